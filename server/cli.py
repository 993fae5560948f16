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
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from sqlalchemy import select

from .auth import create_user, issue_robot_token, issue_user_token
from .db import Database
from .models import Robot, RobotState, Role, User
from .settings import ServerSettings

app = typer.Typer(help="The trifinger-cluster service.", no_args_is_help=True, add_completion=False)
users_app = typer.Typer(help="Users and their API tokens.", no_args_is_help=True)
robots_app = typer.Typer(help="Robots and their worker tokens.", no_args_is_help=True)
db_app = typer.Typer(help="The database.", no_args_is_help=True)
app.add_typer(users_app, name="users")
app.add_typer(robots_app, name="robots")
app.add_typer(db_app, name="db")
console = Console(stderr=True)


def _database(settings: ServerSettings) -> Database:
    return Database(settings.database_url)


def upgrade_database(settings: ServerSettings) -> None:
    from .migrate import upgrade

    upgrade(settings.database_url)


@db_app.command("upgrade")
def db_upgrade() -> None:
    """Apply the migrations (alembic upgrade head)."""
    settings = ServerSettings()
    upgrade_database(settings)
    console.print("database is up to date")


@users_app.command("add")
def users_add(
    name: str,
    role: Annotated[Role, typer.Option(help="researcher, operator or admin")] = Role.RESEARCHER,
    email: Annotated[str | None, typer.Option(help="For alerts and notices.")] = None,
) -> None:
    """Create a user and print its API token (shown once, stored only as a hash)."""
    settings = ServerSettings()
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
    settings = ServerSettings()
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
    settings = ServerSettings()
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

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    uvicorn.run(create_app(ServerSettings()), host=host, port=port, log_level="info")


@app.command("dispatcher")
def dispatcher() -> None:
    """Run the dispatcher: reap silent robots, send queued jobs to idle robots."""
    from .dispatcher import Dispatcher, celery_sender

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s %(message)s")
    settings = ServerSettings()
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    with contextlib.suppress(KeyboardInterrupt):
        Dispatcher(_database(settings), settings, celery_sender(settings)).run_forever(stop)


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

    SQLite, a broker that needs no daemon (SQLite too) and a local artifact folder.
    Prints the URL and an admin token; Ctrl-C stops everything.
    """
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True)
    env = {
        **os.environ,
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
    settings = ServerSettings()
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

    def start(name: str, command: list[str], extra: dict[str, str] | None = None) -> None:
        log_file = (logs / f"{name}.log").open("ab")
        children.append(
            subprocess.Popen(
                command, env={**env, **(extra or {})}, stdout=log_file, stderr=log_file
            )
        )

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
                    "--robot-token",
                    token,
                    "--broker-url",
                    settings.broker_url,
                    "--queue",
                    settings.robot_queue(name),
                ],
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
        for child in children:
            if child.poll() is None:
                child.terminate()
        for child in children:
            try:
                child.wait(timeout=10)
            except subprocess.TimeoutExpired:
                child.kill()


if __name__ == "__main__":
    app()
