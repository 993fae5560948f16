"""Campaigns through the real HTTP API (``/api/v1/campaigns``, ``/api/v1/robot-sets``):
creating one on the robots in service, on named robots or on an operator's robot set;
its trials, one job per seed and robot, pinned to that robot through host errors and
out-of-service waits (a missing trial, never another robot); cancel and resume; who
may see it; and its trials sharing the queue fairly with other users' jobs.

The real app on SQLite and PostgreSQL, the real dispatcher (its Celery send recorded),
workers as the internal API sees them (``server_fixtures``); time is moved in the
database, never waited for.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Mapping
from datetime import timedelta
from typing import Any

import pytest
import server_fixtures as sf
from httpx import Response
from server_fixtures import API, Cluster, UserHandle, Worker
from sqlalchemy import text

from trifinger_cluster.policy_interface.protocol.benchmark_api import STANDARD_ROBOT_SET
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import (
    Base,
    Campaign,
    DatasetReference,
    Job,
    Robot,
    RobotSet,
    RobotState,
    Role,
)

#: an evaluation's wait for its robot in these tests (time is moved, not waited for)
WAIT_S = 60.0

# -- helpers (the leaderboard tests use them too) ---------------------------------------


def results(
    success: float,
    ret: float | None = None,
    n_episodes: int = 8,
    curve: list[float] | None = None,
) -> dict[str, Any]:
    """A trial's results summary as the worker reports it."""
    summary: dict[str, Any] = {
        "success": {"mean": success, "std": 0.0},
        "return": {"mean": 100.0 + 400.0 * success if ret is None else ret, "std": 0.0},
        "n_episodes": n_episodes,
    }
    if curve is not None:
        summary["curve_bin_steps"] = 10
        summary["momentary_success_curve"] = curve
    return summary


def seeds(n: int, repository: str = sf.REPOSITORY) -> list[dict[str, str]]:
    return [{"repository": repository, "ref": f"seed-{seed}"} for seed in range(n)]


def create(
    cluster: Cluster,
    user: UserHandle,
    name: str,
    n_seeds: int = 2,
    **body: Any,
) -> Response:
    payload: dict[str, Any] = {
        "name": name,
        "task": "push",
        "dataset": "real-expert",
        "algorithm": "CRR",
        "seeds": seeds(n_seeds),
        "clock": "fast",
        "episode_length": 10,
    }
    payload.update(body)
    return cluster.client.post(f"{API}/campaigns", json=payload, headers=user.headers)


def create_ok(
    cluster: Cluster, user: UserHandle, name: str, n_seeds: int = 2, **body: Any
) -> dict[str, Any]:
    response = create(cluster, user, name, n_seeds, **body)
    assert response.status_code == 202, response.text
    campaign: dict[str, Any] = response.json()
    return campaign


def get_campaign(cluster: Cluster, user: UserHandle, name: str) -> dict[str, Any]:
    response = cluster.client.get(f"{API}/campaigns/{name}", headers=user.headers)
    assert response.status_code == 200, response.text
    campaign: dict[str, Any] = response.json()
    return campaign


def action(cluster: Cluster, user: UserHandle, name: str, verb: str) -> Response:
    return cluster.client.post(f"{API}/campaigns/{name}/{verb}", headers=user.headers)


def trial_jobs(campaign: Mapping[str, Any]) -> dict[tuple[int, str], int]:
    """(seed, robot) -> the trial's current job."""
    return {(t["seed"], t["robot"]): t["job_id"] for t in campaign["trials"]}


def statuses(campaign: Mapping[str, Any]) -> dict[tuple[int, str], str]:
    return {(t["seed"], t["robot"]): t["status"] for t in campaign["trials"]}


def run_campaign(
    cluster: Cluster,
    owner: UserHandle,
    name: str,
    workers: Mapping[str, Worker],
    outcome: Mapping[tuple[int, str], dict[str, Any] | JobStatus],
) -> dict[str, Any]:
    """Dispatch and run every trial of the campaign to the end: a results summary makes
    it succeed, a ``JobStatus`` ends it so (failed with episode results none the less)."""
    jobs = {job: key for key, job in trial_jobs(get_campaign(cluster, owner, name)).items()}
    for _ in range(4 * len(jobs) + 4):
        sent = cluster.dispatch()
        if not sent:
            break
        for assignment in sent:
            key = jobs[assignment.job_id]
            assert key[1] == assignment.robot_name, "a trial ran on another robot"
            wanted = outcome[key]
            if isinstance(wanted, JobStatus):
                workers[key[1]].run_to(
                    assignment.job_id, wanted, message="policy crashed", results=results(0.0)
                )
            else:
                workers[key[1]].run_to(assignment.job_id, results=wanted)
    return get_campaign(cluster, owner, name)


def operator_robot_action(cluster: Cluster, operator: UserHandle, robot: str, verb: str) -> None:
    response = cluster.client.post(f"{API}/robots/{robot}/{verb}", headers=operator.headers)
    assert response.status_code == 200, response.text


def define_robot_set(cluster: Cluster, user: UserHandle, name: str, robots: list[str]) -> Response:
    return cluster.client.put(
        f"{API}/robot-sets/{name}",
        json={"robots": robots, "description": "not used for data collection"},
        headers=user.headers,
    )


def age_wait(cluster: Cluster, job_id: int, seconds: float) -> None:
    """Move the job's (re)queueing and its robot's last change of state into the past."""
    with cluster.db.write() as session:
        job = session.get(Job, job_id)
        assert job is not None and job.requested_robot_id is not None
        robot = session.get(Robot, job.requested_robot_id)
        assert robot is not None and job.queued_at is not None
        job.queued_at -= timedelta(seconds=seconds)
        robot.state_changed_at -= timedelta(seconds=seconds)


def detail(response: Response) -> str:
    return str(response.json()["detail"])


# -- creating ---------------------------------------------------------------------------


def test_default_robots_are_those_in_service(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2", "r3", "r4"):
        cluster.robot(name)
    cluster.robot("r5", online=False)  # offline: in service, its trials wait for it
    operator_robot_action(cluster, olga, "r3", "drain")
    operator_robot_action(cluster, olga, "r4", "deactivate")

    campaign = create_ok(cluster, alice, "crr-push", n_seeds=2)
    assert campaign["robots"] == ["r1", "r2", "r5"]
    assert campaign["robot_set"] == STANDARD_ROBOT_SET
    assert campaign["state"] == "running" and campaign["owner"] == "alice"
    assert (campaign["task"], campaign["dataset"], campaign["algorithm"]) == (
        "push",
        "real-expert",
        "CRR",
    )
    assert [(s["seed"], s["ref"], s["commit"]) for s in campaign["seeds"]] == [
        (0, "seed-0", None),
        (1, "seed-1", None),
    ]
    assert len({s["evaluation_id"] for s in campaign["seeds"]}) == 2
    assert campaign["n_episodes"] == 8  # push's protocol: 8 goals per robot
    jobs = trial_jobs(campaign)
    assert sorted(jobs) == [(s, r) for s in (0, 1) for r in ("r1", "r2", "r5")]
    assert len(set(jobs.values())) == 6
    for (seed, robot), job_id in jobs.items():
        job = cluster.get_job(alice, job_id)
        assert job["requested_robot"] == robot
        assert job["ref"] == f"seed-{seed}"
        assert job["state"] == "queued"
    progress = campaign["progress"]
    assert progress == {
        "n_trials": 6,
        "succeeded": 0,
        "running": 0,
        "queued": 4,
        "waiting": 2,
        "failed": 0,
        "missing": 0,
        "cancelled": 0,
        "host_error": 0,
    }
    assert "waiting for r5" in campaign["waiting_reason"]

    listed = cluster.client.get(f"{API}/campaigns", headers=alice.headers)
    assert listed.status_code == 200, listed.text
    assert [(c["name"], c["progress"]["n_trials"]) for c in listed.json()] == [("crr-push", 6)]
    assert "trials" not in listed.json()[0]


def test_explicit_robots_and_their_refusals(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    for name in ("r1", "r2", "r3"):
        cluster.robot(name)
    campaign = create_ok(cluster, alice, "named", n_seeds=1, robots=["r3", "r1"])
    assert campaign["robots"] == ["r1", "r3"]
    assert campaign["robot_set"] == STANDARD_ROBOT_SET
    assert sorted(trial_jobs(campaign)) == [(0, "r1"), (0, "r3")]
    drill = create_ok(cluster, alice, "drill", n_seeds=1, robots=["r2"], n_episodes=2)
    assert drill["n_episodes"] == 2
    (drill_job,) = trial_jobs(drill).values()
    assert cluster.get_job(alice, drill_job)["n_episodes"] == 2

    unknown = create(cluster, alice, "unknown", robots=["r1", "r9"])
    assert unknown.status_code == 422 and "'r9'" in detail(unknown)
    assert "r1" not in detail(unknown).replace("GET", "")  # names only the unknown one
    twice = create(cluster, alice, "twice", robots=["r1", "r1"])
    assert twice.status_code == 422 and "twice" in detail(twice)
    both = create(cluster, alice, "both", robots=["r1"], robot_set="holdout")
    assert both.status_code == 422
    assert detail(both) == "give either robots or robot_set, not both"
    no_set = create(cluster, alice, "no-set", robot_set="holdout")
    assert no_set.status_code == 422 and "'holdout'" in detail(no_set)
    assert "none" in detail(no_set)  # no set is defined yet
    # nothing was created by a refusal
    names = [
        c["name"] for c in cluster.client.get(f"{API}/campaigns", headers=alice.headers).json()
    ]
    assert names == ["drill", "named"]


def test_named_robot_set_is_an_operators_and_runs_exactly_its_robots(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2", "r3"):
        cluster.robot(name)
    refused = define_robot_set(cluster, alice, "holdout", ["r3"])
    assert refused.status_code == 403, refused.text
    unknown = define_robot_set(cluster, olga, "holdout", ["r3", "r7"])
    assert unknown.status_code == 422 and "'r7'" in detail(unknown)
    reserved = define_robot_set(cluster, olga, STANDARD_ROBOT_SET, ["r3"])
    assert reserved.status_code == 422
    defined = define_robot_set(cluster, olga, "holdout", ["r3", "r2"])
    assert defined.status_code == 200, defined.text
    assert defined.json()["robots"] == ["r2", "r3"]
    # redefined: the set is what the operator said last
    defined = define_robot_set(cluster, olga, "holdout", ["r3"])
    assert defined.json() == {
        "name": "holdout",
        "robots": ["r3"],
        "description": "not used for data collection",
    }
    listed = cluster.client.get(f"{API}/robot-sets", headers=alice.headers)
    assert [s["name"] for s in listed.json()] == ["holdout"]
    one = cluster.client.get(f"{API}/robot-sets/holdout", headers=alice.headers)
    assert one.status_code == 200 and one.json()["robots"] == ["r3"]
    assert cluster.client.get(f"{API}/robot-sets/nope", headers=alice.headers).status_code == 404

    campaign = create_ok(cluster, alice, "crr-holdout", n_seeds=2, robot_set="holdout")
    assert campaign["robot_set"] == "holdout" and campaign["robots"] == ["r3"]
    assert sorted(trial_jobs(campaign)) == [(0, "r3"), (1, "r3")]
    other_set = create(cluster, alice, "other", robot_set="hold-out")
    assert other_set.status_code == 422 and "holdout" in detail(other_set)


def test_a_kinematic_robot_is_no_campaigns(cluster: Cluster) -> None:
    """A kinematic robot has no physics and no self-test: its results say nothing about a
    policy, so a campaign never takes it, by default or by name."""
    alice = cluster.user("alice")
    cluster.robot("kin-1", backend="kinematic")
    alone = create(cluster, alice, "on-kinematic")
    assert alone.status_code == 422
    assert "but for kinematic ones" in detail(alone)
    cluster.robot("r1")
    default = create_ok(cluster, alice, "by-default", n_seeds=1)
    assert default["robots"] == ["r1"]
    named = create(cluster, alice, "named", n_seeds=1, robots=["r1", "kin-1"])
    assert named.status_code == 422
    assert "'kin-1' runs the kinematic backend" in detail(named) and "'r1'" not in detail(named)


def test_names_repositories_and_quota(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    with_no_robot = create(cluster, alice, "early")
    assert with_no_robot.status_code == 422 and "no robot is in service" in detail(with_no_robot)
    cluster.robot("r1")
    create_ok(cluster, alice, "crr-push", n_seeds=1)
    # names are global: the refusal says a name is taken, and nothing of whose or what
    duplicate = create(cluster, bob, "crr-push", n_seeds=1)
    assert duplicate.status_code == 409 and "'crr-push'" in detail(duplicate)
    assert "alice" not in duplicate.text
    hidden = cluster.client.get(f"{API}/campaigns/crr-push", headers=bob.headers)
    assert hidden.status_code == 404 and "alice" not in hidden.text

    for bad in ("-leading-dash", "has space", "x" * 65, "", "semi;colon", "ümlaut"):
        response = create(cluster, bob, bad, n_seeds=1)
        assert response.status_code == 422, (bad, response.text)
    for field in ("dataset", "algorithm"):
        response = create(cluster, bob, "fine-name", n_seeds=1, **{field: "a/b"})
        assert response.status_code == 422, (field, response.text)
    assert create(cluster, bob, "zero-seeds", n_seeds=0).status_code == 422
    assert create(cluster, bob, "bad-task", task="stack").status_code == 422
    assert create(cluster, bob, "extra", n_seeds=1, colour="red").status_code == 422

    bad_seeds = [
        {"repository": sf.REPOSITORY, "ref": "v1"},
        {"repository": "https://evil.example.org/policy", "ref": "v1"},
    ]
    bad_repository = create(cluster, bob, "bad-repo", seeds=bad_seeds)
    assert bad_repository.status_code == 422, bad_repository.text
    assert detail(bad_repository).startswith("seed 1: ")
    listed = cluster.client.get(f"{API}/campaigns", headers=bob.headers).json()
    assert listed == []  # nothing half-created

    # the quota is the user's queue: full, no campaign; a campaign may queue past it
    for _ in range(cluster.settings.max_queued_jobs_per_user):
        cluster.submit_ok(bob)
    over = create(cluster, bob, "over-quota", n_seeds=1)
    assert over.status_code == 429, over.text
    carol = cluster.user("carol")
    cluster.robot("r2")
    big = create_ok(cluster, carol, "big", n_seeds=3)
    assert big["progress"]["n_trials"] == 6 > cluster.settings.max_queued_jobs_per_user
    assert create(cluster, carol, "big-2", n_seeds=1).status_code == 429


# -- trials -----------------------------------------------------------------------------


def test_a_host_error_reruns_the_trial_on_its_own_robot(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=1)
    jobs = trial_jobs(campaign)
    workers["r3"] = cluster.robot("r3")  # idle and not the campaign's: never given a trial
    sent = {a.robot_name: a.job_id for a in cluster.dispatch()}
    assert sent == {"r1": jobs[(0, "r1")], "r2": jobs[(0, "r2")]}
    workers["r1"].run_to(sent["r1"], results=results(1.0))
    r2_job = sent["r2"]
    assert workers["r2"].claim(r2_job).status_code == 200
    assert workers["r2"].report(r2_job, JobStatus.RUNNING).status_code == 204
    running = get_campaign(cluster, alice, "crr-push")
    assert statuses(running) == {(0, "r1"): "succeeded", (0, "r2"): "running"}
    assert running["progress"]["running"] == 1 and running["progress"]["succeeded"] == 1
    assert running["seeds"][0]["commit"] is None  # the worker reported none

    response = workers["r2"].report(r2_job, JobStatus.HOST_ERROR, message="camera lost")
    assert response.status_code == 204, response.text
    again = get_campaign(cluster, alice, "crr-push")
    assert again["state"] == "running"
    assert trial_jobs(again)[(0, "r2")] == r2_job  # the same job, its next attempt
    assert statuses(again)[(0, "r2")] == "queued"
    job = cluster.get_job(alice, r2_job)
    assert job["requested_robot"] == "r2" and job["attempt"] == 2

    # r1 and r3 are idle, r2 is busy a moment with another user's job: the trial waits
    bob = cluster.user("bob")
    bobs = cluster.submit_ok(bob, robot="r2")
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(bobs, "r2")]
    workers["r2"].run_to(bobs, results=results(0.0))
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(r2_job, "r2")]
    workers["r2"].run_to(r2_job, results=results(0.5), commit="c0ffee" * 6 + "c0ff")

    finished = get_campaign(cluster, alice, "crr-push")
    assert finished["state"] == "finished"
    assert statuses(finished) == {(0, "r1"): "succeeded", (0, "r2"): "succeeded"}
    trials = {t["robot"]: t for t in finished["trials"]}
    assert trials["r2"]["success"] == 0.5 and trials["r2"]["n_episodes"] == 8
    assert trials["r2"]["return"] == 300.0
    assert finished["progress"]["succeeded"] == 2
    assert finished["seeds"][0]["commit"] == "c0ffee" * 6 + "c0ff"  # the seed's job ran it


def host_errors_until_the_end(cluster: Cluster, robot: Worker) -> int:
    """The one trial's job reports a host error on ``robot`` until it ends; its id."""
    job_ids: set[int] = set()
    for attempt in range(cluster.settings.max_host_errors):
        (assignment,) = cluster.dispatch()
        assert assignment.robot_name == robot.name
        assert robot.claim(assignment.job_id).status_code == 200
        response = robot.report(
            assignment.job_id, JobStatus.HOST_ERROR, message=f"glitch {attempt}"
        )
        assert response.status_code == 204, response.text
        job_ids.add(assignment.job_id)
    (job_id,) = job_ids
    return job_id


def test_host_errors_end_the_trial_after_the_last_retry(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    cluster.robot("r2")  # idle all along: never given the trial
    create_ok(cluster, alice, "flaky", n_seeds=1, robots=["r1"])
    job_id = host_errors_until_the_end(cluster, r1)
    finished = get_campaign(cluster, alice, "flaky")
    assert finished["state"] == "finished"
    (trial,) = finished["trials"]
    assert trial["job_id"] == job_id and trial["robot"] == "r1"
    assert trial["reason"] == f"{cluster.settings.max_host_errors} host errors, the last: glitch 1"
    assert cluster.get_job(alice, job_id)["attempt"] == cluster.settings.max_host_errors
    assert cluster.dispatch() == []


def test_a_trial_ended_by_host_errors_is_not_the_policys_failure(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    create_ok(cluster, alice, "flaky", n_seeds=1, robots=["r1"])
    old_job = host_errors_until_the_end(cluster, r1)
    (row,) = cluster.client.get(
        f"{API}/leaderboards/push/real-expert", headers=alice.headers
    ).json()["rows"]
    assert row["n_failed"] == 0
    resumed = action(cluster, alice, "flaky", "resume")
    assert resumed.status_code == 200, resumed.text
    (trial,) = resumed.json()["trials"]
    assert trial["job_id"] != old_job and trial["status"] == "queued"
    assert cluster.get_job(alice, trial["job_id"])["requested_robot"] == "r1"


def test_a_robot_out_of_service_too_long_makes_its_trial_missing(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(evaluation_robot_wait_s=WAIT_S)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=1)
    jobs = trial_jobs(campaign)
    operator_robot_action(cluster, olga, "r2", "drain")
    workers["r3"] = cluster.robot("r3")  # idle, in service, not the campaign's

    waiting = get_campaign(cluster, alice, "crr-push")
    assert statuses(waiting)[(0, "r2")] == "waiting"
    assert waiting["progress"]["waiting"] == 1 and waiting["progress"]["queued"] == 1
    assert waiting["waiting_reason"].startswith("waiting for r2, out of service (draining")
    (trial,) = [t for t in waiting["trials"] if t["robot"] == "r2"]
    assert trial["reason"] == waiting["waiting_reason"]

    sent = {a.robot_name: a.job_id for a in cluster.dispatch()}
    assert sent == {"r1": jobs[(0, "r1")]}  # r3 is idle, and is not given r2's trial
    workers["r1"].run_to(sent["r1"], results=results(1.0))
    age_wait(cluster, jobs[(0, "r2")], WAIT_S / 2)
    assert cluster.dispatch() == []
    assert statuses(get_campaign(cluster, alice, "crr-push"))[(0, "r2")] == "waiting"

    age_wait(cluster, jobs[(0, "r2")], WAIT_S)
    assert cluster.dispatch() == []  # given up, not substituted
    finished = get_campaign(cluster, alice, "crr-push")
    assert finished["state"] == "finished" and finished["waiting_reason"] is None
    assert statuses(finished) == {(0, "r1"): "succeeded", (0, "r2"): "missing"}
    (trial,) = [t for t in finished["trials"] if t["robot"] == "r2"]
    assert "r2 stayed out of service" in trial["reason"]
    assert finished["progress"]["missing"] == 1
    assert cluster.job_row(jobs[(0, "r2")]).robot_id is None  # it never ran anywhere

    # resume: a new job on r2, which waits for it again; back in service, it runs there
    resumed = action(cluster, alice, "crr-push", "resume")
    assert resumed.status_code == 200, resumed.text
    new_job = trial_jobs(resumed.json())[(0, "r2")]
    assert new_job != jobs[(0, "r2")]
    assert trial_jobs(resumed.json())[(0, "r1")] == jobs[(0, "r1")]
    assert cluster.get_job(alice, new_job)["requested_robot"] == "r2"
    assert cluster.get_job(alice, jobs[(0, "r2")])["state"] == "cancelled"  # kept
    assert statuses(resumed.json())[(0, "r2")] == "waiting"
    assert resumed.json()["state"] == "running"
    assert cluster.dispatch() == []
    operator_robot_action(cluster, olga, "r2", "resume")
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(new_job, "r2")]
    workers["r2"].run_to(new_job, results=results(0.25))
    done = get_campaign(cluster, alice, "crr-push")
    assert done["state"] == "finished"
    assert statuses(done) == {(0, "r1"): "succeeded", (0, "r2"): "succeeded"}


def test_progress_from_queued_to_finished(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=3)
    assert campaign["progress"]["queued"] == 6 and campaign["state"] == "running"
    outcome: dict[tuple[int, str], dict[str, Any] | JobStatus] = {
        key: results(0.5) for key in trial_jobs(campaign)
    }
    outcome[(1, "r2")] = JobStatus.FAILED
    finished = run_campaign(cluster, alice, "crr-push", workers, outcome)
    assert finished["state"] == "finished"
    assert finished["progress"] == {
        "n_trials": 6,
        "succeeded": 5,
        "running": 0,
        "queued": 0,
        "waiting": 0,
        "failed": 1,
        "missing": 0,
        "cancelled": 0,
        "host_error": 0,
    }
    failed = [t for t in finished["trials"] if t["status"] == "failed"]
    assert [(t["seed"], t["robot"], t["reason"]) for t in failed] == [(1, "r2", "policy crashed")]
    assert failed[0]["success"] is None and failed[0]["n_episodes"] == 0
    # finished campaigns refuse a resume with nothing to run again
    assert action(cluster, alice, "crr-push", "resume").status_code == 409


# -- cancel and resume ------------------------------------------------------------------


def test_cancel_keeps_results_and_resume_reruns_what_never_started(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=2)
    jobs = trial_jobs(campaign)
    sent = {a.robot_name: a.job_id for a in cluster.dispatch()}
    assert sent == {"r1": jobs[(0, "r1")], "r2": jobs[(0, "r2")]}
    workers["r1"].run_to(sent["r1"], results=results(0.75))
    assert workers["r2"].claim(sent["r2"]).status_code == 200
    assert workers["r2"].report(sent["r2"], JobStatus.RUNNING).status_code == 204
    # seed 1 on r1 is dispatched, not claimed yet: cancelling gives r1 back
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(jobs[(1, "r1")], "r1")]

    cancelled = action(cluster, alice, "crr-push", "cancel")
    assert cancelled.status_code == 200, cancelled.text
    body = cancelled.json()
    assert body["state"] == "cancelled" and body["cancelled_at"] is not None
    assert statuses(body) == {
        (0, "r1"): "succeeded",
        (0, "r2"): "running",
        (1, "r1"): "cancelled",
        (1, "r2"): "cancelled",
    }
    assert cluster.job_row(jobs[(0, "r2")]).cancel_requested
    assert workers["r2"].heartbeat()["cancel_requested"] is True
    assert cluster.robot_row(workers["r1"].id).state is RobotState.IDLE
    assert workers["r1"].claim(jobs[(1, "r1")]).status_code == 409
    twice = action(cluster, alice, "crr-push", "cancel")
    assert twice.status_code == 409 and "cancelled already" in detail(twice)

    # the worker stops the running trial and reports it cancelled
    assert workers["r2"].report(jobs[(0, "r2")], JobStatus.CANCELLED).status_code == 204
    ended = get_campaign(cluster, alice, "crr-push")
    assert ended["state"] == "cancelled"
    assert ended["progress"]["cancelled"] == 3 and ended["progress"]["succeeded"] == 1
    kept = {(t["seed"], t["robot"]): t for t in ended["trials"]}[(0, "r1")]
    assert (kept["success"], kept["job_id"]) == (0.75, jobs[(0, "r1")])
    assert cluster.dispatch() == []

    # the trials that never started run again; seed 0 on r2 had started: its run is the
    # trial's result, and no new run replaces it
    resumed = action(cluster, alice, "crr-push", "resume")
    assert resumed.status_code == 200, resumed.text
    body = resumed.json()
    assert body["state"] == "running" and body["cancelled_at"] is None
    new_jobs = trial_jobs(body)
    assert new_jobs[(0, "r1")] == jobs[(0, "r1")]
    assert new_jobs[(0, "r2")] == jobs[(0, "r2")]
    for key in ((1, "r1"), (1, "r2")):
        assert new_jobs[key] not in jobs.values()
        job = cluster.get_job(alice, new_jobs[key])
        assert (job["requested_robot"], job["ref"]) == (key[1], f"seed-{key[0]}")
        assert cluster.get_job(alice, jobs[key])["state"] == "cancelled"  # history kept
    assert body["progress"]["queued"] == 2 and body["progress"]["cancelled"] == 1
    nothing = action(cluster, alice, "crr-push", "resume")
    assert nothing.status_code == 409, nothing.text
    assert "a run that started is its trial's result" in detail(nothing)

    outcome: dict[tuple[int, str], dict[str, Any] | JobStatus] = {
        key: results(0.5) for key in new_jobs
    }
    finished = run_campaign(cluster, alice, "crr-push", workers, outcome)
    assert finished["state"] == "finished" and finished["progress"]["succeeded"] == 3
    (row,) = cluster.client.get(
        f"{API}/leaderboards/push/real-expert", headers=alice.headers
    ).json()["rows"]
    # the cancelled run counts beside, as failed: not as a zero, and not hidden
    assert (row["n_counted"], row["n_failed"], row["n_missing"]) == (3, 1, 0)


def test_a_trial_seen_and_cancelled_cannot_be_rerolled(cluster: Cluster) -> None:
    """The owner sees a trial's first episodes, cancels its job and resumes: the trial
    keeps that run, and the leaderboard says it failed. Before, resume gave it a fresh
    job, the board counted only the newest, and the discarded run left no trace."""
    alice = cluster.user("alice")
    r1 = cluster.robot("r1")
    campaign = create_ok(cluster, alice, "picky", n_seeds=1, robots=["r1"])
    (job_id,) = trial_jobs(campaign).values()
    assert [a.job_id for a in cluster.dispatch()] == [job_id]
    assert r1.claim(job_id).status_code == 200
    assert r1.report(job_id, JobStatus.RUNNING).status_code == 204
    stopped = cluster.cancel(alice, job_id)
    assert stopped.status_code == 200, stopped.text
    assert r1.report(job_id, JobStatus.CANCELLED).status_code == 204

    refused = action(cluster, alice, "picky", "resume")
    assert refused.status_code == 409, refused.text
    assert "a run that started is its trial's result" in detail(refused)
    (trial,) = get_campaign(cluster, alice, "picky")["trials"]
    assert (trial["job_id"], trial["status"]) == (job_id, "cancelled")
    (row,) = cluster.client.get(
        f"{API}/leaderboards/push/real-expert", headers=alice.headers
    ).json()["rows"]
    assert (row["n_counted"], row["n_failed"]) == (0, 1)


def test_only_the_owner_and_admins_see_and_control_a_campaign(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    ada = cluster.user("ada", Role.ADMIN)
    olga = cluster.user("olga", Role.OPERATOR)
    cluster.robot("r1")
    create_ok(cluster, alice, "alices", n_seeds=1)
    for verb in ("cancel", "resume"):
        refused = action(cluster, bob, "alices", verb)
        assert refused.status_code == 404, (verb, refused.text)
    hidden = cluster.client.get(f"{API}/campaigns/alices", headers=bob.headers)
    assert hidden.status_code == 404
    assert detail(hidden) == "campaign 'alices' not found"  # as if it did not exist
    assert cluster.client.get(f"{API}/campaigns", headers=bob.headers).json() == []
    assert get_campaign(cluster, alice, "alices")["state"] == "running"  # bob changed nothing

    assert get_campaign(cluster, olga, "alices")["owner"] == "alice"
    listed = cluster.client.get(f"{API}/campaigns", headers=ada.headers).json()
    assert [c["name"] for c in listed] == ["alices"]
    cancelled = action(cluster, ada, "alices", "cancel")
    assert cancelled.status_code == 200, cancelled.text
    assert cancelled.json()["state"] == "cancelled"
    resumed = action(cluster, ada, "alices", "resume")
    assert resumed.status_code == 200, resumed.text
    (trial,) = resumed.json()["trials"]
    assert cluster.get_job(alice, trial["job_id"])["user"] == "alice"  # still alice's
    unauthenticated = cluster.client.get(f"{API}/campaigns/alices")
    assert unauthenticated.status_code == 401


# -- fair share -------------------------------------------------------------------------


def test_campaign_trials_share_the_queue_fairly(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    bob = cluster.user("bob")
    workers = {name: cluster.robot(name) for name in ("r1", "r2")}
    campaign = create_ok(cluster, alice, "big", n_seeds=4)
    jobs = trial_jobs(campaign)
    sent = {a.robot_name: a.job_id for a in cluster.dispatch()}
    assert sent == {"r1": jobs[(0, "r1")], "r2": jobs[(0, "r2")]}
    # bob submits after alice's six remaining trials, and his job is next
    bobs = cluster.submit_ok(bob)
    assert cluster.get_job(bob, bobs)["queue_position"] == 1
    workers["r1"].run_to(sent["r1"], results=results(1.0))
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(bobs, "r1")]
    # then alice again, trial by trial in her order, each on its own robot
    workers["r2"].run_to(sent["r2"], results=results(1.0))
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(jobs[(1, "r2")], "r2")]
    # bob's second job, submitted now, goes before alice's next once r1 frees
    bobs_second = cluster.submit_ok(bob)
    workers["r1"].run_to(bobs, results=results(0.0))
    workers["r2"].run_to(jobs[(1, "r2")], results=results(1.0))
    both = {a.job_id: a.robot_name for a in cluster.dispatch()}
    assert len(both) == 2 and bobs_second in both
    (alices,) = set(both) - {bobs_second}
    assert alices in (jobs[(1, "r1")], jobs[(2, "r2")])  # her oldest on the robot left
    assert {job: key for key, job in jobs.items()}[alices][1] == both[alices]
    progress = get_campaign(cluster, alice, "big")["progress"]
    assert (progress["succeeded"], progress["queued"]) == (3, 5)


def test_a_robot_set_redefined_later_does_not_move_a_campaign(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2"):
        cluster.robot(name)
    assert define_robot_set(cluster, olga, "holdout", ["r2"]).status_code == 200
    create_ok(cluster, alice, "crr-holdout", n_seeds=1, robot_set="holdout")
    assert define_robot_set(cluster, olga, "holdout", ["r1"]).status_code == 200
    campaign = get_campaign(cluster, alice, "crr-holdout")
    assert campaign["robots"] == ["r2"] and sorted(trial_jobs(campaign)) == [(0, "r2")]
    assert [a.robot_name for a in cluster.dispatch()] == ["r2"]


# -- races and corners ----------------------------------------------------------------


def test_a_bad_ref_names_its_seed(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    bad_seeds = [
        {"repository": sf.REPOSITORY, "ref": "v1"},
        {"repository": sf.REPOSITORY, "ref": "-upload-pack=evil"},
    ]
    response = create(cluster, alice, "bad-ref", seeds=bad_seeds)
    assert response.status_code == 422, response.text
    assert cluster.client.get(f"{API}/campaigns", headers=alice.headers).json() == []
    assert detail(response).startswith("seed 1: ")


def test_resume_while_a_trial_is_still_stopping_keeps_its_run(cluster: Cluster) -> None:
    """The owner cancels the campaign and resumes it before the worker's next heartbeat:
    the trial that was running had started, so its run stays the trial's (it is not run
    again), and the resume only lifts the campaign's cancel."""
    alice = cluster.user("alice")
    workers = {"r1": cluster.robot("r1")}
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=1, robots=["r1"])
    (job_id,) = trial_jobs(campaign).values()
    assert [a.job_id for a in cluster.dispatch()] == [job_id]
    assert workers["r1"].claim(job_id).status_code == 200
    assert workers["r1"].report(job_id, JobStatus.RUNNING).status_code == 204
    assert action(cluster, alice, "crr-push", "cancel").status_code == 200
    resumed = action(cluster, alice, "crr-push", "resume")
    assert resumed.status_code == 200, resumed.text
    assert trial_jobs(resumed.json()) == {(0, "r1"): job_id}
    # the worker does what its heartbeat says
    assert workers["r1"].heartbeat()["cancel_requested"] is True
    assert workers["r1"].report(job_id, JobStatus.CANCELLED).status_code == 204
    assert cluster.dispatch() == []
    finished = get_campaign(cluster, alice, "crr-push")
    assert finished["state"] == "finished"
    assert statuses(finished) == {(0, "r1"): "cancelled"}


def test_trials_waiting_for_their_robots_do_not_hold_up_the_owners_other_trials(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=100)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    for name in ("r1", "r2", "r3", "r4"):
        cluster.robot(name)
    # 17 seeds on three robots that are out of service: 51 trials wait (an hour each)
    create_ok(cluster, alice, "waits", n_seeds=17, robots=["r1", "r2", "r3"])
    for name in ("r1", "r2", "r3"):
        operator_robot_action(cluster, olga, name, "drain")
    later = create_ok(cluster, alice, "holdout-run", n_seeds=1, robots=["r4"])
    (job_id,) = trial_jobs(later).values()
    assert [(a.job_id, a.robot_name) for a in cluster.dispatch()] == [(job_id, "r4")]


def second_while_first_uncommitted(
    cluster: Cluster, first: Base, second: Callable[[], Response]
) -> list[object]:
    """``second`` (an HTTP request) while another transaction has inserted ``first`` and
    not yet committed; returns what the request ended in: its status or the server's
    error. Waits until the request's transaction waits on the first's row lock."""
    outcome: list[object] = []

    def run_second() -> None:
        try:
            outcome.append(second().status_code)
        except Exception as error:  # the test client raises the server's error
            outcome.append(repr(error))

    thread = threading.Thread(target=run_second)
    with cluster.db.write() as session:  # committed when the block ends
        session.add(first)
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
    return outcome


def only_on_postgresql(cluster: Cluster) -> None:
    if cluster.db.engine.dialect.name != "postgresql":
        pytest.skip("SQLite's write lock makes the second wait for the first's commit")


def test_two_creations_of_one_name_at_once_refuse_the_second(cluster: Cluster) -> None:
    only_on_postgresql(cluster)
    alice = cluster.user("alice")
    cluster.robot("r1")
    first = Campaign(
        name="same",
        user_id=alice.id,
        task="push",
        dataset="real-expert",
        algorithm="CRR",
        robot_set=STANDARD_ROBOT_SET,
        robots=["r1"],
        n_episodes=8,
        episode_length=None,
        clock="fast",
    )
    outcome = second_while_first_uncommitted(
        cluster, first, lambda: create(cluster, alice, "same", n_seeds=1)
    )
    assert outcome == [409]


def test_two_definitions_of_a_new_robot_set_at_once_both_succeed(cluster: Cluster) -> None:
    only_on_postgresql(cluster)
    olga = cluster.user("olga", Role.OPERATOR)
    cluster.robot("r1")
    first = RobotSet(name="holdout", robots=["r1"], description="the first")
    outcome = second_while_first_uncommitted(
        cluster, first, lambda: define_robot_set(cluster, olga, "holdout", ["r1"])
    )
    assert outcome == [200]
    defined = cluster.client.get(f"{API}/robot-sets/holdout", headers=olga.headers).json()
    assert defined["description"] == "not used for data collection"  # the later one


def test_two_first_references_of_a_dataset_at_once_both_succeed(cluster: Cluster) -> None:
    only_on_postgresql(cluster)
    olga = cluster.user("olga", Role.OPERATOR)
    first = DatasetReference(
        task="push", dataset="real-expert", values={"success": 0.5}, source="operator: olga"
    )
    outcome = second_while_first_uncommitted(
        cluster,
        first,
        lambda: cluster.client.put(
            f"{API}/datasets/push/real-expert/reference",
            json={"success": 0.9},
            headers=olga.headers,
        ),
    )
    assert outcome == [200]
    stored = cluster.client.get(
        f"{API}/datasets/push/real-expert/reference", headers=olga.headers
    ).json()
    assert stored["values"] == {"success": 0.9}  # the later one


def test_claiming_ahead_never_takes_another_robots_trial(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    cluster.robot("r2")
    campaign = create_ok(cluster, alice, "crr-push", n_seeds=2)
    jobs = trial_jobs(campaign)
    operator_robot_action(cluster, olga, "r2", "drain")  # r2's trials wait for it
    assert [a.job_id for a in cluster.dispatch()] == [jobs[(0, "r1")]]
    assert r1.claim(jobs[(0, "r1")]).status_code == 200
    assert r1.report(jobs[(0, "r1")], JobStatus.RUNNING).status_code == 204

    def claim_next() -> Any:
        response = r1._post("/robots/r1/claim-next")
        assert response.status_code == 200, response.text
        return response.json()["job"]

    following = claim_next()
    assert following is not None and following["id"] == jobs[(1, "r1")]
    r1.finish(jobs[(0, "r1")], results=results(1.0))
    assert r1.report(jobs[(1, "r1")], JobStatus.RUNNING).status_code == 204
    assert claim_next() is None  # only r2's trials are left
    r1.finish(jobs[(1, "r1")], results=results(1.0))
    assert cluster.dispatch() == []
    assert statuses(get_campaign(cluster, alice, "crr-push")) == {
        (0, "r1"): "succeeded",
        (1, "r1"): "succeeded",
        (0, "r2"): "waiting",
        (1, "r2"): "waiting",
    }
