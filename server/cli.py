"""``trifinger-cluster``: run and administer the service.

The commands that run part of the server (serve, dispatcher, notifier, up, db, users,
robots add) read the server's settings (``cli_settings.py``); the operator commands
(robots list/drain/resume/..., alerts) are calls of the API with trifinger-submit's client
and login (``cli_operator.py``). Every command exits with the one table of
``trifinger_cluster.client.exit_codes`` (docs/cli.md).
"""

from __future__ import annotations

import contextlib
import logging
import signal
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from sqlalchemy import select

from trifinger_cluster.client.cli_common import command_line_app, examples
from trifinger_cluster.client.exit_codes import ExitCode

from . import cli_operator, cli_up
from .auth import create_user, issue_robot_token, issue_user_token
from .cli_settings import console, database, load_settings, upgrade_database
from .models import Robot, RobotState, Role, User

PROGRAM = "trifinger-cluster"


def _typer(help_text: str) -> typer.Typer:
    return typer.Typer(help=help_text, no_args_is_help=True)


app: typer.Typer = command_line_app(
    PROGRAM, "The trifinger-cluster service: run it, administer it, operate its robots."
)
users_app = _typer("Users and their API tokens.")
robots_app = _typer("Robots: register them, and operate them over the API.")
db_app = _typer("The database.")
alerts_app = _typer("Operator alerts (over the API).")
app.add_typer(users_app, name="users")
app.add_typer(robots_app, name="robots")
app.add_typer(alerts_app, name="alerts")
app.add_typer(db_app, name="db")


def _examples(*lines: str) -> str:
    shown: str = examples(PROGRAM, *lines)
    return shown


@db_app.command("upgrade", epilog=_examples("db upgrade"))
def db_upgrade() -> None:
    """Apply the migrations (alembic upgrade head)."""
    settings = load_settings()
    upgrade_database(settings)
    console.print("database is up to date")


@db_app.command("backup", epilog=_examples("db backup /var/backups/cluster-$(date +%F).db"))
def db_backup(
    path: Annotated[Path, typer.Argument(help="The backup file to write (a new file, 0600).")],
) -> None:
    """Copy the database to PATH, safe while the cluster runs.

    SQLite: its online backup API; PostgreSQL: pg_dump (custom format). See
    docs/database.md."""
    from .backup import backup

    _database_tool(backup, path)


@db_app.command("restore", epilog=_examples("db restore /var/backups/cluster-2026-01-31.db"))
def db_restore(
    path: Annotated[Path, typer.Argument(help="A file written by `db backup`.")],
) -> None:
    """Replace the database by the backup PATH (stop the API and the dispatcher first).

    Refused while they have the database open, or if the backup is not sound. See
    docs/database.md."""
    from .backup import restore

    _database_tool(restore, path)


def _database_tool(tool: Callable[[str, Path], str], path: Path) -> None:
    """Run ``backup`` or ``restore`` on the configured database; exit 1 with its error."""
    from .backup import BackupError

    settings = load_settings()
    try:
        summary = tool(settings.database_url, path)
    except BackupError as error:
        console.print(f"error: {error}", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(ExitCode.FAILED) from None
    console.print(summary, markup=False, highlight=False, soft_wrap=True)


@users_app.command(
    "add",
    epilog=_examples("users add alice", "users add bob --role operator --email bob@example.org"),
)
def users_add(
    name: str,
    role: Annotated[Role, typer.Option(help="researcher, operator or admin")] = Role.RESEARCHER,
    email: Annotated[str | None, typer.Option(help="For alerts and notices.")] = None,
) -> None:
    """Create a user and print its API token (shown once, stored only as a hash)."""
    settings = load_settings()
    db = database(settings)
    with db.write() as session:
        if session.scalar(select(User).where(User.name == name)) is not None:
            console.print(f"[red]error:[/red] user {name!r} exists; use 'users token {name}'")
            raise typer.Exit(ExitCode.USAGE)
        user = create_user(session, name, role, email)
        token = issue_user_token(session, user, settings.token_pepper)
    typer.echo(token)


@users_app.command("token", epilog=_examples("users token alice"))
def users_token(name: str) -> None:
    """Issue another token for an existing user."""
    settings = load_settings()
    with database(settings).write() as session:
        user = session.scalar(select(User).where(User.name == name))
        if user is None:
            console.print(f"[red]error:[/red] no user {name!r}; create it with 'users add {name}'")
            raise typer.Exit(ExitCode.USAGE)
        token = issue_user_token(session, user, settings.token_pepper)
    typer.echo(token)


@robots_app.command(
    "add", epilog=_examples("robots add robot-1 --backend real", "robots add sim-3")
)
def robots_add(
    name: str, backend: Annotated[str, typer.Option(help="sim, real or kinematic")] = "sim"
) -> None:
    """Register a robot and print the token its worker uses (shown once)."""
    settings = load_settings()
    with database(settings).write() as session:
        robot = session.scalar(select(Robot).where(Robot.name == name))
        if robot is None:
            robot = Robot(name=name, backend=backend, state=RobotState.OFFLINE)
            session.add(robot)
            session.flush()
        token = issue_robot_token(session, robot, settings.token_pepper)
    typer.echo(token)


@app.command("serve", epilog=_examples("serve --host 0.0.0.0 --port 8000"))
def serve(
    host: Annotated[str, typer.Option(help="Address to bind.")] = "127.0.0.1",
    port: Annotated[int, typer.Option(help="Port.")] = 8000,
) -> None:
    """Run the API server (uvicorn)."""
    import uvicorn

    from .app import create_app
    from .backup import BackupError

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = load_settings()
    logging.getLogger(__name__).info("event=serve %s", listen_message(host, port))
    try:
        application = create_app(settings)
    except BackupError as error:  # the database file is corrupt, or cannot be checked
        console.print(f"error: {error}", markup=False, highlight=False, soft_wrap=True)
        raise typer.Exit(ExitCode.USAGE) from None
    uvicorn.run(application, host=host, port=port, log_level="info")


def listen_message(host: str, port: int) -> str:
    """Where ``serve`` listens, and who can reach it from there."""
    url = f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"
    if host in ("127.0.0.1", "localhost", "::1"):
        return (
            f"the API listens on {url}: reachable from this machine only; pass --host 0.0.0.0 "
            "(or an address of this host) to serve robot PCs and researchers"
        )
    if host in ("0.0.0.0", "::", ""):
        return f"the API listens on {url}: every address of this host"
    return f"the API listens on {url}"


@app.command("dispatcher", epilog=_examples("dispatcher"))
def dispatcher() -> None:
    """Run the dispatcher: reap silent robots, send queued jobs to idle robots."""
    from .dispatcher import Dispatcher, celery_sender

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = load_settings()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with contextlib.suppress(KeyboardInterrupt):
        Dispatcher(database(settings), settings, celery_sender(settings)).run_forever(stop)


@app.command("notifier", epilog=_examples("notifier --interval 5"))
def notifier(
    interval: Annotated[float, typer.Option(help="Seconds between delivery rounds.")] = 2.0,
) -> None:
    """Send pending alert deliveries (e-mail, webhook), retrying failures with backoff.

    The API process does this itself unless TRIFINGER_ALERT_DELIVERY_INTERVAL_S=0; run this
    instead when the API runs with several replicas (claims make double sends impossible
    either way)."""
    from .notify import Notifier

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = load_settings()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    loop = Notifier(database(settings), settings, interval)
    with contextlib.suppress(KeyboardInterrupt):
        loop.start()
        while not stop.wait(1.0):
            pass
    loop.stop()


app.command("up", epilog=_examples("up", "up --robots 4 --port 8080 --data-dir /tmp/cluster"))(
    cli_up.up
)


def _operator(group: typer.Typer, name: str, command: Callable[..., Any], key: str = "") -> None:
    group.command(name, epilog=_examples(*cli_operator.EXAMPLES[key or name]))(command)


_operator(robots_app, "list", cli_operator.robots_list)
_operator(robots_app, "drain", cli_operator.robots_drain)
_operator(robots_app, "deactivate", cli_operator.robots_deactivate)
_operator(robots_app, "resume", cli_operator.robots_resume)
_operator(robots_app, "selftest", cli_operator.robots_selftest)
_operator(robots_app, "inject-fault", cli_operator.robots_inject_fault)
_operator(robots_app, "self-tests", cli_operator.robots_self_tests)
_operator(alerts_app, "list", cli_operator.alerts_list, "alerts list")
_operator(alerts_app, "ack", cli_operator.alerts_ack)


if __name__ == "__main__":
    app()
