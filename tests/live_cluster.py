"""A live cluster for tests and benchmarks, with real parts only: a real ``redis-server``,
the real server app under uvicorn (in a thread), the real dispatcher (in a thread), one
real ``trifinger-worker serve`` process per robot (Celery, solo pool), and real git
repositories fetched through ``file://`` URLs.

Importable from the tests folder (``import live_cluster``) and from ``bench/`` (after
putting ``tests/`` on ``sys.path``)::

    with RedisServer(tmp_path / "redis") as redis, start_cluster(
        tmp_path, redis.url, robots=["r1", "r2"], users=["alice", "bob"],
        worker_env={"TRIFINGER_WORKER_ROBOT_BACKEND": "kinematic"},
        heartbeat_timeout_s=4.0,
    ) as cluster:
        job_id = cluster.submit(make_policy_repo(tmp_path / "repo"), user="bob")
        cluster.wait_state(job_id, {"succeeded"})

Everything a cluster owns (its Redis files, its SQLite database, its artifact folder,
its workers' logs and work folders) lives under the folder given to it.
"""

from __future__ import annotations

import contextlib
import json
import os
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
from hostile_repos import GitRepo, git_repo, policy_repo
from migrated_db import migrate
from served_app import free_port, serve_in_thread
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import robot_queue
from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatcher import Dispatcher, celery_sender
from trifinger_cluster.server.models import JobEvent, Robot, Role
from trifinger_cluster.server.settings import ServerSettings

__all__ = [
    "ADMIN",
    "FINAL",
    "KINEMATIC",
    "Cluster",
    "GitRepo",
    "RedisServer",
    "create_schema",
    "git_repo",
    "make_policy_repo",
    "start_cluster",
    "states_of",
    "wait_for",
]

FINAL = {"succeeded", "failed", "cancelled", "timed_out"}
#: a worker's environment for the kinematic backend (no physics, no self-test)
KINEMATIC = {"TRIFINGER_WORKER_ROBOT_BACKEND": "kinematic"}
#: the name of the admin user every cluster has (``cluster.client(ADMIN)``)
ADMIN = "admin"


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.2) -> Any:
    """Poll ``predicate`` until it returns something truthy (returned) or time runs out."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def states_of(events: list[dict[str, Any]]) -> list[str]:
    """The ``to`` states of a job's state events, in order."""
    return [e["data"]["to"] for e in events if e["kind"] == "state"]


def make_policy_repo(path: Path, get_action: str = "return np.zeros(9)", **kwargs: Any) -> GitRepo:
    """A policy git repository at ``path`` (branch ``main``) whose ``get_action`` body is
    ``get_action`` (``np``, ``time`` and ``self.step`` are available); a plain package
    folder (no packaging) unless ``packaging="pyproject"`` is given."""
    kwargs.setdefault("packaging", None)
    return policy_repo(path, get_action=get_action, **kwargs)


# -- Redis --------------------------------------------------------------------------------------


class RedisServer:
    """A real ``redis-server`` on a free port (or ``port``), its files in ``folder``.

    Append-only persistence is on, so :meth:`restart` (same port, same data folder) keeps
    what was queued. Use as a context manager or call :meth:`start` / :meth:`stop`."""

    def __init__(self, folder: Path, port: int | None = None) -> None:
        binary = shutil.which("redis-server")
        assert binary is not None, "redis-server is not installed (scripts/install-system-deps.sh)"
        self.binary = binary
        self.folder = folder
        self.folder.mkdir(parents=True, exist_ok=True)
        self.port = port or free_port()
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"redis://127.0.0.1:{self.port}/0"

    def answers(self) -> bool:
        try:
            with socket.create_connection(("127.0.0.1", self.port), timeout=0.5) as sock:
                sock.sendall(b"PING\r\n")
                return sock.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    def start(self) -> None:
        assert self.process is None or self.process.poll() is not None, "already running"
        with (self.folder / "redis.log").open("ab") as log_file:
            self.process = subprocess.Popen(
                [
                    self.binary,
                    "--port",
                    str(self.port),
                    "--bind",
                    "127.0.0.1",
                    "--dir",
                    str(self.folder),
                    "--save",
                    "",
                    "--appendonly",
                    "yes",
                    "--appendfsync",
                    "always",
                ],
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
        wait_for(self.answers, 10, "redis-server to answer", 0.05)

    def stop(self, kill: bool = False) -> None:
        """SIGTERM (a clean shutdown) or SIGKILL; waits until it is gone."""
        process = self.process
        if process is None or process.poll() is not None:
            return
        process.send_signal(signal.SIGKILL if kill else signal.SIGTERM)
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        wait_for(lambda: not self.answers(), 5, "redis-server to stop", 0.05)

    def restart(self, kill: bool = False, down_s: float = 0.0) -> None:
        """Stop, stay down ``down_s`` seconds, start again on the same port and folder."""
        self.stop(kill=kill)
        time.sleep(down_s)
        self.start()

    def __enter__(self) -> RedisServer:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


# -- the server ---------------------------------------------------------------------------------


def create_schema(url: str, db: Database) -> None:
    """The newest schema in the cluster's database (see ``migrated_db``)."""
    migrate(url)


def settings_env(settings: ServerSettings) -> dict[str, str]:
    """``settings`` as the ``TRIFINGER_*`` environment a server process reads."""
    env = {}
    for name, value in settings.model_dump(mode="json").items():
        text = json.dumps(value) if isinstance(value, list | dict | bool) else str(value)
        env[f"TRIFINGER_{name.upper()}"] = text
    return env


class ApiProcess:
    """The API as its own ``trifinger-cluster serve`` process, so that a test can
    ``kill -9`` it and start it again on the same port (same database, same store)."""

    def __init__(self, settings: ServerSettings, port: int, log_path: Path) -> None:
        self.settings = settings
        self.port = port
        self.log_path = log_path
        self.process: subprocess.Popen[bytes] | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def answers(self) -> bool:
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1.0).status_code == 200
        except httpx.HTTPError:
            return False

    def start(self) -> None:
        assert self.process is None or self.process.poll() is not None, "already running"
        env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("TRIFINGER_")},
            **settings_env(self.settings),
        }
        command = [str(Path(sys.executable).parent / "trifinger-cluster"), "serve"]
        with self.log_path.open("ab") as log_file:
            self.process = subprocess.Popen(
                [*command, "--port", str(self.port)],
                env=env,
                stdout=log_file,
                stderr=subprocess.STDOUT,
            )
        wait_for(self.answers, 60, "the API process to answer", 0.1)

    def kill(self) -> None:
        """``kill -9``: no shutdown, no last words."""
        process = self.process
        if process is None or process.poll() is not None:
            return
        process.kill()
        process.wait()
        wait_for(lambda: not self.answers(), 5, "the API process to be gone", 0.05)

    def stop(self) -> None:
        process = self.process
        if process is None or process.poll() is not None:
            return
        process.terminate()
        try:
            process.wait(15)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


# -- the cluster --------------------------------------------------------------------------------


@dataclass
class Cluster:
    """A running cluster: the API at ``base_url``, users' clients, robots' workers."""

    base_url: str
    settings: ServerSettings
    folder: Path
    broker_url: str
    db: Database
    #: user name -> API token / an httpx client authenticated as that user
    user_tokens: dict[str, str]
    clients: dict[str, httpx.Client]
    #: robot name -> its own robot token
    robot_tokens: dict[str, str]
    #: environment overrides for every worker (``TRIFINGER_WORKER_*`` etc.)
    worker_env: dict[str, str] = field(default_factory=dict)
    #: robot name -> its current (or last) worker process
    workers: dict[str, subprocess.Popen[bytes]] = field(default_factory=dict)
    #: every worker process ever started, to clean up
    processes: list[subprocess.Popen[bytes]] = field(default_factory=list)
    #: the API's own process (``start_cluster(api_process=True)``); else a thread here
    api: ApiProcess | None = None

    # -- names ---------------------------------------------------------------------------

    @property
    def robots(self) -> list[str]:
        return list(self.robot_tokens)

    @property
    def user(self) -> httpx.Client:
        """The first user's client."""
        return next(iter(self.clients.values()))

    def client(self, user: str | None = None) -> httpx.Client:
        return self.user if user is None else self.clients[user]

    def queue(self, robot: str) -> str:
        return robot_queue(robot)

    def work_dir(self, robot: str) -> Path:
        return self.folder / "work" / robot

    def worker_log(self, robot: str) -> Path:
        return self.folder / f"worker-{robot}.log"

    # -- workers ---------------------------------------------------------------------------

    def start_worker(
        self, robot: str, env: Mapping[str, str] | None = None, wait: bool = True
    ) -> subprocess.Popen[bytes]:
        """A real ``trifinger-worker serve`` process for ``robot``; returns once it
        consumes its queue (unless ``wait`` is false). Its output is appended to
        :meth:`worker_log`."""
        current = self.workers.get(robot)
        assert current is None or current.poll() is not None, f"{robot}'s worker is running"
        full_env = {
            **os.environ,
            "TRIFINGER_WORKER_ROBOT_TOKEN": self.robot_tokens[robot],
            "TRIFINGER_WORKER_WORK_DIR": str(self.work_dir(robot)),
            "TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": "true",
            "TRIFINGER_WORKER_STARTUP_TIMEOUT_S": "60",
            "TRIFINGER_WORKER_BUILD_TIMEOUT_S": "120",
            "TRIFINGER_WORKER_SANDBOX_MAX_PROCESSES": "64",
            # rendering is the video tests' own: other tests' robots report none
            "TRIFINGER_WORKER_RENDER_VIDEOS": "false",
            "PYTHONUNBUFFERED": "1",
            **self.worker_env,
            **(env or {}),
        }
        log_path = self.worker_log(robot)
        ready_before = self.worker_log_text(robot).count(" ready.")
        with log_path.open("ab") as log_handle:
            worker = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "trifinger_cluster.worker.cli",
                    "serve",
                    "--server-url",
                    self.base_url,
                    "--broker-url",
                    self.broker_url,
                    "--queue",
                    self.queue(robot),
                ],
                env=full_env,
                stdout=log_handle,
                stderr=subprocess.STDOUT,
                cwd=self.folder,
            )
        self.workers[robot] = worker
        self.processes.append(worker)
        if wait:
            self.wait_worker_ready(robot, ready_before)
        return worker

    def wait_worker_ready(self, robot: str, ready_before: int = 0, timeout: float = 60) -> None:
        worker = self.workers[robot]

        def ready() -> bool:
            assert worker.poll() is None, f"{robot}'s worker exited\n{self.worker_tail(robot)}"
            return self.worker_log_text(robot).count(" ready.") > ready_before

        wait_for(ready, timeout, f"{robot}'s worker to register and consume its queue")

    def start_workers(self, robots: Iterable[str] | None = None) -> None:
        """Start several workers, then wait for all (they start in parallel)."""
        names = list(self.robots if robots is None else robots)
        before = {name: self.worker_log_text(name).count(" ready.") for name in names}
        for name in names:
            self.start_worker(name, wait=False)
        for name in names:
            self.wait_worker_ready(name, before[name])

    def stop_worker(self, robot: str, timeout: float = 30) -> int | None:
        """SIGTERM (Celery's warm shutdown: the current job ends first), then wait."""
        worker = self.workers.get(robot)
        if worker is None:
            return None
        if worker.poll() is None:
            worker.send_signal(signal.SIGTERM)
        try:
            return worker.wait(timeout)
        except subprocess.TimeoutExpired:
            worker.kill()
            return worker.wait()

    def kill_worker(self, robot: str) -> None:
        """``kill -9`` of the robot's worker: the job and the heartbeat stop together."""
        worker = self.workers[robot]
        worker.send_signal(signal.SIGKILL)
        worker.wait(10)

    def restart_worker(self, robot: str, kill: bool = False) -> subprocess.Popen[bytes]:
        if kill:
            self.kill_worker(robot)
        else:
            self.stop_worker(robot)
        return self.start_worker(robot)

    def stop_workers(self) -> None:
        for worker in self.processes:
            if worker.poll() is None:
                worker.send_signal(signal.SIGTERM)
        for worker in self.processes:
            try:
                worker.wait(30)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()

    # -- jobs --------------------------------------------------------------------------------

    def submit(self, repo: GitRepo | str, user: str | None = None, **fields: Any) -> int:
        """``POST /api/v1/jobs`` as ``user`` (default: the first): a short job on the fast
        clock unless ``fields`` say otherwise. Returns the job id."""
        body = {
            "repository": repo if isinstance(repo, str) else repo.url,
            "ref": "main",
            "task": "push",
            "n_episodes": 1,
            "episode_length": 10,
            "clock": "fast",
            **fields,
        }
        response = self.client(user).post("/api/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        job_id: int = response.json()["id"]
        return job_id

    def job(self, job_id: int, user: str | None = None) -> dict[str, Any]:
        response = self.client(user).get(f"/api/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        document: dict[str, Any] = response.json()
        return document

    def wait_state(
        self,
        job_id: int,
        states: set[str],
        timeout: float = 300,
        user: str | None = None,
        interval: float = 0.3,
    ) -> dict[str, Any]:
        """Wait for the job to reach one of ``states``; fails early on another final one."""

        def reached() -> dict[str, Any] | None:
            job = self.job(job_id, user)
            if job["state"] in states:
                return job
            if job["state"] in FINAL:
                raise AssertionError(
                    f"job {job_id} ended {job['state']} ({job['error']}), not in {states}\n"
                    + self.worker_tail()
                )
            return None

        try:
            found: dict[str, Any] = wait_for(
                reached, timeout, f"job {job_id} in {states}", interval
            )
        except AssertionError as error:
            if "timed out" not in str(error):
                raise
            raise AssertionError(f"{error}\n{self.worker_tail()}") from None
        return found

    def events(self, job_id: int, user: str | None = None) -> list[dict[str, Any]]:
        """The job's events, read from the server-sent event stream (the job has ended)."""
        events: list[dict[str, Any]] = []
        with self.client(user).stream(
            "GET", f"/api/v1/jobs/{job_id}/events", timeout=60
        ) as response:
            assert response.status_code == 200
            kind = None
            for line in response.iter_lines():
                if line.startswith("event: "):
                    kind = line.removeprefix("event: ")
                elif line.startswith("data: ") and kind != "end":
                    events.append(json.loads(line.removeprefix("data: ")))
                if kind == "end" and line == "":
                    break
        return events

    def events_so_far(self, job_id: int, user: str | None = None) -> list[dict[str, Any]]:
        """The job's events up to now, also while it has not ended (the stream is read
        until it falls silent)."""
        events: list[dict[str, Any]] = []
        timeout = httpx.Timeout(10.0, read=2.0)
        with (
            contextlib.suppress(httpx.ReadTimeout),
            self.client(user).stream(
                "GET", f"/api/v1/jobs/{job_id}/events", timeout=timeout
            ) as response,
        ):
            assert response.status_code == 200
            for line in response.iter_lines():
                if line.startswith("data: "):
                    events.append(json.loads(line.removeprefix("data: ")))
                if line.startswith("event: end"):
                    break
        return events

    def state_events(self, to: str | None = None) -> list[tuple[int, int, dict[str, Any]]]:
        """Every job's state events from the database, in commit order: ``(event id,
        job id, data)``; only those into state ``to`` if given. Cheaper than the event
        stream for jobs that have not ended."""
        with self.db.read() as session:
            rows = session.execute(
                select(JobEvent.id, JobEvent.job_id, JobEvent.data)
                .where(JobEvent.kind == "state")
                .order_by(JobEvent.id)
            ).all()
        return [(e, j, d) for e, j, d in rows if to is None or d.get("to") == to]

    def claim_order(self, job_ids: Iterable[int] | None = None) -> list[int]:
        """Job ids in the order they were first claimed (reached ``preparing``)."""
        wanted = None if job_ids is None else set(job_ids)
        order: list[int] = []
        for _, job_id, _ in self.state_events("preparing"):
            if (wanted is None or job_id in wanted) and job_id not in order:
                order.append(job_id)
        return order

    def artifacts(
        self, job_id: int, attempt: int | None = None, user: str | None = None
    ) -> list[dict[str, Any]]:
        params = {} if attempt is None else {"attempt": attempt}
        response = self.client(user).get(f"/api/v1/jobs/{job_id}/artifacts", params=params)
        assert response.status_code == 200, response.text
        data: list[dict[str, Any]] = response.json()["data"]
        return data

    def robot(self, name: str | None = None) -> dict[str, Any]:
        name = name or self.robots[0]
        response = self.user.get("/api/v1/robots")
        assert response.status_code == 200, response.text
        (robot,) = [r for r in response.json()["data"] if r["name"] == name]
        found: dict[str, Any] = robot
        return found

    def wait_idle(self, name: str | None = None, timeout: float = 15) -> dict[str, Any]:
        def idle() -> dict[str, Any] | None:
            robot = self.robot(name)
            if robot["state"] == "idle" and robot["current_job_id"] is None:
                return robot
            return None

        found: dict[str, Any] = wait_for(idle, timeout, f"robot {name} to be idle")
        return found

    # -- logs ----------------------------------------------------------------------------------

    def worker_log_text(self, robot: str | None = None) -> str:
        """One robot's worker log, or every robot's (concatenated) without ``robot``."""
        names = self.robots if robot is None else [robot]
        texts = []
        for name in names:
            path = self.worker_log(name)
            texts.append(path.read_text(errors="replace") if path.exists() else "")
        return "\n".join(texts)

    def worker_tail(self, robot: str | None = None, lines: int = 60) -> str:
        names = self.robots if robot is None else [robot]
        parts = []
        for name in names:
            tail = self.worker_log_text(name).splitlines()[-lines:]
            parts.append(f"worker log of {name} (tail):\n" + "\n".join(tail))
        return "\n".join(parts)


@contextlib.contextmanager
def start_cluster(
    folder: Path,
    broker_url: str,
    robots: Iterable[str] = ("sim-test-1",),
    users: Iterable[str | tuple[str, Role]] = ("alice",),
    worker_env: Mapping[str, str] | None = None,
    start_workers: bool = True,
    api_process: bool = False,
    **settings: Any,
) -> Iterator[Cluster]:
    """A cluster under ``folder``: SQLite database (or ``database_url=``), the API under
    uvicorn and the dispatcher (threads of this process), one worker process per robot (unless
    ``start_workers`` is false). ``users``: names (researchers) or ``(name, role)``; an
    admin user ``ADMIN`` is added unless named there (the first user stays the default).
    ``settings``: :class:`ServerSettings` overrides (e.g. ``heartbeat_timeout_s=4``).
    ``api_process``: the API in its own process (``cluster.api``: kill it, start it)."""
    folder.mkdir(parents=True, exist_ok=True)
    database_url = settings.pop("database_url", None) or f"sqlite:///{folder / 'cluster.db'}"
    values: dict[str, Any] = {
        "database_url": database_url,
        "broker_url": broker_url,
        "artifact_dir": folder / "artifacts",
        "allow_local_repositories": True,
        "heartbeat_timeout_s": 20.0,
        "job_wall_time_s": 300.0,
        "dispatch_interval_s": 0.2,
        # random per cluster, as `trifinger-cluster up` makes one per data folder
        "token_pepper": secrets.token_urlsafe(32),
        "metrics_token": secrets.token_urlsafe(32),
        **settings,
    }
    server_settings = ServerSettings(**values)
    db = Database(database_url)
    create_schema(database_url, db)
    user_tokens: dict[str, str] = {}
    robot_tokens: dict[str, str] = {}
    entries = list(users)
    if not any((e if isinstance(e, str) else e[0]) == ADMIN for e in entries):
        entries.append((ADMIN, Role.ADMIN))  # sees every job: for the tests' own reads
    with db.write() as session:
        for entry in entries:
            name, role = (entry, Role.RESEARCHER) if isinstance(entry, str) else entry
            user = auth.create_user(session, name, role)
            user_tokens[name] = auth.issue_user_token(session, user, server_settings.token_pepper)
        for name in robots:
            robot = Robot(name=name)
            session.add(robot)
            session.flush()
            robot_tokens[name] = auth.issue_robot_token(
                session, robot, server_settings.token_pepper
            )

    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    api: ApiProcess | None = None
    serving = contextlib.ExitStack()
    if api_process:
        api = ApiProcess(server_settings, port, folder / "api.log")
        api.start()
    else:
        serving.enter_context(serve_in_thread(create_app(server_settings, db), port=port))

    stop_dispatcher = threading.Event()
    dispatcher = Dispatcher(db, server_settings, celery_sender(server_settings))
    dispatcher_thread = threading.Thread(
        target=dispatcher.run_forever, args=(stop_dispatcher,), name="dispatcher", daemon=True
    )
    dispatcher_thread.start()

    clients = {
        name: httpx.Client(
            base_url=base_url, headers={"Authorization": f"Bearer {token}"}, timeout=30
        )
        for name, token in user_tokens.items()
    }
    cluster = Cluster(
        base_url=base_url,
        settings=server_settings,
        folder=folder,
        broker_url=broker_url,
        db=db,
        user_tokens=user_tokens,
        clients=clients,
        robot_tokens=robot_tokens,
        worker_env=dict(worker_env or {}),
        api=api,
    )
    try:
        if start_workers:
            cluster.start_workers()
        yield cluster
    finally:
        cluster.stop_workers()
        stop_dispatcher.set()
        dispatcher_thread.join(10)
        if api is not None:
            api.stop()
        serving.close()
        for client in clients.values():
            client.close()
        db.dispose()
