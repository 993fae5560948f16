"""``trifinger-cluster``: run and administer the service."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import robot_queue

from .auth import create_user, issue_robot_token, issue_user_token
from .db import Database
from .models import Robot, RobotState, Role, User
from .settings import ServerSettings

app = typer.Typer(help="The trifinger-cluster service.", no_args_is_help=True, add_completion=False)
users_app = typer.Typer(help="Users and their API tokens.", no_args_is_help=True)
robots_app = typer.Typer(help="Robots and their worker tokens.", no_args_is_help=True)
db_app = typer.Typer(help="The database.", no_args_is_help=True)
alerts_app = typer.Typer(help="Operator alerts (over the API).", no_args_is_help=True)
app.add_typer(users_app, name="users")
app.add_typer(robots_app, name="robots")
app.add_typer(alerts_app, name="alerts")
app.add_typer(db_app, name="db")
console = Console(stderr=True)


def _database(settings: ServerSettings) -> Database:
    return Database(settings.database_url)


#: what every server command (db upgrade, users add, robots add, serve, dispatcher) needs
#: outside development: the embedded defaults (a SQLite file and a broker in the current
#: folder, a placeholder pepper) would silently make a second, empty cluster
REQUIRED_OUTSIDE_DEVELOPMENT = ("database_url", "broker_url", "artifact_dir", "token_pepper")
ENV_FILE_HINT = (
    "every trifinger-cluster command reads the same TRIFINGER_* variables: load the host's "
    "environment file first (set -a; . /etc/trifinger-cluster/server.env; set +a), see "
    "docs/bare-metal.md"
)


def _settings_error(message: str) -> typer.Exit:
    console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(2)


def load_settings() -> ServerSettings:
    """The server's settings from the environment, or exit 2 with what is wrong: a
    variable the environment requires and does not have, or a value it refuses."""
    from pydantic import ValidationError

    given = {key.upper() for key in os.environ}
    environment = next(
        (v for k, v in os.environ.items() if k.upper() == "TRIFINGER_ENVIRONMENT"), "development"
    )
    names = [f"TRIFINGER_{field.upper()}" for field in REQUIRED_OUTSIDE_DEVELOPMENT]
    missing = [name for name in names if name not in given]
    if environment != "development" and missing:
        raise _settings_error(
            f"TRIFINGER_ENVIRONMENT={environment} and {', '.join(missing)} not set; "
            + ENV_FILE_HINT
        )
    try:
        settings = ServerSettings()
    except ValidationError as error:
        problems = "; ".join(e["msg"].removeprefix("Value error, ") for e in error.errors())
        raise _settings_error(f"invalid server settings: {problems}; {ENV_FILE_HINT}") from None
    if "database_url" not in settings.model_fields_set:
        console.print(
            "warning: TRIFINGER_DATABASE_URL is not set: using the development database "
            f"{settings.database_url} in {Path.cwd()}; {ENV_FILE_HINT}",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    return settings


def upgrade_database(settings: ServerSettings) -> None:
    from .migrate import upgrade

    upgrade(settings.database_url)


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Apply the migrations (alembic upgrade head)."""
    settings = load_settings()
    upgrade_database(settings)
    console.print("database is up to date")


@db_app.command("backup")
def db_backup(
    path: Annotated[Path, typer.Argument(help="The backup file to write (a new file, 0600).")],
) -> None:
    """Copy the database to PATH, safe while the cluster runs.

    SQLite: its online backup API; PostgreSQL: pg_dump (custom format). See
    docs/database.md."""
    from .backup import backup

    _database_tool(backup, path)


@db_app.command("restore")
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
        raise typer.Exit(1) from None
    console.print(summary, markup=False, highlight=False, soft_wrap=True)


@users_app.command("add")
def users_add(
    name: str,
    role: Annotated[Role, typer.Option(help="researcher, operator or admin")] = Role.RESEARCHER,
    email: Annotated[str | None, typer.Option(help="For alerts and notices.")] = None,
) -> None:
    """Create a user and print its API token (shown once, stored only as a hash)."""
    settings = load_settings()
    db = _database(settings)
    with db.write() as session:
        if session.scalar(select(User).where(User.name == name)) is not None:
            console.print(f"[red]error:[/red] user {name!r} exists; use 'users token {name}'")
            raise typer.Exit(2)
        user = create_user(session, name, role, email)
        token = issue_user_token(session, user, settings.token_pepper)
    typer.echo(token)


@users_app.command("token")
def users_token(name: str) -> None:
    """Issue another token for an existing user."""
    settings = load_settings()
    with _database(settings).write() as session:
        user = session.scalar(select(User).where(User.name == name))
        if user is None:
            console.print(f"[red]error:[/red] no user {name!r}; create it with 'users add {name}'")
            raise typer.Exit(2)
        token = issue_user_token(session, user, settings.token_pepper)
    typer.echo(token)


@robots_app.command("add")
def robots_add(
    name: str, backend: Annotated[str, typer.Option(help="sim, real or kinematic")] = "sim"
) -> None:
    """Register a robot and print the token its worker uses (shown once)."""
    settings = load_settings()
    with _database(settings).write() as session:
        robot = session.scalar(select(Robot).where(Robot.name == name))
        if robot is None:
            robot = Robot(name=name, backend=backend, state=RobotState.OFFLINE)
            session.add(robot)
            session.flush()
        token = issue_robot_token(session, robot, settings.token_pepper)
    typer.echo(token)


@app.command("serve")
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
        raise typer.Exit(2) from None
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


@app.command("dispatcher")
def dispatcher() -> None:
    """Run the dispatcher: reap silent robots, send queued jobs to idle robots."""
    from .dispatcher import Dispatcher, celery_sender

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = load_settings()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with contextlib.suppress(KeyboardInterrupt):
        Dispatcher(_database(settings), settings, celery_sender(settings)).run_forever(stop)


def _interrupt(_signum: int, _frame: object) -> None:
    raise KeyboardInterrupt


def _wait_ready(url: str, timeout_s: float = 30.0) -> None:
    import httpx

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{url}/readyz", timeout=1.0).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    raise RuntimeError(f"the API at {url} did not become ready within {timeout_s:g} s")


#: how ``trifinger-worker serve`` takes its robot's token (the variable, or a file named by
#: the second); see ``worker/queue_worker.py``
_WORKER_TOKEN_VARIABLES = ("TRIFINGER_WORKER_ROBOT_TOKEN", "TRIFINGER_WORKER_ROBOT_TOKEN_FILE")


@app.command("up")
def up(
    robots: Annotated[int, typer.Option(help="Simulated robots to start.")] = 2,
    port: Annotated[int, typer.Option(help="API port.")] = 8000,
    data_dir: Annotated[Path, typer.Option(help="Database, broker, artifacts, jobs.")] = Path(
        "trifinger-cluster-data"
    ),
    allow_local_repositories: Annotated[
        bool, typer.Option(help="Accept file:// repositories (local development).")
    ] = True,
) -> None:
    """A local cluster on embedded defaults: API, dispatcher and simulated robots.

    SQLite, a broker that needs no daemon (SQLite too) and a local artifact folder, all in
    the data folder, with random secrets of its own (DATA_DIR/secrets.env, made once and
    reused). Prints the URL and an admin token; Ctrl-C stops everything.
    """
    from .local_secrets import SECRET_SETTINGS, SecretsFileError, load_or_create, secrets_path

    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    had_database = (data_dir / "cluster.db").exists()
    try:
        # random per folder, made once and reused: a fixed default is a secret everyone
        # knows (anyone could sign a dashboard ticket with it)
        folder_secrets, made = load_or_create(data_dir)
    except SecretsFileError as error:
        raise _settings_error(str(error)) from None
    if made and had_database:
        console.print(
            f"note: made new secrets in {secrets_path(data_dir)}; tokens issued for this "
            "folder before (hashed with the old built-in pepper) are no longer valid",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    overridden = [k for k, v in folder_secrets.items() if os.environ.get(k, v) != v]
    if overridden:
        console.print(
            f"note: {', '.join(overridden)} of this shell ignored: 'up' uses the data folder's "
            f"({secrets_path(data_dir)})",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    env = {
        **os.environ,
        **folder_secrets,
        "TRIFINGER_DATABASE_URL": f"sqlite:///{data_dir / 'cluster.db'}",
        "TRIFINGER_BROKER_URL": f"sqla+sqlite:///{data_dir / 'broker.db'}",
        "TRIFINGER_ARTIFACT_DIR": str(data_dir / "artifacts"),
        "TRIFINGER_ALLOW_LOCAL_REPOSITORIES": "true" if allow_local_repositories else "false",
        "TRIFINGER_WORKER_WORK_DIR": str(data_dir / "jobs"),
        "TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": "true"
        if allow_local_repositories
        else "false",
    }
    os.environ.update(env)
    settings = load_settings()
    upgrade_database(settings)
    db = _database(settings)
    with db.write() as session:
        admin = session.scalar(select(User).where(User.name == "admin"))
        if admin is None:
            admin = create_user(session, "admin", Role.ADMIN)
        admin_token = issue_user_token(session, admin, settings.token_pepper)
        robot_tokens: dict[str, str] = {}
        for index in range(1, robots + 1):
            name = f"sim-{index}"
            robot = session.scalar(select(Robot).where(Robot.name == name))
            if robot is None:
                robot = Robot(name=name, backend="sim", state=RobotState.OFFLINE)
                session.add(robot)
                session.flush()
            robot_tokens[name] = issue_robot_token(session, robot, settings.token_pepper)
    db.dispose()
    url = f"http://127.0.0.1:{port}"
    exe = Path(sys.executable).parent
    children: list[subprocess.Popen[bytes]] = []
    logs = data_dir / "logs"
    logs.mkdir(exist_ok=True)
    # No child inherits a robot token from this shell; each worker gets its own below.
    base_env = {k: v for k, v in env.items() if k not in _WORKER_TOKEN_VARIABLES}
    # The server's secrets are the API's and the dispatcher's; a worker (which runs
    # researchers' code) never has them.
    worker_env = {k: v for k, v in base_env.items() if k not in SECRET_SETTINGS}

    def start(name: str, command: list[str], child_env: dict[str, str] | None = None) -> None:
        # Secrets go to a child in its environment (readable only by this user and root),
        # never in its command line (/proc/PID/cmdline is readable by every local user).
        log_file = (logs / f"{name}.log").open("ab")
        children.append(
            subprocess.Popen(
                command,
                env=base_env if child_env is None else child_env,
                stdout=log_file,
                stderr=log_file,
            )
        )

    # SIGTERM (a service manager, or a shell's background job, which ignores SIGINT)
    # stops the cluster the way Ctrl-C does.
    signal.signal(signal.SIGTERM, _interrupt)
    start("api", [str(exe / "trifinger-cluster"), "serve", "--port", str(port)])
    try:
        _wait_ready(url)
        start("dispatcher", [str(exe / "trifinger-cluster"), "dispatcher"])
        for name, token in robot_tokens.items():
            start(
                f"worker-{name}",
                [
                    str(exe / "trifinger-worker"),
                    "serve",
                    "--server-url",
                    url,
                    "--broker-url",
                    settings.broker_url,
                    "--queue",
                    robot_queue(name),
                ],
                {**worker_env, _WORKER_TOKEN_VARIABLES[0]: token},
            )
        typer.echo(
            json.dumps({"url": url, "admin_token": admin_token, "robots": list(robot_tokens)})
        )
        console.print(f"cluster up at {url} with {robots} simulated robots; logs in {logs}")
        console.print("Ctrl-C stops it")
        while all(child.poll() is None for child in children):
            time.sleep(0.5)
        failed = [c.args for c in children if c.poll() is not None]
        console.print(f"[red]a cluster process exited:[/red] {failed}; see {logs}")
        raise typer.Exit(1)
    except KeyboardInterrupt:
        pass
    finally:
        # Workers first (their last reports need the API), then the dispatcher, the API.
        for group in (children[2:], children[1:2], children[:1]):
            for child in group:
                if child.poll() is None:
                    child.terminate()
            for child in group:
                try:
                    child.wait(timeout=10)
                except subprocess.TimeoutExpired:
                    child.kill()
                    child.wait()


@app.command("notifier")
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
    loop = Notifier(_database(settings), settings, interval)
    with contextlib.suppress(KeyboardInterrupt):
        loop.start()
        while not stop.wait(1.0):
            pass
    loop.stop()


# -- operator commands over the API ---------------------------------------------------------

#: exit codes of the operator commands
EXIT_REFUSED = 2  # the API said no: 4xx (not an operator, no such robot, not allowed)
EXIT_UNREACHABLE = 3  # no answer from the API
EXIT_FAILED = 1  # the action ran and failed (a resume whose self-test failed)
EXIT_TIMEOUT = 4  # --wait gave up

UrlOption = Annotated[
    str,
    typer.Option(
        "--url", envvar="TRIFINGER_URL", help="The API, e.g. http://server:8000 (TRIFINGER_URL)."
    ),
]
TokenOption = Annotated[
    str,
    typer.Option(
        "--token", envvar="TRIFINGER_TOKEN", help="An operator's API token (TRIFINGER_TOKEN)."
    ),
]
JsonOption = Annotated[bool, typer.Option("--json", help="Print JSON (for scripts).")]


class _Api:
    def __init__(self, url: str, token: str) -> None:
        import httpx

        if not token:
            console.print("[red]error:[/red] no token: pass --token or set TRIFINGER_TOKEN")
            raise typer.Exit(EXIT_REFUSED)
        base = url.rstrip("/")
        self.base = base if base.endswith("/api/v1") else base + "/api/v1"
        self.client = httpx.Client(
            headers={"Authorization": f"Bearer {token}"}, timeout=httpx.Timeout(30.0)
        )

    def call(self, method: str, path: str, **kwargs: Any) -> Any:
        import httpx

        try:
            response = self.client.request(method, self.base + path, **kwargs)
        except httpx.HTTPError as error:
            console.print(f"[red]error:[/red] no answer from {self.base}: {error}")
            raise typer.Exit(EXIT_UNREACHABLE) from None
        if response.status_code >= 400:
            try:
                detail = response.json().get("detail", response.text)
            except ValueError:
                detail = response.text
            console.print(f"[red]error {response.status_code}:[/red] {detail}")
            raise typer.Exit(EXIT_UNREACHABLE if response.status_code >= 500 else EXIT_REFUSED)
        return response.json() if response.content else None


def _print_table(title: str, columns: list[str], rows: list[list[str]]) -> None:
    from rich.table import Table

    table = Table(title=title)
    for column in columns:
        table.add_column(column)
    for row in rows:
        table.add_row(*row)
    Console().print(table)


def _short_time(value: str | None) -> str:
    return "-" if not value else value.replace("T", " ")[:19]


@robots_app.command("list")
def robots_list(
    url: UrlOption = "http://127.0.0.1:8000", token: TokenOption = "", json_out: JsonOption = False
) -> None:
    """The fleet: state, reason, current job, last self-test, open alerts."""
    fleet = _Api(url, token).call("GET", "/operators/robots")
    if json_out:
        typer.echo(json.dumps(fleet, indent=2))
        return
    rows = []
    for robot in fleet["data"]:
        job = robot["current_job"]
        test = robot["last_self_test"]
        rows.append(
            [
                robot["name"],
                robot["backend"],
                robot["state"],
                (robot["state_reason"] or "")[:60],
                "-"
                if job is None
                else f"{job['id']} {job['state']} ep {job['episode']}/{job['n_episodes']}",
                "-" if test is None else ("passed" if test["passed"] else "FAILED"),
                str(robot["open_alerts"]),
                _short_time(robot["last_heartbeat_at"]),
            ]
        )
    _print_table(
        f"{fleet['count']} robots",
        ["robot", "backend", "state", "reason", "job", "self-test", "alerts", "heartbeat"],
        rows,
    )


def _robot_action(
    url: str, token: str, name: str, action: str, body: dict[str, Any] | None, json_out: bool
) -> dict[str, Any]:
    done: dict[str, Any] = _Api(url, token).call("POST", f"/robots/{name}/{action}", json=body)
    if json_out:
        typer.echo(json.dumps(done))
    else:
        console.print(f"{done['robot']}: {done['state']}; {done['message']}")
    return done


ReasonOption = Annotated[str | None, typer.Option(help="Why (recorded with the state).")]


@robots_app.command("drain")
def robots_drain(
    name: str,
    reason: ReasonOption = None,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Let the robot finish its current job and take no new one."""
    _robot_action(url, token, name, "drain", {"reason": reason}, json_out)


@robots_app.command("deactivate")
def robots_deactivate(
    name: str,
    reason: ReasonOption = None,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Take the robot out of service (resume runs its self-test first)."""
    _robot_action(url, token, name, "deactivate", {"reason": reason}, json_out)


def _wait_command(api: _Api, name: str, command_id: int, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for command in api.call("GET", f"/robots/{name}/commands")["data"]:
            if command["id"] == command_id and command["acked_at"] is not None:
                found: dict[str, Any] = command
                return found
        time.sleep(1.0)
    console.print(
        f"[yellow]timeout:[/yellow] robot {name}'s worker has not run command {command_id} "
        f"within {timeout_s:g} s (is it online and idle?)"
    )
    raise typer.Exit(EXIT_TIMEOUT)


WaitOption = Annotated[
    bool, typer.Option("--wait/--no-wait", help="Wait for the self-test's outcome.")
]
TimeoutOption = Annotated[float, typer.Option(help="Seconds to wait.")]


def _self_test_command(
    url: str, token: str, name: str, action: str, wait: bool, timeout: float, json_out: bool
) -> None:
    api = _Api(url, token)
    done = api.call("POST", f"/robots/{name}/{action}")
    command_id = done.get("command_id")
    if not wait or command_id is None:
        if json_out:
            typer.echo(json.dumps(done))
        else:
            console.print(f"{done['robot']}: {done['state']}; {done['message']}")
        return
    if not json_out:
        console.print(f"{name}: {done['message']}; waiting for the self-test ...")
    command = _wait_command(api, name, command_id, timeout)
    result = command.get("result") or {}
    robot = next(r for r in api.call("GET", "/operators/robots")["data"] if r["name"] == name)
    if json_out:
        typer.echo(json.dumps({"command": command, "state": robot["state"]}))
    elif result.get("passed"):
        console.print(f"[green]{name}: self-test passed[/green]; robot is {robot['state']}")
    else:
        console.print(
            f"[red]{name}: {result.get('summary') or result.get('error') or 'self-test failed'}"
            f"[/red]; robot is {robot['state']}"
        )
    if not result.get("passed"):
        raise typer.Exit(EXIT_FAILED)


@robots_app.command("resume")
def robots_resume(
    name: str,
    wait: WaitOption = True,
    timeout: TimeoutOption = 600.0,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Back into service: a drained robot at once, a deactivated one only after its
    self-test passes (exit 1 when it fails)."""
    _self_test_command(url, token, name, "resume", wait, timeout, json_out)


@robots_app.command("selftest")
def robots_selftest(
    name: str,
    wait: WaitOption = True,
    timeout: TimeoutOption = 600.0,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Run the robot's self-test when it is idle (a failure deactivates it)."""
    _self_test_command(url, token, name, "selftest", wait, timeout, json_out)


@robots_app.command("inject-fault")
def robots_inject_fault(
    name: str,
    fault: Annotated[
        str | None,
        typer.Argument(help="weak_joint:J[:SCALE], stuck_joint:J, camera_dropout, lost_tracking"),
    ] = None,
    clear: Annotated[bool, typer.Option("--clear", help="Remove every injected fault.")] = False,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Simulated robots only (drills, tests): a fault for every following job and
    self-test, until --clear."""
    if (fault is None) == (not clear):
        console.print("[red]error:[/red] give a FAULT or --clear")
        raise typer.Exit(EXIT_REFUSED)
    body: dict[str, Any] = {"clear": True} if clear else {"fault": fault}
    _robot_action(url, token, name, "inject-fault", body, json_out)


@robots_app.command("self-tests")
def robots_self_tests(
    name: str,
    limit: Annotated[int, typer.Option(help="Newest N.")] = 20,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """The robot's self-test history with every check's value and threshold."""
    history = _Api(url, token).call("GET", f"/robots/{name}/self-tests", params={"limit": limit})
    if json_out:
        typer.echo(json.dumps(history, indent=2))
        return
    rows = []
    for record in history["data"]:
        failed = [c for c in record["checks"] if c.get("passed") is False]
        rows.append(
            [
                str(record["id"]),
                _short_time(record["created_at"]),
                "passed" if record["passed"] else "FAILED",
                str(record["job_id"] or "-"),
                "; ".join(
                    f"{c['name']} {c.get('value', 0):.3g} vs {c.get('threshold')}" for c in failed
                )[:80],
            ]
        )
    _print_table(f"self-tests of {name}", ["id", "at", "result", "job", "failed checks"], rows)


@alerts_app.command("list")
def alerts_list(
    all_alerts: Annotated[bool, typer.Option("--all", help="Acknowledged ones too.")] = False,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Open alerts (--all: acknowledged too), with each channel's delivery status."""
    params = {} if all_alerts else {"open": "true"}
    found = _Api(url, token).call("GET", "/alerts", params=params)
    if json_out:
        typer.echo(json.dumps(found, indent=2))
        return
    rows = []
    for alert in found["data"]:
        deliveries = ", ".join(
            f"{d['channel']} {d['status']}" + (f" ({d['attempts']})" if d["attempts"] > 1 else "")
            for d in alert["deliveries"]
        )
        rows.append(
            [
                str(alert["id"]),
                alert["robot"],
                alert["kind"],
                alert["title"][:60],
                str(alert["count"]),
                _short_time(alert["last_seen_at"]),
                deliveries or "-",
                "-" if alert["acknowledged_by"] is None else alert["acknowledged_by"],
            ]
        )
    _print_table(
        f"{found['count']} alerts",
        ["id", "robot", "kind", "title", "count", "last seen", "delivery", "acked by"],
        rows,
    )


@alerts_app.command("ack")
def alerts_ack(
    alert_id: int,
    url: UrlOption = "http://127.0.0.1:8000",
    token: TokenOption = "",
    json_out: JsonOption = False,
) -> None:
    """Acknowledge an alert (the next repeat opens a new one)."""
    alert = _Api(url, token).call("POST", f"/alerts/{alert_id}/ack")
    if json_out:
        typer.echo(json.dumps(alert))
    else:
        console.print(f"alert {alert['id']} acknowledged by {alert['acknowledged_by']}")


if __name__ == "__main__":
    app()
