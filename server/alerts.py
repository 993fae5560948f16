"""Operator alerts: raised by the robot services, deduplicated, acknowledged; their
deliveries are queued here and sent by :mod:`.notify`.

Kinds::

    self_test_failed   a robot's self-test failed: every failed check with its value,
                       threshold and bound, and the job that ran before it
    robot_offline      a robot stopped sending heartbeats (the job it was running)
    host_errors        N host errors on one robot within a window

Dedupe: while an alert of a robot and kind is open (not acknowledged), a repeat raises
its ``count`` and ``last_seen_at`` and updates what it says, but queues deliveries again
only once ``alert_cooldown_s`` has passed since the last ones, so a flapping robot sends
one mail an hour, not a hundred. Acknowledging closes it; the next repeat opens a new one.

Functions take the caller's session and do not commit it. Sending happens elsewhere
(:func:`.notify.deliver_pending`), never inside an API request.
"""

from __future__ import annotations

from datetime import timedelta
from typing import Any

from sqlalchemy import select
from sqlalchemy.orm import Session

from .errors import Conflict, NotFound
from .models import Alert, AlertDelivery, Job, Robot, utcnow
from .settings import ServerSettings

SELF_TEST_FAILED = "self_test_failed"
ROBOT_OFFLINE = "robot_offline"
HOST_ERRORS = "host_errors"
JOB_OVERDUE = "job_overdue"
KINDS = (SELF_TEST_FAILED, ROBOT_OFFLINE, HOST_ERRORS, JOB_OVERDUE)

EMAIL = "email"
WEBHOOK = "webhook"

PENDING = "pending"
RETRYING = "retrying"
SENT = "sent"
GAVE_UP = "gave_up"
#: statuses a sender still has to work on
OPEN_DELIVERY = (PENDING, RETRYING)


def channels(settings: ServerSettings) -> list[str]:
    """The configured delivery channels (the dashboard lists every alert anyway)."""
    found = []
    if settings.smtp_host and settings.alert_email_to:
        found.append(EMAIL)
    if settings.alert_webhook_url:
        found.append(WEBHOOK)
    return found


def open_alert(session: Session, robot_id: int, kind: str) -> Alert | None:
    return session.scalar(
        select(Alert)
        .where(Alert.robot_id == robot_id, Alert.kind == kind, Alert.acknowledged_at.is_(None))
        .order_by(Alert.id.desc())
        .limit(1)
    )


def raise_alert(
    session: Session,
    robot: Robot,
    kind: str,
    title: str,
    message: str,
    details: dict[str, Any],
    job_id: int | None,
    settings: ServerSettings,
) -> Alert:
    """Open an alert, or count a repeat of the open one; queue deliveries unless a
    previous delivery is within the cooldown."""
    now = utcnow()
    alert = open_alert(session, robot.id, kind)
    if alert is None:
        alert = Alert(
            robot_id=robot.id,
            kind=kind,
            title=title[:256],
            message=message,
            details=details,
            job_id=job_id,
            count=1,
            first_seen_at=now,
            last_seen_at=now,
        )
        session.add(alert)
        session.flush()
        notify = True
    else:
        alert.count += 1
        alert.last_seen_at = now
        alert.title = title[:256]
        alert.message = message
        alert.details = details
        alert.resolved_at = None
        if job_id is not None:
            alert.job_id = job_id
        last = alert.last_notified_at
        notify = last is None or now - last >= timedelta(seconds=settings.alert_cooldown_s)
    if notify:
        alert.last_notified_at = now
        for channel in channels(settings):
            session.add(
                AlertDelivery(
                    alert_id=alert.id,
                    channel=channel,
                    status=PENDING,
                    attempts=0,
                    next_attempt_at=now,
                )
            )
    return alert


def resolve(session: Session, robot_id: int, kind: str) -> None:
    """The condition cleared: the open alert stays listed (until acked), marked resolved."""
    alert = open_alert(session, robot_id, kind)
    if alert is not None and alert.resolved_at is None:
        alert.resolved_at = utcnow()


def acknowledge(session: Session, alert_id: int, by: str) -> Alert:
    alert = session.get(Alert, alert_id)
    if alert is None:
        raise NotFound(f"no alert {alert_id}")
    if alert.acknowledged_at is not None:
        raise Conflict(
            f"alert {alert_id} was acknowledged by {alert.acknowledged_by} at "
            f"{alert.acknowledged_at.isoformat()}"
        )
    alert.acknowledged_at = utcnow()
    alert.acknowledged_by = by
    return alert


def list_alerts(session: Session, open_only: bool | None, limit: int = 200) -> list[Alert]:
    query = select(Alert).order_by(Alert.id.desc()).limit(limit)
    if open_only is True:
        query = query.where(Alert.acknowledged_at.is_(None))
    elif open_only is False:
        query = query.where(Alert.acknowledged_at.is_not(None))
    return list(session.scalars(query).all())


# -- what the alerts say -------------------------------------------------------------------


def _bound_text(check: dict[str, Any]) -> str:
    return "≤" if check.get("bound") == "max" else "≥"


def format_check(check: dict[str, Any]) -> str:
    """``reach_pose_1: 0.734 (required ≤ 0.2) per-joint error [...]``"""
    value = check.get("value")
    shown = f"{value:.4g}" if isinstance(value, int | float) else str(value)
    text = f"{check.get('name', '?')}: {shown} (required {_bound_text(check)} "
    text += f"{check.get('threshold')})"
    if check.get("detail"):
        text += f" {check['detail']}"
    return text


def self_test_failed(
    session: Session,
    robot: Robot,
    job_id: int | None,
    summary: str,
    checks: list[dict[str, Any]],
    settings: ServerSettings,
) -> Alert:
    failed = [c for c in checks if isinstance(c, dict) and c.get("passed") is False]
    lines = [f"Robot {robot.name} failed its self-test and is deactivated."]
    lines.append(f"Job that ran before it: {job_id}" if job_id is not None else "No job ran.")
    lines.append("Failed checks (value against threshold):")
    lines += [f"  - {format_check(c)}" for c in failed] or [f"  - {summary}"]
    return raise_alert(
        session,
        robot,
        SELF_TEST_FAILED,
        f"robot {robot.name}: self-test failed ({len(failed)} checks)",
        "\n".join(lines),
        {"summary": summary, "failed_checks": failed, "job_id": job_id},
        job_id,
        settings,
    )


def robot_offline(
    session: Session, robot: Robot, job_id: int | None, silent_s: float, settings: ServerSettings
) -> Alert:
    message = (
        f"Robot {robot.name} sent no heartbeat for {silent_s:.0f} s "
        f"(timeout {settings.heartbeat_timeout_s:g} s) and is offline."
    )
    message += (
        f"\nIts job {job_id} is re-queued as a host error." if job_id is not None else "\nNo job."
    )
    return raise_alert(
        session,
        robot,
        ROBOT_OFFLINE,
        f"robot {robot.name}: offline (no heartbeat)",
        message,
        {
            "silent_s": round(silent_s, 1),
            "heartbeat_timeout_s": settings.heartbeat_timeout_s,
            "job_id": job_id,
        },
        job_id,
        settings,
    )


def job_overdue(
    session: Session, robot: Robot, job: Job, reason: str, settings: ServerSettings
) -> Alert:
    message = (
        f"Robot {robot.name} still heartbeats but {reason}. The job is ended as a host "
        f"error (retried on another robot), and the robot takes no new job until an "
        f"operator resumes it: look at its worker's log and its work folder first."
    )
    return raise_alert(
        session,
        robot,
        JOB_OVERDUE,
        f"robot {robot.name}: job {job.id} sent no end",
        message,
        {
            "job_id": job.id,
            "wall_time_s": job.wall_time_s,
            "job_end_grace_s": settings.job_end_grace_s,
        },
        job.id,
        settings,
    )


def host_errors(
    session: Session,
    robot: Robot,
    job_id: int | None,
    count: int,
    reasons: list[str],
    settings: ServerSettings,
) -> Alert:
    window_h = settings.host_error_alert_window_s / 3600
    lines = [
        f"Robot {robot.name} had {count} host errors within {window_h:g} h "
        f"(alert at {settings.host_error_alert_count}).",
        f"The last job: {job_id}.",
        "Reasons, newest first:",
        *[f"  - {r}" for r in reasons],
    ]
    return raise_alert(
        session,
        robot,
        HOST_ERRORS,
        f"robot {robot.name}: {count} host errors within {window_h:g} h",
        "\n".join(lines),
        {
            "count": count,
            "threshold": settings.host_error_alert_count,
            "window_s": settings.host_error_alert_window_s,
            "reasons": reasons,
            "job_id": job_id,
        },
        job_id,
        settings,
    )
