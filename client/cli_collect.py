"""``trifinger-submit collect`` and ``trifinger-submit dataset``: record a dataset on the
robots, then merge it into the files the field's loaders read.

    trifinger-submit collect create push-expert --repo https://github.com/me/expert@3f2a9c1 \\
        --task push --episodes 3840 [--noise 0.2:8] [--images --clock fast] [--robots a,b]
    trifinger-submit collect status push-expert --wait
    trifinger-submit collect cancel push-expert
    trifinger-submit dataset build push-expert --out data/push-expert
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.console import Group, RenderableType
from rich.table import Table

from trifinger_cluster.policy_interface.protocol.collection_api import (
    CollectionJob,
    CollectionPublic,
    CollectionState,
    CollectionSummary,
    DatasetPublic,
)
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import ClockMode, TaskName

from .cli_campaign import parse_seed, robot_names
from .cli_common import (
    FOLLOW_POLL_S,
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
from .cli_format import state_text
from .collections_client import DatasetBuildFailed, DatasetMismatch
from .exit_codes import ExitCode
from .terminal_text import escape

app = typer.Typer(
    help="Data-collection campaigns: record episodes of a policy until a target is reached.",
    no_args_is_help=True,
)
dataset_app = typer.Typer(
    help="A collection's dataset: merged on the server, downloaded and checked.",
    no_args_is_help=True,
)

NameArgument = Annotated[str, typer.Argument(help="The collection's name.")]
NoiseOption = Annotated[
    str | None,
    typer.Option(
        "--noise",
        help="Gaussian action noise AMPLITUDE:PERIOD (Nm : steps), e.g. 0.2:8; added by the "
        "robot, not the policy.",
        show_default=False,
    ),
]
ImagesOption = Annotated[
    bool, typer.Option("--images", help="Record the cameras' images (needs --clock fast).")
]


def parse_noise(text: str | None) -> ActionNoise | None:
    """``--noise AMPLITUDE:PERIOD``; a bad value is a usage error that says the form."""
    if text is None:
        return None
    try:
        return ActionNoise.parse(text)
    except ValueError as error:
        raise typer.BadParameter(str(error)) from None


def duration_text(seconds: float | None) -> str:
    if seconds is None:
        return "-"
    minutes, secs = divmod(round(seconds), 60)
    hours, minutes = divmod(minutes, 60)
    return f"{hours}h{minutes:02d}m" if hours else f"{minutes}m{secs:02d}s"


def progress_text(collection: CollectionSummary | CollectionPublic) -> str:
    p = collection.progress
    parts = [
        f"{p.episodes}/{p.target_episodes} episodes",
        f"{p.transitions:,} transitions",
        f"{p.hours:.2f} h",
    ]
    if p.episodes_pending:
        parts.append(f"{p.episodes_pending} pending in {p.jobs_pending} jobs")
    if p.episodes_host_error:
        parts.append(f"{p.episodes_host_error} left out (host errors)")
    if p.episodes_self_test_failed:
        parts.append(f"{p.episodes_self_test_failed} flagged (self-test failed)")
    if p.eta_s is not None:
        parts.append(f"ETA {duration_text(p.eta_s)}")
    return ", ".join(parts)


def jobs_table(jobs: list[CollectionJob]) -> Table:
    table = Table("job", "robot", "state", "use", "completed", "self-test", "error")
    for job in jobs:
        self_test = {None: "-", True: "passed", False: "[red]failed[/red]"}[job.self_test_passed]
        table.add_row(
            str(job.job_id),
            job.robot or "-",
            state_text(job.state),
            str(job.use),
            str(job.n_completed),
            self_test,
            escape(job.error or ""),
        )
    return table


def collection_view(collection: CollectionPublic) -> Group:
    noise = "none" if collection.action_noise is None else f"{collection.action_noise} (Nm:steps)"
    head = (
        f"collection [bold]{escape(collection.name)}[/bold] ({collection.state}): "
        f"{collection.task}, {escape(collection.repository)}@{escape(collection.ref)}\n"
        f"robots {', '.join(collection.robots)}; {collection.episodes_per_job} episodes per "
        f"job; clock {collection.clock}; action noise {noise}; "
        f"images {'yes' if collection.record_images else 'no'}"
    )
    table = jobs_table(collection.jobs)
    lines: list[RenderableType] = [head, progress_text(collection), table]
    hidden = collection.jobs_total - len(collection.jobs)
    if hidden > 0:
        lines.append(
            f"the newest {len(collection.jobs)} of its {collection.jobs_total} jobs; "
            f"`trifinger-submit collect jobs {collection.name}` lists all of them"
        )
    if collection.reason:
        lines.append(f"[red]{escape(collection.reason)}[/red]")
    return Group(*lines)


@app.command("create")
def create(
    name: NameArgument,
    repo: Annotated[str, typer.Option("--repo", help="The policy as URL@COMMIT.")],
    task: Annotated[TaskName, typer.Option("--task", help="push or lift.")],
    episodes: Annotated[
        int | None, typer.Option("--episodes", min=1, help="Target: this many episodes.")
    ] = None,
    hours: Annotated[
        float | None,
        typer.Option("--hours", min=0.0, help="Target: this many hours of robot time."),
    ] = None,
    noise: NoiseOption = None,
    images: ImagesOption = False,
    robots: Annotated[
        list[str] | None,
        typer.Option("--robots", help="Record on these robots (a,b or repeated); default all."),
    ] = None,
    episodes_per_job: Annotated[
        int | None,
        typer.Option(
            "--episodes-per-job", min=1, help="Episodes per job (default: 8 push, 6 lift)."
        ),
    ] = None,
    episode_length: EpisodeLengthOption = None,
    clock: ClockOption = ClockMode.REALTIME,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Record episodes of a policy across the robots until the target is reached."""
    if (episodes is None) == (hours is None):
        raise typer.BadParameter("give the target as --episodes N or --hours H (one of them)")
    repository, ref = parse_seed(repo)
    action_noise = parse_noise(noise)
    with session(url, token, as_json) as cli:
        collection = cli.client.create_collection(
            name,
            repository,
            ref,
            task,
            target_episodes=episodes,
            target_hours=hours,
            robots=robot_names(robots),
            episodes_per_job=episodes_per_job,
            episode_length=episode_length,
            clock=clock,
            action_noise=action_noise,
            record_images=images,
        )
        if as_json:
            print_json(collection)
            return
        cli.out.print(
            f"Created collection {escape(collection.name)}: "
            f"{collection.progress.target_episodes} episodes on {', '.join(collection.robots)}, "
            f"{collection.episodes_per_job} per job"
        )
        cli.out.print(f"Follow it with: trifinger-submit collect status {collection.name} --wait")


@app.command("list")
def list_command(
    url: UrlOption = None, token: TokenOption = None, as_json: JsonOption = False
) -> None:
    """Your collections, newest first."""
    with session(url, token, as_json) as cli:
        collections = cli.client.list_collections()
        if as_json:
            print_json(collections)
            return
        table = Table("name", "task", "state", "progress")
        for c in collections:
            table.add_row(escape(c.name), c.task, str(c.state), progress_text(c))
        cli.out.print(table)


def _exit_code(collection: CollectionPublic) -> ExitCode:
    return {
        CollectionState.FAILED: ExitCode.FAILED,
        CollectionState.CANCELLED: ExitCode.STOPPED,
    }.get(collection.state, ExitCode.OK)


@app.command("status")
def status(
    name: NameArgument,
    wait: Annotated[
        bool, typer.Option("--wait", help="Wait until the target is recorded.")
    ] = False,
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Progress (episodes, transitions, hours, ETA) and every job of the collection."""
    with session(url, token, as_json) as cli:

        def show(collection: CollectionPublic) -> None:
            if as_json:
                print_json(collection)
            else:
                cli.out.print(collection_view(collection))

        collection = follow(
            cli,
            lambda: cli.client.get_collection(name),
            lambda c: wait and c.state is CollectionState.RUNNING,
            progress_text,
            show,
            timeout,
            f"collection {name}",
        )
        show(collection)
    raise typer.Exit(_exit_code(collection) if wait else ExitCode.OK)


@app.command("jobs")
def jobs_command(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Every job of the collection, newest first (status shows the newest 100)."""
    with session(url, token, as_json) as cli:
        jobs = cli.client.all_collection_jobs(name)
        if as_json:
            print_json(jobs)
            return
        cli.out.print(jobs_table(jobs))


@app.command("cancel")
def cancel(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Stop submitting jobs; queued ones end now, running ones at their next heartbeat.
    The episodes recorded so far stay, and can still be built into a dataset."""
    with session(url, token, as_json) as cli:
        collection = cli.client.cancel_collection(name)
        if as_json:
            print_json(collection)
            return
        cli.out.print(f"Cancelled collection {escape(name)}: {progress_text(collection)}")


# -- trifinger-submit dataset -------------------------------------------------------


def _dataset_line(dataset: DatasetPublic) -> str:
    size = sum(f.size for f in dataset.files)
    return (
        f"dataset of {dataset.collection}: {dataset.state}, {dataset.episodes} episodes, "
        f"{dataset.transitions:,} transitions, {len(dataset.files)} files, {size / 1e6:.1f} MB"
    )


@dataset_app.command("build")
def build(
    name: NameArgument,
    out: Annotated[Path, typer.Option("--out", help="Folder to put the dataset in.")],
    include_failed_self_test: Annotated[
        bool,
        typer.Option(
            "--include-failed-self-test",
            help="Also take the episodes of jobs whose robot then failed its self-test "
            "(flagged in the provenance).",
        ),
    ] = False,
    minari: Annotated[
        bool, typer.Option("--minari/--no-minari", help="Write the Minari dataset too.")
    ] = True,
    timeout: TimeoutOption = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Merge the collection's episodes on the server, then download them into --out:
    NAME.zarr (trifinger_rl_datasets' store), NAME.hdf5 (D4RL keys), minari/ and card/."""
    with session(url, token, as_json) as cli:
        cli.client.build_dataset(
            name, include_failed_self_test=include_failed_self_test, minari=minari
        )
        cli.info(f"building the dataset of {name} on the server ...")
        try:
            dataset = cli.client.wait_dataset(name, timeout=timeout, poll_s=FOLLOW_POLL_S)
            done = cli.client.download_dataset(name, out)
        except DatasetBuildFailed as error:
            cli.fail(ExitCode.FAILED, str(error))
        except DatasetMismatch as error:
            cli.fail(ExitCode.FAILED, f"the download is damaged: {error}; run it again")
        except TimeoutError as error:
            cli.fail(
                ExitCode.STOPPED,
                f"{error}; it keeps building (trifinger-submit dataset "
                f"download {name} --out {out} once it is ready)",
            )
        if as_json:
            print_json({"dataset": dataset, "folder": str(done.folder)})
            return
        cli.out.print(_dataset_line(dataset))
        cli.out.print(f"Downloaded to {escape(str(done.folder))} (every file's SHA-256 checked)")


@dataset_app.command("download")
def download(
    name: NameArgument,
    out: Annotated[Path, typer.Option("--out", help="Folder to put the dataset in.")],
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Download the collection's last built dataset into --out, checked."""
    with session(url, token, as_json) as cli:
        try:
            done = cli.client.download_dataset(name, out)
        except DatasetBuildFailed as error:
            cli.fail(
                ExitCode.FAILED,
                str(error),
                f"build it with: trifinger-submit dataset build {name} --out {out}",
            )
        except DatasetMismatch as error:
            cli.fail(ExitCode.FAILED, f"the download is damaged: {error}; run it again")
        if as_json:
            print_json({"folder": str(done.folder), "files": done.files, "size": done.size})
            return
        cli.out.print(f"Downloaded {done.files} files ({done.size / 1e6:.1f} MB) to {out}")


@dataset_app.command("status")
def dataset_status(
    name: NameArgument,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """The collection's last dataset build and its files."""
    with session(url, token, as_json) as cli:
        dataset = cli.client.get_dataset(name)
        if as_json:
            print_json(dataset)
            return
        cli.out.print(_dataset_line(dataset))
        if dataset.error:
            cli.out.print(f"[red]{escape(dataset.error)}[/red]")
        table = Table("file", "bytes", "sha256")
        for f in dataset.files:
            table.add_row(escape(f.name), str(f.size), f.sha256[:16])
        cli.out.print(table)
