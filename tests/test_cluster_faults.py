"""The queue under faults, with real parts only (see ``live_cluster``): a real
``redis-server``, the API and the dispatcher, two robots with a real ``trifinger-worker
serve`` process each, policies from ``file://`` git repositories.

The robots use the kinematic backend (no physics, no self-test): these tests are about
the queue (fair order, a worker lost mid-job, a broker restart, cancelling a job whose
message waits in the broker), not about the robot. A job that must last is slowed by
its own policy (``time.sleep`` in ``get_action``); a job that must wait for the test is
cancelled when the test is ready for the next step.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import pytest
from live_cluster import (
    ADMIN,
    KINEMATIC,
    Cluster,
    GitRepo,
    RedisServer,
    make_policy_repo,
    start_cluster,
    states_of,
    wait_for,
)

R1, R2 = "kin-1", "kin-2"
#: a policy that takes ~0.1 s a step: 1500 steps last far longer than any test waits
SLOW = "time.sleep(0.1)\nreturn np.zeros(9)"


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


def _claims(cluster: Cluster, job_id: int) -> int:
    """How often a worker claimed the job: from its message, or ahead of a running job."""
    return len(re.findall(rf"event=claimed(_ahead)? job={job_id} ", cluster.worker_log_text()))


# -- fair share ------------------------------------------------------------------------------


def test_two_users_take_turns_on_two_robots(
    tmp_path: Path, redis: RedisServer, cluster_database_url: str | None
) -> None:
    """A submits 4 jobs, then B 2: the robots take them A, B, A, B, A, A.

    No worker runs while the jobs are submitted (so none is taken before B's are in);
    then robot 1 comes up and takes A's first, robot 2 B's first; after that a robot
    frees up only when the test cancels its job, one at a time, so the order of the
    claims is the scheduler's and not a race between the robots."""
    with start_cluster(
        tmp_path / "cluster",
        redis.url,
        database_url=cluster_database_url,
        robots=[R1, R2],
        users=["anna", "bert"],
        worker_env=KINEMATIC,
        start_workers=False,
    ) as cluster:
        repo = make_policy_repo(tmp_path / "repo", SLOW)
        jobs_a = [cluster.submit(repo, user="anna", episode_length=1500) for _ in range(4)]
        jobs_b = [cluster.submit(repo, user="bert", episode_length=1500) for _ in range(2)]
        owner = {**{j: "A" for j in jobs_a}, **{j: "B" for j in jobs_b}}
        everything = jobs_a + jobs_b

        def claimed(count: int) -> list[int]:
            return wait_for(
                lambda: (
                    (order := cluster.claim_order(everything)) and len(order) >= count and order
                ),
                60,
                f"{count} jobs to be claimed",
                0.3,
            )

        cluster.start_worker(R1)
        claimed(1)
        cluster.start_worker(R2)
        order = claimed(2)
        for step in range(4):
            # free the robot that runs the oldest running job
            running = order[step]
            user = "anna" if owner[running] == "A" else "bert"
            response = cluster.client(user).post(f"/api/v1/jobs/{running}/cancel")
            assert response.status_code == 200, response.text
            cluster.wait_state(running, {"cancelled"}, timeout=60, user=user)
            order = claimed(3 + step)
        assert [owner[j] for j in order] == ["A", "B", "A", "B", "A", "A"], order
        # each user's own jobs in submission order
        assert [j for j in order if owner[j] == "A"] == jobs_a
        assert [j for j in order if owner[j] == "B"] == jobs_b
        for job_id in order[-2:]:
            cluster.client("anna").post(f"/api/v1/jobs/{job_id}/cancel")
        for job_id in order[-2:]:
            cluster.wait_state(job_id, {"cancelled"}, timeout=60, user="anna")


# -- a worker killed mid-job -----------------------------------------------------------------


def test_job_of_a_killed_worker_finishes_on_the_other_robot(
    tmp_path: Path, redis: RedisServer, cluster_database_url: str | None
) -> None:
    """``kill -9`` while running; the worker stays dead. The reaper (heartbeat timeout
    5 s) calls it a host error, the job goes back to the queue as attempt 2 and runs on
    the other robot; each attempt's artifacts stay its own."""
    with start_cluster(
        tmp_path / "cluster",
        redis.url,
        database_url=cluster_database_url,
        robots=[R1, R2],
        worker_env=KINEMATIC,
        heartbeat_timeout_s=5.0,
    ) as cluster:
        # ~4 s of steps: long enough to be killed mid-run, short enough to run again
        repo = make_policy_repo(tmp_path / "repo", "time.sleep(0.02)\nreturn np.zeros(9)")
        job_id = cluster.submit(repo, episode_length=200)
        wait_for(
            lambda: cluster.wait_state(job_id, {"running"}, timeout=60)["progress"]["step"] > 0,
            60,
            "the first steps",
            0.1,
        )
        first = cluster.job(job_id)["robot"]
        other = R2 if first == R1 else R1
        cluster.kill_worker(first)

        job = cluster.wait_state(job_id, {"succeeded"}, timeout=90)
        assert job["attempt"] == 2 and job["robot"] == other, job
        events = cluster.events(job_id)
        assert states_of(events) == [
            "queued",
            "preparing",
            "running",
            "host_error",
            "queued",
            "preparing",
            "running",
            "succeeded",
        ]
        host_error = [e["data"] for e in events if e["kind"] == "state"][3]
        assert "heartbeat" in host_error["reason"], host_error
        preparing = [
            e["data"] for e in events if e["kind"] == "state" and e["data"]["to"] == "preparing"
        ]
        assert [p.get("robot") for p in preparing] == [first, other]
        assert cluster.robot(first)["state"] == "offline"
        assert _claims(cluster, job_id) == 2

        # attempt 1 uploads nothing before its end (if it had, they would be listed
        # under attempt 1 only); attempt 2's are the job's
        first_attempt = cluster.artifacts(job_id, attempt=1)
        assert all(a["attempt"] == 1 for a in first_attempt), first_attempt
        assert "results.json" not in {a["name"] for a in first_attempt}
        final = cluster.artifacts(job_id)
        assert final == cluster.artifacts(job_id, attempt=2)
        names = {a["name"] for a in final}
        assert {"info.json", "results.json", "episodes.hdf5", "report.json"} <= names, names
        assert all(a["attempt"] == 2 for a in final)
        info = json.loads(cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/info.json").content)
        assert info["attempt"] == 2 and info["job_id"] == job_id, info
        report = cluster.user.get(f"/api/v1/jobs/{job_id}/artifacts/report.json")
        assert json.loads(report.content)["status"] == "succeeded"
        assert not (cluster.work_dir(other) / f"job-{job_id}-attempt-2").exists()


# -- the broker restarts ---------------------------------------------------------------------


def _dispatched_to(cluster: Cluster, job_ids: list[int], robot: str) -> int:
    def find() -> int | None:
        for job_id in job_ids:
            job = cluster.job(job_id, user=ADMIN)
            if job["state"] == "queued" and job["robot"] == robot:
                return job_id
        return None

    found: int = wait_for(find, 30, f"a job dispatched to {robot}", 0.1)
    return found


def test_redis_restart_loses_no_job_and_runs_none_twice(
    tmp_path: Path, redis: RedisServer, cluster_database_url: str | None
) -> None:
    """Robot 2's worker is down (killed; its last heartbeat is still fresh), so the jobs
    sent to it wait in its Redis queue, unclaimed; robot 1 runs jobs; the rest are queued
    in the database. The first job sent to robot 2 is cancelled there (the next one is
    sent in its place); then redis-server stops and starts again (same port, same
    append-only file) while robot 1 runs a job. Robot 2's worker comes back: it refuses
    the cancelled job's message and runs the other. Every job ends once, attempt 1."""
    with start_cluster(
        tmp_path / "cluster",
        redis.url,
        database_url=cluster_database_url,
        robots=[R1, R2],
        users=["anna", "bert"],
        worker_env=KINEMATIC,
        heartbeat_timeout_s=60.0,  # robot 2 stays "idle" while its worker is down
    ) as cluster:
        cluster.kill_worker(R2)
        repo: GitRepo = make_policy_repo(tmp_path / "repo", "time.sleep(0.02)\nreturn np.zeros(9)")
        job_ids = [
            cluster.submit(repo, user=user, episode_length=100)
            for user in ["anna", "bert", "anna", "bert", "anna", "bert"]
        ]
        owners = dict(zip(job_ids, ["anna", "bert"] * 3, strict=True))

        # a message waits in robot.kin-2; cancel its job: the robot is given another
        cancelled = _dispatched_to(cluster, job_ids, R2)
        response = cluster.client(owners[cancelled]).post(f"/api/v1/jobs/{cancelled}/cancel")
        assert response.status_code == 200 and response.json()["state"] == "cancelled"
        rest = [j for j in job_ids if j != cancelled]
        waiting = _dispatched_to(cluster, rest, R2)

        # restart the broker while robot 1 runs a job
        running = wait_for(
            lambda: next((j for j in rest if cluster.job(j, ADMIN)["state"] == "running"), None),
            60,
            "robot 1 to run a job",
            0.1,
        )
        redis.restart(down_s=1.0)
        assert cluster.job(waiting, ADMIN)["state"] == "queued"
        cluster.start_worker(R2)

        for job_id in rest:
            job = cluster.wait_state(job_id, {"succeeded"}, timeout=120, user=owners[job_id])
            assert job["attempt"] == 1, job
            events = cluster.events(job_id, user=owners[job_id])
            assert states_of(events) == ["queued", "preparing", "running", "succeeded"], job_id
            assert _claims(cluster, job_id) == 1, (job_id, cluster.worker_tail())
        assert cluster.job(waiting, ADMIN)["robot"] == R2
        assert cluster.job(running, ADMIN)["robot"] == R1
        assert cluster.job(cancelled, user=owners[cancelled])["state"] == "cancelled"
        assert _claims(cluster, cancelled) == 0
        wait_for(
            lambda: f"event=claim_refused job={cancelled}" in cluster.worker_log_text(R2),
            30,
            "robot 2 to refuse the cancelled job's message",
        )
        for robot in (R1, R2):
            cluster.wait_idle(robot)
