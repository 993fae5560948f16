"""Shared fixtures and helpers for the server tests: a real app on a real database.

Every API test runs twice, on SQLite (a file in the test's ``tmp_path``) and on PostgreSQL
(a fresh database on the session's throwaway server, see ``tests/pg.py``), migrated with the
packaged Alembic migrations. Nothing is mocked: users and robots get real tokens, workers
talk to the internal API with their robot's token, and the dispatcher is the real one with
a recording function in place of the Celery send.

Use from a test module (pytest finds fixtures by the names in the module)::

    import server_fixtures as sf

    postgres_server = sf.postgres_server
    postgres_url = sf.postgres_url
    database_url = sf.database_url
    make_cluster = sf.make_cluster
    cluster = sf.cluster
"""

from __future__ import annotations

import hashlib
import secrets
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import timedelta
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from httpx import Response
from migrated_db import migrate
from sqlalchemy import select

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import Assignment
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.models import (
    ApiInstance,
    Job,
    JobEvent,
    Robot,
    RobotState,
    Role,
    utcnow,
)
from trifinger_cluster.server.settings import ServerSettings

API = "/api/v1"
REPOSITORY = "https://github.com/someone/policy"
#: random per test process: no pepper is a known value, not even a test's
PEPPER = secrets.token_urlsafe(32)


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request: pytest.FixtureRequest, tmp_path: Path) -> str:
    """A fresh, empty database: a SQLite file, or a new database on the PostgreSQL server."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'server.db'}"
    url: str = request.getfixturevalue("postgres_url")
    return url


def test_settings(database_url: str, artifact_dir: Path, **overrides: Any) -> ServerSettings:
    values: dict[str, Any] = {
        "database_url": database_url,
        "artifact_dir": artifact_dir,
        "allow_local_repositories": False,
        "allowed_hosts": ("github.com",),
        "token_pepper": PEPPER,
        "max_queued_jobs_per_user": 3,
        "max_running_jobs_per_user": 4,
        "heartbeat_timeout_s": 30.0,
        "max_host_errors": 2,
        "max_request_bytes": 64 * 1024,
        "dispatch_interval_s": 0.01,
    }
    values.update(overrides)
    return ServerSettings(**values)


test_settings.__test__ = False  # type: ignore[attr-defined]  # not a test


# -- actors ----------------------------------------------------------------------------


@dataclass
class UserHandle:
    id: int
    name: str
    role: Role
    token: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}


@dataclass
class Worker:
    """A robot worker as the server sees it: the internal API with the robot's own token."""

    client: TestClient
    id: int
    name: str
    token: str

    @property
    def headers(self) -> dict[str, str]:
        return {"Authorization": f"Bearer {self.token}"}

    def _post(self, path: str, **kwargs: Any) -> Response:
        return self.client.post(f"{API}/internal{path}", headers=self.headers, **kwargs)

    def heartbeat(self) -> dict[str, Any]:
        response = self._post("/robots/heartbeat")
        assert response.status_code == 200, response.text
        answer: dict[str, Any] = response.json()
        return answer

    def claim(self, job_id: int) -> Response:
        return self._post(f"/jobs/{job_id}/claim")

    def report(self, job_id: int, state: JobStatus | str, **body: Any) -> Response:
        return self._post(f"/jobs/{job_id}/state", json={"state": str(state), **body})

    def progress(self, job_id: int, episode: int, step: int, episode_length: int) -> Response:
        return self._post(
            f"/jobs/{job_id}/progress",
            json={"episode": episode, "step": step, "episode_length": episode_length},
        )

    def logs(self, job_id: int, lines: list[str]) -> Response:
        return self._post(f"/jobs/{job_id}/logs", json={"lines": lines})

    def upload(
        self,
        job_id: int,
        name: str,
        content: bytes,
        attempt: int = 1,
        checksum: str | None = "auto",
    ) -> Response:
        headers = dict(self.headers)
        if checksum == "auto":
            checksum = hashlib.sha256(content).hexdigest()
        if checksum is not None:
            headers["X-Checksum-Sha256"] = checksum
        return self.client.put(
            f"{API}/internal/jobs/{job_id}/artifacts/{name}",
            params={"attempt": attempt},
            content=content,
            headers=headers,
        )

    def self_test(self, passed: bool, summary: str = "ok", job_id: int | None = None) -> Response:
        params = {} if job_id is None else {"job_id": job_id}
        return self._post(
            "/robots/self-test",
            params=params,
            json={"passed": passed, "summary": summary, "checks": [{"name": "joints"}]},
        )

    def run_to(self, job_id: int, final: JobStatus = JobStatus.SUCCEEDED, **body: Any) -> None:
        """Claim the job and report it through running (and self_test) to ``final``."""
        claimed = self.claim(job_id)
        assert claimed.status_code == 200, claimed.text
        self.finish(job_id, final, **body)

    def finish(self, job_id: int, final: JobStatus = JobStatus.SUCCEEDED, **body: Any) -> None:
        """Report a claimed job through running (and self_test) to ``final``."""
        steps = [JobStatus.RUNNING]
        if final in (JobStatus.SUCCEEDED,):
            steps.append(JobStatus.SELF_TEST)
        for state in steps:
            response = self.report(job_id, state)
            assert response.status_code == 204, response.text
        response = self.report(job_id, final, **body)
        assert response.status_code == 204, response.text


@dataclass
class Cluster:
    """The server under test: settings, database, app, client, and a dispatcher whose
    Celery send is replaced by a list that records what would have been sent."""

    settings: ServerSettings
    db: Database
    client: TestClient
    sent: list[Assignment] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.dispatcher = Dispatcher(self.db, self.settings, self.sent.append)

    # -- actors

    def user(self, name: str, role: Role = Role.RESEARCHER) -> UserHandle:
        with self.db.write() as session:
            user = auth.create_user(session, name, role, email=f"{name}@example.org")
            token = auth.issue_user_token(session, user, self.settings.token_pepper)
            return UserHandle(user.id, name, role, token)

    def robot(self, name: str, online: bool = True, backend: str = "sim") -> Worker:
        """A robot and its token; ``online`` sends a first heartbeat (offline -> idle)."""
        with self.db.write() as session:
            robot = Robot(name=name, backend=backend, state=RobotState.OFFLINE)
            session.add(robot)
            session.flush()
            token = auth.issue_robot_token(session, robot, self.settings.token_pepper)
            worker = Worker(self.client, robot.id, name, token)
        if online:
            assert worker.heartbeat()["state"] == "idle"
        return worker

    # -- public API

    def submit(self, user: UserHandle, **overrides: Any) -> Response:
        body: dict[str, Any] = {"repository": REPOSITORY, "ref": "main", "task": "push"}
        body.update(overrides)
        return self.client.post(f"{API}/jobs", json=body, headers=user.headers)

    def submit_ok(self, user: UserHandle, **overrides: Any) -> int:
        response = self.submit(user, **overrides)
        assert response.status_code == 202, response.text
        job_id: int = response.json()["id"]
        return job_id

    def get_job(self, user: UserHandle, job_id: int) -> dict[str, Any]:
        response = self.client.get(f"{API}/jobs/{job_id}", headers=user.headers)
        assert response.status_code == 200, response.text
        job: dict[str, Any] = response.json()
        return job

    def cancel(self, user: UserHandle, job_id: int) -> Response:
        return self.client.post(f"{API}/jobs/{job_id}/cancel", headers=user.headers)

    # -- dispatcher and direct DB views

    def dispatch(self) -> list[Assignment]:
        """One dispatcher round; returns what it sent this round."""
        before = len(self.sent)
        self.dispatcher.run_once()
        return self.sent[before:]

    def job_row(self, job_id: int) -> Job:
        with self.db.read() as session:
            job = session.get(Job, job_id)
            assert job is not None
            session.expunge(job)  # keep its loaded values (closing the reader expires them)
            return job

    def robot_row(self, robot_id: int) -> Robot:
        with self.db.read() as session:
            robot = session.get(Robot, robot_id)
            assert robot is not None
            session.expunge(robot)
            return robot

    def events(self, job_id: int, kind: str | None = None) -> list[dict[str, Any]]:
        with self.db.read() as session:
            query = select(JobEvent).where(JobEvent.job_id == job_id).order_by(JobEvent.id)
            if kind is not None:
                query = query.where(JobEvent.kind == kind)
            return [e.data for e in session.scalars(query).all()]

    def update_robot(self, robot_id: int, **values: Any) -> None:
        with self.db.write() as session:
            robot = session.get(Robot, robot_id)
            assert robot is not None
            for key, value in values.items():
                setattr(robot, key, value)

    def age_heartbeat(self, robot_id: int, seconds: float) -> None:
        """The robot has been silent ``seconds``, while the API kept serving."""
        self.update_robot(robot_id, last_heartbeat_at=utcnow() - timedelta(seconds=seconds))
        self.age_api(seconds + 1)

    def age_api(self, seconds: float) -> None:
        """The API has been serving without a break for (at least) ``seconds``."""
        since = utcnow() - timedelta(seconds=seconds)
        with self.db.write() as session:
            for instance in session.scalars(select(ApiInstance)).all():
                instance.available_since = min(instance.available_since, since)

    def age_dispatch(self, job_id: int, seconds: float) -> None:
        with self.db.write() as session:
            job = session.get(Job, job_id)
            assert job is not None
            job.dispatched_at = utcnow() - timedelta(seconds=seconds)


ClusterFactory = Callable[..., Cluster]


@pytest.fixture
def make_cluster(database_url: str, tmp_path: Path) -> Iterator[ClusterFactory]:
    """``make_cluster(**settings_overrides)``: a migrated database, the app and a client."""
    made: list[tuple[Database, TestClient]] = []

    def make(**overrides: Any) -> Cluster:
        assert not made, "one cluster per test (one database)"
        settings = test_settings(database_url, tmp_path / "srv" / "artifacts", **overrides)
        migrate(database_url)
        db = Database(database_url)
        client = TestClient(create_app(settings, db))
        client.__enter__()
        made.append((db, client))
        return Cluster(settings, db, client)

    yield make
    for db, client in made:
        client.__exit__(None, None, None)
        db.dispose()


@pytest.fixture
def cluster(make_cluster: ClusterFactory) -> Cluster:
    return make_cluster()
