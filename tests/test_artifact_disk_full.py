"""The artifact store survives a full disk (issue 10, part 5), on a real server.

The API runs under uvicorn with its artifact folder on a small tmpfs of the test's own
(mounted as in tests/test_full_disk.py; the tests run as root). A worker's upload that
fills the file system while it streams gets 507 with a message, and nothing half-written
is ever listed or served, nor left on the disk; a file stored before under the same name
stays as it was. Once space is freed, the same upload succeeds and the listing shows the
whole file with its sha256.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import server_fixtures as sf
from live_cluster import (
    KINEMATIC,
    RedisServer,
    free_port,
    make_policy_repo,
    start_cluster,
    wait_for,
)
from migrated_db import migrate
from served_app import serve_in_thread
from small_disk import fill, tmpfs

from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.models import Robot, RobotState, Role

#: a big file the server stores and never reads (an episode log must be a real one)
BIG_ARTIFACT = "episode-000.mp4"

API = "/api/v1"
CLI = str(Path(sys.executable).parent / "trifinger-cluster")
DISK_BYTES = 8 * 1024 * 1024
UPLOAD_BYTES = 4 * 1024 * 1024
CHUNK = 256 * 1024


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with tmpfs(tmp_path / "disk", DISK_BYTES) as mount_point:
        yield mount_point


def free_bytes(path: Path) -> int:
    room = os.statvfs(path)
    return room.f_bavail * room.f_frsize


@dataclass
class Live:
    http: httpx.Client
    user_headers: dict[str, str]
    robot_headers: dict[str, str]
    job_id: int
    artifact_dir: Path

    def upload(self, name: str, content: bytes | Iterator[bytes], sha256: str) -> httpx.Response:
        return self.http.put(
            f"{API}/internal/jobs/{self.job_id}/artifacts/{name}",
            params={"attempt": 1},
            content=content,
            headers={**self.robot_headers, "X-Checksum-Sha256": sha256},
        )

    def listing(self) -> dict[str, dict[str, Any]]:
        response = self.http.get(f"{API}/jobs/{self.job_id}/artifacts", headers=self.user_headers)
        assert response.status_code == 200, response.text
        return {a["name"]: a for a in response.json()["data"]}

    def download(self, name: str) -> httpx.Response:
        return self.http.get(
            f"{API}/jobs/{self.job_id}/artifacts/{name}", headers=self.user_headers
        )

    def files_on_disk(self) -> list[str]:
        return sorted(str(p.relative_to(self.artifact_dir)) for p in self.artifact_dir.rglob("*"))


@dataclass
class World:
    """A migrated database with a researcher, a robot and their tokens."""

    settings: Any
    db: Database
    user_headers: dict[str, str]
    robot_headers: dict[str, str]


def make_world(database: Path, artifact_dir: Path) -> World:
    url = f"sqlite:///{database}"
    settings = sf.test_settings(url, artifact_dir, max_queued_jobs_per_user=5)
    migrate(url)
    db = Database(url)
    with db.write() as session:
        user = auth.create_user(session, "alice", Role.RESEARCHER)
        user_token = auth.issue_user_token(session, user, settings.token_pepper)
        robot = Robot(name="r1", backend="sim", state=RobotState.OFFLINE)
        session.add(robot)
        session.flush()
        robot_token = auth.issue_robot_token(session, robot, settings.token_pepper)
    return World(
        settings,
        db,
        {"Authorization": f"Bearer {user_token}"},
        {"Authorization": f"Bearer {robot_token}"},
    )


def claim_a_job(world: World, http: httpx.Client) -> int:
    """The robot beats, alice submits, one dispatcher round, the robot claims: attempt 1."""
    beat = http.post(f"{API}/internal/robots/heartbeat", headers=world.robot_headers)
    assert beat.status_code == 200, beat.text
    submitted = http.post(
        f"{API}/jobs",
        json={"repository": sf.REPOSITORY, "ref": "main", "task": "push"},
        headers=world.user_headers,
    )
    assert submitted.status_code == 202, submitted.text
    job_id: int = submitted.json()["id"]
    sent: list[Any] = []
    Dispatcher(world.db, world.settings, sent.append).run_once()
    assert [a.job_id for a in sent] == [job_id], sent
    claimed = http.post(f"{API}/internal/jobs/{job_id}/claim", headers=world.robot_headers)
    assert claimed.status_code == 200, claimed.text
    return job_id


@contextlib.contextmanager
def live_server(database: Path, artifact_dir: Path) -> Iterator[Live]:
    world = make_world(database, artifact_dir)
    try:
        with (
            serve_in_thread(create_app(world.settings, world.db)) as url,
            httpx.Client(base_url=url, timeout=60) as http,
        ):
            job_id = claim_a_job(world, http)
            yield Live(http, world.user_headers, world.robot_headers, job_id, artifact_dir)
    finally:
        world.db.dispose()


@pytest.fixture
def live(tmp_path: Path, small_disk: Path) -> Iterator[Live]:
    """A real server (uvicorn, SQLite off the tmpfs) whose artifact folder is on the tmpfs,
    and a job claimed by its robot (attempt 1)."""
    with live_server(tmp_path / "server.db", small_disk / "artifacts") as live:
        yield live


def filling_while_streaming(content: bytes, filler: Path) -> Iterator[bytes]:
    """The upload's body (chunked, no Content-Length); after its first half MiB has gone,
    another process takes every byte left on the disk."""
    for offset in range(0, len(content), CHUNK):
        if offset == 2 * CHUNK:
            fill(filler)
        yield content[offset : offset + CHUNK]


def chunks(content: bytes) -> Iterator[bytes]:
    """The body in pieces: sent chunked, without a Content-Length, as a stream is."""
    for offset in range(0, len(content), CHUNK):
        yield content[offset : offset + CHUNK]


def test_full_disk_upload_is_507_leaves_nothing_and_succeeds_once_freed(
    live: Live, small_disk: Path
) -> None:
    content = os.urandom(UPLOAD_BYTES)
    sha256 = hashlib.sha256(content).hexdigest()
    earlier = b'{"status": "succeeded"}\n'
    stored = live.upload("report.json", earlier, hashlib.sha256(earlier).hexdigest())
    assert stored.status_code == 200, stored.text
    filler = small_disk / "filler"

    # 1. the disk fills while the file streams in
    failed = live.upload("episode-1.hdf5", filling_while_streaming(content, filler), sha256)
    assert failed.status_code == 507, failed.text
    detail = failed.json()["detail"]
    assert "episode-1.hdf5" in detail and "full" in detail and "again later" in detail, detail
    assert "episode-1.hdf5" not in live.listing()
    assert live.download("episode-1.hdf5").status_code == 404
    # no temporary file left (its space is back), only what was there before
    assert live.files_on_disk() == ["1", "1/1", "1/1/report.json"]

    # 2. the disk is full when the upload starts: refused before a byte is written
    #    (its Content-Length is more than the room left), and also when it is not known
    for body in (content, chunks(content)):
        again = live.upload("episode-1.hdf5", body, sha256)
        assert again.status_code == 507, again.text
    assert live.files_on_disk() == ["1", "1/1", "1/1/report.json"]

    # 3. other bytes under a stored name are refused (never replaced), on a full disk as
    #    anywhere: the stored one stays listed and served
    replaced = live.upload("report.json", content, sha256)
    assert replaced.status_code == 409, replaced.text
    listed = live.listing()["report.json"]
    assert (listed["size"], listed["sha256"]) == (len(earlier), hashlib.sha256(earlier).hexdigest())
    assert live.download("report.json").content == earlier

    # 4. space comes back: the same upload succeeds, whole, with its checksum
    filler.unlink()
    assert free_bytes(small_disk) > UPLOAD_BYTES
    done = live.upload("episode-1.hdf5", chunks(content), sha256)
    assert done.status_code == 200, done.text
    assert done.json() == {"name": "episode-1.hdf5", "size": UPLOAD_BYTES, "sha256": sha256}
    listed = live.listing()["episode-1.hdf5"]
    assert (listed["size"], listed["sha256"]) == (UPLOAD_BYTES, sha256)
    served = live.download("episode-1.hdf5")
    assert served.status_code == 200
    assert served.headers["X-Checksum-Sha256"] == sha256
    assert hashlib.sha256(served.content).hexdigest() == sha256
    assert not [name for name in live.files_on_disk() if name.endswith(".part")]


# -- end to end: a job whose uploads meet a full disk ------------------------------------------


def test_job_uploads_wait_out_a_full_disk_and_complete(tmp_path: Path, small_disk: Path) -> None:
    """A live cluster (real redis, API, dispatcher, a kinematic robot's worker process)
    whose artifact folder is on the small tmpfs, filled to the last byte by a ballast file
    before the job starts. The job's uploads get 507 and the worker keeps its files and
    retries with backoff; the test removes the ballast and the job completes with all
    its artifacts, each served whole with its sha256."""
    ballast = small_disk / "ballast"
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(
            tmp_path / "cluster",
            redis.url,
            robots=["kin-1"],
            worker_env=KINEMATIC,
            artifact_dir=small_disk / "artifacts",
        ) as cluster,
    ):
        fill(ballast)
        job_id = cluster.submit(make_policy_repo(tmp_path / "repo"), episode_length=50)
        retried = wait_for(
            lambda: [
                line
                for line in cluster.worker_log_text().splitlines()
                if "HTTP 507" in line and f"job={job_id}" in line
            ],
            120,
            "an upload refused with 507",
            0.2,
        )
        assert "artifact store is full" in retried[0], retried[0]
        assert "event=report_retry" in retried[0], retried[0]
        job = cluster.job(job_id)
        assert job["state"] not in ("succeeded", "failed", "host_error"), job
        assert cluster.artifacts(job_id) == []
        assert not [p for p in (small_disk / "artifacts").rglob("*") if p.is_file()]

        ballast.unlink()
        job = cluster.wait_state(job_id, {"succeeded"}, timeout=120)
        assert job["attempt"] == 1, job
        listed = cluster.artifacts(job_id)
        names = {a["name"] for a in listed}
        assert {"info.json", "results.json", "episodes.hdf5", "report.json"} <= names, names
        for artifact in listed:
            served = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/{artifact['name']}")
            assert served.status_code == 200, artifact
            assert len(served.content) == artifact["size"], artifact
            assert hashlib.sha256(served.content).hexdigest() == artifact["sha256"], artifact
        report = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json")
        assert json.loads(report.content)["status"] == "succeeded"
        assert not [p for p in (small_disk / "artifacts").rglob("*.part")]
        assert "event=artifact_lost" not in cluster.worker_log_text()


def test_a_database_on_the_same_full_disk_is_507_too(tmp_path: Path, small_disk: Path) -> None:
    """``up`` keeps the database and the artifacts in one data folder: an upload that takes
    the last bytes leaves the database no room for its row. That is a 507 too, and the
    file is not listed; once there is room the same upload is."""
    with live_server(small_disk / "server.db", small_disk / "artifacts") as live:
        small = b"{}\n"
        assert live.upload("info.json", small, hashlib.sha256(small).hexdigest()).is_success
        content = os.urandom(2 * 1024 * 1024)
        sha256 = hashlib.sha256(content).hexdigest()
        filler = small_disk / "filler"
        fill(filler, leave=len(content))
        failed = live.upload(BIG_ARTIFACT, content, sha256)
        assert failed.status_code == 507, failed.text
        assert "database has no room" in failed.json()["detail"], failed.text
        assert BIG_ARTIFACT not in live.listing()
        assert live.download(BIG_ARTIFACT).status_code == 404
        filler.unlink()
        done = live.upload(BIG_ARTIFACT, content, sha256)
        assert done.status_code == 200, done.text
        listed = live.listing()[BIG_ARTIFACT]
        assert (listed["size"], listed["sha256"]) == (len(content), sha256)
        assert hashlib.sha256(live.download(BIG_ARTIFACT).content).hexdigest() == sha256


class ApiProcess:
    """``trifinger-cluster serve`` as its own process, so that the test can ``kill -9`` it."""

    def __init__(self, world: World, tmp_path: Path) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        settings = world.settings
        self.env = {
            **{k: v for k, v in os.environ.items() if not k.startswith("TRIFINGER_")},
            "TRIFINGER_DATABASE_URL": settings.database_url,
            "TRIFINGER_BROKER_URL": f"sqla+sqlite:///{tmp_path / 'broker.db'}",
            "TRIFINGER_ARTIFACT_DIR": str(settings.artifact_dir),
            "TRIFINGER_TOKEN_PEPPER": settings.token_pepper,
        }
        self.log = tmp_path / "api.log"
        self.process: subprocess.Popen[bytes] | None = None

    def answers(self) -> bool:
        try:
            return httpx.get(f"{self.url}/healthz", timeout=1).status_code == 200
        except httpx.HTTPError:
            return False

    def start(self) -> None:
        with self.log.open("ab") as log:
            self.process = subprocess.Popen(
                [CLI, "serve", "--port", str(self.port)],
                env=self.env,
                stdout=log,
                stderr=subprocess.STDOUT,
            )
        wait_for(self.answers, 60, "the API process to answer", 0.1)

    def kill(self) -> None:
        if self.process is not None and self.process.poll() is None:
            self.process.kill()
            self.process.wait()


def test_an_upload_cut_by_a_killed_server_takes_no_room_for_good(
    tmp_path: Path, small_disk: Path
) -> None:
    """``kill -9`` of the API mid-upload leaves its temporary file (never listed). The
    robot's next upload of that file removes it: else the leftover would keep the disk
    full and the retry would get 507 for as long as the worker tries."""
    world = make_world(tmp_path / "server.db", small_disk / "artifacts")
    api = ApiProcess(world, tmp_path)
    content = os.urandom(5 * 1024 * 1024)  # twice does not fit on the 8 MiB disk
    sha256 = hashlib.sha256(content).hexdigest()
    try:
        api.start()
        with httpx.Client(base_url=api.url, timeout=60) as http:
            job_id = claim_a_job(world, http)
        release = threading.Event()

        def stalling() -> Iterator[bytes]:
            yield from chunks(content[: 4 * 1024 * 1024])
            release.wait(60)
            yield content[4 * 1024 * 1024 :]

        def cut_upload() -> None:
            with contextlib.suppress(httpx.HTTPError):
                httpx.put(
                    f"{api.url}{API}/internal/jobs/{job_id}/artifacts/{BIG_ARTIFACT}",
                    params={"attempt": 1},
                    content=stalling(),
                    headers={**world.robot_headers, "X-Checksum-Sha256": sha256},
                    timeout=60,
                )

        uploader = threading.Thread(target=cut_upload)
        uploader.start()
        folder = small_disk / "artifacts" / str(job_id) / "1"
        part = wait_for(
            lambda: [p for p in folder.glob(".*.part") if p.stat().st_size >= 4 * 1024 * 1024],
            60,
            "4 MiB of the upload on the disk",
            0.05,
        )
        api.kill()
        release.set()
        uploader.join(60)
        assert part[0].exists() and free_bytes(small_disk) < len(content)

        api.start()
        with httpx.Client(base_url=api.url, timeout=60) as http:
            live = Live(http, world.user_headers, world.robot_headers, job_id, small_disk)
            assert BIG_ARTIFACT not in live.listing()
            done = live.upload(BIG_ARTIFACT, content, sha256)
            assert done.status_code == 200, done.text
            listed = live.listing()[BIG_ARTIFACT]
            assert (listed["size"], listed["sha256"]) == (len(content), sha256)
        assert [p.name for p in folder.iterdir()] == [BIG_ARTIFACT]
    finally:
        api.kill()
        world.db.dispose()
