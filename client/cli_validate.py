"""``trifinger-submit validate``: the job runner's own checks of a policy folder, run
here by ``trifinger-worker validate`` (the worker extra); trifinger.toml is checked first
without it."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Any

import typer

from trifinger_cluster.policy_interface.experiment_config import load_experiment_config
from trifinger_cluster.policy_interface.protocol.names import TaskName

from .cli_common import Cli, JsonOption, print_json, session
from .exit_codes import ExitCode
from .terminal_text import escape

EXAMPLES = """\b
Examples:
  trifinger-submit validate                    # the current folder, trifinger.toml's task
  trifinger-submit validate path/to/policy --task lift --steps 100 --keep"""


def _worker_command() -> list[str] | None:
    """``trifinger-worker``: on PATH, or beside this Python (an unactivated venv)."""
    found = shutil.which("trifinger-worker")
    if found is None:
        beside = Path(sys.executable).parent / "trifinger-worker"
        found = str(beside) if beside.is_file() and os.access(beside, os.X_OK) else None
    return None if found is None else [found]


def validate(
    path: Annotated[Path, typer.Argument(help="The policy's folder.")] = Path("."),
    task: Annotated[
        TaskName | None,
        typer.Option("--task", help="The task (default: trifinger.toml's).", show_default=False),
    ] = None,
    steps: Annotated[int, typer.Option("--steps", min=1, help="Simulated steps to run.")] = 20,
    keep: Annotated[
        bool,
        typer.Option(
            "--keep",
            help="Keep the validation's job folder (build log, user_stderr.txt, episodes.hdf5).",
        ),
    ] = False,
    as_json: JsonOption = False,
) -> None:
    """Run the job runner's own checks locally (`trifinger-worker validate`): trifinger.toml,
    the sandboxed build, loading the policy, and a few steps on a simulated robot."""
    with session(None, None, as_json, connect=False) as cli:
        if not path.is_dir():
            cli.fail(ExitCode.USAGE, f"{path} is not a directory; pass the policy's folder")
        task_name = None if task is None else task.value
        load_experiment_config(path).resolve_task(task_name)  # the quick check, with its fix
        report = _run_validator(cli, path, task_name, steps, keep)
        if as_json:
            print_json(report)
        else:
            _show(cli, report)
    raise typer.Exit(ExitCode.OK if report.get("passed") else ExitCode.FAILED)


def _run_validator(
    cli: Cli, path: Path, task: str | None, steps: int, keep: bool
) -> dict[str, Any]:
    command = _worker_command()
    if command is None:
        cli.fail(
            ExitCode.USAGE,
            "the local validator is the job runner's `trifinger-worker validate`, which is "
            "not installed here (trifinger.toml itself is fine)",
            "install the worker in this environment: pip install 'trifinger-cluster[worker]' "
            "(it brings the simulator and the sandbox)",
        )
    args = [*command, "validate", "--json", "--steps", str(steps)]
    args += ["--task", task] if task else []
    args += ["--keep"] if keep else []
    args.append(str(path))
    cli.info(f"[dim]running {escape(' '.join(args))}[/dim]")
    done = subprocess.run(args, capture_output=True, text=True, check=False)
    try:
        report: dict[str, Any] = json.loads(done.stdout)
    except ValueError:
        cli.fail(
            ExitCode.USAGE,
            f"trifinger-worker validate exited {done.returncode} without a report: "
            f"{(done.stderr or done.stdout).strip()[-2000:]}",
        )
    return report


def _show(cli: Cli, report: dict[str, Any]) -> None:
    for check in report.get("checks", []):
        mark = "[green]ok[/green]  " if check.get("passed") else "[red]FAIL[/red]"
        cli.out.print(
            f"{mark} {escape(str(check.get('name')))}: {escape(str(check.get('detail')))}"
        )
    verdict = "[green]ready to submit[/green]" if report.get("passed") else "[red]not ready[/red]"
    cli.out.print(verdict)
    if report.get("kept_dir"):
        cli.out.print(f"the job's folder is kept: {escape(str(report['kept_dir']))}")
