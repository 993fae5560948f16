"""The dispatcher process: reap silent robots, give up on evaluation jobs whose robot
stays out of service and on videos whose robot sends no news, queue the jobs data
collections need, assign queued jobs, send them to Celery. It needs no API process.

The server sends ``run_job(job_id)`` by task name to the robot's own queue and imports
no worker code. Only ids cross the broker, never pickles.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from typing import Any

from celery import Celery

from trifinger_cluster.policy_interface.protocol.names import RUN_JOB_TASK, robot_queue

from . import videos, wakeup
from .data_collection import top_up
from .db import Database
from .dispatch import (
    RESEND_AFTER_S,
    Assignment,
    assign,
    expire_robot_waits,
    lock_round,
    unclaimed,
)
from .overdue_jobs import end_overdue
from .robots import reap
from .settings import ServerSettings

log = logging.getLogger(__name__)


#: After a failed send (the broker is down), the sender tries the job again this often,
#: so it goes out within about a second of the broker's return, not at the next
#: ``unclaimed`` resend (every ``RESEND_AFTER_S``). That resend stays the durable path:
#: it needs no memory of the failure, so it also covers a restarted dispatcher.
RETRY_UNSENT_S = 1.0
#: A broker that does not answer (a network partition, no "connection refused") must not
#: hang a dispatch round, whose reaper and assignments need no broker.
BROKER_SOCKET_TIMEOUT_S = 5.0


def _transport_options(broker_url: str) -> dict[str, Any]:
    # Only Redis knows these; the SQLAlchemy transport passes unknown options to
    # create_engine(), which refuses them.
    scheme = broker_url.split("://", 1)[0].lower()
    if scheme in {"redis", "rediss", "redis+socket", "sentinel"}:
        return {
            "socket_connect_timeout": BROKER_SOCKET_TIMEOUT_S,
            "socket_timeout": BROKER_SOCKET_TIMEOUT_S,
        }
    return {}


def celery_sender(
    settings: ServerSettings, retry_unsent_s: float = RETRY_UNSENT_S
) -> Callable[[Assignment], None]:
    """``send(assignment)``: ``run_job(job_id)`` to the robot's queue. Raises when the
    broker does not take it; the job stays assigned but unsent (``queued`` with its robot
    in the database) and this sender tries it again every ``retry_unsent_s`` for up to
    ``RESEND_AFTER_S``, after which the dispatcher's ``unclaimed`` sends it again (and a
    failure there starts the retries anew). A message sent twice is harmless: the claim
    refuses a job that is no longer queued for that robot."""
    app = Celery("trifinger_dispatcher", broker=settings.broker_url)
    app.conf.task_serializer = "json"
    app.conf.accept_content = ["json"]
    app.conf.broker_transport_options = _transport_options(settings.broker_url)
    publishing = threading.Lock()  # one publisher at a time: the dispatcher or the retries
    state = threading.Lock()
    #: job id -> (its latest assignment, until when to retry it)
    unsent: dict[int, tuple[Assignment, float]] = {}
    retrier: list[threading.Thread] = []

    def publish(assignment: Assignment) -> None:
        with publishing:
            app.send_task(
                RUN_JOB_TASK,
                args=[assignment.job_id],
                queue=robot_queue(assignment.robot_name),
            )

    def sent(assignment: Assignment) -> None:
        with state:
            if unsent.get(assignment.job_id, (None, 0.0))[0] == assignment:
                del unsent[assignment.job_id]

    def retry_unsent() -> None:
        while True:
            time.sleep(retry_unsent_s)
            with state:
                now = time.monotonic()
                for job_id in [j for j, (_, until) in unsent.items() if until < now]:
                    del unsent[job_id]  # the dispatcher's resend takes over
                pending = [assignment for assignment, _ in unsent.values()]
                if not pending:
                    retrier.clear()
                    return
            for assignment in pending:
                try:
                    publish(assignment)
                except Exception as error:
                    log.debug("event=send_retry_failed job=%s error=%r", assignment.job_id, error)
                    break  # the broker is still down: the others would fail too
                sent(assignment)
                log.info(
                    "event=dispatched job=%s robot=%s after=send_failed",
                    assignment.job_id,
                    assignment.robot_name,
                )

    def send(assignment: Assignment) -> None:
        try:
            publish(assignment)
        except Exception:
            with state:
                unsent[assignment.job_id] = (assignment, time.monotonic() + RESEND_AFTER_S)
                if not retrier:
                    thread = threading.Thread(
                        target=retry_unsent, name="dispatcher-send-retry", daemon=True
                    )
                    retrier.append(thread)
                    thread.start()
            raise
        with state:
            unsent.pop(assignment.job_id, None)

    return send


class Dispatcher:
    def __init__(
        self, db: Database, settings: ServerSettings, send: Callable[[Assignment], None]
    ) -> None:
        self.db = db
        self.settings = settings
        self.send = send

    def run_once(self) -> list[Assignment]:
        with self.db.write() as session:
            lock_round(session)
            for robot in reap(session, self.settings):
                log.warning("event=robot_offline robot=%s", robot.name)
            for job in expire_robot_waits(session, self.settings):
                log.warning(
                    "event=robot_wait_expired job=%s evaluation=%s", job.id, job.evaluation_id
                )
            for job in end_overdue(session, self.settings):
                log.warning("event=job_overdue job=%s robot=%s", job.id, job.robot_id)
            for job in videos.expire_overdue(session, self.settings):
                log.warning("event=videos_overdue job=%s", job.id)
            for job in top_up(session, self.settings):
                log.info("event=collection_job job=%s collection=%s", job.id, job.collection_id)
            assignments = assign(session, self.settings) + unclaimed(session)
        for assignment in assignments:
            try:
                self.send(assignment)
                log.info(
                    "event=dispatched job=%s robot=%s", assignment.job_id, assignment.robot_name
                )
            except Exception:
                log.exception(
                    "event=send_failed job=%s robot=%s", assignment.job_id, assignment.robot_name
                )
        return assignments

    def run_forever(self, stop: threading.Event) -> None:
        """A round every ``dispatch_interval_s``, and one right after each wake-up (a job
        queued, a robot free; server/wakeup.py) when ``settings.wakeups`` is on."""
        woken = threading.Event()
        unsubscribe = None
        wakeups = None
        if self.settings.wakeups:
            wakeups = wakeup.wakeups_for(self.settings)
            wakeup.attach(self.db, wakeups)
            unsubscribe = wakeups.subscribe(wakeup.DISPATCH, lambda _message: woken.set())
        try:
            while not stop.is_set():
                woken.clear()  # a wake-up during the round asks for another one
                try:
                    self.run_once()
                except Exception:
                    log.exception("event=dispatch_round_failed")
                wakeup.wait_for(woken, self.settings.dispatch_interval_s, stop)
        finally:
            if unsubscribe is not None:
                unsubscribe()
            if wakeups is not None:
                wakeups.close()
