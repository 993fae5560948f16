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

import math
import threading
import time
from collections.abc import Mapping
from typing import Any

import pytest
import server_fixtures as sf
from httpx import Response
from server_fixtures import API, Cluster, UserHandle, Worker
from sqlalchemy import text

from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Collection, Role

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
        uploaded = worker.upload(job_id, "episodes.hdf5", log)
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


def host_errors_until_the_end(
    cluster: Cluster, worker: Worker, job_id: int, completed: int
) -> None:
    """The job reports host errors until it ends (the last with ``completed`` episodes)."""
    for attempt in range(cluster.settings.max_host_errors):
        assert dispatched(cluster) == {worker.name: job_id}  # its own robot, every attempt
        assert worker.claim(job_id).status_code == 200
        response = worker.report(
            job_id,
            JobStatus.HOST_ERROR,
            message=f"glitch {attempt}",
            results=results(completed, completed + 1),
        )
        assert response.status_code == 204, response.text


# -- creating -----------------------------------------------------------------------------


def test_default_robots_are_those_in_service_with_the_tasks_episodes_per_job(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2", "r3", "r4"):
        cluster.robot(name)
    cluster.robot("r5", online=False)  # offline: in service, but given no job while away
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


def n_episodes_of(cluster: Cluster, user: UserHandle, job_id: int) -> int:
    return int(cluster.get_job(user, job_id)["n_episodes"])


@pytest.mark.parametrize(
    ("task", "hours", "episode_length", "episodes"),
    [
        ("push", 16.0, None, 3840),  # the paper's Push datasets: 16 h of 15 s episodes
        ("lift", 20.0, None, 2400),  # and Lift's: 20 h of 30 s episodes
        ("push", 0.001, 7, math.ceil(3.6 / 0.14)),  # 3.6 s of 0.14 s episodes: rounded up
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
    duplicate = create(cluster, bob, "named")  # names are global
    assert duplicate.status_code == 409 and "'named'" in detail(duplicate)

    # nothing was created by a refusal: alice has her one collection and its two jobs
    listed = cluster.client.get(f"{API}/collections", headers=alice.headers).json()
    assert [c["name"] for c in listed] == ["named"]
    assert cluster.client.get(f"{API}/collections", headers=bob.headers).json() == []
    with cluster.db.read() as session:
        assert session.scalar(text("SELECT count(*) FROM jobs")) == 2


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
