"""Sending alerts: e-mail over SMTP and a webhook (JSON with a Slack-compatible ``text``).

:func:`deliver_pending` sends what is due and records each channel's outcome on the
alert's :class:`~.models.AlertDelivery` rows; a failure is retried with exponential
backoff (``alert_retry_base_s`` doubling up to ``alert_retry_max_s``) until
``alert_max_attempts``, then the delivery is ``gave_up``. The dashboard needs no sending:
it lists the alerts, with each channel's status.

Nothing here runs inside an API request. The API process runs a :class:`Notifier` thread
(``alert_delivery_interval_s``; 0 switches it off) and ``trifinger-cluster notifier``
runs the same loop as its own process. Deliveries are claimed in a short transaction
(``claimed_until``, ``SKIP LOCKED`` on PostgreSQL) and sent outside it, so several
senders never send one delivery twice and no database lock is held while a mail server
thinks.
"""

from __future__ import annotations

import logging
import smtplib
import ssl
import threading
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta
from email.message import EmailMessage
from typing import Any

import httpx
from sqlalchemy import or_, select

from . import alerts
from .db import Database
from .models import Alert, AlertDelivery, Robot, utcnow
from .settings import ServerSettings

log = logging.getLogger(__name__)

#: a claimed delivery is left to its sender this long (then another may take it)
CLAIM_S = 120.0
BATCH = 20


@dataclass(frozen=True)
class AlertMessage:
    """What a channel sends, read from the database in the claim transaction."""

    alert_id: int
    robot: str
    kind: str
    title: str
    message: str
    details: dict[str, Any]
    job_id: int | None
    count: int
    first_seen_at: datetime
    last_seen_at: datetime

    def text(self) -> str:
        repeat = f" (seen {self.count} times)" if self.count > 1 else ""
        return f"[trifinger] {self.title}{repeat}\n{self.message}"

    def document(self) -> dict[str, Any]:
        return {
            "id": self.alert_id,
            "robot": self.robot,
            "kind": self.kind,
            "title": self.title,
            "message": self.message,
            "details": self.details,
            "job_id": self.job_id,
            "count": self.count,
            "first_seen_at": self.first_seen_at.isoformat(),
            "last_seen_at": self.last_seen_at.isoformat(),
        }


Sender = Callable[[AlertMessage, ServerSettings], None]


def send_email(alert: AlertMessage, settings: ServerSettings) -> None:
    """One mail to ``alert_email_to`` over SMTP (TLS from the start, or STARTTLS; login
    when a username is set). Raises on any failure."""
    mail = EmailMessage()
    mail["Subject"] = f"[trifinger] {alert.title}"
    mail["From"] = settings.alert_email_from
    mail["To"] = ", ".join(settings.alert_email_to)
    body = alert.text() + f"\n\nAlert {alert.alert_id}, first seen {alert.first_seen_at:%c} UTC."
    body += "\nAcknowledge: trifinger-cluster alerts ack " + str(alert.alert_id) + "\n"
    mail.set_content(body)
    context = ssl.create_default_context()
    smtp: smtplib.SMTP
    if settings.smtp_ssl:
        smtp = smtplib.SMTP_SSL(
            settings.smtp_host, settings.smtp_port, timeout=settings.smtp_timeout_s, context=context
        )
    else:
        smtp = smtplib.SMTP(settings.smtp_host, settings.smtp_port, timeout=settings.smtp_timeout_s)
    with smtp:
        if not settings.smtp_ssl and settings.smtp_starttls:
            smtp.starttls(context=context)
        if settings.smtp_username:
            smtp.login(settings.smtp_username, settings.smtp_password)
        smtp.send_message(mail)


def chat_escaped(text: str) -> str:
    """``text`` with the three characters chat webhooks read as markup escaped (Slack and
    Mattermost: ``&``, ``<``, ``>``), so that a policy's or a repository's words quoted in
    an alert cannot ping ``<!channel>`` or hide a link."""
    return text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")


def send_webhook(alert: AlertMessage, settings: ServerSettings) -> None:
    """POST ``{"text": ..., "alert": {...}}``; a status other than 2xx is a failure. The
    text is for a chat (markup escaped); the alert's fields are the plain values."""
    response = httpx.post(
        settings.alert_webhook_url,
        json={"text": chat_escaped(alert.text()), "alert": alert.document()},
        timeout=settings.alert_webhook_timeout_s,
    )
    if not 200 <= response.status_code < 300:
        raise RuntimeError(f"webhook answered {response.status_code}: {response.text[:200]}")


SENDERS: dict[str, Sender] = {alerts.EMAIL: send_email, alerts.WEBHOOK: send_webhook}


def backoff_s(attempts: int, settings: ServerSettings) -> float:
    """Wait before the next try after ``attempts`` failed ones: 5, 10, 20, ... s."""
    return float(min(settings.alert_retry_max_s, settings.alert_retry_base_s * 2 ** (attempts - 1)))


def _claim(db: Database, now: datetime) -> list[tuple[int, str, AlertMessage]]:
    with db.write() as session:
        query = (
            select(AlertDelivery, Alert, Robot.name)
            .join(Alert, AlertDelivery.alert_id == Alert.id)
            .join(Robot, Alert.robot_id == Robot.id)
            .where(
                AlertDelivery.status.in_(alerts.OPEN_DELIVERY),
                AlertDelivery.next_attempt_at <= now,
                or_(AlertDelivery.claimed_until.is_(None), AlertDelivery.claimed_until < now),
            )
            .order_by(AlertDelivery.next_attempt_at, AlertDelivery.id)
            .limit(BATCH)
        )
        if db.engine.dialect.name == "postgresql":
            query = query.with_for_update(skip_locked=True, of=AlertDelivery)
        claimed = []
        for delivery, alert, robot_name in session.execute(query).all():
            delivery.claimed_until = now + timedelta(seconds=CLAIM_S)
            claimed.append(
                (
                    delivery.id,
                    delivery.channel,
                    AlertMessage(
                        alert_id=alert.id,
                        robot=robot_name,
                        kind=alert.kind,
                        title=alert.title,
                        message=alert.message,
                        details=dict(alert.details),
                        job_id=alert.job_id,
                        count=alert.count,
                        first_seen_at=alert.first_seen_at,
                        last_seen_at=alert.last_seen_at,
                    ),
                )
            )
        return claimed


def deliver_pending(
    db: Database, settings: ServerSettings, senders: dict[str, Sender] | None = None
) -> dict[str, int]:
    """Send every due delivery once; returns how many were ``sent`` and ``failed``."""
    senders = SENDERS if senders is None else senders
    outcome = {"sent": 0, "failed": 0}
    for delivery_id, channel, message in _claim(db, utcnow()):
        error: str | None = None
        sender = senders.get(channel)
        try:
            if sender is None:
                raise RuntimeError(f"no sender for channel {channel!r}")
            sender(message, settings)
        except Exception as failure:
            error = f"{type(failure).__name__}: {failure}"[:2000]
        with db.write() as session:
            delivery = session.get(AlertDelivery, delivery_id)
            if delivery is None:
                continue
            delivery.attempts += 1
            delivery.claimed_until = None
            now = utcnow()
            if error is None:
                delivery.status = alerts.SENT
                delivery.sent_at = now
                delivery.last_error = None
                outcome["sent"] += 1
                log.info(
                    "event=alert_sent alert=%s robot=%s channel=%s attempts=%d",
                    message.alert_id,
                    message.robot,
                    channel,
                    delivery.attempts,
                )
                continue
            outcome["failed"] += 1
            delivery.last_error = error
            if delivery.attempts >= settings.alert_max_attempts:
                delivery.status = alerts.GAVE_UP
            else:
                delivery.status = alerts.RETRYING
                delivery.next_attempt_at = now + timedelta(
                    seconds=backoff_s(delivery.attempts, settings)
                )
            log.warning(
                "event=alert_delivery_failed alert=%s robot=%s channel=%s attempts=%d "
                "status=%s error=%r",
                message.alert_id,
                message.robot,
                channel,
                delivery.attempts,
                delivery.status,
                error,
            )
    return outcome


class Notifier:
    """Calls :func:`deliver_pending` every ``interval_s`` in a thread. Start with
    :meth:`start`; the constructor starts nothing."""

    def __init__(self, db: Database, settings: ServerSettings, interval_s: float) -> None:
        self.db = db
        self.settings = settings
        self.interval_s = interval_s
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is not None:
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, name="trifinger-notifier", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=30)
            self._thread = None

    def run(self) -> None:
        while not self._stop.wait(self.interval_s):
            try:
                deliver_pending(self.db, self.settings)
            except Exception:  # the loop must outlive a database hiccup
                log.exception("event=alert_delivery_round_failed")
