"""The operators' scenario of issue 6, end to end with real parts only (``live_cluster``):
a real redis-server, the API under uvicorn and the dispatcher, two real
``trifinger-worker serve`` processes on simulated robots (PyBullet), a real SMTP server
(aiosmtpd) and a real webhook receiver.

1. An operator drains sim-2 and injects ``stuck_joint:4`` into sim-1 (operator API).
2. A job runs on sim-1; its self-test fails: sim-1 is deactivated, the job is re-queued
   as a host error, and (sim-2 resumed) completes on sim-2.
3. The alert names sim-1, the failed checks with values against thresholds, and the job;
   it arrives by e-mail and by webhook, and the API (the dashboard's source) lists it.
4. ``resume`` of sim-1 fails while the fault is there and succeeds once it is cleared.
5. sim-2's worker is killed: sim-2 goes offline, with an alert.
6. ``/metrics`` shows the self-test failures.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from alert_receivers import WebhookReceiver, body_of, smtp_server
from live_cluster import ADMIN, Cluster, RedisServer, make_policy_repo, start_cluster, wait_for
from prometheus_client.parser import text_string_to_metric_families

S1, S2 = "sim-1", "sim-2"


@pytest.fixture
def redis(tmp_path: Path) -> Iterator[RedisServer]:
    with RedisServer(tmp_path / "redis") as server:
        yield server


def _op(cluster: Cluster) -> httpx.Client:
    return cluster.client(ADMIN)


def _post(cluster: Cluster, path: str, **kwargs: Any) -> dict[str, Any]:
    response = _op(cluster).post(f"/api/v1{path}", **kwargs)
    assert response.status_code == 200, response.text
    document: dict[str, Any] = response.json()
    return document


def _get(cluster: Cluster, path: str, **kwargs: Any) -> dict[str, Any]:
    response = _op(cluster).get(f"/api/v1{path}", **kwargs)
    assert response.status_code == 200, response.text
    document: dict[str, Any] = response.json()
    return document


def _command_done(cluster: Cluster, robot: str, command_id: int, timeout: float = 120) -> Any:
    def done() -> dict[str, Any] | None:
        for command in _get(cluster, f"/robots/{robot}/commands")["data"]:
            if command["id"] == command_id and command["acked_at"] is not None:
                found: dict[str, Any] = command
                return found
        return None

    try:
        return wait_for(done, timeout, f"{robot} to run command {command_id}", 0.3)
    except AssertionError as error:
        raise AssertionError(f"{error}\n{cluster.worker_tail(robot)}") from None


def _fleet(cluster: Cluster) -> dict[str, dict[str, Any]]:
    return {r["name"]: r for r in _get(cluster, "/operators/robots")["data"]}


def _alerts(cluster: Cluster, kind: str, robot: str) -> list[dict[str, Any]]:
    data = _get(cluster, "/alerts", params={"open": "true"})["data"]
    return [a for a in data if a["kind"] == kind and a["robot"] == robot]


def test_fault_self_test_alert_requeue_resume_offline(tmp_path: Path, redis: RedisServer) -> None:
    with (
        smtp_server() as (smtp_port, mailbox),
        WebhookReceiver(fail_first=1) as hook,
        start_cluster(
            tmp_path / "cluster",
            redis.url,
            robots=[S1, S2],
            users=["alice"],
            heartbeat_timeout_s=6.0,
            smtp_host="127.0.0.1",
            smtp_port=smtp_port,
            smtp_starttls=False,
            smtp_username="alerts",
            smtp_password="s3cret",
            alert_email_to=("ops@example.org",),
            alert_webhook_url=hook.url,
            alert_retry_base_s=0.5,
            alert_delivery_interval_s=0.2,
        ) as cluster,
    ):
        # researchers may not act on robots
        refused = cluster.client("alice").post(
            f"/api/v1/robots/{S1}/inject-fault", json={"fault": "stuck_joint:4"}
        )
        assert refused.status_code == 403

        # 1. drain sim-2 (so the job goes to sim-1), break sim-1's joint 4
        assert _post(cluster, f"/robots/{S2}/drain", json={"reason": "drill"})["state"] == (
            "draining"
        )
        injected = _post(cluster, f"/robots/{S1}/inject-fault", json={"fault": "stuck_joint:4"})
        _command_done(cluster, S1, injected["command_id"])

        # 2. the job runs on sim-1, whose self-test fails
        repo = make_policy_repo(tmp_path / "repo")
        job_id = cluster.submit(repo, episode_length=20)

        def deactivated() -> bool:
            return bool(_fleet(cluster)[S1]["state"] == "deactivated")

        wait_for(deactivated, 300, "sim-1 to be deactivated by its self-test", 0.5)
        robot = _fleet(cluster)[S1]
        assert robot["state_changed_by"] == "self-test"
        assert "reach_pose" in robot["state_reason"]
        wait_for(
            lambda: cluster.job(job_id)["state"] == "queued", 60, "the job to be re-queued", 0.3
        )
        assert cluster.job(job_id)["attempt"] == 2
        _post(cluster, f"/robots/{S2}/resume")  # drained: back at once
        job = cluster.wait_state(job_id, {"succeeded"}, timeout=300)
        assert job["robot"] == S2
        states = [e["data"]["to"] for e in cluster.events(job_id) if e["kind"] == "state"]
        assert "host_error" in states and states[-1] == "succeeded"

        # 3. the alert: API, e-mail, webhook (whose first try is refused, then retried)
        (alert,) = _alerts(cluster, "self_test_failed", S1)
        assert alert["job_id"] == job_id
        failed = alert["details"]["failed_checks"]
        assert failed and all(c["name"].startswith(("reach_pose_", "tip_force_")) for c in failed)
        (mail,) = mailbox.wait(1, timeout=60)
        body = body_of(mail)
        assert S1 in mail["Subject"]
        check = failed[0]
        assert f"{check['name']}: " in body
        assert f"{check['value']:.4g}" in body
        assert f"required ≤ {check['threshold']}" in body
        assert f"Job that ran before it: {job_id}" in body
        (received,) = hook.wait(1, timeout=60)
        assert S1 in received["text"] and check["name"] in received["text"]
        assert hook.attempts == 2
        wait_for(
            lambda: (
                {d["status"] for d in _alerts(cluster, "self_test_failed", S1)[0]["deliveries"]}
                == {"sent"}
            ),
            30,
            "both deliveries to be marked sent",
        )

        # 4. resume: fails while the fault is there ...
        resume = _post(cluster, f"/robots/{S1}/resume")
        assert resume["state"] == "deactivated"
        outcome = _command_done(cluster, S1, resume["command_id"])
        assert outcome["result"]["passed"] is False
        assert _fleet(cluster)[S1]["state"] == "deactivated"
        # ... and succeeds once it is cleared
        cleared = _post(cluster, f"/robots/{S1}/inject-fault", json={"clear": True})
        _command_done(cluster, S1, cleared["command_id"])
        resume = _post(cluster, f"/robots/{S1}/resume")
        outcome = _command_done(cluster, S1, resume["command_id"])
        assert outcome["result"]["passed"] is True, outcome
        assert _fleet(cluster)[S1]["state"] == "idle"
        history = _get(cluster, f"/robots/{S1}/self-tests")["data"]
        assert [r["passed"] for r in history[:3]] == [True, False, False]
        assert all(len(r["checks"]) > 10 for r in history[:3])
        # a flapping robot: the second failure counted on the same alert, not mailed again
        (alert,) = _alerts(cluster, "self_test_failed", S1)
        assert alert["count"] == 2
        assert len(mailbox.messages) == 1

        # 5. heartbeats stop: offline, with an alert
        cluster.kill_worker(S2)
        wait_for(lambda: _fleet(cluster)[S2]["state"] == "offline", 60, "sim-2 to go offline", 0.5)
        (offline,) = _alerts(cluster, "robot_offline", S2)
        assert "no heartbeat" in offline["message"]
        mailbox.wait(2, timeout=60)
        assert "offline" in mailbox.messages[1]["Subject"]

        # 6. metrics, scraped over HTTP
        scraper = {"Authorization": f"Bearer {cluster.settings.metrics_token}"}
        assert httpx.get(f"{cluster.base_url}/metrics", timeout=10).status_code == 401
        text = httpx.get(f"{cluster.base_url}/metrics", headers=scraper, timeout=10).text
        failures = {
            s.labels["robot"]: s.value
            for family in text_string_to_metric_families(text)
            for s in family.samples
            if s.name == "trifinger_self_test_failures_total"
        }
        assert failures == {S1: 2.0, S2: 0.0}
