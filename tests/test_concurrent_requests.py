"""Requests that must take effect once, sent many at the same moment, on PostgreSQL
(where the API's sessions really run side by side; SQLite serialises its writers): the
real app under uvicorn, eight threads of real HTTP requests released together.

- ``POST /jobs/{id}/videos``: one render command for the robot, the others refused;
- ``POST /campaigns/{name}/resume``: one new job per trial, the others refused.
"""

from __future__ import annotations

import threading
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from _collection_logs import write_job_log
from served_app import serve_in_thread
from server_fixtures import API, Cluster, UserHandle

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.app import create_app

N_REQUESTS = 8
pytestmark = pytest.mark.parametrize("database_url", ["postgresql"], indirect=True)


@pytest.fixture
def served(cluster: Cluster) -> Iterator[str]:
    with serve_in_thread(create_app(cluster.settings, cluster.db)) as url:
        yield url


def at_once(url: str, path: str, user: UserHandle) -> Counter[int]:
    """``N_REQUESTS`` POSTs of ``path``, released together; their status codes."""
    start = threading.Barrier(N_REQUESTS)
    codes: list[int] = []

    def post() -> None:
        with httpx.Client(base_url=url, headers=user.headers, timeout=30) as client:
            start.wait()
            codes.append(client.post(f"{API}{path}").status_code)

    threads = [threading.Thread(target=post) for _ in range(N_REQUESTS)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    return Counter(codes)


def test_videos_asked_for_at_once_make_one_command(
    cluster: Cluster, served: str, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    robot = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=1, video=False)
    cluster.dispatch()
    assert robot.claim(job_id).status_code == 200
    log = write_job_log(tmp_path / "log.hdf5", 1, [EpisodeEnd.COMPLETED], 10)
    assert robot.upload(job_id, EPISODE_LOG_FILE, log).is_success
    robot.finish(job_id)

    codes = at_once(served, f"/jobs/{job_id}/videos", alice)
    assert codes == Counter({202: 1, 409: N_REQUESTS - 1}), codes
    commands = [c for c in robot.heartbeat()["commands"] if c["kind"] == "render_videos"]
    assert len(commands) == 1, commands
    assert len(cluster.events(job_id, "video")) == 1


def test_resumes_at_once_give_each_trial_one_new_job(cluster: Cluster, served: str) -> None:
    alice = cluster.user("alice")
    for name in ("r1", "r2"):
        cluster.robot(name)
    body = {
        "name": "concurrent",
        "task": "push",
        "dataset": "real-expert",
        "algorithm": "CRR",
        "seeds": [{"repository": "https://github.com/someone/policy", "ref": f"seed-{seed}"}
                  for seed in range(2)],
        "clock": "fast",
        "episode_length": 10,
    }  # fmt: skip
    created = cluster.client.post(f"{API}/campaigns", json=body, headers=alice.headers)
    assert created.status_code == 202, created.text
    cancelled = cluster.client.post(f"{API}/campaigns/concurrent/cancel", headers=alice.headers)
    assert cancelled.status_code == 200, cancelled.text

    codes = at_once(served, "/campaigns/concurrent/resume", alice)
    assert codes == Counter({200: 1, 409: N_REQUESTS - 1}), codes
    campaign = cluster.client.get(f"{API}/campaigns/concurrent", headers=alice.headers).json()
    jobs = cluster.client.get(
        f"{API}/jobs", params={"limit": 100}, headers=alice.headers
    ).json()["data"]
    queued = [j for j in jobs if j["state"] == JobStatus.QUEUED.value]
    assert len(queued) == len(campaign["trials"]) == 4, [j["id"] for j in queued]
    assert {t["job_id"] for t in campaign["trials"]} == {j["id"] for j in queued}
