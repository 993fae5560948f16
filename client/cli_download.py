"""``trifinger-submit download``: a job's files with progress bars, resumed and checked."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.progress import (
    BarColumn,
    DownloadColumn,
    Progress,
    TaskID,
    TextColumn,
    TransferSpeedColumn,
)

from .api import Artifact, DownloadResult
from .cli_common import Cli, JsonOption, TokenOption, UrlOption, print_json, session
from .exit_codes import ExitCode

EXAMPLES = """\b
Examples:
  trifinger-submit download 42                        # every file, into ./job-42
  trifinger-submit download 42 --only episodes.hdf5 --to data/"""


def download(
    job: Annotated[int, typer.Argument(help="The job id.")],
    to: Annotated[
        Path | None, typer.Option("--to", help="Folder (default: ./job-JOB).", show_default=False)
    ] = None,
    only: Annotated[
        list[str] | None,
        typer.Option("--only", help="Only this file (repeatable).", show_default=False),
    ] = None,
    url: UrlOption = None,
    token: TokenOption = None,
    as_json: JsonOption = False,
) -> None:
    """Download the job's files with a progress bar; resumes, checks each sha256."""
    folder = to if to is not None else Path(f"job-{job}")
    with session(url, token, as_json) as cli:
        artifacts = _chosen(cli, job, cli.client.list_artifacts(job), only)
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
        if as_json:
            print_json({"job": job, "folder": str(folder), "files": done})


def _chosen(
    cli: Cli, job: int, artifacts: list[Artifact], only: list[str] | None
) -> list[Artifact]:
    """The files to fetch: every one, or those ``--only`` names (each must exist)."""
    if only:
        missing = sorted(set(only) - {a.name for a in artifacts})
        if missing:
            names = ", ".join(a.name for a in artifacts) or "none yet"
            cli.fail(ExitCode.USAGE, f"job {job} has no file {', '.join(missing)}; it has: {names}")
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
