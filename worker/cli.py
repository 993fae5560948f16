"""``trifinger-worker``: the robot worker's command line."""

from __future__ import annotations

import dataclasses
import json
import logging
import shutil
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any, NoReturn

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    MofNCompleteColumn,
    Progress,
    TaskID,
    TextColumn,
    TimeElapsedColumn,
)

from trifinger_cluster.client.cli_common import command_line_app, examples
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.policy_interface import quiet_imports
from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.protocol.names import JobStatus, TaskName
from trifinger_cluster.policy_interface.tasks import UnknownTaskError, get_task

from .cli_common import EXIT_CODES, console, usage_error
from .control_loop import DEFAULT_WARM_UP_CALLS, ClockMode, StepProgress
from .faults import Fault, parse_fault
from .policy_process import DEFAULT_FIRST_ACTION_TIMEOUT_S
from .settings import WorkerSettings

if TYPE_CHECKING:
    from .job import JobOutcome

# The simulator (pybullet, gym) is imported by the commands that run a robot, never for
# --help or a usage error, and then without its import-time banner and notice.
quiet_imports.install()

PROGRAM = "trifinger-worker"

app: typer.Typer = command_line_app(PROGRAM, "Robot worker of trifinger-cluster.")


def _examples(*lines: str) -> str:
    shown: str = examples(PROGRAM, *lines)
    return shown


class ProgressObserver:
    """Shows episode k/N and the steps of the current episode."""

    def __init__(self, progress: Progress, n_episodes: int) -> None:
        self.progress = progress
        self.episodes: TaskID = progress.add_task("episodes", total=n_episodes)
        self.steps: TaskID | None = None

    def on_status(self, status: JobStatus, message: str) -> None:
        self.progress.console.log(f"[bold]{status.value}[/bold] {escape(message)}")

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        if self.steps is not None:
            self.progress.remove_task(self.steps)
        self.steps = self.progress.add_task(f"episode {episode_index + 1}/{n_episodes}", total=None)

    def on_step(self, progress: StepProgress) -> None:
        if self.steps is not None:
            self.progress.update(
                self.steps,
                completed=progress.step,
                total=progress.episode_length,
                description=(
                    f"episode {progress.episode_index + 1} return {progress.episode_return:.1f}"
                ),
            )

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        self.progress.advance(self.episodes)
        verdict = "[green]success[/green]" if summary["success"] else "[yellow]no success[/yellow]"
        if summary["end"] != "completed":
            verdict = f"[red]{summary['end']}[/red]: {escape(summary['message'])}"
        self.progress.console.log(
            f"episode {summary['episode_index'] + 1}: return {summary['return']:.2f}, {verdict}"
        )


@app.command(
    "run-local",
    epilog=_examples(
        "run-local examples/scripted_push --out out/",
        "run-local . --out out/ --task lift --episodes 1 --episode-length 500 --clock fast",
        "run-local . --out out/ --overwrite --fault weak_joint:3:0.5",
    ),
)
def run_local(
    path: Annotated[Path, typer.Argument(help="Policy directory with a trifinger.toml.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the job's outputs.")],
    task: Annotated[
        TaskName | None, typer.Option(help="The task (default: trifinger.toml's).")
    ] = None,
    robot_id: Annotated[
        int, typer.Option("--robot-id", help="Simulated robot id; fixes the goals.")
    ] = 1,
    episodes: Annotated[int | None, typer.Option(help="Episodes (default 8 Push, 6 Lift).")] = None,
    clock: Annotated[
        ClockMode, typer.Option(help="realtime: 1 kHz wall clock; fast: as fast as PyBullet.")
    ] = ClockMode.REALTIME,
    charge_policy_time: Annotated[
        bool, typer.Option(help="fast clock: charge the policy's compute time as robot ticks.")
    ] = True,
    episode_length: Annotated[
        int | None, typer.Option(help="Steps per episode (tests, drills).")
    ] = None,
    fault: Annotated[
        list[str] | None,
        typer.Option(
            help="Inject a fault: weak_joint:J[:SCALE], stuck_joint:J, camera_dropout, "
            "lost_tracking."
        ),
    ] = None,
    step_timeout: Annotated[
        float, typer.Option(help="Seconds a get_action may take before the policy counts as hung.")
    ] = 10.0,
    startup_timeout: Annotated[
        float, typer.Option(help="Seconds for the policy's import and constructor.")
    ] = 120.0,
    first_action_timeout: Annotated[
        float,
        typer.Option(help="Seconds the robot holds still for each episode's first action."),
    ] = DEFAULT_FIRST_ACTION_TIMEOUT_S,
    warm_up_calls: Annotated[
        int,
        typer.Option(
            min=0, help="get_action calls before the first episode (actions thrown away)."
        ),
    ] = DEFAULT_WARM_UP_CALLS,
    overwrite: Annotated[
        bool, typer.Option("--overwrite", help="Replace the results a run left in --out.")
    ] = False,
) -> None:
    """Run one job of a local policy directory on a simulated robot, without a server."""
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s %(message)s"
    )
    if not path.is_dir():
        raise usage_error(f"{path} is not a directory; pass the policy repository folder")
    try:
        config = load_experiment_config(path)
        resolved_task = config.resolve_task(None if task is None else task.value)
        faults: list[Fault] = [parse_fault(f) for f in fault or []]
    except (ExperimentConfigError, UnknownTaskError, ValueError) as error:
        raise usage_error(str(error)) from None
    if episodes is not None and episodes < 1:
        raise usage_error("--episodes must be at least 1")
    if episode_length is not None and episode_length < 1:
        raise usage_error("--episode-length must be at least 1")
    _clear_out(out, overwrite)
    n_episodes = episodes or resolved_task.default_episodes_per_job
    from .job import JobSpec, PolicyLaunch, run_job

    spec = JobSpec(
        task=resolved_task,
        robot_id=robot_id,
        policy_class=config.policy_for(resolved_task),
        n_episodes=n_episodes,
        clock=clock,
        charge_policy_time=charge_policy_time,
        episode_length=episode_length,
        startup_timeout_s=startup_timeout,
        step_timeout_s=step_timeout,
        first_action_timeout_s=first_action_timeout,
        warm_up_calls=warm_up_calls,
        faults=faults,
        info={"repository": str(path.resolve()), "commit": None},
    )
    source = path.resolve()
    python_path = [source / "src", source] if (source / "src").is_dir() else [source]
    outcome = _run_with_progress(
        n_episodes,
        lambda observer: run_job(
            spec, out, launch=PolicyLaunch(python_path=python_path), observer=observer
        ),
    )
    _finish(outcome)


def _clear_out(out: Path, overwrite: bool) -> None:
    """Refuse an ``--out`` that holds a run's results (the new run would fail on them
    half-way), unless ``--overwrite``: then remove them, and nothing else of the folder."""
    from . import job

    outputs = (
        job.INFO_FILE,
        job.BUILD_OUTPUT_FILE,
        job.USER_STDOUT_FILE,
        job.USER_STDERR_FILE,
        job.RESULTS_FILE,
        job.EPISODES_FILE,
        job.REWARD_PLOT_FILE,
        job.REPORT_FILE,
    )
    if out.exists() and not out.is_dir():
        raise usage_error(f"--out {out} is a file; pass a folder")
    found = [out / name for name in outputs if (out / name).exists()]
    if found and not overwrite:
        raise usage_error(
            f"{out} already holds the results of a run ({', '.join(p.name for p in found)}); "
            "pass --overwrite to replace them, or another --out"
        )
    for path in found:
        path.unlink()


Runner = Callable[[ProgressObserver], "JobOutcome"]


def _run_with_progress(n_episodes: int, run: Runner) -> JobOutcome:
    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TimeElapsedColumn(),
        console=console,
    ) as progress:
        return run(ProgressObserver(progress, n_episodes))


def _finish(outcome: JobOutcome) -> NoReturn:
    """Print the results table and the verdict; exit with the status's code."""
    from .job import RESULTS_FILE
    from .results import results_table

    out_console = Console()
    results_path = outcome.out_dir / RESULTS_FILE
    document = json.loads(results_path.read_text()) if results_path.exists() else None
    if document and document.get("episodes"):
        out_console.print(results_table(document))
    colour = "green" if outcome.status is JobStatus.SUCCEEDED else "red"
    out_console.print(f"[{colour}]{outcome.status.value}[/{colour}]: {escape(outcome.message)}")
    self_test = outcome.self_test
    if self_test and not self_test["passed"]:
        out_console.print(f"[red]{escape(self_test['summary'])}[/red]")
    out_console.print(f"outputs in {escape(str(outcome.out_dir))}")
    raise typer.Exit(EXIT_CODES.get(outcome.status, ExitCode.FAILED))


@app.command(
    "run-job",
    epilog=_examples(
        "run-job --repo https://github.com/me/policy --ref main --task push",
        "run-job --repo file:///src/policy --ref HEAD --task lift --allow-local-repositories",
    ),
)
def run_job_command(
    repo: Annotated[str, typer.Option("--repo", help="Repository URL (https; file:// in dev).")],
    ref: Annotated[str, typer.Option("--ref", help="Branch, tag or commit to run.")],
    task: Annotated[TaskName, typer.Option(help="The task.")],
    out: Annotated[
        Path | None, typer.Option("--out", help="Folder for the outputs (default: JOB/output).")
    ] = None,
    robot_id: Annotated[int, typer.Option("--robot-id", help="Simulated robot id.")] = 1,
    episodes: Annotated[int | None, typer.Option(help="Episodes (default 8 Push, 6 Lift).")] = None,
    clock: Annotated[ClockMode, typer.Option(help="realtime or fast.")] = ClockMode.REALTIME,
    charge_policy_time: Annotated[
        bool, typer.Option(help="fast clock: charge the policy's compute time as robot ticks.")
    ] = True,
    episode_length: Annotated[int | None, typer.Option(help="Steps per episode.")] = None,
    fault: Annotated[list[str] | None, typer.Option(help="Inject a sim fault.")] = None,
    job_dir: Annotated[
        Path | None, typer.Option("--job-dir", help="Job folder (default: a new one in work_dir).")
    ] = None,
    allow_local_repositories: Annotated[
        bool | None, typer.Option(help="Allow file:// and local paths (development).")
    ] = None,
    keep_sandbox: Annotated[bool, typer.Option(help="Keep the checkout and venv.")] = False,
) -> None:
    """Fetch a repository at a ref, build it and run it sandboxed on a simulated robot.

    The same job runner the queue calls. Settings come from TRIFINGER_WORKER_* variables.
    """
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    overrides: dict[str, Any] = {}
    if allow_local_repositories is not None:
        overrides["allow_local_repositories"] = allow_local_repositories
    try:
        settings = WorkerSettings(**overrides)
        resolved_task = get_task(task.value)
        faults: list[Fault] = [parse_fault(f) for f in fault or []]
    except (UnknownTaskError, ValueError) as error:
        raise usage_error(str(error)) from None
    if episodes is not None and episodes < 1:
        raise usage_error("--episodes must be at least 1")
    n_episodes = episodes or resolved_task.default_episodes_per_job
    if job_dir is None:
        settings.work_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        job_dir = Path(tempfile.mkdtemp(prefix="job-", dir=settings.work_dir))
    from .job import JobOrder
    from .repository_job import RepositoryJobRequest, run_repository_job

    order = JobOrder(
        task=resolved_task,
        robot_id=robot_id,
        n_episodes=n_episodes,
        clock=clock,
        charge_policy_time=charge_policy_time,
        episode_length=episode_length,
        faults=faults,
    )
    request = RepositoryJobRequest(repository=repo, ref=ref, order=order)
    outcome = _run_with_progress(
        n_episodes,
        lambda observer: run_repository_job(
            request, job_dir, settings, observer=observer, keep_sandbox_dir=keep_sandbox
        ),
    )
    if out is not None and out.resolve() != outcome.out_dir.resolve():
        shutil.copytree(outcome.out_dir, out, dirs_exist_ok=True)
        outcome = dataclasses.replace(outcome, out_dir=out)
    _finish(outcome)


@app.command(
    "validate",
    epilog=_examples("validate", "validate path/to/policy --task lift --steps 100 --keep --json"),
)
def validate_command(
    path: Annotated[Path, typer.Argument(help="Policy repository folder.")] = Path("."),
    task: Annotated[
        TaskName | None, typer.Option(help="The task (default: trifinger.toml's).")
    ] = None,
    steps: Annotated[int, typer.Option(help="Steps to run on the simulated robot.")] = 20,
    as_json: Annotated[bool, typer.Option("--json", help="Machine-readable output.")] = False,
    keep: Annotated[
        bool,
        typer.Option(
            "--keep", help="Keep the job folder (build log, user_stderr.txt, episodes.hdf5)."
        ),
    ] = False,
) -> None:
    """Check a policy repository before submitting: toml, sandboxed build, load, a few steps."""
    from .validate import report_json, validate_policy

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(message)s")
    if not path.is_dir():
        raise usage_error(f"{path} is not a directory; pass the policy repository folder")
    if steps < 1:
        raise usage_error("--steps must be at least 1")
    settings = WorkerSettings(work_dir=Path(tempfile.gettempdir()))
    task_name = None if task is None else task.value
    report = validate_policy(path, task_name, settings, steps=steps, keep=keep)
    if as_json:
        typer.echo(report_json(report))
    else:
        out_console = Console()
        for check in report.checks:
            mark = "[green]ok[/green]  " if check.passed else "[red]FAIL[/red]"
            out_console.print(f"{mark} {escape(check.name)}: {escape(check.detail)}")
        verdict = "[green]ready to submit[/green]" if report.passed else "[red]not ready[/red]"
        out_console.print(verdict)
        if report.kept_dir is not None:
            out_console.print(f"the job's folder is kept: {escape(str(report.kept_dir))}")
    raise typer.Exit(ExitCode.OK if report.passed else ExitCode.FAILED)


# registered here so that `trifinger-worker --help` lists it; its body is the queue worker's
from .serve_cli import serve_command  # noqa: E402

app.command(
    "serve",
    epilog=_examples(
        "serve --server-url http://api-host:8000 --broker-url redis://api-host:6379/0 "
        "--queue robot.robot-1"
    ),
)(serve_command)


if __name__ == "__main__":
    sys.exit(app())
