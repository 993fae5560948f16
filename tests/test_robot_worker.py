"""The robot worker end to end, with real parts only: a real ``redis-server``, the real
server app under uvicorn, the real dispatcher, a real ``trifinger-worker serve`` process
(Celery, solo pool) and real git repositories fetched through ``file://`` URLs, built and
run in the sandbox on the simulated robot with short episodes.

Each test owns its cluster: its Redis, its SQLite database, its artifact folder, its
worker and its work folder, all in the test's ``tmp_path``.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from celery import Celery
from hostile_repos import GitRepo, policy_repo

from trifinger_cluster.client.http import ApiError, HttpClient, RetryPolicy, ServerUnreachable
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatcher import RUN_JOB_TASK, Dispatcher, celery_sender
from trifinger_cluster.server.models import Base, Robot, Role
from trifinger_cluster.server.settings import ServerSettings

FINAL = {"succeeded", "failed", "cancelled", "timed_out"}
ROBOT = "sim-test-1"
QUEUE = f"robot.{ROBOT}"


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


def wait_for(predicate: Callable[[], Any], timeout: float, what: str, interval: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


# -- Redis ----------------------------------------------------------------------------------


@pytest.fixture
def redis_url(tmp_path: Path) -> Iterator[str]:
    """A real redis-server on a free port, its files in the test's folder."""
    binary = shutil.which("redis-server")
    assert binary is not None, "redis-server is not installed (scripts/install-system-deps.sh)"
    port = free_port()
    folder = tmp_path / "redis"
    folder.mkdir()
    log_file = (folder / "redis.log").open("wb")
    process = subprocess.Popen(
        [
            binary,
            "--port",
            str(port),
            "--bind",
            "127.0.0.1",
            "--dir",
            str(folder),
            "--save",
            "",
            "--appendonly",
            "no",
        ],
        stdout=log_file,
        stderr=subprocess.STDOUT,
    )

    def answers() -> bool:
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5) as sock:
                sock.sendall(b"PING\r\n")
                return sock.recv(16).startswith(b"+PONG")
        except OSError:
            return False

    try:
        wait_for(answers, 10, "redis-server to answer")
        yield f"redis://127.0.0.1:{port}/0"
    finally:
        process.terminate()
        try:
            process.wait(10)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()
        log_file.close()


# -- the cluster ------------------------------------------------------------------------------


@dataclass
class Cluster:
    base_url: str
    user: httpx.Client
    robot_token: str
    settings: ServerSettings
    worker_log: Path
    tmp_path: Path
    redis_url: str
    workers: list[subprocess.Popen[bytes]] = field(default_factory=list)

    def start_worker(self) -> subprocess.Popen[bytes]:
        """A real ``trifinger-worker serve`` process; returns once it consumes its queue.
        Its output is appended to ``worker.log``."""
        env = {
            **os.environ,
            "TRIFINGER_WORKER_ROBOT_TOKEN": self.robot_token,
            "TRIFINGER_WORKER_WORK_DIR": str(self.tmp_path / "work"),
            "TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": "true",
            "TRIFINGER_WORKER_STARTUP_TIMEOUT_S": "60",
            "TRIFINGER_WORKER_BUILD_TIMEOUT_S": "120",
            "TRIFINGER_WORKER_SANDBOX_MAX_PROCESSES": "64",
            "PYTHONUNBUFFERED": "1",
        }
        ready_before = self.worker_log_text().count(" ready.")
        with self.worker_log.open("ab") as log_handle:
            worker = subprocess.Popen(
                [
                    sys.executable,
                    "-m",
                    "trifinger_cluster.worker.cli",
                    "serve",
                    "--server-url",
                    self.base_url,
                    "--broker-url",
                    self.redis_url,
                    "--queue",
                    QUEUE,
                ],
                env=env,
                stdout=log_handle,
                stderr=subprocess.STDOUT,
                cwd=self.tmp_path,
            )
        self.workers.append(worker)

        def ready() -> bool:
            assert worker.poll() is None, f"the worker exited\n{self.worker_tail()}"
            return self.worker_log_text().count(" ready.") > ready_before

        wait_for(ready, 60, "the worker to register and consume its queue")
        return worker

    def stop_workers(self) -> None:
        for worker in self.workers:
            if worker.poll() is None:
                worker.send_signal(signal.SIGTERM)
        for worker in self.workers:
            try:
                worker.wait(30)
            except subprocess.TimeoutExpired:
                worker.kill()
                worker.wait()

    def submit(self, repo: GitRepo, **fields: Any) -> int:
        body = {
            "repository": repo.url,
            "ref": "main",
            "task": "push",
            "n_episodes": 1,
            "episode_length": 10,
            "clock": "fast",
            **fields,
        }
        response = self.user.post("/api/v1/jobs", json=body)
        assert response.status_code == 202, response.text
        job_id: int = response.json()["id"]
        return job_id

    def job(self, job_id: int) -> dict[str, Any]:
        response = self.user.get(f"/api/v1/jobs/{job_id}")
        assert response.status_code == 200, response.text
        document: dict[str, Any] = response.json()
        return document

    def wait_state(self, job_id: int, states: set[str], timeout: float = 300) -> dict[str, Any]:
        def reached() -> dict[str, Any] | None:
            job = self.job(job_id)
            if job["state"] in states:
                return job
            if job["state"] in FINAL:
                raise AssertionError(
                    f"job {job_id} ended {job['state']} ({job['error']}), not in {states}\n"
                    + self.worker_tail()
                )
            return None

        try:
            found: dict[str, Any] = wait_for(reached, timeout, f"job {job_id} in {states}", 0.3)
        except AssertionError as error:
            raise AssertionError(f"{error}\n{self.worker_tail()}") from None
        return found

    def events(self, job_id: int) -> list[dict[str, Any]]:
        """The job's events, read from the server-sent event stream (the job has ended)."""
        events: list[dict[str, Any]] = []
        with self.user.stream("GET", f"/api/v1/jobs/{job_id}/events", timeout=60) as response:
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

    def events_so_far(self, job_id: int) -> list[dict[str, Any]]:
        """The job's events up to now, also while it has not ended (the stream is read
        until it falls silent)."""
        events: list[dict[str, Any]] = []
        timeout = httpx.Timeout(10.0, read=2.0)
        with (
            contextlib.suppress(httpx.ReadTimeout),
            self.user.stream("GET", f"/api/v1/jobs/{job_id}/events", timeout=timeout) as response,
        ):
            assert response.status_code == 200
            for line in response.iter_lines():
                if line.startswith("data: "):
                    events.append(json.loads(line.removeprefix("data: ")))
                if line.startswith("event: end"):
                    break
        return events

    def robot(self) -> dict[str, Any]:
        response = self.user.get("/api/v1/robots")
        assert response.status_code == 200, response.text
        (robot,) = [r for r in response.json()["data"] if r["name"] == ROBOT]
        found: dict[str, Any] = robot
        return found

    def worker_log_text(self) -> str:
        return self.worker_log.read_text(errors="replace") if self.worker_log.exists() else ""

    def worker_tail(self, lines: int = 60) -> str:
        return "worker log (tail):\n" + "\n".join(self.worker_log_text().splitlines()[-lines:])


def _create_schema(url: str, db: Database) -> None:
    try:
        from trifinger_cluster.server.migrate import upgrade
    except ImportError:
        Base.metadata.create_all(db.engine)
    else:
        upgrade(url)


class _Uvicorn(uvicorn.Server):
    def install_signal_handlers(self) -> None:  # the test process keeps its own
        pass


@pytest.fixture
def cluster(tmp_path: Path, redis_url: str) -> Iterator[Cluster]:
    database_url = f"sqlite:///{tmp_path / 'cluster.db'}"
    settings = ServerSettings(
        database_url=database_url,
        broker_url=redis_url,
        artifact_dir=tmp_path / "artifacts",
        allow_local_repositories=True,
        heartbeat_timeout_s=20.0,
        job_wall_time_s=300.0,
        dispatch_interval_s=0.2,
    )
    db = Database(database_url)
    _create_schema(database_url, db)
    with db.write() as session:
        user = auth.create_user(session, "alice", Role.RESEARCHER)
        user_token = auth.issue_user_token(session, user, settings.token_pepper)
        robot = Robot(name=ROBOT)
        session.add(robot)
        session.flush()
        robot_token = auth.issue_robot_token(session, robot, settings.token_pepper)

    port = free_port()
    base_url = f"http://127.0.0.1:{port}"
    server = _Uvicorn(
        uvicorn.Config(create_app(settings, db), host="127.0.0.1", port=port, log_level="warning")
    )
    server_thread = threading.Thread(target=server.run, name="uvicorn", daemon=True)
    server_thread.start()
    wait_for(lambda: server.started, 20, "the server to start")

    stop_dispatcher = threading.Event()
    dispatcher = Dispatcher(db, settings, celery_sender(settings))
    dispatcher_thread = threading.Thread(
        target=dispatcher.run_forever, args=(stop_dispatcher,), name="dispatcher", daemon=True
    )
    dispatcher_thread.start()

    user_client = httpx.Client(
        base_url=base_url, headers={"Authorization": f"Bearer {user_token}"}, timeout=30
    )
    found = Cluster(
        base_url, user_client, robot_token, settings, tmp_path / "worker.log", tmp_path, redis_url
    )
    try:
        found.start_worker()
        yield found
    finally:
        found.stop_workers()
        stop_dispatcher.set()
        dispatcher_thread.join(10)
        server.should_exit = True
        server_thread.join(10)
        user_client.close()
        db.dispose()


# -- the tests ----------------------------------------------------------------------------------


def _states(events: list[dict[str, Any]]) -> list[str]:
    return [e["data"]["to"] for e in events if e["kind"] == "state"]


def test_job_runs_on_the_worker_and_reports_everything(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", packaging=None)
    job_id = cluster.submit(repo)

    job = cluster.wait_state(job_id, {"succeeded"})
    assert job["commit"] == repo.commit
    assert job["robot"] == ROBOT
    assert job["results"] is not None and "success" in json.dumps(job["results"])
    assert job["progress"]["step"] == 10

    listing = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts").json()
    names = {a["name"] for a in listing["data"]}
    assert {"info.json", "results.json", "episodes.hdf5", "report.json"} <= names, names
    assert {"build_output.txt", "user_stdout.txt", "user_stderr.txt"} <= names, names
    for artifact in listing["data"]:
        assert artifact["attempt"] == 1
        response = cluster.user.get(artifact["url"])
        assert response.status_code == 200, response.text
        assert hashlib.sha256(response.content).hexdigest() == artifact["sha256"]
        assert response.headers["x-checksum-sha256"] == artifact["sha256"]
        assert len(response.content) == artifact["size"]
    report = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content)
    assert report["status"] == "succeeded"
    assert report["self_test"]["passed"] is True

    events = cluster.events(job_id)
    assert _states(events) == ["queued", "preparing", "running", "self_test", "succeeded"]
    progress = [e["data"] for e in events if e["kind"] == "progress"]
    assert progress, "no progress events"
    summaries = [p["summary"] for p in progress if p.get("summary")]
    assert len(summaries) == 1 and summaries[0]["n_steps"] == 10
    assert progress[-1]["step"] == 10 and progress[-1]["episode"] == 1
    logs = [e["data"]["line"] for e in events if e["kind"] == "log"]
    assert any("episode 1/1 started" in line for line in logs), logs
    assert any(line.startswith("succeeded") for line in logs), logs

    def idle() -> bool:
        robot = cluster.robot()
        return robot["state"] == "idle" and robot["current_job_id"] is None

    wait_for(idle, 10, "the robot to be idle again")
    robot = cluster.robot()
    assert robot["last_self_test"]["passed"] is True
    assert robot["last_self_test"]["job_id"] == job_id
    text = cluster.worker_log_text()
    assert f"event=claimed job={job_id} robot={ROBOT}" in text
    assert f"event=job_done job={job_id} robot={ROBOT} state=succeeded" in text
    # the worker keeps nothing of a job whose reports all arrived
    assert not (tmp_path / "work" / f"job-{job_id}-attempt-1").exists()


def test_cancel_while_running_stops_safely(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", get_action="time.sleep(0.05)\nreturn np.zeros(9)", packaging=None
    )
    job_id = cluster.submit(repo, episode_length=1500)
    wait_for(
        lambda: cluster.wait_state(job_id, {"running"})["progress"]["step"] > 0,
        120,
        "the first steps",
    )
    response = cluster.user.post(f"/api/v1/jobs/{job_id}/cancel")
    assert response.status_code == 200, response.text
    cancelled_at = time.monotonic()

    job = cluster.wait_state(job_id, {"cancelled"}, timeout=120)
    # heartbeat every 2 s, then zero torque, self-test and uploads
    assert time.monotonic() - cancelled_at < 60
    assert job["progress"]["step"] < 1500

    events = cluster.events(job_id)
    assert _states(events) == ["queued", "preparing", "running", "self_test", "cancelled"]
    report = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content)
    assert report["status"] == "cancelled"
    assert report["self_test"] is not None and report["self_test"]["passed"] is True
    (summary,) = [
        e["data"]["summary"] for e in events if e["kind"] == "progress" and e["data"].get("summary")
    ]
    assert summary["end"] == "cancelled" and summary["n_steps"] < 1500

    robot = wait_for(
        lambda: (r := cluster.robot())["state"] == "idle" and r, 10, "the robot to be idle"
    )
    assert robot["last_self_test"]["job_id"] == job_id and robot["last_self_test"]["passed"]
    assert f"event=cancel_requested job={job_id}" in cluster.worker_log_text()


def test_redelivered_message_does_not_run_the_job_twice(cluster: Cluster, tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", packaging=None)
    job_id = cluster.submit(repo)
    cluster.wait_state(job_id, {"succeeded"})
    before = cluster.events(job_id)

    sender = Celery("test_sender", broker=cluster.settings.broker_url)
    sender.conf.task_serializer = "json"
    sender.conf.accept_content = ["json"]
    sender.send_task(RUN_JOB_TASK, args=[job_id], queue=QUEUE)

    try:
        wait_for(
            lambda: f"event=claim_refused job={job_id}" in cluster.worker_log_text(),
            60,
            "the worker to refuse the redelivered job",
        )
    except AssertionError as error:
        raise AssertionError(f"{error}\n{cluster.worker_tail()}") from None
    time.sleep(1.0)
    job = cluster.job(job_id)
    assert job["state"] == "succeeded" and job["attempt"] == 1
    assert _states(cluster.events(job_id)) == _states(before)
    assert cluster.worker_log_text().count(f"event=claimed job={job_id} ") == 1
    assert cluster.robot()["state"] == "idle"

    # and the robot's token cannot claim it either: the server says 409
    with RobotClient(cluster.base_url, cluster.robot_token) as robot:
        with pytest.raises(ApiError) as refused:
            robot.claim_job(job_id)
        assert refused.value.status_code == 409
        assert "succeeded" in str(refused.value.detail)
    with contextlib.suppress(Exception):
        sender.close()


def test_killed_worker_hands_its_job_back_when_it_restarts(
    cluster: Cluster, tmp_path: Path
) -> None:
    """``kill -9`` of the worker stops the job and the heartbeat together (solo pool); the
    restarted worker tells the server at registration, and the job is retried elsewhere
    (a host error, not the user's failure)."""
    repo = policy_repo(
        tmp_path / "repo", get_action="time.sleep(0.05)\nreturn np.zeros(9)", packaging=None
    )
    job_id = cluster.submit(repo, episode_length=1500)
    cluster.wait_state(job_id, {"running"}, timeout=120)
    (worker,) = cluster.workers
    worker.send_signal(signal.SIGKILL)
    worker.wait(10)
    last_beat = cluster.robot()["last_heartbeat_at"]
    time.sleep(3)  # the heartbeat thread died with the job
    assert cluster.robot()["last_heartbeat_at"] == last_beat

    cluster.start_worker()
    job = wait_for(
        lambda: (j := cluster.job(job_id))["attempt"] == 2 and j, 30, "the job to be handed back"
    )
    # its only robot is now excluded for this job: it waits in the queue for another
    assert job["state"] == "queued" and job["robot"] is None
    events = cluster.events_so_far(job_id)
    assert _states(events)[:5] == ["queued", "preparing", "running", "host_error", "queued"]
    host_error = [e["data"] for e in events if e["kind"] == "state"][3]
    assert "restarted" in host_error["reason"]
    robot = wait_for(
        lambda: (r := cluster.robot())["state"] == "idle" and r, 10, "the robot to be idle"
    )
    assert robot["current_job_id"] is None
    assert f"event=stale_job job={job_id} robot={ROBOT}" in cluster.worker_log_text()


# -- the HTTP base: which requests are retried -----------------------------------------------


def _counting_client(status: int) -> tuple[HttpClient, list[str]]:
    seen: list[str] = []

    def answer(request: httpx.Request) -> httpx.Response:
        seen.append(request.method)
        return httpx.Response(status, json={"detail": f"answer {status}"})

    client = HttpClient(
        "http://server.invalid/api/v1",
        "tfr_x",
        retry=RetryPolicy(attempts=3, backoff_s=0.0),
        transport=httpx.MockTransport(answer),
    )
    return client, seen


def test_only_safe_requests_are_retried() -> None:
    client, seen = _counting_client(503)
    for method, safe, tries in [
        ("GET", None, 3),
        ("PUT", None, 3),
        ("POST", None, 1),
        ("POST", True, 3),
    ]:
        seen.clear()
        with pytest.raises(ApiError) as error:
            client.request(method, "/x", safe_to_retry=safe)
        assert error.value.status_code == 503 and error.value.detail == "answer 503"
        assert len(seen) == tries, (method, safe)
    client, seen = _counting_client(409)
    with pytest.raises(ApiError) as refused:
        client.request("PUT", "/x")
    assert refused.value.status_code == 409 and len(seen) == 1  # a refusal is final


def test_unreachable_server_names_the_url() -> None:
    url = f"http://127.0.0.1:{free_port()}"
    client = HttpClient(url, retry=RetryPolicy(attempts=2, backoff_s=0.0))
    with pytest.raises(ServerUnreachable) as error:
        client.request("GET", "/api/v1/healthz")
    assert f"{url}/api/v1/healthz" in str(error.value)
