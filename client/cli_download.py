"""``trifinger-submit download``: a job's files with progress bars, resumed and checked.

Every file of the job is fetched, its episode videos (``episode-000.mp4``, ...) too. They
are rendered by the robot after the job has ended, so they may not be there yet:
download says so (run it again later), or waits for them with ``--wait-videos``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TaskID,
    TextColumn,
    TransferSpeedColumn,
)

from .api import Artifact, DownloadResult, Job, VideoState
from .cli_common import Cli, JsonOption, TokenOption, UrlOption, print_json, session
from .cli_format import video_note, video_text
from .exit_codes import ExitCode
from .terminal_text import escape

EXAMPLES = """\b
Examples:
  trifinger-submit download 42                        # every file, into ./job-42
  trifinger-submit download 42 --only episodes.hdf5 --to data/
  trifinger-submit download 42 --wait-videos --timeout 600   # once the videos are there"""


def download(
    job: Annotated[int, typer.Argument(help="The job id.")],
    to: Annotated[
        Path | None, typer.Option("--to", help="Folder (default: ./job-JOB).", show_default=False)
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option("--only", help="Only this file (repeatable).", show_default=False),
    ] = None,
    wait_videos: Annotated[
        bool,
        typer.Option(
            "--wait-videos",
            help="First wait until the episode videos are rendered (or will not be).",
        ),
    ] = False,
    timeout: Annotated[
        float | None,
        typer.Option(
            "--timeout",
            min=0,
            show_default=False,
            help="With --wait-videos: wait at most this many seconds, then download what "
            "there is and exit 4.",
        ),
    ] = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Download the job's files, its episode videos too, with a progress bar; resumes,
    checks each sha256."""
    if timeout is not None and not wait_videos:
        raise typer.BadParameter("--timeout bounds --wait-videos: pass both, or neither")
    folder = to if to is not None else Path(f"job-{job}")
    with session(url, token, as_json) as cli:
        found = cli.client.get_job(job)
        if wait_videos and not found.video_state.is_settled:
            cli.info(f"waiting for the videos of job {job}: {video_text(found)}")
            found = cli.client.wait_videos(job, timeout=timeout)
        # listed after the wait: the videos uploaded meanwhile are in it
        artifacts = _chosen(cli, found, cli.client.list_artifacts(job), only)
        folder.mkdir(parents=True, exist_ok=True)
        bars = Progress(
            TextColumn("{task.description}"),
            BarColumn(),
            DownloadColumn(),
            TransferSpeedColumn(),
            console=cli.err if as_json else cli.out,
            disable=as_json or not cli.out.is_terminal,
        )
        with bars:
            done = [_fetch(cli, bars, job, artifact, folder) for artifact in artifacts]
        waited_out = wait_videos and not found.video_state.is_settled
        if as_json:
            print_json(
                {
                    "job": job,
                    "folder": str(folder),
                    "files": done,
                    "video_state": found.video_state,
                    "video_message": found.video_message,
                }
            )
        elif waited_out:
            cli.err.print(
                f"the videos of job {job} are still {found.video_state.value} after "
                f"{timeout or 0:g} s; the other files are downloaded: run this again later "
                "for the videos"
            )
        elif not only:
            _say_videos(cli, found)
    if waited_out:
        raise typer.Exit(ExitCode.STOPPED)


def _say_videos(cli: Cli, job: Job) -> None:
    """What is missing of the videos, and how to get it."""
    state = job.video_state
    if state in (VideoState.PENDING, VideoState.RENDERING):
        cli.out.print(
            f"the videos of job {job.id} are still being rendered ({state.value}: "
            f"{escape(video_note(job))}); "
            f"run `trifinger-submit download {job.id}` again later to fetch them, or add "
            "--wait-videos to wait for them"
        )
    elif state is VideoState.UNAVAILABLE:
        cli.out.print(f"job {job.id} has no videos: {video_text(job)}")


def _chosen(
    cli: Cli, found: Job, artifacts: list[Artifact], only: list[str] | None
) -> list[Artifact]:
    """The files to fetch: every one, or those ``--only`` names (each must exist)."""
    job = found.id
    if only:
        missing = sorted(set(only) - {a.name for a in artifacts})
        if missing:
            names = ", ".join(a.name for a in artifacts) or "none yet"
            # a video asked for by name may just not be rendered yet
            rendering = not found.video_state.is_settled and any(
                name.endswith(".mp4") for name in missing
            )
            cli.fail(
                ExitCode.USAGE,
                f"job {job} has no file {', '.join(missing)}; it has: {names}",
                "its videos are still being rendered: --wait-videos waits for them"
                if rendering
                else None,
            )
        artifacts = [a for a in artifacts if a.name in only]
    if not artifacts:
        cli.fail(ExitCode.USAGE, f"job {job} has no files yet (trifinger-submit status {job})")
    return artifacts


def _fetch(cli: Cli, bars: Progress, job: int, artifact: Artifact, folder: Path) -> dict[str, Any]:
    """One file, its bar advancing; what was done, for ``--json``."""
    bar = bars.add_task(artifact.name, total=artifact.size)

    def advance(n: int, total: int, bar: TaskID = bar) -> None:
        bars.update(bar, completed=n, total=total)

    result = cli.client.download(job, artifact.name, folder, advance, attempt=artifact.attempt)
    if not cli.as_json:
        bars.console.print(
            f"[green]✓[/green] {escape(str(result.path))}  {result.size} bytes, "
            f"sha256 verified{_note(result)}"
        )
    return {
        "name": artifact.name,
        "path": str(result.path),
        "size": result.size,
        "sha256": result.sha256,
        "verified": True,
        "resumed_from": result.resumed_from,
        "skipped": result.skipped,
    }


def _note(result: DownloadResult) -> str:
    if result.skipped:
        return " (already there)"
    if result.resumed_from:
        return f" (resumed at {result.resumed_from} bytes)"
    return ""
