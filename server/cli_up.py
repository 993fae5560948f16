"""``trifinger-cluster up``: a whole cluster on one machine, on embedded defaults (the
API, the dispatcher and simulated robots as child processes of this command)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Annotated, Any

import typer
from sqlalchemy import select

from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.policy_interface.protocol.names import robot_queue

from .auth import create_user, issue_robot_token, issue_user_token
from .cli_settings import console, database, load_settings, settings_error, upgrade_database
from .models import Robot, RobotState, Role, User
from .settings import ServerSettings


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
#: the second); see ``worker/robot_token.py``
_WORKER_TOKEN_VARIABLES = ("TRIFINGER_WORKER_ROBOT_TOKEN", "TRIFINGER_WORKER_ROBOT_TOKEN_FILE")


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
    data_dir = data_dir.resolve()
    data_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
    env = _cluster_env(data_dir, allow_local_repositories)
    os.environ.update(env)
    settings = load_settings()
    upgrade_database(settings)
    admin_token, robot_tokens = _issue_tokens(settings, robots)
    url = f"http://127.0.0.1:{port}"
    cluster = _Children(data_dir / "logs", env)
    # SIGTERM (a service manager, or a shell's background job, which ignores SIGINT)
    # stops the cluster the way Ctrl-C does.
    signal.signal(signal.SIGTERM, _interrupt)
    cluster.start("api", [_EXE_DIR / "trifinger-cluster", "serve", "--port", str(port)])
    try:
        _wait_ready(url)
        cluster.start("dispatcher", [_EXE_DIR / "trifinger-cluster", "dispatcher"])
        for name, token in robot_tokens.items():
            cluster.start_worker(name, token, url, settings.broker_url)
        typer.echo(
            json.dumps({"url": url, "admin_token": admin_token, "robots": list(robot_tokens)})
        )
        console.print(f"cluster up at {url} with {robots} simulated robots; logs in {cluster.logs}")
        console.print("Ctrl-C stops it")
        failed = cluster.wait_for_an_exit()
        console.print(f"[red]a cluster process exited:[/red] {failed}; see {cluster.logs}")
        raise typer.Exit(ExitCode.FAILED)
    except KeyboardInterrupt:
        pass
    finally:
        cluster.stop()


def _cluster_env(data_dir: Path, allow_local_repositories: bool) -> dict[str, str]:
    """This shell's environment with the data folder's secrets and embedded defaults."""
    from .local_secrets import SecretsFileError, load_or_create, secrets_path

    had_database = (data_dir / "cluster.db").exists()
    try:
        # random per folder, made once and reused: a fixed default is a secret everyone
        # knows (anyone could sign a dashboard ticket with it)
        folder_secrets, made = load_or_create(data_dir)
    except SecretsFileError as error:
        raise settings_error(str(error)) from None
    if made and had_database:
        _note(
            f"note: made new secrets in {secrets_path(data_dir)}; tokens issued for this "
            "folder before (hashed with the old built-in pepper) are no longer valid"
        )
    overridden = [k for k, v in folder_secrets.items() if os.environ.get(k, v) != v]
    if overridden:
        _note(
            f"note: {', '.join(overridden)} of this shell ignored: 'up' uses the data folder's "
            f"({secrets_path(data_dir)})"
        )
    local = "true" if allow_local_repositories else "false"
    return {
        **os.environ,
        **folder_secrets,
        "TRIFINGER_DATABASE_URL": f"sqlite:///{data_dir / 'cluster.db'}",
        "TRIFINGER_BROKER_URL": f"sqla+sqlite:///{data_dir / 'broker.db'}",
        "TRIFINGER_ARTIFACT_DIR": str(data_dir / "artifacts"),
        "TRIFINGER_ALLOW_LOCAL_REPOSITORIES": local,
        "TRIFINGER_WORKER_WORK_DIR": str(data_dir / "jobs"),
        "TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": local,
    }


def _note(message: str) -> None:
    console.print(message, markup=False, highlight=False, soft_wrap=True)


def _issue_tokens(settings: ServerSettings, robots: int) -> tuple[str, dict[str, str]]:
    """A fresh token for the admin user and for each robot sim-1 .. sim-N (made if new)."""
    db = database(settings)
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
    return admin_token, robot_tokens


_EXE_DIR = Path(sys.executable).parent


class _Children:
    """The cluster's processes, each logging to LOGS/NAME.log; stopped in reverse order."""

    def __init__(self, logs: Path, env: dict[str, str]) -> None:
        from .local_secrets import SECRET_SETTINGS

        self.logs = logs
        logs.mkdir(exist_ok=True)
        self.children: list[subprocess.Popen[bytes]] = []
        # No child inherits a robot token from this shell; each worker gets its own.
        self.env = {k: v for k, v in env.items() if k not in _WORKER_TOKEN_VARIABLES}
        # The server's secrets are the API's and the dispatcher's; a worker (which runs
        # researchers' code) never has them.
        self.worker_env = {k: v for k, v in self.env.items() if k not in SECRET_SETTINGS}

    def start(
        self, name: str, command: list[Path | str], env: dict[str, str] | None = None
    ) -> None:
        # Secrets go to a child in its environment (readable only by this user and root),
        # never in its command line (/proc/PID/cmdline is readable by every local user).
        log_file = (self.logs / f"{name}.log").open("ab")
        self.children.append(
            subprocess.Popen(
                [str(part) for part in command],
                env=self.env if env is None else env,
                stdout=log_file,
                stderr=log_file,
            )
        )

    def start_worker(self, robot: str, token: str, url: str, broker_url: str) -> None:
        command: list[Path | str] = [_EXE_DIR / "trifinger-worker", "serve", "--server-url", url]
        command += ["--broker-url", broker_url, "--queue", robot_queue(robot)]
        self.start(
            f"worker-{robot}", command, {**self.worker_env, _WORKER_TOKEN_VARIABLES[0]: token}
        )

    def wait_for_an_exit(self) -> list[Any]:
        """Wait until one of them exits; their command lines of those that did."""
        while all(child.poll() is None for child in self.children):
            time.sleep(0.5)
        return [c.args for c in self.children if c.poll() is not None]

    def stop(self) -> None:
        # Workers first (their last reports need the API), then the dispatcher, the API.
        children = self.children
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
