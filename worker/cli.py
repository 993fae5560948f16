"""``trifinger-worker``: the robot worker's command line."""

from __future__ import annotations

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

from trifinger_cluster.policy_interface import quiet_imports
from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.protocol.names import JobStatus, robot_of_queue
from trifinger_cluster.policy_interface.tasks import UnknownTaskError, get_task

from .control_loop import DEFAULT_WARM_UP_CALLS, ClockMode, StepProgress
from .faults import Fault, parse_fault
from .policy_process import DEFAULT_FIRST_ACTION_TIMEOUT_S
from .settings import WorkerSettings

if TYPE_CHECKING:
    from .job import JobOutcome

# The simulator (pybullet, gym) is imported by the commands that run a robot, never for
# --help or a usage error, and then without its import-time banner and notice.
quiet_imports.install()

app = typer.Typer(
    help="Robot worker of trifinger-cluster.", no_args_is_help=True, add_completion=False
)
console = Console(stderr=True)

#: Exit codes: 0 succeeded, 1 the policy failed, 2 usage error, 4 cancelled, 5 host error.
EXIT_CODES = {
    JobStatus.SUCCEEDED: 0,
    JobStatus.FAILED: 1,
    JobStatus.CANCELLED: 4,
    JobStatus.TIMED_OUT: 4,
    JobStatus.HOST_ERROR: 5,
}
EXIT_USAGE = 2


@app.callback()
def main() -> None:
    """Robot worker of trifinger-cluster."""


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


def _usage_error(message: str) -> typer.Exit:
    console.print(f"[red]error:[/red] {escape(message)}")
    return typer.Exit(EXIT_USAGE)


@app.command("run-local")
def run_local(
    path: Annotated[Path, typer.Argument(help="Policy directory with a trifinger.toml.")],
    out: Annotated[Path, typer.Option("--out", help="Folder for the job's outputs.")],
    task: Annotated[
        str | None, typer.Option(help="push or lift (default: trifinger.toml's task).")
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
) -> None:
    """Run one job of a local policy directory on a simulated robot, without a server."""
    logging.basicConfig(
        level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s %(message)s"
    )
    if not path.is_dir():
        raise _usage_error(f"{path} is not a directory; pass the policy repository folder")
    try:
        config = load_experiment_config(path)
        resolved_task = config.resolve_task(task)
        faults: list[Fault] = [parse_fault(f) for f in fault or []]
    except (ExperimentConfigError, UnknownTaskError, ValueError) as error:
        raise _usage_error(str(error)) from None
    if episodes is not None and episodes < 1:
        raise _usage_error("--episodes must be at least 1")
    if episode_length is not None and episode_length < 1:
        raise _usage_error("--episode-length must be at least 1")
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
    self_test = outcome.report.get("self_test")
    if self_test and not self_test["passed"]:
        out_console.print(f"[red]{escape(self_test['summary'])}[/red]")
    out_console.print(f"outputs in {escape(str(outcome.out_dir))}")
    raise typer.Exit(EXIT_CODES.get(outcome.status, 1))


@app.command("run-job")
def run_job_command(
    repo: Annotated[str, typer.Option("--repo", help="Repository URL (https; file:// in dev).")],
    ref: Annotated[str, typer.Option("--ref", help="Branch, tag or commit to run.")],
    task: Annotated[str, typer.Option(help="push or lift.")],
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
        resolved_task = get_task(task)
        faults: list[Fault] = [parse_fault(f) for f in fault or []]
    except (UnknownTaskError, ValueError) as error:
        raise _usage_error(str(error)) from None
    if episodes is not None and episodes < 1:
        raise _usage_error("--episodes must be at least 1")
    n_episodes = episodes or resolved_task.default_episodes_per_job
    if job_dir is None:
        settings.work_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        job_dir = Path(tempfile.mkdtemp(prefix="job-", dir=settings.work_dir))
    from .job import JobSpec
    from .repository_job import RepositoryJobRequest, run_repository_job

    spec = JobSpec(
        task=resolved_task,
        robot_id=robot_id,
        policy_class="",
        n_episodes=n_episodes,
        clock=clock,
        charge_policy_time=charge_policy_time,
        episode_length=episode_length,
        faults=faults,
    )
    request = RepositoryJobRequest(repository=repo, ref=ref, spec=spec)
    outcome = _run_with_progress(
        n_episodes,
        lambda observer: run_repository_job(
            request, job_dir, settings, observer=observer, keep_sandbox_dir=keep_sandbox
        ),
    )
    if out is not None and out.resolve() != outcome.out_dir.resolve():
        shutil.copytree(outcome.out_dir, out, dirs_exist_ok=True)
        outcome.out_dir = out
    _finish(outcome)


@app.command("validate")
def validate_command(
    path: Annotated[Path, typer.Argument(help="Policy repository folder.")] = Path("."),
    task: Annotated[
        str | None, typer.Option(help="push or lift (default: trifinger.toml's).")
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
        raise _usage_error(f"{path} is not a directory; pass the policy repository folder")
    if steps < 1:
        raise _usage_error("--steps must be at least 1")
    settings = WorkerSettings(work_dir=Path(tempfile.gettempdir()))
    report = validate_policy(path, task, settings, steps=steps, keep=keep)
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
    raise typer.Exit(0 if report.passed else 1)


@app.command("serve")
def serve_command(
    queue: Annotated[
        str,
        typer.Option(
            "--queue", envvar="TRIFINGER_WORKER_QUEUE", help="The robot's queue: robot.NAME."
        ),
    ],
    server_url: Annotated[
        str,
        typer.Option(
            "--server-url", envvar="TRIFINGER_WORKER_SERVER_URL", help="e.g. http://server:8000"
        ),
    ],
    robot_token_file: Annotated[
        Path | None,
        typer.Option(
            "--robot-token-file",
            envvar="TRIFINGER_WORKER_ROBOT_TOKEN_FILE",
            help="File holding the robot's token, readable by its owner only (chmod 600). "
            "Or pass the token itself in TRIFINGER_WORKER_ROBOT_TOKEN.",
        ),
    ] = None,
    robot_token: Annotated[
        str | None,
        # refused: a command line is readable by every local user (ps, /proc/PID/cmdline)
        typer.Option("--robot-token", hidden=True),
    ] = None,
    broker_url: Annotated[
        str, typer.Option("--broker-url", envvar="TRIFINGER_BROKER_URL", help="Celery broker.")
    ] = "redis://127.0.0.1:6379/0",
    loglevel: Annotated[str, typer.Option("--loglevel", help="Celery's log level.")] = "INFO",
) -> None:
    """Run this robot's queue worker: one job at a time, heartbeats, reports to the server.

    One process per robot (Celery solo pool, prefetch 1, late acks). The robot's token
    comes from TRIFINGER_WORKER_ROBOT_TOKEN or --robot-token-file, never the command
    line. Job settings come from TRIFINGER_WORKER_* variables (work_dir,
    allow_local_repositories, ...).
    """
    import os

    from .queue_worker import (
        ROBOT_TOKEN_ENV,
        ROBOT_TOKEN_FILE_ENV,
        ConfigurationError,
        robot_token_from_env,
    )

    if robot_token is not None:
        raise _usage_error(
            "--robot-token would show the token to every user of this machine (ps, "
            f"/proc/PID/cmdline); set {ROBOT_TOKEN_ENV} or pass --robot-token-file PATH "
            "(a file only this user can read, chmod 600)"
        )
    if robot_of_queue(queue) is None:
        raise _usage_error(f"--queue {queue!r}: use the robot's queue, robot.NAME")
    if robot_token_file is not None:
        os.environ[ROBOT_TOKEN_FILE_ENV] = str(robot_token_file.absolute())
    try:
        token = robot_token_from_env()
    except ConfigurationError as error:
        raise _usage_error(str(error)) from None
    if not token:
        raise _usage_error(
            f"no robot token: set {ROBOT_TOKEN_ENV} or pass --robot-token-file PATH; an "
            "operator issues it with 'trifinger-cluster robots add NAME'"
        )
    if not server_url.startswith(("http://", "https://")):
        raise _usage_error(f"--server-url {server_url!r}: use http(s)://HOST[:PORT]")
    try:
        settings = WorkerSettings()
    except ValueError as error:
        raise _usage_error(f"TRIFINGER_WORKER_* settings: {error}") from None
    from .job_limits import JobLimitsUnavailable
    from .repository_job import check_worker_host

    try:
        # before the first job: sweep what a dead worker left, refuse to run unbounded
        check_worker_host(settings)
    except JobLimitsUnavailable as error:
        console.print(
            f"[red]this worker refuses to start:[/red] {escape(error.reason)}\n"
            "(development only: TRIFINGER_WORKER_ALLOW_WITHOUT_JOB_LIMITS=1 runs jobs "
            "without per-job limits)"
        )
        raise typer.Exit(EXIT_CODES[JobStatus.HOST_ERROR]) from None
    os.environ["TRIFINGER_WORKER_SERVER_URL"] = server_url
    os.environ["TRIFINGER_BROKER_URL"] = broker_url
    from .celery_app import app as celery_app

    celery_app.conf.broker_url = broker_url
    celery_app.worker_main(
        [
            "worker",
            "--pool",
            "solo",
            "-c",
            "1",
            "--prefetch-multiplier",
            "1",
            "-Q",
            queue,
            "-n",
            f"{queue}@%h",
            "--without-gossip",
            "--without-mingle",
            "--loglevel",
            loglevel,
        ]
    )


if __name__ == "__main__":
    sys.exit(app())
