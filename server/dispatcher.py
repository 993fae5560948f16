"""The dispatcher process: reap silent robots, give up on evaluation jobs whose robot
stays out of service, assign queued jobs, send them to Celery. It needs no API process.

The server sends ``run_job(job_id)`` by task name to the robot's own queue and imports
no worker code. Only ids cross the broker, never pickles.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

from celery import Celery

from .db import Database
from .dispatch import Assignment, assign, expire_robot_waits, unclaimed
from .robots import reap
from .settings import ServerSettings

log = logging.getLogger(__name__)

RUN_JOB_TASK = "trifinger.run_job"


def celery_sender(settings: ServerSettings) -> Callable[[Assignment], None]:
    app = Celery("trifinger_dispatcher", broker=settings.broker_url)
    app.conf.task_serializer = "json"
    app.conf.accept_content = ["json"]

    def send(assignment: Assignment) -> None:
        app.send_task(
            RUN_JOB_TASK,
            args=[assignment.job_id],
            queue=settings.robot_queue(assignment.robot_name),
        )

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
            for robot in reap(session, self.settings):
                log.warning("event=robot_offline robot=%s", robot.name)
            for job in expire_robot_waits(session, self.settings):
                log.warning(
                    "event=robot_wait_expired job=%s evaluation=%s", job.id, job.evaluation_id
                )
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
        while not stop.is_set():
            try:
                self.run_once()
            except Exception:
                log.exception("event=dispatch_round_failed")
            stop.wait(self.settings.dispatch_interval_s)
