"""The benchmark API (``/api/v1/campaigns``, ``/api/v1/leaderboards``, ``/api/v1/robot-sets``,
``/api/v1/datasets``): campaigns, the leaderboards built from them, the named robot sets
they run on and the datasets' reference values.

A *campaign* is one benchmark entry: an algorithm trained on a dataset, one submission per
training seed. Each seed is evaluated on the same robots, each robot with its own fixed
goals (one job per robot and seed: a *trial*). A *leaderboard* compares the algorithms
of one task and dataset: per seed the metric over its trials, then mean ± std over the
seeds, the best in bold, a star where Welch's t-test says the best is significantly
better (see ``docs/benchmarks.md``).
"""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Annotated

from pydantic import BaseModel, ConfigDict, Field, StringConstraints

from ..tasks import MAX_EPISODE_STEPS
from .names import ClockMode, TaskName
from .researcher_api import TrialStatus
from .robot_api import StoredText

#: A campaign, dataset, algorithm or robot-set name: it appears in URLs, file names and
#: LaTeX tables, so only letters, digits and ``.``, ``_``, ``-``, ``+``.
Label = Annotated[
    str,
    StringConstraints(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9][A-Za-z0-9._+-]*$"),
]

#: The std over seeds is the sample std (ddof=1), the estimate Welch's test itself uses.
#: The paper does not say which it used; every export states it.
DEFAULT_DDOF = 1
#: The robot set of a campaign given no named set: the robots in service at its creation
#: (or the robots it names).
STANDARD_ROBOT_SET = "standard"


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


# -- campaigns ----------------------------------------------------------------------


class SeedSubmission(_Request):
    """One training seed's policy: a repository and its commit (or a tag or branch, which
    is resolved to a commit when the seed's jobs are fetched)."""

    repository: StoredText = Field(min_length=1, max_length=2048, description="Git URL (https)")
    ref: StoredText = Field(min_length=1, max_length=255, description="Commit, tag or branch")


class CampaignCreate(_Request):
    """``POST /campaigns``: evaluate every seed of one algorithm on a robot set."""

    name: Label
    task: TaskName
    dataset: Label = Field(description="The dataset it was trained on, e.g. real-expert")
    algorithm: Label = Field(description="The leaderboard's row, e.g. CRR")
    seeds: list[SeedSubmission] = Field(min_length=1, max_length=20)
    #: run on these robots (default: every robot in service)
    robots: list[Label] | None = Field(default=None, min_length=1, max_length=32)
    #: run on an operator's named robot set (e.g. the hold-out robot)
    robot_set: Label | None = None
    #: episodes per trial, each with the next of the robot's goals; None is the task's
    #: (the paper's 8 for Push, 6 for Lift)
    n_episodes: int | None = Field(default=None, ge=1, le=100)
    #: steps per episode (short drills); None is the task's
    episode_length: int | None = Field(default=None, ge=1, le=MAX_EPISODE_STEPS)
    clock: ClockMode = ClockMode.REALTIME


class CampaignState(enum.StrEnum):
    RUNNING = "running"
    #: every trial has ended: succeeded, failed or missing
    FINISHED = "finished"
    #: cancelled by its owner; ``resume`` queues its unfinished trials again
    CANCELLED = "cancelled"


class CampaignTrial(_Answer):
    """One seed on one robot: its current job (earlier ones were cancelled or missing)."""

    seed: int
    robot: str
    job_id: int
    status: TrialStatus
    #: the job's error, or why it waits
    reason: str | None
    #: the campaign's metrics of this trial's episodes (None before it succeeded)
    success: float | None
    return_: float | None = Field(alias="return")
    n_episodes: int

    model_config = ConfigDict(extra="ignore", frozen=True, populate_by_name=True)


class CampaignSeed(_Answer):
    seed: int
    repository: str
    ref: str
    #: the commit the seed's first fetched job ran (None before any was fetched)
    commit: str | None
    evaluation_id: int


class CampaignProgress(_Answer):
    n_trials: int
    succeeded: int
    running: int
    queued: int
    #: queued for a robot that is out of service
    waiting: int
    failed: int
    missing: int
    cancelled: int
    #: ended by host errors on every attempt (resume runs them again)
    host_error: int

    @property
    def ended(self) -> int:
        return self.succeeded + self.failed + self.missing + self.cancelled + self.host_error


class CampaignPublic(_Answer):
    id: int
    name: str
    owner: str
    task: TaskName
    dataset: str
    algorithm: str
    robot_set: str
    robots: list[str]
    clock: ClockMode
    n_episodes: int
    episode_length: int | None
    state: CampaignState
    created_at: datetime
    cancelled_at: datetime | None
    progress: CampaignProgress
    seeds: list[CampaignSeed]
    #: seed by seed, robot by robot
    trials: list[CampaignTrial]
    #: why it is not finishing, while a trial waits for its robot
    waiting_reason: str | None


class CampaignSummary(_Answer):
    """A campaign in a list: no trials."""

    id: int
    name: str
    owner: str
    task: TaskName
    dataset: str
    algorithm: str
    robot_set: str
    state: CampaignState
    created_at: datetime
    progress: CampaignProgress


# -- leaderboards ---------------------------------------------------------------------


class LeaderboardMetric(enum.StrEnum):
    """What a leaderboard compares: a seed's value is its trials' episode mean."""

    SUCCESS = "success"
    RETURN = "return"


class Comparison(enum.StrEnum):
    """Whom the best algorithm must beat for its star: every other (the paper's Push
    tables) or the second best (its Lift tables)."""

    ALL_OTHERS = "all-others"
    SECOND_BEST = "second-best"


class LeaderboardCell(_Answer):
    """One algorithm in one comparison group: mean ± std over its seeds' values."""

    #: one value per seed with results, in seed order
    values: list[float]
    mean: float | None
    std: float | None
    #: the best mean of its group (ties are all bold)
    bold: bool
    #: 0, 1 (``*``: p < 0.05) or 2 (``**``: p < 0.01); only the best cell has stars
    stars: int
    #: Welch's p-value behind the stars (the largest over the compared algorithms);
    #: None where there is no test: not the best, the best tied, no other algorithm,
    #: fewer than 2 seeds on a side, or scipy's NaN
    p_value: float | None


class LeaderboardRow(_Answer):
    algorithm: str
    campaign: str
    cell: LeaderboardCell
    #: the mean divided by the dataset's reference value (None without one)
    normalised: float | None
    #: the campaign's seeds; ``cell.values`` holds those with a counted trial
    n_seeds: int
    #: trials (seed x robot) in the values, and those left out: failed (the policy's
    #: result) and missing (no result: the robot stayed out of service, or host errors
    #: ended every attempt)
    n_counted: int
    n_failed: int
    n_missing: int
    #: robot -> mean ± std over seeds of this robot's trials (the per-robot view)
    per_robot: dict[str, LeaderboardCell]
    #: fraction of the counted episodes whose goal is achieved, per time bin of
    #: ``LeaderboardPublic.curve_bin_s`` seconds (empty without such data)
    momentary_success: list[float]

    @property
    def seeds_text(self) -> str:
        """The seeds the mean is over: "5", or "3/5" when only 3 of the 5 have results."""
        with_values = len(self.cell.values)
        return str(with_values) if with_values == self.n_seeds else f"{with_values}/{self.n_seeds}"


class LeaderboardPublic(_Answer):
    """``GET /leaderboards/{task}/{dataset}``: rows are algorithms."""

    task: TaskName
    dataset: str
    robot_set: str
    metric: LeaderboardMetric
    comparison: Comparison
    ddof: int
    #: the dataset's own mean of ``metric`` (the 'data' column), and where it came from
    data: float | None
    data_source: str | None
    rows: list[LeaderboardRow]
    #: every robot of any row, sorted (the per-robot view's columns)
    robots: list[str]
    curve_bin_s: float


class TaskTableRow(_Answer):
    dataset: str
    data: float | None
    data_source: str | None
    #: algorithm -> its cell (None: no campaign of it on this dataset)
    cells: dict[str, LeaderboardCell | None]


class TaskTablePublic(_Answer):
    """``GET /leaderboards/{task}``: the paper's table, rows are datasets, columns the
    'data' value and then the algorithms; bold and stars within each row."""

    task: TaskName
    robot_set: str
    metric: LeaderboardMetric
    comparison: Comparison
    ddof: int
    algorithms: list[str]
    rows: list[TaskTableRow]
    #: algorithm -> its mean over datasets of (mean / data), over the datasets that
    #: have both (None: none has)
    normalised: dict[str, float | None]
    #: algorithm -> how many datasets its normalised value averages
    normalised_over: dict[str, int]


class LeaderboardIndexEntry(_Answer):
    task: TaskName
    dataset: str
    robot_set: str
    algorithms: list[str]


# -- robot sets and dataset reference values ------------------------------------------


class RobotSetDefine(_Request):
    """``PUT /robot-sets/{name}`` (operators): e.g. the hold-out robot of the benchmark."""

    robots: list[Label] = Field(min_length=1, max_length=32)
    description: StoredText = Field(default="", max_length=500)


class RobotSetPublic(_Answer):
    name: str
    robots: list[str]
    description: str


class DatasetReferenceSet(_Request):
    """``PUT /datasets/{task}/{dataset}/reference`` (operators): the dataset's own mean
    success rate and return (its 'data' column)."""

    success: float | None = Field(default=None, ge=0.0, le=1.0)
    return_: float | None = Field(default=None, alias="return")
    note: StoredText = Field(default="", max_length=500)

    model_config = ConfigDict(extra="forbid", populate_by_name=True)


class DatasetReferencePublic(_Answer):
    task: TaskName
    dataset: str
    #: metric -> value
    values: dict[str, float]
    #: where the values come from ("operator: <name>"; a data-collection campaign later)
    source: str
    note: str
    updated_at: datetime
