"""``trifinger-worker serve``: one robot's queue worker, from the command line."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape

from trifinger_cluster.policy_interface.protocol.names import JobStatus, robot_of_queue

from .cli_common import EXIT_CODES, console, usage_error
from .robot_token import ConfigurationError
from .settings import DEFAULT_BROKER_URL, WorkerSettings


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
    ] = DEFAULT_BROKER_URL,
    loglevel: Annotated[str, typer.Option("--loglevel", help="Celery's log level.")] = "INFO",
) -> None:
    """Run this robot's queue worker: one job at a time, heartbeats, reports to the server.

    One process per robot (Celery solo pool, prefetch 1, late acks). The robot's token
    comes from TRIFINGER_WORKER_ROBOT_TOKEN or --robot-token-file, never the command
    line. Job settings come from TRIFINGER_WORKER_* variables (work_dir,
    allow_local_repositories, ...).
    """
    if robot_token is not None:
        raise usage_error(
            "--robot-token would show the token to every user of this machine (ps, "
            "/proc/PID/cmdline); set TRIFINGER_WORKER_ROBOT_TOKEN or pass "
            "--robot-token-file PATH (a file only this user can read, chmod 600)"
        )
    if robot_of_queue(queue) is None:
        raise usage_error(f"--queue {queue!r}: use the robot's queue, robot.NAME")
    if not server_url.startswith(("http://", "https://")):
        raise usage_error(f"--server-url {server_url!r}: use http(s)://HOST[:PORT]")
    given: dict[str, Any] = {"queue": queue, "server_url": server_url, "broker_url": broker_url}
    if robot_token_file is not None:
        given["robot_token_file"] = robot_token_file.absolute()
    try:
        settings = WorkerSettings(**given)
    except ValueError as error:
        raise usage_error(f"TRIFINGER_WORKER_* settings: {error}") from None
    try:
        settings.token()  # refuses a token file others may read, before Celery starts
    except ConfigurationError as error:
        raise usage_error(str(error)) from None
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
    from .celery_app import build_celery_app

    celery_app = build_celery_app(settings)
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
