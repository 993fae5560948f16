"""Data-collection campaigns through the real HTTP API (``/api/v1/collections``):
creating one (robots, target, defaults, refusals), the jobs the dispatcher's top-up
queues for it (one per robot, pinned, the last one trimmed, re-collecting what host
errors and failed self-tests lost, giving up on a policy that records nothing), its
jobs sharing the queue fairly, its progress, cancel, who may see it, and its dataset
built on the server from the jobs' uploaded episode logs and downloaded as a tar.

The real app on SQLite and PostgreSQL, the real dispatcher (its Celery send recorded),
workers as the internal API sees them (``server_fixtures``); time is moved in the
database, never waited for (a dataset build runs in a thread of the app: its state is
polled).
"""

from __future__ import annotations

import hashlib
import io
import json
import math
import tarfile
import threading
import time
from collections.abc import Callable, Mapping
from datetime import timedelta
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import server_fixtures as sf
from _collection_logs import completed_steps, write_job_log
from httpx import Response
from served_app import serve_in_thread
from server_fixtures import API, Cluster, UserHandle, Worker
from sqlalchemy import event, select, text
from typer.testing import CliRunner

from trifinger_cluster.client.cli import app as cli_app
from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.merge import STEP_ARRAYS
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.collection_api import DatasetBuildRequest
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.collection_dataset import (
    open_build,
    ready_dataset,
    request_build,
    tar_stream,
)
from trifinger_cluster.server.collection_tally import Tally, recount
from trifinger_cluster.server.data_collection import MAX_EMPTY_FAILURES_IN_A_ROW, top_up
from trifinger_cluster.server.dispatch import lock_round
from trifinger_cluster.server.models import Collection, DatasetBuild, Job, Role, User

#: steps per episode in these tests (a Push episode is 750)
STEPS = 10
#: a dataset build's longest wait in these tests
BUILD_DEADLINE_S = 60.0
COMPLETED = EpisodeEnd.COMPLETED

# -- helpers ------------------------------------------------------------------------------


def create(cluster: Cluster, user: UserHandle, name: str, **body: Any) -> Response:
    """``POST /collections``; a field given as None is left out of the request."""
    payload: dict[str, Any] = {
        "name": name,
        "repository": sf.REPOSITORY,
        "ref": "main",
        "task": "push",
        "target_episodes": 4,
        "episodes_per_job": 2,
        "episode_length": STEPS,
        "clock": "fast",
    }
    payload.update(body)
    payload = {key: value for key, value in payload.items() if value is not None}
    return cluster.client.post(f"{API}/collections", json=payload, headers=user.headers)


def create_ok(cluster: Cluster, user: UserHandle, name: str, **body: Any) -> dict[str, Any]:
    response = create(cluster, user, name, **body)
    assert response.status_code == 202, response.text
    collection: dict[str, Any] = response.json()
    return collection


def get(cluster: Cluster, user: UserHandle, name: str) -> dict[str, Any]:
    response = cluster.client.get(f"{API}/collections/{name}", headers=user.headers)
    assert response.status_code == 200, response.text
    collection: dict[str, Any] = response.json()
    return collection


def cancel(cluster: Cluster, user: UserHandle, name: str) -> Response:
    return cluster.client.post(f"{API}/collections/{name}/cancel", headers=user.headers)


def detail(response: Response) -> str:
    return str(response.json()["detail"])


def jobs_of(collection: Mapping[str, Any]) -> list[tuple[str, int]]:
    """(robot, episodes of the job) of every job, oldest first."""
    return [(j["robot"], j["n_completed"]) for j in collection["jobs"]]


def pending(collection: Mapping[str, Any]) -> dict[str, int]:
    """robot -> the job id of its pending job (each robot has at most one)."""
    found: dict[str, int] = {}
    for job in collection["jobs"]:
        if job["use"] == "pending":
            assert job["robot"] not in found, f"two pending jobs on {job['robot']}"
            found[job["robot"]] = job["job_id"]
    return found


def results(n_completed: int, n_episodes: int | None = None) -> dict[str, Any]:
    """A job's results summary as the worker reports it (``worker/results.py``)."""
    total = n_completed if n_episodes is None else n_episodes
    return {
        "n_episodes": total,
        "n_completed": n_completed,
        "success": {"mean": 0.5, "std": 0.0},
        "return": {"mean": 10.0, "std": 0.0},
    }


def n_episodes_of(cluster: Cluster, user: UserHandle, job_id: int) -> int:
    """The job's size, as its owner sees it."""
    return int(cluster.get_job(user, job_id)["n_episodes"])


def dispatched(cluster: Cluster) -> dict[str, int]:
    """One dispatcher round: robot -> the job it was sent."""
    return {a.robot_name: a.job_id for a in cluster.dispatch()}


def run_job(
    worker: Worker,
    job_id: int,
    completed: int,
    final: JobStatus = JobStatus.SUCCEEDED,
    self_test_passed: bool | None = None,
    log: bytes | None = None,
    message: str | None = None,
) -> None:
    """Claim the job and run it to ``final`` with ``completed`` episodes completed; the
    robot's post-job self-test (when given) and the episode log's upload come before the
    final report, as the worker sends them."""
    claimed = worker.claim(job_id)
    assert claimed.status_code == 200, claimed.text
    assert worker.report(job_id, JobStatus.RUNNING).status_code == 204
    if log is not None:
        uploaded = worker.upload(job_id, EPISODE_LOG_FILE, log)
        assert uploaded.status_code in (200, 201, 204), uploaded.text
    if self_test_passed is not None:
        assert worker.report(job_id, JobStatus.SELF_TEST).status_code == 204
        tested = worker.self_test(self_test_passed, "joint 4 stuck", job_id=job_id)
        assert tested.status_code == 204, tested.text
    body: dict[str, Any] = {"results": results(completed, claimed.json()["n_episodes"])}
    if message is not None:
        body["message"] = message
    assert worker.report(job_id, final, **body).status_code == 204


def operator_action(cluster: Cluster, operator: UserHandle, robot: str, verb: str) -> None:
    response = cluster.client.post(f"{API}/robots/{robot}/{verb}", headers=operator.headers)
    assert response.status_code == 200, response.text


def host_error(cluster: Cluster, worker: Worker, job_id: int, completed: int) -> None:
    """The job reports a host error after ``completed`` episodes: a collection's job is
    not retried, it ends there."""
    assert dispatched(cluster) == {worker.name: job_id}
    assert worker.claim(job_id).status_code == 200
    response = worker.report(
        job_id, JobStatus.HOST_ERROR, message="glitch", results=results(completed, completed + 1)
    )
    assert response.status_code == 204, response.text


# -- creating -----------------------------------------------------------------------------


def test_default_robots_are_those_in_service_with_the_tasks_episodes_per_job(
    make_cluster: sf.ClusterFactory,
) -> None:
    # room for both collections' jobs in alice's queue (the quota holds for them too)
    cluster = make_cluster(max_queued_jobs_per_user=10)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2", "r3", "r4"):
        cluster.robot(name)
    r5 = cluster.robot("r5", online=False)  # offline: in service, given no job while away
    operator_action(cluster, olga, "r3", "drain")
    operator_action(cluster, olga, "r4", "deactivate")

    push = create_ok(cluster, alice, "push-expert", target_episodes=20, episodes_per_job=None)
    assert push["robots"] == ["r1", "r2", "r5"]
    assert push["episodes_per_job"] == 8  # the paper's Push jobs
    assert (push["state"], push["owner"], push["task"]) == ("running", "alice", "push")
    assert (push["target_hours"], push["progress"]["target_episodes"]) == (None, 20)
    assert jobs_of(push) == [("r1", 0), ("r2", 0)]
    for job in push["jobs"]:
        public = cluster.get_job(alice, job["job_id"])
        assert (public["requested_robot"], public["n_episodes"]) == (job["robot"], 8)
        assert public["user"] == "alice" and public["state"] == "queued"
        assert public["collection_id"] is not None
        assert (public["episode_length"], public["clock"]) == (STEPS, "fast")
    assert (push["progress"]["episodes_pending"], push["progress"]["jobs_pending"]) == (16, 2)
    # r5's worker starts: its job has the episodes the target still needs
    assert r5.heartbeat()["state"] == "idle"
    sent = dispatched(cluster)
    assert sorted(sent) == ["r1", "r2", "r5"]
    assert n_episodes_of(cluster, alice, sent["r5"]) == 4

    lift = create_ok(
        cluster,
        alice,
        "lift-expert",
        task="lift",
        target_episodes=20,
        episodes_per_job=None,
        robots=["r1"],
    )
    assert lift["episodes_per_job"] == 6  # the paper's Lift jobs
    (job,) = lift["jobs"]
    assert n_episodes_of(cluster, alice, job["job_id"]) == 6


@pytest.mark.parametrize(
    ("task", "hours", "episode_length", "episodes"),
    [
        ("push", 16.0, None, 3840),  # the paper's Push datasets: 16 h of 15 s episodes
        ("lift", 20.0, None, 2400),  # and Lift's: 20 h of 30 s episodes
        ("push", 0.001, 7, math.ceil(3.6 / 0.14)),  # 3.6 s of 0.14 s episodes: rounded up
        # 3,960 s of 15 s episodes, exactly: not one more for floating point's sake
        ("push", 1.1, None, 264),
    ],
)
def test_a_target_in_hours_is_whole_episodes_of_robot_time(
    cluster: Cluster, task: str, hours: float, episode_length: int | None, episodes: int
) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    collection = create_ok(
        cluster,
        alice,
        "by-hours",
        task=task,
        target_episodes=None,
        target_hours=hours,
        episode_length=episode_length,
    )
    assert collection["target_hours"] == hours
    assert collection["progress"]["target_episodes"] == episodes
    assert collection["episode_length"] == episode_length


def test_named_robots_and_the_refusals(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    for name in ("r1", "r2", "r3"):
        cluster.robot(name)
    named = create_ok(cluster, alice, "named", robots=["r3", "r1"])
    assert named["robots"] == ["r1", "r3"]
    assert jobs_of(named) == [("r1", 0), ("r3", 0)]

    unknown = create(cluster, alice, "unknown", robots=["r1", "r9"])
    assert unknown.status_code == 422 and "'r9'" in detail(unknown)
    assert "'r1'" not in detail(unknown)  # names only the unknown one
    twice = create(cluster, alice, "twice", robots=["r1", "r1"])
    assert twice.status_code == 422 and "twice" in detail(twice)
    both = create(cluster, alice, "both", target_episodes=4, target_hours=1.0)
    assert both.status_code == 422
    assert "either in episodes or in hours" in both.text
    neither = create(cluster, alice, "neither", target_episodes=None)
    assert neither.status_code == 422
    assert "either in episodes or in hours" in neither.text
    realtime = create(cluster, alice, "images", record_images=True, clock="realtime")
    assert realtime.status_code == 422
    assert "fast clock" in detail(realtime) and "clock: fast" in detail(realtime)
    bad_noise = create(cluster, alice, "noisy", action_noise={"std_nm": 0.2, "period_steps": 0})
    assert bad_noise.status_code == 422
    elsewhere = create(cluster, alice, "elsewhere", repository="https://evil.example.org/p")
    assert elsewhere.status_code == 422
    # names are global: the refusal says a name is taken, and nothing of whose or what
    duplicate = create(cluster, bob, "named")
    assert duplicate.status_code == 409 and "'named'" in detail(duplicate)
    assert "alice" not in duplicate.text
    hidden = cluster.client.get(f"{API}/collections/named", headers=bob.headers)
    assert hidden.status_code == 404 and "alice" not in hidden.text

    # nothing was created by a refusal: alice has her one collection and its two jobs
    listed = cluster.client.get(f"{API}/collections", headers=alice.headers).json()
    assert [c["name"] for c in listed] == ["named"]
    assert cluster.client.get(f"{API}/collections", headers=bob.headers).json() == []
    with cluster.db.read() as session:
        assert session.scalar(text("SELECT count(*) FROM jobs")) == 2


def test_a_kinematic_robot_records_no_collection(cluster: Cluster) -> None:
    """No dataset gets episodes without physics: a collection refuses a kinematic robot
    by name and leaves it out by default."""
    alice = cluster.user("alice")
    cluster.robot("kin-1", backend="kinematic")
    alone = create(cluster, alice, "on-kinematic")
    assert alone.status_code == 422 and "but for kinematic ones" in detail(alone)
    cluster.robot("r1")
    assert create_ok(cluster, alice, "by-default")["robots"] == ["r1"]
    named = create(cluster, alice, "named", robots=["kin-1"])
    assert named.status_code == 422
    assert "'kin-1' runs the kinematic backend" in detail(named)


def test_noise_and_images_reach_the_job_and_the_robots_claim(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    r2 = cluster.robot("r2")
    noise = {"std_nm": 0.2, "period_steps": 8}
    collection = create_ok(
        cluster, alice, "noisy", robots=["r1"], action_noise=noise, record_images=True
    )
    assert collection["action_noise"] == noise and collection["record_images"] is True
    (job_id,) = pending(collection).values()
    public = cluster.get_job(alice, job_id)
    assert public["action_noise"] == noise and public["record_images"] is True
    # an ordinary job of the same user meets the benchmark's goals, without noise
    regular = cluster.submit_ok(alice, robot="r2", clock="fast")
    assert cluster.get_job(alice, regular)["action_noise"] is None
    assert dispatched(cluster) == {"r1": job_id, "r2": regular}

    order = r1.claim(job_id)
    assert order.status_code == 200, order.text
    assert order.json()["action_noise"] == noise and order.json()["record_images"] is True
    assert order.json()["goal_offset"] == job_id * 100  # fresh goals for every collection job
    assert (order.json()["n_episodes"], order.json()["episode_length"]) == (2, STEPS)
    assert order.json()["clock"] == "fast"
    ordinary = r2.claim(regular)
    assert ordinary.status_code == 200, ordinary.text
    assert ordinary.json()["goal_offset"] == 0
    assert ordinary.json()["action_noise"] is None
    assert ordinary.json()["record_images"] is False


def test_two_creations_of_one_name_at_once_refuse_the_second(cluster: Cluster) -> None:
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock makes the second wait for the first's commit")
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    cluster.robot("r1")
    # a creation that has inserted its row and not committed: the request's insert waits
    # for it on the name's unique index, and is refused once it commits
    outcome: list[object] = []

    def second() -> None:
        try:
            outcome.append(create(cluster, bob, "same").status_code)
        except Exception as error:  # the test client raises the server's error
            outcome.append(repr(error))

    thread = threading.Thread(target=second)
    with cluster.db.write() as session:
        session.add(
            Collection(
                name="same",
                user_id=alice.id,
                task="push",
                repository=sf.REPOSITORY,
                ref="main",
                target_episodes=4,
                robots=["r1"],
                episodes_per_job=2,
                episode_length=STEPS,
                clock="fast",
                record_images=False,
            )
        )
        session.flush()
        thread.start()
        with cluster.db.engine.connect() as probe:
            for _ in range(500):
                waiting = probe.execute(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE "
                        "datname = current_database() AND wait_event_type = 'Lock'"
                    )
                ).scalar()
                probe.rollback()
                if waiting or not thread.is_alive():
                    break
                time.sleep(0.02)
    thread.join(timeout=30)
    assert outcome == [409]

    # two requests at once: one collection, one refusal, never a server error
    answers: list[object] = []

    def create_racing(user: UserHandle) -> None:
        try:
            answers.append(create(cluster, user, "raced").status_code)
        except Exception as error:
            answers.append(repr(error))

    racers = [threading.Thread(target=create_racing, args=(u,)) for u in (alice, bob)]
    for racer in racers:
        racer.start()
    for racer in racers:
        racer.join(timeout=30)
    assert sorted(answers, key=str) == [202, 409]


# -- top-up -------------------------------------------------------------------------------


def test_one_job_per_robot_pinned_the_last_trimmed_until_the_target(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    cluster.robot("r3")  # idle, not the collection's: never given its jobs
    collection = create_ok(cluster, alice, "five", target_episodes=5, robots=["r1", "r2"])
    first = pending(collection)
    assert sorted(first) == ["r1", "r2"]
    assert [n_episodes_of(cluster, alice, first[r]) for r in ("r1", "r2")] == [2, 2]
    assert dispatched(cluster) == first  # each on its own robot, r3 gets nothing
    assert dispatched(cluster) == {}  # a round while both run adds nothing

    run_job(workers["r1"], first["r1"], 2)
    # r1 is free: its next job has the one episode the target still needs (5 - 2 - 2)
    sent = dispatched(cluster)
    assert list(sent) == ["r1"]
    assert n_episodes_of(cluster, alice, sent["r1"]) == 1
    run_job(workers["r2"], first["r2"], 2)
    assert dispatched(cluster) == {}  # recorded and pending reach the target: no job for r2
    middle = get(cluster, alice, "five")
    assert middle["state"] == "running" and pending(middle) == {"r1": sent["r1"]}
    assert (middle["progress"]["episodes"], middle["progress"]["episodes_pending"]) == (4, 1)

    run_job(workers["r1"], sent["r1"], 1)
    assert dispatched(cluster) == {}
    done = get(cluster, alice, "five")
    assert done["state"] == "finished" and done["finished_at"] is not None
    assert done["progress"]["episodes"] == 5 and done["progress"]["jobs_counted"] == 3
    assert done["progress"]["eta_s"] is None
    assert [j["use"] for j in done["jobs"]] == ["counted"] * 3
    assert jobs_of(done) == [("r1", 2), ("r2", 2), ("r1", 1)]
    assert dispatched(cluster) == {}  # finished: no more jobs, ever
    assert len(get(cluster, alice, "five")["jobs"]) == 3


def test_the_completed_episodes_of_a_failed_job_count(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    collection = create_ok(cluster, alice, "crashy", target_episodes=3, robots=["r1"])
    (job_id,) = pending(collection).values()
    assert dispatched(cluster) == {"r1": job_id}
    run_job(r1, job_id, 1, final=JobStatus.FAILED, message="policy crashed in episode 1")
    after = get(cluster, alice, "crashy")
    (job,) = after["jobs"]
    assert (job["state"], job["use"], job["n_completed"]) == ("failed", "counted", 1)
    assert after["progress"]["episodes"] == 1 and after["state"] == "running"
    assert after["reason"] is None
    sent = dispatched(cluster)
    assert list(sent) == ["r1"] and n_episodes_of(cluster, alice, sent["r1"]) == 2
    run_job(r1, sent["r1"], 2)
    assert dispatched(cluster) == {}
    assert get(cluster, alice, "crashy")["state"] == "finished"


def test_a_job_ended_by_host_errors_is_collected_again(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    collection = create_ok(cluster, alice, "flaky", target_episodes=2, robots=["r1"])
    (job_id,) = pending(collection).values()
    host_error(cluster, r1, job_id, completed=1)
    after = get(cluster, alice, "flaky")
    (job,) = [j for j in after["jobs"] if j["job_id"] == job_id]
    assert (job["state"], job["use"]) == ("failed", "host_error")
    progress = after["progress"]
    assert (progress["episodes"], progress["episodes_host_error"]) == (0, 1)
    assert after["state"] == "running" and after["reason"] is None  # not the policy's failure

    sent = dispatched(cluster)
    assert list(sent) == ["r1"] and sent["r1"] != job_id
    assert n_episodes_of(cluster, alice, sent["r1"]) == 2  # all of it again
    run_job(r1, sent["r1"], 2)
    assert dispatched(cluster) == {}
    done = get(cluster, alice, "flaky")
    assert done["state"] == "finished" and done["progress"]["episodes"] == 2


def test_a_failed_self_test_drops_the_jobs_episodes_and_the_robot(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    collection = create_ok(cluster, alice, "selftest", target_episodes=4)
    first = pending(collection)
    assert dispatched(cluster) == first
    run_job(workers["r1"], first["r1"], 2, self_test_passed=False)
    assert cluster.robot_row(workers["r1"].id).state.value == "deactivated"
    after = get(cluster, alice, "selftest")
    (job,) = [j for j in after["jobs"] if j["job_id"] == first["r1"]]
    assert (job["use"], job["self_test_passed"], job["n_completed"]) == (
        "self_test_failed",
        False,
        2,
    )
    assert (after["progress"]["episodes"], after["progress"]["episodes_self_test_failed"]) == (
        0,
        2,
    )
    assert dispatched(cluster) == {}  # r1 is out of service, r2 still busy

    run_job(workers["r2"], first["r2"], 2, self_test_passed=True)
    sent = dispatched(cluster)
    assert list(sent) == ["r2"]  # the lost episodes again, on the robot left
    assert n_episodes_of(cluster, alice, sent["r2"]) == 2
    run_job(workers["r2"], sent["r2"], 2, self_test_passed=True)
    assert dispatched(cluster) == {}
    done = get(cluster, alice, "selftest")
    assert done["state"] == "finished" and done["progress"]["episodes"] == 4
    assert [j["robot"] for j in done["jobs"]] == ["r1", "r2", "r2"]


@pytest.mark.parametrize("verb", ["drain", "deactivate"])
def test_a_queued_job_of_a_robot_gone_out_of_service_goes_to_the_others(
    cluster: Cluster, verb: str
) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    collection = create_ok(cluster, alice, "moving", target_episodes=4)
    first = pending(collection)
    if verb == "deactivate":
        # dispatched, not yet claimed: it has not started
        assert dispatched(cluster) == first
        assert workers["r1"].claim(first["r1"]).status_code == 200
    operator_action(cluster, olga, "r2", verb)
    sent = dispatched(cluster)
    assert "r2" not in sent
    moved = get(cluster, alice, "moving")
    (job,) = [j for j in moved["jobs"] if j["job_id"] == first["r2"]]
    assert (job["state"], job["use"]) == ("cancelled", "empty")
    assert "r2 went out of service before the job started" in job["error"]
    assert moved["state"] == "running" and moved["progress"]["episodes_pending"] == 2
    assert workers["r2"].claim(first["r2"]).status_code == 409

    if verb == "drain":
        assert sent == {"r1": first["r1"]}
        workers["r1"].claim(first["r1"])
    workers["r1"].finish(first["r1"], results=results(2))
    sent = dispatched(cluster)
    assert list(sent) == ["r1"] and n_episodes_of(cluster, alice, sent["r1"]) == 2
    run_job(workers["r1"], sent["r1"], 2)
    assert dispatched(cluster) == {}
    done = get(cluster, alice, "moving")
    assert done["state"] == "finished" and done["progress"]["episodes"] == 4


def test_three_failed_empty_jobs_in_a_row_fail_the_collection(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    create_ok(cluster, alice, "broken", target_episodes=20, robots=["r1"])
    errors = ["ImportError: no module named 'policy'", "ImportError again", "ImportError: 3"]
    # two empty failures, then a job that records something: the count starts again
    job_ids = []
    for message in errors[:2]:
        (job_id,) = dispatched(cluster).values()
        run_job(r1, job_id, 0, final=JobStatus.FAILED, message=message)
        job_ids.append(job_id)
    (job_id,) = dispatched(cluster).values()
    run_job(r1, job_id, 1, final=JobStatus.FAILED, message="crashed in episode 1")
    for message in errors:
        assert get(cluster, alice, "broken")["state"] == "running"
        (job_id,) = dispatched(cluster).values()
        run_job(r1, job_id, 0, final=JobStatus.FAILED, message=message)
        job_ids.append(job_id)
    # the next dispatch round decides it: no more jobs, and the collection is failed
    assert dispatched(cluster) == {}
    failed = get(cluster, alice, "broken")
    assert failed["state"] == "failed"
    assert f"job {job_ids[-1]}" in failed["reason"] and errors[-1] in failed["reason"]
    assert failed["progress"]["episodes"] == 1
    assert len(get(cluster, alice, "broken")["jobs"]) == 6


def test_three_host_error_jobs_in_a_row_stop_the_collection(cluster: Cluster) -> None:
    """A policy whose every job the robots fail (a hostile exception message made each a
    host error once): the collection stops, instead of a new job every round."""
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    create_ok(cluster, alice, "doomed", target_episodes=2, robots=["r1"])
    job_ids = []
    for _ in range(3):
        assert get(cluster, alice, "doomed")["state"] == "running"
        (job_id,) = dispatched(cluster).values()
        assert r1.claim(job_id).status_code == 200
        assert r1.report(job_id, JobStatus.HOST_ERROR, message="glitch").status_code == 204
        job_ids.append(job_id)
    assert dispatched(cluster) == {}
    stopped = get(cluster, alice, "doomed")
    assert stopped["state"] == "failed", stopped
    assert "ended in host errors (robots r1)" in stopped["reason"]
    assert "not the policy's" in stopped["reason"] and f"job {job_ids[-1]}" in stopped["reason"]
    assert len(stopped["jobs"]) == 3


def test_a_failed_collection_stays_failed_when_an_older_job_ends_later(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    first = pending(create_ok(cluster, alice, "broken", target_episodes=20))
    assert dispatched(cluster) == first
    # r2's job runs long; r1's jobs fail one after the other without an episode
    assert workers["r2"].claim(first["r2"]).status_code == 200
    assert workers["r2"].report(first["r2"], JobStatus.RUNNING).status_code == 204
    job_id = first["r1"]
    for attempt in range(3):
        run_job(workers["r1"], job_id, 0, final=JobStatus.FAILED, message=f"ImportError {attempt}")
        sent = dispatched(cluster)
        if attempt < 2:
            (job_id,) = sent.values()
    assert get(cluster, alice, "broken")["state"] == "failed"
    assert sent == {}
    # the long job ends with its episodes: the policy still failed three times in a row
    workers["r2"].finish(first["r2"], results=results(2))
    assert dispatched(cluster) == {}
    after = get(cluster, alice, "broken")
    assert after["state"] == "failed" and after["reason"] is not None


def test_episodes_of_a_host_error_attempt_never_count_when_the_retry_is_cancelled(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    first = pending(create_ok(cluster, alice, "retried", target_episodes=2, episodes_per_job=1))
    assert dispatched(cluster) == first
    # attempt 1 on r1 recorded its episode, then the host failed; the retry waits for r1
    assert workers["r1"].claim(first["r1"]).status_code == 200
    assert workers["r1"].report(first["r1"], JobStatus.RUNNING).status_code == 204
    lost = workers["r1"].report(
        first["r1"], JobStatus.HOST_ERROR, message="camera lost", results=results(1)
    )
    assert lost.status_code == 204, lost.text
    operator_action(cluster, olga, "r1", "drain")
    # a collection's job is not retried: the collection records the episode again
    again = dispatched(cluster)
    after = get(cluster, alice, "retried")
    (job,) = [j for j in after["jobs"] if j["job_id"] == first["r1"]]
    assert job["state"] == "failed" and job["use"] == "host_error"
    assert cluster.get_job(alice, first["r1"])["attempt"] == 1
    assert after["progress"]["episodes"] == 0
    assert after["progress"]["episodes_host_error"] == 1
    assert again == {} and after["progress"]["episodes_pending"] == 1  # r2's job
    workers["r2"].run_to(first["r2"], results=results(1))
    (new_job,) = dispatched(cluster).values()  # on r2: r1 is drained
    assert new_job not in first.values()


def test_a_self_test_failure_as_the_worker_reports_it_is_flagged_in_the_dataset(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    first = pending(create_ok(cluster, alice, "as-the-worker-does", target_episodes=4))
    assert dispatched(cluster) == first
    for robot, passed in (("r1", True), ("r2", False)):
        worker, job_id = workers[robot], first[robot]
        log = write_job_log(tmp_path / f"{robot}.hdf5", job_id, [COMPLETED] * 2, STEPS)
        assert worker.claim(job_id).status_code == 200
        assert worker.report(job_id, JobStatus.RUNNING).status_code == 204
        assert worker.upload(job_id, EPISODE_LOG_FILE, log).status_code in (200, 201, 204)
        assert worker.report(job_id, JobStatus.SELF_TEST).status_code == 204
        assert worker.self_test(passed, "joint 4 stuck", job_id=job_id).status_code == 204
        final = JobStatus.SUCCEEDED if passed else JobStatus.HOST_ERROR
        reported = worker.report(job_id, final, message="joint 4 stuck", results=results(2))
        assert reported.status_code == 204, reported.text
    dispatched(cluster)
    after = get(cluster, alice, "as-the-worker-does")
    (flagged,) = [j for j in after["jobs"] if j["job_id"] == first["r2"]]
    assert (flagged["use"], flagged["self_test_passed"]) == ("self_test_failed", False)
    assert after["progress"]["episodes_self_test_failed"] == 2
    with_flagged = built(cluster, alice, "as-the-worker-does", include_failed_self_test=True)
    assert with_flagged["state"] == "ready", with_flagged["error"]
    assert with_flagged["episodes"] == 4


# -- fair share ---------------------------------------------------------------------------


def test_collection_jobs_share_the_queue_fairly(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    first = pending(create_ok(cluster, alice, "big", target_episodes=20))
    assert dispatched(cluster) == first
    # bob's job is queued behind none of alice's: she was served, he was not
    bobs = cluster.submit_ok(bob, clock="fast")
    run_job(workers["r1"], first["r1"], 2)
    # the round queues alice's next job for r1, and gives r1 to bob, the least recently served
    assert dispatched(cluster) == {"r1": bobs}
    (alices_r1,) = [j for r, j in pending(get(cluster, alice, "big")).items() if r == "r1"]
    assert cluster.job_row(alices_r1).state is JobStatus.QUEUED
    run_job(workers["r2"], first["r2"], 2)
    # bob has nothing queued: alice's next job for r2 goes, her r1 job waits for r1
    second = dispatched(cluster)
    assert list(second) == ["r2"] and second["r2"] != alices_r1
    run_job(workers["r1"], bobs, 1)
    assert dispatched(cluster) == {"r1": alices_r1}


def test_the_running_jobs_limit_applies_to_collection_jobs(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(max_running_jobs_per_user=1)
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    for name in ("r1", "r2"):
        cluster.robot(name)
    first = pending(create_ok(cluster, alice, "big", target_episodes=20))
    assert sorted(first) == ["r1", "r2"]
    bobs = cluster.submit_ok(bob, clock="fast")
    sent = dispatched(cluster)
    # one of alice's jobs runs (her limit), bob's takes the other robot
    assert len(sent) == 2 and bobs in sent.values()
    (alices,) = set(sent.values()) - {bobs}
    assert alices in first.values()
    assert first[next(r for r, j in sent.items() if j == alices)] == alices  # on its robot
    waiting = [j for j in first.values() if j != alices]
    assert [cluster.job_row(j).state for j in waiting] == [JobStatus.QUEUED]
    assert cluster.job_row(waiting[0]).robot_id is None


# -- progress and who sees it -------------------------------------------------------------


def test_progress_episodes_transitions_hours_and_eta(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    collection = create_ok(cluster, alice, "progress", target_episodes=6, robots=["r1"])
    progress = collection["progress"]
    assert progress == {
        "target_episodes": 6,
        "episodes": 0,
        "transitions": 0,
        "hours": 0.0,
        "episodes_pending": 2,
        "episodes_host_error": 0,
        "episodes_self_test_failed": 0,
        "jobs_counted": 0,
        "jobs_pending": 1,
        "eta_s": None,
    }
    (job_id,) = pending(collection).values()
    assert dispatched(cluster) == {"r1": job_id}
    assert r1.claim(job_id).status_code == 200
    assert r1.report(job_id, JobStatus.RUNNING).status_code == 204
    assert get(cluster, alice, "progress")["progress"]["eta_s"] is None  # nothing recorded yet
    # the job started ten minutes ago, and recorded its two episodes (the ETA moves with
    # the clock: a minute of this test's own time would be 10 % of it)
    with cluster.db.write() as session:
        job = session.get(Job, job_id)
        assert job is not None and job.started_at is not None
        job.started_at -= timedelta(seconds=600)
    r1.finish(job_id, results=results(2))
    after = get(cluster, alice, "progress")["progress"]
    assert (after["episodes"], after["transitions"]) == (2, 2 * STEPS)
    assert after["hours"] == pytest.approx(2 * STEPS * 0.02 / 3600)
    assert (after["jobs_counted"], after["episodes_pending"], after["jobs_pending"]) == (1, 0, 0)
    # 4 episodes to go at 2 in ten minutes: about twenty minutes
    assert after["eta_s"] == pytest.approx(1200.0, rel=0.1)
    sent = dispatched(cluster)
    assert get(cluster, alice, "progress")["progress"]["episodes_pending"] == 2
    assert list(sent) == ["r1"]


def test_only_the_owner_and_operators_see_a_collection(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    olga = cluster.user("olga", Role.OPERATOR)
    ada = cluster.user("ada", Role.ADMIN)
    cluster.robot("r1")
    create_ok(cluster, alice, "alices", robots=["r1"])
    create_ok(cluster, bob, "bobs", robots=["r1"])

    def names(user: UserHandle) -> list[str]:
        response = cluster.client.get(f"{API}/collections", headers=user.headers)
        assert response.status_code == 200, response.text
        return [c["name"] for c in response.json()]

    assert names(alice) == ["alices"] and names(bob) == ["bobs"]
    assert names(olga) == ["bobs", "alices"] == names(ada)  # newest first
    listed = cluster.client.get(f"{API}/collections", headers=alice.headers).json()
    assert listed[0]["owner"] == "alice" and "jobs" not in listed[0]
    assert listed[0]["progress"]["episodes_pending"] == 2
    hidden = cluster.client.get(f"{API}/collections/alices", headers=bob.headers)
    assert hidden.status_code == 404 and detail(hidden) == "collection 'alices' not found"
    assert cancel(cluster, bob, "alices").status_code == 404
    refused = cluster.client.post(f"{API}/collections/alices/dataset", json={}, headers=bob.headers)
    assert refused.status_code == 404
    assert get(cluster, alice, "alices")["state"] == "running"  # bob changed nothing
    assert get(cluster, olga, "alices")["owner"] == "alice"
    assert cluster.client.get(f"{API}/collections/alices").status_code == 401
    missing = cluster.client.get(f"{API}/collections/nope", headers=alice.headers)
    assert missing.status_code == 404
    # an admin may stop it; the jobs stay alice's
    stopped = cancel(cluster, ada, "alices")
    assert stopped.status_code == 200, stopped.text
    assert stopped.json()["state"] == "cancelled"
    for job in stopped.json()["jobs"]:
        public = cluster.get_job(alice, job["job_id"])
        assert (public["state"], public["user"]) == ("cancelled", "alice")


# -- cancel -------------------------------------------------------------------------------


def test_collections_keep_to_the_owners_queue_quota(
    make_cluster: sf.ClusterFactory, tmp_path: Path
) -> None:
    """A collection's jobs are the owner's: three collections on two robots queue at most
    ``max_queued_jobs_per_user`` jobs together, and the room a job leaves is filled once,
    in the next round."""
    cluster = make_cluster(max_queued_jobs_per_user=3)
    alice = cluster.user("alice")
    workers = {w.id: w for w in (cluster.robot("r1"), cluster.robot("r2"))}
    for name in ("one", "two", "three"):
        create_ok(cluster, alice, name, target_episodes=4, robots=["r1", "r2"])
        cluster.dispatch()

    def queued() -> list[tuple[int, int | None]]:
        with cluster.db.read() as session:
            rows = session.execute(
                select(Job.id, Job.robot_id).where(
                    Job.user_id == alice.id, Job.state == JobStatus.QUEUED
                )
            ).all()
            return [(job_id, robot_id) for job_id, robot_id in rows]

    assert len(queued()) == 3  # not 3 collections x 2 robots
    refused = cluster.submit(alice)
    assert refused.status_code == 429, refused.text
    job_id, robot_id = next(row for row in queued() if row[1] is not None)
    assert robot_id is not None
    log = write_job_log(tmp_path / "log.hdf5", 1, [COMPLETED, COMPLETED], STEPS)
    run_job(workers[robot_id], job_id, 2, log=log)
    cluster.dispatch()
    assert len(queued()) == 3
    cluster.dispatch()
    assert len(queued()) == 3


def test_cancel_ends_queued_jobs_and_stops_running_ones(make_cluster: sf.ClusterFactory) -> None:
    cluster = make_cluster(max_running_jobs_per_user=2)
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2", "r3")}
    first = pending(create_ok(cluster, alice, "stopping", target_episodes=20))
    # r1's job runs, r2's is dispatched and not claimed, r3's waits (alice's limit)
    assert dispatched(cluster) == {"r1": first["r1"], "r2": first["r2"]}
    assert workers["r1"].claim(first["r1"]).status_code == 200
    assert workers["r1"].report(first["r1"], JobStatus.RUNNING).status_code == 204

    response = cancel(cluster, alice, "stopping")
    assert response.status_code == 200, response.text
    body = response.json()
    assert body["state"] == "cancelled" and body["cancelled_at"] is not None
    states = {j["robot"]: j["state"] for j in body["jobs"]}
    assert states == {"r1": "running", "r2": "cancelled", "r3": "cancelled"}
    assert cluster.job_row(first["r1"]).cancel_requested
    assert workers["r1"].heartbeat()["cancel_requested"] is True
    assert workers["r2"].claim(first["r2"]).status_code == 409
    twice = cancel(cluster, alice, "stopping")
    assert twice.status_code == 409 and "cancelled already" in detail(twice)

    # the worker stops the job; what it completed still counts
    assert (
        workers["r1"].report(first["r1"], JobStatus.CANCELLED, results=results(1, 2)).status_code
        == 204
    )
    ended = get(cluster, alice, "stopping")
    assert ended["state"] == "cancelled"
    (job,) = [j for j in ended["jobs"] if j["job_id"] == first["r1"]]
    assert (job["use"], job["n_completed"]) == ("counted", 1)
    assert ended["progress"]["episodes"] == 1 and ended["progress"]["eta_s"] is None
    assert dispatched(cluster) == {}  # no top-up after a cancel, with three robots idle
    assert len(get(cluster, alice, "stopping")["jobs"]) == 3

    # a finished collection is not cancelled
    small = pending(create_ok(cluster, alice, "small", target_episodes=1, robots=["r1"]))
    assert dispatched(cluster) == small
    run_job(workers["r1"], small["r1"], 1)
    assert dispatched(cluster) == {}
    assert get(cluster, alice, "small")["state"] == "finished"
    finished = cancel(cluster, alice, "small")
    assert finished.status_code == 409 and "finished" in detail(finished)


# -- the dataset --------------------------------------------------------------------------


def build(cluster: Cluster, user: UserHandle, name: str, **body: Any) -> Response:
    return cluster.client.post(
        f"{API}/collections/{name}/dataset", json={"minari": False, **body}, headers=user.headers
    )


def dataset(cluster: Cluster, user: UserHandle, name: str) -> dict[str, Any]:
    response = cluster.client.get(f"{API}/collections/{name}/dataset", headers=user.headers)
    assert response.status_code == 200, response.text
    answer: dict[str, Any] = response.json()
    return answer


def built(cluster: Cluster, user: UserHandle, name: str, **body: Any) -> dict[str, Any]:
    """Ask for a build and wait until it has ended (ready or failed)."""
    response = build(cluster, user, name, **body)
    assert response.status_code == 202, response.text
    assert response.json()["state"] == "building"
    deadline = time.monotonic() + BUILD_DEADLINE_S
    while True:
        answer = dataset(cluster, user, name)
        if answer["state"] != "building":
            return answer
        assert time.monotonic() < deadline, f"the build of {name} did not end: {answer}"
        time.sleep(0.05)


def archive_members(cluster: Cluster, user: UserHandle, name: str) -> dict[str, bytes]:
    response = cluster.client.get(f"{API}/collections/{name}/dataset/archive", headers=user.headers)
    assert response.status_code == 200, response.text
    assert response.headers["content-type"] == "application/x-tar"
    members: dict[str, bytes] = {}
    with tarfile.open(fileobj=io.BytesIO(response.content), mode="r:") as tar:
        for member in tar.getmembers():
            assert member.isfile(), member.name
            extracted = tar.extractfile(member)
            assert extracted is not None
            members[member.name] = extracted.read()
    assert int(response.headers["X-Dataset-Bytes"]) == sum(len(b) for b in members.values())
    return members


def test_a_collections_dataset_built_on_the_server_and_downloaded(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    collection = create_ok(cluster, alice, "push-data", target_episodes=4)
    assert dataset(cluster, alice, "push-data")["state"] == "none"
    early = build(cluster, alice, "push-data")
    assert early.status_code == 409 and "no episode yet" in detail(early)
    nothing = cluster.client.get(
        f"{API}/collections/push-data/dataset/archive", headers=alice.headers
    )
    assert nothing.status_code == 404

    logs: dict[int, Path] = {}

    def run_with_log(robot: str, job_id: int, ends: list[EpisodeEnd], **kwargs: Any) -> None:
        logs[job_id] = tmp_path / f"job-{job_id}.hdf5"
        log = write_job_log(logs[job_id], job_id, ends, STEPS)
        completed = sum(1 for end in ends if end is COMPLETED)
        run_job(workers[robot], job_id, completed, log=log, **kwargs)

    first = pending(collection)
    assert dispatched(cluster) == first
    run_with_log("r1", first["r1"], [COMPLETED, COMPLETED], self_test_passed=True)
    # r2 failed its self-test after its job: the job's episodes are flagged, r2 is out
    run_with_log("r2", first["r2"], [COMPLETED, COMPLETED], self_test_passed=False)
    (third,) = dispatched(cluster).values()
    run_with_log(
        "r1",
        third,
        [COMPLETED, EpisodeEnd.POLICY_ERROR],
        final=JobStatus.FAILED,
        message="policy crashed in episode 1",
    )
    (fourth,) = dispatched(cluster).values()
    assert n_episodes_of(cluster, alice, fourth) == 1
    run_with_log("r1", fourth, [COMPLETED])
    assert dispatched(cluster) == {}
    assert get(cluster, alice, "push-data")["state"] == "finished"
    counted = [first["r1"], third, fourth]

    ready = built(cluster, alice, "push-data")
    assert ready["state"] == "ready", ready
    assert (ready["episodes"], ready["transitions"]) == (4, 4 * STEPS)
    assert ready["include_failed_self_test"] is False and ready["error"] is None
    names = [f["name"] for f in ready["files"]]
    assert "push-data.hdf5" in names and "card/README.md" in names
    assert any(n.startswith("push-data.zarr/") for n in names)
    assert not any(n.startswith("minari/") for n in names)  # not asked for

    members = archive_members(cluster, alice, "push-data")
    assert sorted(members) == sorted(names)
    for entry in ready["files"]:
        content = members[entry["name"]]
        assert len(content) == entry["size"] > 0, entry["name"]
        assert hashlib.sha256(content).hexdigest() == entry["sha256"], entry["name"]
    merged = tmp_path / "merged.hdf5"
    merged.write_bytes(members["push-data.hdf5"])
    want = completed_steps([logs[job] for job in counted])
    with h5py.File(merged) as d4rl:
        for name in STEP_ARRAYS:
            np.testing.assert_array_equal(d4rl[name][:], want[name], err_msg=name)
        assert list(d4rl["episodes/job_id"][:]) == [first["r1"], first["r1"], third, fourth]
        assert d4rl["episodes/self_test_passed"][:].all()
        assert d4rl.attrs["collection"] == "push-data"
        np.testing.assert_array_equal(d4rl["episode_ends"][:], np.arange(1, 5) * STEPS - 1)

    # one file of it, by its listed name; nothing else
    readme = cluster.client.get(
        f"{API}/collections/push-data/dataset/files/card/README.md", headers=alice.headers
    )
    assert readme.status_code == 200, readme.text
    assert readme.content == members["card/README.md"]
    for path in (
        "card/nope.md",
        "..%2F..%2Fserver.db",
        "card/..%2F..%2F..%2Fserver.db",
        "%2e%2e/%2e%2e/%2e%2e/server.db",
        "push-data.zarr",  # a folder, not a listed file
        "card/..%2Fpush-data.hdf5",  # a listed file, by a name the list does not have
    ):
        refused = cluster.client.get(
            f"{API}/collections/push-data/dataset/files/{path}", headers=alice.headers
        )
        assert refused.status_code == 404, (path, refused.status_code)
        assert "has no file" in detail(refused), path  # the route's refusal, not routing's

    # with the flagged episodes: r2's job in its place in job order, marked
    flagged = built(cluster, alice, "push-data", include_failed_self_test=True)
    assert flagged["state"] == "ready", flagged
    assert (flagged["episodes"], flagged["include_failed_self_test"]) == (6, True)
    members = archive_members(cluster, alice, "push-data")
    merged.write_bytes(members["push-data.hdf5"])
    with_flagged = sorted([*counted, first["r2"]])
    want = completed_steps([logs[job] for job in with_flagged])
    with h5py.File(merged) as d4rl:
        np.testing.assert_array_equal(d4rl["observations"][:], want["observations"])
        jobs = list(d4rl["episodes/job_id"][:])
        assert jobs == [first["r1"], first["r1"], first["r2"], first["r2"], third, fourth]
        passed = list(d4rl["episodes/self_test_passed"][:])
        assert passed == [True, True, False, False, True, True]
    assert (
        cluster.client.get(
            f"{API}/collections/push-data/dataset/files/push-data.hdf5", headers=alice.headers
        ).content
        == members["push-data.hdf5"]
    )

    # a download under way when two rebuilds replace its build (its folder removed) still
    # sends that build whole: what the route streams, opened as the route opens it
    with cluster.db.read() as session:
        owner = session.get(User, alice.id)
        assert owner is not None
        serving = ready_dataset(session, owner, "push-data", cluster.settings)
    stream = tar_stream(open_build(serving))
    started = next(stream)
    for _ in range(2):
        assert built(cluster, alice, "push-data")["state"] == "ready"
    assert not serving.folder.exists()
    with tarfile.open(fileobj=io.BytesIO(started + b"".join(stream)), mode="r:") as tar:
        sent = {m.name: tar.extractfile(m).read() for m in tar.getmembers()}  # type: ignore[union-attr]
    assert {name: hashlib.sha256(data).hexdigest() for name, data in sent.items()} == {
        entry["name"]: entry["sha256"] for entry in flagged["files"]
    }


def test_dataset_build_refusals_and_failures(cluster: Cluster, tmp_path: Path) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    (job_id,) = pending(
        create_ok(cluster, alice, "lost", target_episodes=1, robots=["r1"])
    ).values()
    assert dispatched(cluster) == {"r1": job_id}
    run_job(r1, job_id, 1)  # completed an episode, and never uploaded its log
    failed = built(cluster, alice, "lost")
    assert failed["state"] == "failed"
    assert f"job {job_id}" in failed["error"] and EPISODE_LOG_FILE in failed["error"]
    assert failed["files"] == [] and failed["finished_at"] is not None
    gone = cluster.client.get(f"{API}/collections/lost/dataset/archive", headers=alice.headers)
    assert gone.status_code == 404

    # a build in progress refuses a second one; one whose process is gone does not
    with cluster.db.write() as session:
        row = session.get(DatasetBuild, session.scalar(select(Collection.id)))
        assert row is not None
        row.state = "building"
    again = build(cluster, alice, "lost")
    assert again.status_code == 409 and "being built already" in detail(again)
    with cluster.db.write() as session:
        row = session.get(DatasetBuild, session.scalar(select(Collection.id)))
        assert row is not None
        row.builder = "an-api-process-that-died"
    retried = built(cluster, alice, "lost")
    assert retried["state"] == "failed" and f"job {job_id}" in retried["error"]


def recorded(cluster: Cluster, user: UserHandle, tmp_path: Path, name: str) -> int:
    """A finished collection of one job of two episodes on a new robot, its log uploaded;
    the job's id."""
    worker = cluster.robot(f"{name}-robot")
    created = create_ok(cluster, user, name, target_episodes=2, robots=[worker.name])
    (job_id,) = pending(created).values()
    assert dispatched(cluster) == {worker.name: job_id}
    log = write_job_log(tmp_path / f"{name}.hdf5", job_id, [COMPLETED, COMPLETED], STEPS)
    run_job(worker, job_id, 2, log=log)
    assert dispatched(cluster) == {}
    return job_id


def api_instance(cluster: Cluster) -> str:
    return str(cluster.client.app.state.api_liveness.instance)  # type: ignore[attr-defined]


def test_the_previous_build_stays_downloadable_while_the_next_one_runs(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    recorded(cluster, alice, tmp_path, "rebuilt")
    ready = built(cluster, alice, "rebuilt")
    assert ready["state"] == "ready", ready
    before = archive_members(cluster, alice, "rebuilt")
    # what a second POST leaves while its build's thread is still merging
    with cluster.db.write() as session:
        owner = session.get(User, alice.id)
        assert owner is not None
        request_build(
            session,
            owner,
            "rebuilt",
            DatasetBuildRequest(minari=False),
            api_instance(cluster),
            cluster.settings,
        )
    assert dataset(cluster, alice, "rebuilt")["state"] == "building"
    assert archive_members(cluster, alice, "rebuilt") == before


def test_two_first_builds_at_once_refuse_the_second(cluster: Cluster, tmp_path: Path) -> None:
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock makes the second wait for the first's commit")
    alice = cluster.user("alice")
    recorded(cluster, alice, tmp_path, "raced")
    with cluster.db.read() as session:
        collection_id = session.scalar(select(Collection.id).where(Collection.name == "raced"))
    outcome: list[object] = []

    def second() -> None:
        try:
            outcome.append(build(cluster, alice, "raced").status_code)
        except Exception as error:  # the test client raises the server's error
            outcome.append(repr(error))

    thread = threading.Thread(target=second)
    with cluster.db.write() as session:  # the first build's row, committed when the block ends
        session.add(
            DatasetBuild(
                collection_id=collection_id,
                number=1,
                state="building",
                include_failed_self_test=False,
                minari=False,
                builder=api_instance(cluster),
                files=[],
            )
        )
        session.flush()
        thread.start()
        with cluster.db.engine.connect() as probe:
            for _ in range(500):
                waiting = probe.execute(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE "
                        "datname = current_database() AND wait_event_type = 'Lock'"
                    )
                ).scalar()
                probe.rollback()
                if waiting or not thread.is_alive():
                    break
                time.sleep(0.02)
    thread.join(timeout=30)
    assert outcome == [409]


def test_the_default_build_has_a_minari_dataset_that_loads(
    cluster: Cluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import minari

    alice = cluster.user("alice")
    recorded(cluster, alice, tmp_path, "with-minari")
    ready = built(cluster, alice, "with-minari", minari=True)  # the request's default
    assert ready["state"] == "ready", ready
    out = tmp_path / "downloaded"
    for name, content in archive_members(cluster, alice, "with-minari").items():
        (out / name).parent.mkdir(parents=True, exist_ok=True)
        (out / name).write_bytes(content)
    assert (out / "minari" / "with-minari-v0").is_dir()
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(out / "minari"))
    loaded = minari.load_dataset("with-minari-v0")
    assert loaded.total_episodes == 2
    assert [len(e.actions) for e in loaded.iterate_episodes()] == [STEPS - 1] * 2


def test_a_cancel_during_a_dispatch_round_leaves_no_job_queued(cluster: Cluster) -> None:
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock makes the cancel wait for the round's commit")
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    (job_id,) = pending(
        create_ok(cluster, alice, "raced", target_episodes=4, robots=["r1"])
    ).values()
    assert dispatched(cluster) == {"r1": job_id}
    run_job(r1, job_id, 2)  # the next round queues the next job for r1
    outcome: list[object] = []

    def cancel_now() -> None:
        try:
            outcome.append(cancel(cluster, alice, "raced").status_code)
        except Exception as error:  # the test client raises the server's error
            outcome.append(repr(error))

    thread = threading.Thread(target=cancel_now)
    with cluster.db.write() as session:  # a dispatch round, committed when the block ends
        lock_round(session)
        (added,) = top_up(session, cluster.settings)
        session.flush()
        thread.start()
        with cluster.db.engine.connect() as probe:
            for _ in range(500):
                waiting = probe.execute(
                    text(
                        "SELECT count(*) FROM pg_stat_activity WHERE "
                        "datname = current_database() AND wait_event_type = 'Lock'"
                    )
                ).scalar()
                probe.rollback()
                if waiting or not thread.is_alive():
                    break
                time.sleep(0.02)
    thread.join(timeout=30)
    assert outcome == [200]
    after = get(cluster, alice, "raced")
    assert after["state"] == "cancelled"
    assert pending(after) == {}, f"job {added.id} of the cancelled collection is still queued"
    assert dispatched(cluster) == {}


def test_a_host_errors_log_is_never_merged_its_episodes_are_recorded_again(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    (job_id,) = pending(
        create_ok(cluster, alice, "retried", target_episodes=2, robots=["r1"])
    ).values()
    assert dispatched(cluster) == {"r1": job_id}
    # the job uploads its log, then its host fails: the job ends, not retried
    assert r1.claim(job_id).status_code == 200
    assert r1.report(job_id, JobStatus.RUNNING).status_code == 204
    lost = write_job_log(tmp_path / "lost.hdf5", 1, [COMPLETED, COMPLETED], STEPS)
    assert r1.upload(job_id, EPISODE_LOG_FILE, lost, attempt=1).status_code in (200, 201, 204)
    assert r1.report(job_id, JobStatus.HOST_ERROR, message="camera lost").status_code == 204
    (again,) = dispatched(cluster).values()
    assert again != job_id and cluster.get_job(alice, job_id)["state"] == "failed"
    kept = tmp_path / "kept.hdf5"
    log = write_job_log(kept, 2, [COMPLETED, COMPLETED], STEPS)
    assert r1.claim(again).status_code == 200
    assert r1.report(again, JobStatus.RUNNING).status_code == 204
    assert r1.upload(again, EPISODE_LOG_FILE, log).status_code in (200, 201, 204)
    r1.finish(again, results=results(2))
    assert get(cluster, alice, "retried")["progress"]["episodes"] == 2

    ready = built(cluster, alice, "retried")
    assert ready["state"] == "ready", ready
    merged = tmp_path / "merged.hdf5"
    merged.write_bytes(archive_members(cluster, alice, "retried")["retried.hdf5"])
    want = completed_steps([kept])
    with h5py.File(merged) as d4rl:
        for name in STEP_ARRAYS:
            np.testing.assert_array_equal(d4rl[name][:], want[name], err_msg=name)


def test_any_collection_name_builds_its_default_dataset(cluster: Cluster, tmp_path: Path) -> None:
    alice = cluster.user("alice")
    recorded(cluster, alice, tmp_path, "push.sim+noise")
    ready = built(cluster, alice, "push.sim+noise", minari=True)  # the request's default
    assert ready["state"] == "ready", ready["error"]


# -- a long history (issue 31, finding 9) --------------------------------------------------


def _add_history(cluster: Cluster, name: str, n_jobs: int) -> None:
    """``n_jobs`` ended jobs of one completed episode each, as if the collection had run
    for months: written to the database (through the robot API each takes a claim and
    three reports), its sums then counted again as the migration that made them did."""
    with cluster.db.write() as session:
        collection = session.scalar(select(Collection).where(Collection.name == name))
        assert collection is not None
        robot_id = session.scalar(
            select(Job.requested_robot_id).where(Job.collection_id == collection.id)
        )
        for _ in range(n_jobs):
            session.add(
                Job(
                    user_id=collection.user_id,
                    state=JobStatus.SUCCEEDED,
                    task=collection.task,
                    repository=collection.repository,
                    ref=collection.ref,
                    n_episodes=1,
                    episode_length=collection.episode_length,
                    clock=collection.clock,
                    requested_robot_id=robot_id,
                    robot_id=robot_id,
                    collection_id=collection.id,
                    results_summary=results(1),
                )
            )
        session.flush()
        recount(session, collection)


def _jobs_loaded(cluster: Cluster, act: Callable[[], object]) -> int:
    """How many job rows ``act`` read from the database into objects."""
    loaded = 0

    def count(target: object, _context: object) -> None:
        nonlocal loaded
        loaded += isinstance(target, Job)

    event.listen(Job, "load", count)
    try:
        act()
    finally:
        event.remove(Job, "load", count)
    return loaded


def _round(cluster: Cluster) -> None:
    with cluster.db.write() as session:
        lock_round(session)
        top_up(session, cluster.settings)


def test_a_round_and_a_listing_read_the_active_jobs_not_the_history(cluster: Cluster) -> None:
    """Reproduction: every round loaded every job the collection ever had, twice, and
    ``GET /collections/NAME`` listed them all (2.6 MB at 20,000 jobs). Now a round reads
    the sums, the pending jobs and the last few that ended, and the listing shows the
    newest 100 (``bench/collection_history.py`` measures 20,000)."""
    alice = cluster.user("alice")
    cluster.robot("r1")
    cluster.robot("r2")
    create_ok(cluster, alice, "months", target_episodes=100_000)
    _add_history(cluster, "months", 200)
    after_200 = _jobs_loaded(cluster, lambda: _round(cluster))
    _add_history(cluster, "months", 200)
    after_400 = _jobs_loaded(cluster, lambda: _round(cluster))
    # the two pending jobs (read twice: before and after cancelling stale ones, the same
    # rows) and the last three that ended, whatever the history
    assert after_400 == after_200 <= 2 + MAX_EMPTY_FAILURES_IN_A_ROW + 1, (after_200, after_400)
    shown: dict[str, Any] = {}
    listed = _jobs_loaded(cluster, lambda: shown.update(get(cluster, alice, "months")))
    assert listed <= 100 + 2 + 3, listed
    assert (len(shown["jobs"]), shown["jobs_total"]) == (100, 402)
    assert shown["progress"]["episodes"] == 400 and shown["progress"]["jobs_counted"] == 400
    assert shown["progress"]["jobs_pending"] == 2
    summaries = cluster.client.get(f"{API}/collections", headers=alice.headers).json()
    assert [s["progress"]["episodes"] for s in summaries] == [400]


def test_a_collections_jobs_are_paged_newest_first_each_once(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    create_ok(cluster, alice, "paged", target_episodes=100_000)
    _add_history(cluster, "paged", 230)
    shown = get(cluster, alice, "paged")
    ids = [j["job_id"] for j in shown["jobs"]]
    assert ids == sorted(ids) and len(ids) == 100  # the newest, oldest first as before
    seen: list[int] = []
    before: int | None = None
    while True:
        params = {"limit": 100} if before is None else {"limit": 100, "before_id": before}
        page = cluster.client.get(
            f"{API}/collections/paged/jobs", params=params, headers=alice.headers
        )
        assert page.status_code == 200, page.text
        rows = [j["job_id"] for j in page.json()]
        if not rows:
            break
        assert rows == sorted(rows, reverse=True)
        seen += rows
        before = rows[-1]
    assert len(seen) == len(set(seen)) == shown["jobs_total"] == 231
    assert seen[:100] == list(reversed(ids))
    other = cluster.user("bob")
    hidden = cluster.client.get(f"{API}/collections/paged/jobs", headers=other.headers)
    assert hidden.status_code == 404, hidden.text


def test_the_sums_follow_each_end_and_a_self_test_that_comes_after_it(cluster: Cluster) -> None:
    """The sums a round reads are kept as jobs end (``collection_tally.py``); a failed
    self-test that arrives after its job's end (a report the worker kept and resent)
    moves that job's episodes from counted to flagged. A recount of the whole history
    agrees with them at every step."""
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    r2 = cluster.robot("r2")
    create_ok(cluster, alice, "sums", target_episodes=40, episodes_per_job=2)

    def progress_and_recount() -> dict[str, Any]:
        with cluster.db.write() as session:
            collection = session.scalar(select(Collection).where(Collection.name == "sums"))
            assert collection is not None
            kept = Tally.of(collection)
            assert recount(session, collection) == kept
        found: dict[str, Any] = get(cluster, alice, "sums")["progress"]
        del found["eta_s"]  # moves with the clock
        return found

    first = dispatched(cluster)
    run_job(r1, first["r1"], completed=2, self_test_passed=True)
    assert r2.claim(first["r2"]).status_code == 200
    response = r2.report(first["r2"], JobStatus.HOST_ERROR, message="glitch", results=results(1, 2))
    assert response.status_code == 204, response.text
    p = progress_and_recount()
    assert (p["episodes"], p["jobs_counted"], p["episodes_host_error"]) == (2, 1, 1)

    _round(cluster)
    again = dispatched(cluster)
    run_job(r1, again["r1"], completed=2)  # no self-test yet: counted
    p = progress_and_recount()
    assert (p["episodes"], p["jobs_counted"], p["episodes_self_test_failed"]) == (4, 2, 0)
    late = r1.self_test(False, "joint 4 stuck", job_id=again["r1"])
    assert late.status_code == 204, late.text
    p = progress_and_recount()
    assert (p["episodes"], p["jobs_counted"], p["episodes_self_test_failed"]) == (2, 1, 2)
    # the same report again changes nothing
    assert r1.self_test(False, "joint 4 stuck", job_id=again["r1"]).status_code == 204
    assert progress_and_recount() == p
    uses = {j["job_id"]: j["use"] for j in get(cluster, alice, "sums")["jobs"]}
    assert uses[again["r1"]] == "self_test_failed" and uses[first["r2"]] == "host_error"


def test_status_says_which_jobs_it_shows_and_collect_jobs_lists_them_all(
    cluster: Cluster, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The CLI as a researcher runs it against a served app: ``collect status`` says it
    shows the newest 100 of 131 jobs and how to see the rest; ``collect jobs`` pages
    through all of them."""
    alice = cluster.user("alice")
    cluster.robot("r1")
    create_ok(cluster, alice, "long-run", target_episodes=100_000)
    _add_history(cluster, "long-run", 130)
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config.toml"))
    monkeypatch.setenv("COLUMNS", "200")
    with serve_in_thread(cluster.client.app) as base:
        env = {"TRIFINGER_URL": base, "TRIFINGER_TOKEN": alice.token}
        status = CliRunner().invoke(cli_app, ["collect", "status", "long-run"], env=env)
        assert status.exit_code == 0, status.output
        text = " ".join(status.output.split())
        assert "the newest 100 of its 131 jobs" in text, text
        assert "trifinger-submit collect jobs long-run" in text, text
        listed = CliRunner().invoke(cli_app, ["collect", "jobs", "long-run", "--json"], env=env)
    assert listed.exit_code == 0, listed.output
    ids = [job["job_id"] for job in json.loads(listed.stdout)]
    assert len(ids) == len(set(ids)) == 131 and ids == sorted(ids, reverse=True)
