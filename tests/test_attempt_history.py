"""A job retried after a host error: each attempt's history with its number (API, event
stream, ``trifinger-submit status`` and ``watch``), the job's error is the current
attempt's only, and the dashboard lists it under "Recent failures" only if it ended
failed.

The real app on SQLite and PostgreSQL, the real dispatcher, workers as the internal API
sees them (``server_fixtures``); the CLI against a live cluster (``live_cluster``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import httpx
from live_cluster import Cluster as LiveCluster
from live_cluster import RedisServer, make_policy_repo, start_cluster, wait_for
from server_fixtures import API, Cluster, UserHandle, Worker
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.models import Role

SELF_TEST_FAILED = "self-test failed: joint 4 stuck"


def first_attempt_fails_its_self_test(worker: Worker, job_id: int) -> None:
    assert worker.claim(job_id).status_code == 200
    assert worker.report(job_id, JobStatus.RUNNING).status_code == 204
    assert worker.self_test(False, SELF_TEST_FAILED, job_id=job_id).status_code == 204
    assert worker.report(job_id, JobStatus.HOST_ERROR, message=SELF_TEST_FAILED).status_code == 204


def state_events(
    cluster: Cluster, user: UserHandle, job_id: int, after: int = 0
) -> list[dict[str, Any]]:
    """The state events of the (finished) job's event stream, as the API sends them."""
    response = cluster.client.get(
        f"{API}/jobs/{job_id}/events", params={"after": after}, headers=user.headers
    )
    assert response.status_code == 200, response.text
    events = []
    for line in response.text.splitlines():
        if line.startswith("data: "):
            event = json.loads(line.removeprefix("data: "))
            if event.get("kind") == "state":
                events.append(event)
    return events


def test_success_on_the_second_attempt_keeps_the_first_error_in_its_attempt(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1, r2 = cluster.robot("r1"), cluster.robot("r2")
    retried = cluster.submit_ok(alice)
    failed = cluster.submit_ok(alice)
    sent = {a.job_id: a.robot_name for a in cluster.dispatch()}
    workers = {"r1": r1, "r2": r2}
    first = workers[sent[retried]]
    first_attempt_fails_its_self_test(first, retried)
    workers[sent[failed]].run_to(failed, JobStatus.FAILED, message="episode 0: bad action")

    # while the second attempt runs, the first one's error is not the job's
    second = r2 if first is r1 else r1
    assert cluster.dispatch()[0].job_id == retried
    assert second.claim(retried).status_code == 200
    running = cluster.get_job(alice, retried)
    assert running["state"] == "preparing" and running["attempt"] == 2
    assert running["error"] is None
    second.finish(retried)

    job = cluster.get_job(alice, retried)
    assert job["state"] == "succeeded" and job["error"] is None
    attempts = [(a["attempt"], a["robot"], a["state"], a["error"]) for a in job["attempts"]]
    assert attempts == [
        (1, first.name, "host_error", SELF_TEST_FAILED),
        (2, second.name, "succeeded", None),
    ]
    assert all(a["started_at"] and a["ended_at"] for a in job["attempts"])
    listed = cluster.client.get(f"{API}/jobs", headers=alice.headers).json()["data"]
    assert {j["id"]: j["attempts"] for j in listed}[retried] == job["attempts"]

    # the event stream numbers every state event by its attempt, also from the middle
    events = state_events(cluster, alice, retried)
    numbered = [(e["data"]["to"], e["data"]["attempt"]) for e in events]
    assert numbered[0] == ("queued", 1)
    assert ("host_error", 1) in numbered and numbered[-1] == ("succeeded", 2)
    requeue = next(e for e in events if e["data"].get("from") == "host_error")
    assert requeue["data"]["attempt"] == 2
    later = state_events(cluster, alice, retried, after=requeue["id"])
    assert [e["data"]["attempt"] for e in later] == [2] * len(later) and later

    # "Recent failures": only the job that ended failed
    snapshot = cluster.client.get(
        f"{API}/dashboard/snapshot", params={"scope": "fleet"}, headers=olga.headers
    ).json()
    assert [(j["id"], j["state"]) for j in snapshot["failures"]] == [(failed, "failed")]
    assert snapshot["failures"][0]["error"] == "episode 0: bad action"


# -- status and watch, against a live cluster -----------------------------------------------


class RobotApi:
    """A robot's side of the internal API over HTTP with its own token, as its worker
    uses it (the cluster runs no worker: the test says what the robot reports)."""

    def __init__(self, cluster: LiveCluster, name: str) -> None:
        self.name = name
        self.http = httpx.Client(
            base_url=f"{cluster.base_url}{API}/internal",
            headers={"Authorization": f"Bearer {cluster.robot_tokens[name]}"},
            timeout=30,
        )

    def post(self, path: str, **kwargs: Any) -> None:
        response = self.http.post(path, **kwargs)
        assert response.status_code in (200, 204), response.text

    def report(self, job_id: int, state: JobStatus, message: str | None = None) -> None:
        self.post(f"/jobs/{job_id}/state", json={"state": str(state), "message": message})

    def self_test(self, job_id: int, passed: bool, summary: str) -> None:
        body = {"passed": passed, "summary": summary, "checks": [{"name": "joints"}]}
        self.post("/robots/self-test", params={"job_id": job_id}, json=body)


def run_cli(cluster: LiveCluster, args: list[str]) -> Result:
    env = {"TRIFINGER_URL": cluster.base_url, "TRIFINGER_TOKEN": cluster.user_tokens["alice"]}
    return CliRunner().invoke(app, args, env=env, catch_exceptions=False)


def test_status_and_watch_show_each_attempt(tmp_path: Path) -> None:
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(
            tmp_path / "cluster",
            redis.url,
            robots=["sim-a", "sim-b"],
            start_workers=False,
            heartbeat_timeout_s=300.0,
        ) as live,
    ):
        sim_a, sim_b = RobotApi(live, "sim-a"), RobotApi(live, "sim-b")
        sim_a.post("/robots/heartbeat")
        job_id = live.submit(make_policy_repo(tmp_path / "policy"))
        wait_for(lambda: live.job(job_id)["robot"] == "sim-a", 20, "dispatch to sim-a")
        sim_a.post(f"/jobs/{job_id}/claim")
        sim_a.report(job_id, JobStatus.RUNNING)
        sim_a.self_test(job_id, False, SELF_TEST_FAILED)
        sim_a.report(job_id, JobStatus.HOST_ERROR, SELF_TEST_FAILED)
        sim_b.post("/robots/heartbeat")
        wait_for(lambda: live.job(job_id)["robot"] == "sim-b", 20, "dispatch to sim-b")
        sim_b.post(f"/jobs/{job_id}/claim")
        for state in (JobStatus.RUNNING, JobStatus.SELF_TEST, JobStatus.SUCCEEDED):
            sim_b.report(job_id, state)

        status = run_cli(live, ["status", str(job_id)])
        assert status.exit_code == 0, status.output
        rows = [line.split(None, 2) for line in status.stdout.splitlines() if line.strip()]
        by_key = {" ".join(r[:2]) if r[0] == "attempt" else r[0]: r[-1].strip() for r in rows}
        assert by_key["attempt 1"] == f"sim-a: host_error: {SELF_TEST_FAILED}"
        assert by_key["attempt 2"] == "sim-b: succeeded"
        assert "error" not in by_key  # the first attempt's error is not the job's

        watched = run_cli(live, ["watch", str(job_id)])
        assert watched.exit_code == 0, watched.output
        out = watched.stdout
        assert f"state host_error (attempt 1): {SELF_TEST_FAILED}" in out
        assert "state queued (attempt 2): retried on another robot" in out
        assert f"job {job_id} succeeded\n  attempt 1: sim-a: host_error: {SELF_TEST_FAILED}" in out
        assert "  attempt 2: sim-b: succeeded\nvideos: " in out
        sim_a.http.close()
        sim_b.http.close()
