"""Alerts: raised by a failed self-test, a robot gone offline and repeated host errors;
deduplicated; acknowledged; delivered by e-mail to a real SMTP server (aiosmtpd, with
AUTH) and to a real webhook receiver that fails first, so the delivery is retried and its
status shown."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from alert_receivers import WebhookReceiver, body_of, smtp_server
from server_fixtures import API, Cluster, ClusterFactory, Worker

from trifinger_cluster.server.models import RobotState, Role
from trifinger_cluster.server.notify import deliver_pending

CHECKS = [
    {"name": "robot_driver", "passed": True, "value": 0.0, "threshold": 0.0, "bound": "max"},
    {
        "name": "reach_pose_1",
        "passed": False,
        "value": 0.7342,
        "threshold": 0.2,
        "bound": "max",
        "detail": "per-joint error [0.000, 0.000, 0.000, 0.000, 0.734, ...] rad",
    },
    {
        "name": "tracking_confidence",
        "passed": False,
        "value": 0.12,
        "threshold": 0.5,
        "bound": "min",
        "detail": "",
    },
]


@pytest.fixture
def receivers() -> Iterator[tuple[int, Any, WebhookReceiver]]:
    with smtp_server() as (port, mailbox), WebhookReceiver(fail_first=2) as hook:
        yield port, mailbox, hook


@pytest.fixture
def alerting(make_cluster: ClusterFactory, receivers: tuple[int, Any, WebhookReceiver]) -> Cluster:
    port, _, hook = receivers
    return make_cluster(
        smtp_host="127.0.0.1",
        smtp_port=port,
        smtp_starttls=False,
        smtp_username="alerts",
        smtp_password="s3cret",
        alert_email_from="cluster@example.org",
        alert_email_to=("ops@example.org", "oncall@example.org"),
        alert_webhook_url=hook.url,
        # long enough that a loaded CI machine never reaches "due" between two calls
        alert_retry_base_s=1.5,
        alert_delivery_interval_s=0,  # the test calls deliver_pending itself
    )


def _fail_self_test(worker: Worker, job_id: int | None = None) -> None:
    params = {} if job_id is None else {"job_id": job_id}
    response = worker._post(
        "/robots/self-test",
        params=params,
        json={"passed": False, "summary": "self-test failed: reach_pose_1", "checks": CHECKS},
    )
    assert response.status_code == 204, response.text


def _alerts(cluster: Cluster, token: dict[str, str], **params: Any) -> list[dict[str, Any]]:
    response = cluster.client.get(f"{API}/alerts", headers=token, params=params)
    assert response.status_code == 200, response.text
    data: list[dict[str, Any]] = response.json()["data"]
    return data


def test_self_test_alert_mail_webhook_retry_dedupe_ack(
    alerting: Cluster, receivers: tuple[int, Any, WebhookReceiver]
) -> None:
    _, mailbox, hook = receivers
    cluster = alerting
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    assert r1.claim(job_id).status_code == 200
    r1.report(job_id, "running")
    r1.report(job_id, "self_test")
    _fail_self_test(r1, job_id)
    assert cluster.robot_row(r1.id).state is RobotState.DEACTIVATED

    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert alert["robot"] == "r1"
    assert alert["kind"] == "self_test_failed"
    assert alert["job_id"] == job_id
    assert [c["name"] for c in alert["details"]["failed_checks"]] == [
        "reach_pose_1",
        "tracking_confidence",
    ]
    assert {d["channel"]: d["status"] for d in alert["deliveries"]} == {
        "email": "pending",
        "webhook": "pending",
    }

    # round 1: the mail goes out, the webhook answers 503
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 1, "failed": 1}
    (mail,) = mailbox.wait(1)
    assert mailbox.envelopes[0] == (
        "cluster@example.org",
        ["ops@example.org", "oncall@example.org"],
    )
    assert "r1" in mail["Subject"] and "self-test failed" in mail["Subject"]
    body = body_of(mail)
    for text in (
        "Robot r1",
        f"Job that ran before it: {job_id}",
        "reach_pose_1: 0.7342 (required ≤ 0.2)",
        "tracking_confidence: 0.12 (required ≥ 0.5)",
        "0.734",
    ):
        assert text in body, (text, body)
    (alert,) = _alerts(cluster, olga.headers, open="true")
    webhook = next(d for d in alert["deliveries"] if d["channel"] == "webhook")
    assert webhook["status"] == "retrying"
    assert webhook["attempts"] == 1
    assert "503" in webhook["last_error"]
    # not due yet: nothing is sent again at once
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 0}
    # backoff 1.5 s, then 3 s: the third try gets through
    time.sleep(1.6)
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 1}
    time.sleep(3.1)
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 1, "failed": 0}
    (received,) = hook.wait(1)
    assert hook.attempts == 3
    assert "r1" in received["text"] and "reach_pose_1: 0.7342 (required ≤ 0.2)" in received["text"]
    assert received["alert"]["job_id"] == job_id
    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert {d["channel"]: (d["status"], d["attempts"]) for d in alert["deliveries"]} == {
        "email": ("sent", 1),
        "webhook": ("sent", 3),
    }

    # flapping: the same failure again and again is one alert, counted, not re-sent
    for _ in range(5):
        _fail_self_test(r1)
    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert alert["count"] == 6
    assert len(alert["deliveries"]) == 2
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 0}
    assert len(mailbox.messages) == 1

    # acknowledged: who and when; the next failure opens a new alert (and mails)
    acked = cluster.client.post(f"{API}/alerts/{alert['id']}/ack", headers=olga.headers)
    assert acked.status_code == 200, acked.text
    assert acked.json()["acknowledged_by"] == "operator:olga"
    assert acked.json()["acknowledged_at"] is not None
    again = cluster.client.post(f"{API}/alerts/{alert['id']}/ack", headers=olga.headers)
    assert again.status_code == 409
    assert _alerts(cluster, olga.headers, open="true") == []
    _fail_self_test(r1)
    (fresh,) = _alerts(cluster, olga.headers, open="true")
    assert fresh["id"] != alert["id"] and fresh["count"] == 1
    assert deliver_pending(cluster.db, cluster.settings)["sent"] == 2
    mailbox.wait(2)
    assert len(_alerts(cluster, olga.headers)) == 2


def test_cooldown_sends_a_repeat_again(
    make_cluster: ClusterFactory, receivers: tuple[int, Any, WebhookReceiver]
) -> None:
    _, _, hook = receivers
    hook.fail_first = 0
    cluster = make_cluster(
        alert_webhook_url=hook.url, alert_cooldown_s=0.3, alert_delivery_interval_s=0
    )
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    _fail_self_test(r1)
    _fail_self_test(r1)
    assert deliver_pending(cluster.db, cluster.settings)["sent"] == 1
    time.sleep(0.35)
    _fail_self_test(r1)
    assert deliver_pending(cluster.db, cluster.settings)["sent"] == 1
    (alert,) = _alerts(cluster, olga.headers)
    assert alert["count"] == 3
    assert [d["status"] for d in alert["deliveries"]] == ["sent", "sent"]
    assert "seen 3 times" in hook.wait(2)[1]["text"]


def test_a_delivery_gives_up_after_its_attempts(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(
        alert_webhook_url="http://127.0.0.1:9/nothing-listens",
        alert_retry_base_s=0.0,
        alert_max_attempts=2,
        alert_delivery_interval_s=0,
    )
    olga = cluster.user("olga", Role.OPERATOR)
    _fail_self_test(cluster.robot("r1"))
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 1}
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 1}
    assert deliver_pending(cluster.db, cluster.settings) == {"sent": 0, "failed": 0}
    (delivery,) = _alerts(cluster, olga.headers)[0]["deliveries"]
    assert (delivery["status"], delivery["attempts"]) == ("gave_up", 2)
    assert "ConnectError" in delivery["last_error"]


def test_offline_robot_alert_names_its_job(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(alert_delivery_interval_s=0)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    job_id = cluster.submit_ok(alice)
    cluster.dispatch()
    r1.claim(job_id)
    r1.report(job_id, "running")
    cluster.age_heartbeat(r1.id, cluster.settings.heartbeat_timeout_s + 5)
    cluster.dispatch()
    assert cluster.robot_row(r1.id).state is RobotState.OFFLINE
    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert alert["kind"] == "robot_offline"
    assert alert["robot"] == "r1"
    assert alert["job_id"] == job_id
    assert alert["details"]["silent_s"] >= cluster.settings.heartbeat_timeout_s
    assert f"job {job_id}" in alert["message"]
    # back online: still listed until acknowledged, marked resolved
    r1.heartbeat()
    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert alert["resolved_at"] is not None


def test_repeated_host_errors_alert(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(alert_delivery_interval_s=0, max_host_errors=5)
    alice = cluster.user("alice")
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    for attempt in range(2):
        job_id = cluster.submit_ok(alice, robot="r1")  # pinned: it may come back to r1
        assert cluster.dispatch(), attempt
        assert r1.claim(job_id).status_code == 200
        assert r1.report(job_id, "host_error", message=f"sandbox died {attempt}").status_code == 204
        kinds = [a["kind"] for a in _alerts(cluster, olga.headers, open="true")]
        assert kinds == ([] if attempt == 0 else ["host_errors"])
        cluster.cancel(alice, job_id)
    (alert,) = _alerts(cluster, olga.headers, open="true")
    assert alert["details"]["count"] == 2
    assert alert["details"]["reasons"] == ["sandbox died 1", "sandbox died 0"]
