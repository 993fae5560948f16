"""``trifinger-submit campaign``: a benchmark entry, one algorithm's seeds on the robots.

    trifinger-submit campaign create crr-expert --task push --dataset real-expert \\
        --algorithm CRR --seed-repo https://github.com/me/crr@3f2a... --seed-repo ...
    trifinger-submit campaign status crr-expert --wait
    trifinger-submit campaign results crr-expert
    trifinger-submit campaign cancel crr-expert      # and: campaign resume crr-expert
"""

from __future__ import annotations

from typing import Annotated

import typer
from rich.console import Group, RenderableType
from rich.table import Table

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    CampaignPublic,
    CampaignState,
    CampaignSummary,
)
from trifinger_cluster.policy_interface.protocol.names import ClockMode, TaskName

from .cli_common import (
    ClockOption,
    EpisodeLengthOption,
    JsonOption,
    TimeoutOption,
    TokenOption,
    UrlOption,
    follow,
    print_json,
    session,
)
from .cli_format import fmt, state_text
from .exit_codes import ExitCode
from .terminal_text import escape

app = typer.Typer(
    help="Benchmark campaigns: every seed of one algorithm on the same robots.",
    no_args_is_help=True,
)

NameArgument = Annotated[str, typer.Argument(help="The campaign's name.")]


def parse_seed(text: str) -> tuple[str, str]:
    """``URL@COMMIT`` -> (URL, COMMIT); the last ``@`` splits (a ref holds none)."""
    repository, at, ref = text.rpartition("@")
    if not at or not repository or not ref or "/" not in repository:
        raise typer.BadParameter(
            f"{text!r}: give the seed's policy as URL@COMMIT, "
            "e.g. https://github.com/me/crr-policy@3f2a9c1"
        )
    return repository, ref


def robot_names(values: list[str] | None) -> list[str] | None:
    """``--robots a,b --robots c`` -> [a, b, c]."""
    if not values:
        return None
    return [name for value in values for name in value.split(",") if name.strip()]


def progress_text(campaign: CampaignSummary | CampaignPublic) -> str:
    p = campaign.progress
    parts = [f"{p.succeeded} succeeded"]
    for count, word in (
        (p.running, "running"),
        (p.queued, "queued"),
        (p.waiting, "waiting for their robot"),
        (p.failed, "failed"),
        (p.missing, "missing"),
        (p.cancelled, "cancelled"),
        (p.host_error, "ended by host errors"),
    ):
        if count:
            parts.append(f"{count} {word}")
    return f"{p.ended}/{p.n_trials} trials ended: " + ", ".join(parts)


def campaign_table(campaign: CampaignPublic) -> Group:
    head = (
        f"campaign [bold]{escape(campaign.name)}[/bold] ({campaign.state}): "
        f"{escape(campaign.algorithm)} on {campaign.task} / {escape(campaign.dataset)}, "
        f"{len(campaign.seeds)} seeds x {len(campaign.robots)} robots "
        f"(robot set {escape(campaign.robot_set)}: {', '.join(campaign.robots)})"
    )
    table = Table("seed", "robot", "job", "status", "success", "return", "reason")
    for trial in campaign.trials:
        table.add_row(
            str(trial.seed),
            trial.robot,
            str(trial.job_id),
            state_text(trial.status),
            fmt(trial.success),
            fmt(trial.return_, 1),
            escape(trial.reason or ""),
        )
    lines: list[RenderableType] = [head, progress_text(campaign), table]
    if campaign.waiting_reason:
        lines.append(f"[yellow]{escape(campaign.waiting_reason)}[/yellow]")
    return Group(*lines)


def _episode_mean(values: list[tuple[float | None, int]]) -> float | None:
    """The mean over episodes of trials given as (trial mean, episodes)."""
    known = [(v, max(n, 1)) for v, n in values if v is not None]
    total = sum(n for _, n in known)
    return sum(v * n for v, n in known) / total if known else None


def seeds_table(campaign: CampaignPublic) -> Table:
    """Per seed: its commit, its counted trials, and its episode-weighted metrics."""
    table = Table("seed", "repository", "commit", "trials counted", "success", "return")
    for seed in campaign.seeds:
        trials = [t for t in campaign.trials if t.seed == seed.seed and t.success is not None]
        table.add_row(
            str(seed.seed),
            escape(seed.repository),
            escape((seed.commit or seed.ref)[:12]),
            f"{len(trials)}/{len(campaign.robots)}",
            fmt(_episode_mean([(t.success, t.n_episodes) for t in trials])),
            fmt(_episode_mean([(t.return_, t.n_episodes) for t in trials]), 1),
        )
    return table


@app.command("create")
def create(
    name: NameArgument,
    task: Annotated[TaskName, typer.Option("--task", help="push or lift.")],
    dataset: Annotated[
        str, typer.Option("--dataset", help="The training dataset, e.g. real-expert.")
    ],
    algorithm: Annotated[str, typer.Option("--algorithm", help="The leaderboard's row, e.g. CRR.")],
    seed_repo: Annotated[
        list[str],
        typer.Option("--seed-repo", help="One seed's policy as URL@COMMIT; give it once per seed."),
    ],
    robots: Annotated[
        list[str] | None,
        typer.Option("--robots", help="Run on these robots (a,b or repeated); default all."),
    ] = None,
    robot_set: Annotated[
        str | None,
        typer.Option("--robot-set", help="Run on an operator's named set, e.g. holdout."),
    ] = None,
    episodes: Annotated[
        int | None,
        typer.Option(
            "--episodes", min=1, help="Episodes per trial (default: 8 for push, 6 for lift)."
        ),
    ] = None,
    episode_length: EpisodeLengthOption = None,
    clock: ClockOption = ClockMode.REALTIME,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Evaluate every seed of an algorithm on the same robots, each with its goals."""
    seeds = [parse_seed(s) for s in seed_repo]
    with session(url, token, as_json) as cli:
        campaign = cli.client.create_campaign(
            name,
            task,
            dataset,
            algorithm,
            seeds,
            robots=robot_names(robots),
            robot_set=robot_set,
            n_episodes=episodes,
            episode_length=episode_length,
            clock=clock,
        )
        if as_json:
            print_json(campaign)
            return
        cli.out.print(
            f"Created campaign {escape(campaign.name)}: {len(campaign.seeds)} seeds x "
            f"{len(campaign.robots)} robots = {campaign.progress.n_trials} trials "
            f"({', '.join(campaign.robots)})"
        )
        cli.out.print(f"Follow it with: trifinger-submit campaign status {campaign.name} --wait")


@app.command("list")
def list_command(
    url: UrlOption = None, token: TokenOption = None, as_json: JsonOption = False
) -> None:
    """Your campaigns, newest first."""
    with session(url, token, as_json) as cli:
        campaigns = cli.client.list_campaigns()
        if as_json:
            print_json(campaigns)
            return
        table = Table("name", "task", "dataset", "algorithm", "robot set", "state", "progress")
        for c in campaigns:
            table.add_row(
                escape(c.name),
                c.task,
                escape(c.dataset),
                escape(c.algorithm),
                escape(c.robot_set),
                str(c.state),
                progress_text(c),
            )
        cli.out.print(table)


def _exit_code(campaign: CampaignPublic) -> ExitCode:
    if campaign.state is CampaignState.RUNNING:
        return ExitCode.OK
    if campaign.state is CampaignState.CANCELLED:
        return ExitCode.STOPPED
    p = campaign.progress
    return ExitCode.FAILED if p.failed or p.missing else ExitCode.OK


@app.command("status")
def status(
    name: NameArgument,
    wait: Annotated[bool, typer.Option("--wait", help="Wait until every trial has ended.")] = False,
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Where each trial stands (seed x robot), and the campaign's progress."""
    with session(url, token, as_json) as cli:

        def show(campaign: CampaignPublic) -> None:
            if as_json:
                print_json(campaign)
            else:
                cli.out.print(campaign_table(campaign))

        campaign = follow(
            cli,
            lambda: cli.client.get_campaign(name),
            lambda c: wait and c.state is CampaignState.RUNNING,
            progress_text,
            show,
            timeout,
            f"campaign {name}",
        )
        show(campaign)
    raise typer.Exit(_exit_code(campaign) if wait else ExitCode.OK)


@app.command("results")
def results(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Each seed's success rate and return over its counted trials, and the campaign's
    row of its leaderboard."""
    with session(url, token, as_json) as cli:
        campaign = cli.client.get_campaign(name)
        board = cli.client.leaderboard(
            campaign.task, campaign.dataset, robot_set=campaign.robot_set
        )
        row = next((r for r in board.rows if r.campaign == campaign.name), None)
        if as_json:
            print_json({"campaign": campaign, "leaderboard_row": row})
            return
        cli.out.print(campaign_table(campaign))
        cli.out.print(seeds_table(campaign))
        if row is None:
            cli.out.print(
                f"not on the leaderboard {campaign.task}/{campaign.dataset}: a newer campaign "
                f"of {campaign.algorithm} is, or this one is cancelled"
            )
        elif row.cell.mean is not None:
            cli.out.print(
                f"success over seeds: {row.cell.mean:.3f} ± {fmt(row.cell.std)} "
                f"(ddof={board.ddof}, {len(row.cell.values)} of {row.n_seeds} seeds, "
                f"{row.n_counted} trials counted, "
                f"{row.n_failed} failed, {row.n_missing} missing)"
            )


def _act(name: str, url: str | None, token: str | None, as_json: bool, resume: bool) -> None:
    with session(url, token, as_json) as cli:
        act = cli.client.resume_campaign if resume else cli.client.cancel_campaign
        campaign = act(name)
        if as_json:
            print_json(campaign)
            return
        verb = "Resumed" if resume else "Cancelled"
        cli.out.print(f"{verb} campaign {escape(name)}: {progress_text(campaign)}")


@app.command("cancel")
def cancel(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Cancel the trials that have not ended; the succeeded ones keep their results.

    A trial whose run had started is decided by that run: it ends cancelled, counts as
    failed on the leaderboard, and resume does not run it again."""
    _act(name, url, token, as_json, resume=False)


@app.command("resume")
def resume(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Queue again, each on its own robot, the trials cancelled before their run
    started, the missing ones and those host errors ended."""
    _act(name, url, token, as_json, resume=True)
