"""Leaderboards: the campaigns of one task and dataset (on one robot set), compared.

Each algorithm's row comes from its owner's newest campaign of it that is not cancelled;
two researchers' campaigns of one algorithm label are two rows, "CRR (alice)" and
"CRR (bob)", so that nobody replaces another's entry. A seed's value
is the metric over the episodes of its counted trials (those whose job succeeded;
failed and missing trials are counted beside, never as zeros; a trial is decided by its
first run that started, ``campaigns.decides_its_trial``); the row is mean ± std over
seeds (``leaderboard_stats.score_group``). The per-robot view does the same with each
robot's trials alone. The statistics, exports and plots are pure functions of the
answer models (``leaderboard_stats``, ``leaderboard_export``, ``leaderboard_plots``);
this module only gathers their input from the database, in one query per board.
"""

from __future__ import annotations

from collections import defaultdict
from dataclasses import dataclass, field

from sqlalchemy import select
from sqlalchemy.orm import Session, joinedload

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DEFAULT_DDOF,
    STANDARD_ROBOT_SET,
    Comparison,
    LeaderboardIndexEntry,
    LeaderboardMetric,
    LeaderboardPublic,
    LeaderboardRow,
    TaskTablePublic,
    TaskTableRow,
)
from trifinger_cluster.policy_interface.protocol.names import TaskName
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, TICKS_PER_STEP

from .campaigns import Trial, campaign_trials, decides_its_trial, trial_episodes, trial_metric
from .dataset_references import reference_for
from .leaderboard_stats import average_normalised, normalise, pool_curves, score_group
from .models import Campaign
from .schemas import TrialStatus

#: whom the best must beat for a star, as in the paper's tables: every other algorithm
#: on Push, the second best on Lift
PAPER_COMPARISON = {TaskName.PUSH: Comparison.ALL_OTHERS, TaskName.LIFT: Comparison.SECOND_BEST}
STEP_SECONDS = TICKS_PER_STEP / TICKS_PER_SECOND


@dataclass
class AlgorithmResults:
    """One campaign's values, ready for the statistics."""

    campaign: Campaign
    #: the row's name: the algorithm, with the owner when another owner has one too
    label: str = ""
    #: one value per seed that has a counted trial, in seed order
    seed_values: list[float] = field(default_factory=list)
    #: robot -> one value per seed whose trial on that robot counted
    robot_values: dict[str, list[float]] = field(default_factory=dict)
    #: the campaign's seeds, with values or not
    n_seeds: int = 0
    n_counted: int = 0
    n_failed: int = 0
    n_missing: int = 0
    #: the counted trials' momentary-success curves, each with its number of episodes
    curves: list[tuple[list[float], int]] = field(default_factory=list)
    curve_bin_steps: int | None = None


def _weighted_mean(pairs: list[tuple[float, int]]) -> float:
    """The mean over episodes of trials given as (trial mean, episodes)."""
    weights = [max(n, 1) for _, n in pairs]
    return sum(v * w for (v, _), w in zip(pairs, weights, strict=True)) / sum(weights)


def algorithm_results(campaign: Campaign, trials: list[Trial], metric: str) -> AlgorithmResults:
    results = AlgorithmResults(campaign)
    per_seed: dict[int, list[tuple[float, int]]] = defaultdict(list)
    per_robot: dict[str, dict[int, float]] = defaultdict(dict)
    for trial in trials:
        status = trial.status
        if status is TrialStatus.FAILED or (
            # its run started, so it is the trial's result: no re-roll hides it
            status is TrialStatus.CANCELLED and decides_its_trial(trial.job)
        ):
            results.n_failed += 1
        elif status in (TrialStatus.MISSING, TrialStatus.HOST_ERROR):
            results.n_missing += 1
        value = trial_metric(trial.job, metric)
        if value is None:
            continue
        seed = trial.evaluation.seed
        assert seed is not None
        episodes = trial_episodes(trial.job)
        results.n_counted += 1
        per_seed[seed].append((value, episodes))
        per_robot[trial.robot][seed] = value
        summary = trial.job.results_summary or {}
        curve = summary.get("momentary_success_curve")
        if isinstance(curve, list) and curve:
            results.curves.append(([float(v) for v in curve], episodes))
            results.curve_bin_steps = results.curve_bin_steps or summary.get("curve_bin_steps")
    results.n_seeds = len({trial.evaluation.seed for trial in trials})
    results.seed_values = [_weighted_mean(per_seed[s]) for s in sorted(per_seed)]
    results.robot_values = {
        robot: [values[s] for s in sorted(values)] for robot, values in sorted(per_robot.items())
    }
    return results


def _entries(
    session: Session, task: TaskName, robot_set: str, dataset: str | None = None
) -> list[Campaign]:
    """The newest campaign that is not cancelled of each (dataset, algorithm, owner)."""
    query = (
        select(Campaign)
        .where(
            Campaign.task == task.value,
            Campaign.robot_set == robot_set,
            Campaign.cancelled_at.is_(None),
        )
        .options(joinedload(Campaign.user))
        .order_by(Campaign.id)
    )
    if dataset is not None:
        query = query.where(Campaign.dataset == dataset)
    newest: dict[tuple[str, str, int], Campaign] = {}
    for campaign in session.scalars(query):
        newest[(campaign.dataset, campaign.algorithm, campaign.user_id)] = campaign
    return sorted(newest.values(), key=lambda c: (c.dataset, c.algorithm.lower()))


def _all_results(
    session: Session, campaigns: list[Campaign], metric: LeaderboardMetric
) -> list[AlgorithmResults]:
    trials = campaign_trials(session, campaigns)
    results = [algorithm_results(c, trials.get(c.id, []), metric.value) for c in campaigns]
    owners: dict[str, set[int]] = defaultdict(set)
    for c in campaigns:
        owners[c.algorithm].add(c.user_id)
    for r in results:
        shared = len(owners[r.campaign.algorithm]) > 1
        r.label = (
            f"{r.campaign.algorithm} ({r.campaign.user.name})" if shared else r.campaign.algorithm
        )
    return results


def leaderboard(
    session: Session,
    task: TaskName,
    dataset: str,
    robot_set: str = STANDARD_ROBOT_SET,
    metric: LeaderboardMetric = LeaderboardMetric.SUCCESS,
    comparison: Comparison | None = None,
    ddof: int = DEFAULT_DDOF,
) -> LeaderboardPublic:
    comparison = comparison or PAPER_COMPARISON[task]
    results = _all_results(session, _entries(session, task, robot_set, dataset), metric)
    cells = score_group({r.label: r.seed_values for r in results}, comparison, ddof)
    robots = sorted({robot for r in results for robot in r.campaign.robots})
    per_robot = {
        robot: score_group(
            {r.label: r.robot_values.get(robot, []) for r in results},
            comparison,
            ddof,
        )
        for robot in robots
    }
    reference = reference_for(session, task.value, dataset)
    data = None if reference is None else reference.values.get(metric.value)
    rows = [
        LeaderboardRow(
            algorithm=r.label,
            campaign=r.campaign.name,
            cell=cells[r.label],
            normalised=normalise(cells[r.label].mean, data),
            n_seeds=r.n_seeds,
            n_counted=r.n_counted,
            n_failed=r.n_failed,
            n_missing=r.n_missing,
            per_robot={
                robot: per_robot[robot][r.label] for robot in robots if robot in r.campaign.robots
            },
            momentary_success=pool_curves(r.curves),
        )
        for r in results
    ]
    # ranked: the best mean first, algorithms without results last
    rows.sort(key=lambda row: (row.cell.mean is None, -(row.cell.mean or 0.0), row.algorithm))
    bin_steps = next((r.curve_bin_steps for r in results if r.curve_bin_steps), None)
    return LeaderboardPublic(
        task=task,
        dataset=dataset,
        robot_set=robot_set,
        metric=metric,
        comparison=comparison,
        ddof=ddof,
        data=data,
        data_source=None if reference is None else reference.source,
        rows=rows,
        robots=robots,
        curve_bin_s=(bin_steps or 0) * STEP_SECONDS,
    )


def task_table(
    session: Session,
    task: TaskName,
    robot_set: str = STANDARD_ROBOT_SET,
    metric: LeaderboardMetric = LeaderboardMetric.SUCCESS,
    comparison: Comparison | None = None,
    ddof: int = DEFAULT_DDOF,
) -> TaskTablePublic:
    """The paper's table of a task: a row per dataset, a column per algorithm."""
    comparison = comparison or PAPER_COMPARISON[task]
    results = _all_results(session, _entries(session, task, robot_set), metric)
    algorithms = sorted({r.label for r in results}, key=str.lower)
    by_dataset: dict[str, list[AlgorithmResults]] = defaultdict(list)
    for r in results:
        by_dataset[r.campaign.dataset].append(r)
    rows = []
    normalised: dict[str, dict[str, float | None]] = defaultdict(dict)
    for dataset, entries in sorted(by_dataset.items()):
        cells = score_group({r.label: r.seed_values for r in entries}, comparison, ddof)
        reference = reference_for(session, task.value, dataset)
        data = None if reference is None else reference.values.get(metric.value)
        for algorithm, cell in cells.items():
            normalised[algorithm][dataset] = normalise(cell.mean, data)
        rows.append(
            TaskTableRow(
                dataset=dataset,
                data=data,
                data_source=None if reference is None else reference.source,
                cells={a: cells.get(a) for a in algorithms},
            )
        )
    averages = {a: average_normalised(normalised[a]) for a in algorithms}
    return TaskTablePublic(
        task=task,
        robot_set=robot_set,
        metric=metric,
        comparison=comparison,
        ddof=ddof,
        algorithms=algorithms,
        rows=rows,
        normalised={a: averages[a][0] for a in algorithms},
        normalised_over={a: averages[a][1] for a in algorithms},
    )


def leaderboard_index(session: Session) -> list[LeaderboardIndexEntry]:
    """Every (task, dataset, robot set) that has a campaign, with its algorithms."""
    boards: dict[tuple[str, str, str], set[str]] = defaultdict(set)
    for task, dataset, robot_set, algorithm in session.execute(
        select(Campaign.task, Campaign.dataset, Campaign.robot_set, Campaign.algorithm).where(
            Campaign.cancelled_at.is_(None)
        )
    ):
        boards[(task, dataset, robot_set)].add(algorithm)
    return [
        LeaderboardIndexEntry(
            task=task, dataset=dataset, robot_set=robot_set, algorithms=sorted(algos, key=str.lower)
        )
        for (task, dataset, robot_set), algos in sorted(boards.items())
    ]
