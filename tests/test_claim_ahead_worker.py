"""Claim ahead on a live cluster: a real ``trifinger-worker serve`` process claims the
next job during its current job's last episode, prepares it and starts its policy
while the current job ends, and moves the robot for it only once the current job's end
was sent; a robot drained meanwhile hands the job back to the queue unrun.

Real parts only: redis-server, the API under uvicorn, the dispatcher, the worker
process, ``file://`` repositories of a policy that pushes the cube, the simulator.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from live_cluster import ADMIN, Cluster, RedisServer, start_cluster, wait_for
from policies import scripted_push_repo

ROBOT = "sim-ahead-1"


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(tmp_path, redis.url, robots=[ROBOT], users=["alice", "bob"]) as found,
    ):
        yield found


def _event_id(cluster: Cluster, job_id: int, to: str) -> int:
    ids = [e for e, j, _ in cluster.state_events(to) if j == job_id]
    assert ids, f"job {job_id} never went {to}"
    return ids[-1]


def _claimed_ahead(cluster: Cluster, job_id: int) -> list[dict[str, Any]]:
    return [
        d for _, j, d in cluster.state_events("preparing") if j == job_id and d.get("claimed_ahead")
    ]


def test_queued_jobs_follow_each_other_with_their_policy_started_ahead(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = f"file://{scripted_push_repo(tmp_path / 'scripted-push')}"
    first = cluster.submit(repo, user="alice", n_episodes=2, episode_length=300)
    cluster.wait_state(first, {"running"}, timeout=120)
    second = cluster.submit(repo, user="bob", n_episodes=2, episode_length=300)
    third = cluster.submit(repo, user="alice", n_episodes=1, episode_length=300)

    for job_id in (first, second, third):
        job = cluster.wait_state(job_id, {"succeeded"}, timeout=300, user=ADMIN)
        assert job["robot"] == ROBOT and job["attempt"] == 1, job
        report = json.loads(
            cluster.client(ADMIN).get(f"/api/v1/jobs/{job_id}/artifacts/report.json").content
        )
        assert report["self_test"]["passed"] is True
        assert report["episodes_completed"] == job["n_episodes"]

    # the followers were claimed ahead, and prepared while the job before them ran ...
    for before, after in ((first, second), (second, third)):
        assert _claimed_ahead(cluster, after), f"job {after} was not claimed ahead"
        assert _event_id(cluster, after, "preparing") < _event_id(cluster, before, "succeeded")
        # ... but ran only once the job before had ended
        assert _event_id(cluster, after, "running") > _event_id(cluster, before, "succeeded")
    text = cluster.worker_log_text(ROBOT)
    assert f"event=robot_handed_over job={second}" in text
    assert f"event=robot_handed_over job={third}" in text
    robot = cluster.wait_idle(ROBOT)
    assert robot["current_job_id"] is None


def test_a_robot_drained_during_the_last_episode_hands_the_job_ahead_back(
    cluster: Cluster, tmp_path: Path
) -> None:
    repo = f"file://{scripted_push_repo(tmp_path / 'scripted-push')}"
    # one long episode: the claim ahead happens at its start, the drain during it
    first = cluster.submit(repo, user="alice", n_episodes=1, episode_length=1500)
    cluster.wait_state(first, {"preparing", "running"}, timeout=120)
    second = cluster.submit(repo, user="bob", n_episodes=1, episode_length=100)
    wait_for(lambda: _claimed_ahead(cluster, second), 60, "the second job claimed ahead")
    operator = cluster.client(ADMIN)
    response = operator.post(f"/api/v1/robots/{ROBOT}/drain", json={"reason": "maintenance"})
    assert response.status_code == 200, response.text

    assert cluster.wait_state(first, {"succeeded"}, timeout=300)["robot"] == ROBOT
    handed_back = cluster.wait_state(second, {"queued"}, timeout=60, user=ADMIN)
    # the same attempt, not started: it never touched the robot
    assert handed_back["attempt"] == 1 and handed_back["robot"] is None, handed_back
    assert [a["state"] for a in handed_back["attempts"]] == ["queued"], handed_back
    wait_for(
        lambda: f"event=job_handed_back job={second}" in cluster.worker_log_text(ROBOT),
        60,
        "the worker to drop the job it had prepared",
    )
    assert f"event=robot_handed_over job={second}" not in cluster.worker_log_text(ROBOT)
    assert cluster.robot(ROBOT)["state"] == "draining"

    # back in service, the robot runs it from the start
    response = operator.post(f"/api/v1/robots/{ROBOT}/resume")
    assert response.status_code == 200, response.text
    job = cluster.wait_state(second, {"succeeded"}, timeout=300, user=ADMIN)
    assert job["attempt"] == 1 and job["robot"] == ROBOT
