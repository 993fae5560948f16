"""The robot worker's Celery task and its wiring: the one place that connects Celery to
a :class:`~.robot_worker.RobotWorker`.

:func:`wire` registers the task ``trifinger.run_job(job_id)`` and the worker's start and
shutdown on a Celery app. The process's state is one :class:`QueueWorkerProcess`, made
by :func:`wire` and reached by the task's closure; its :class:`RobotWorker` is created
when Celery's worker is ready (``worker_ready``: it registers the robot and starts the
heartbeat, so the robot shows up while idle, before any job) and stopped at
``worker_shutdown``.

The parts, each in its own module: ``robot_worker.py`` (one job: claim, run, end),
``heartbeat.py``, ``commands.py`` (operators' commands), ``claims.py``,
``reporting.py`` (reports while a job runs), ``final_report.py`` and ``job_end.py`` (a
job's end, kept on this PC until the server has it), ``delivery.py`` (the one retry
policy). Settings: :class:`~.settings.WorkerSettings`.
"""

from __future__ import annotations

import logging
import threading
from typing import Any

from celery import Celery
from celery.signals import worker_ready, worker_shutdown

from trifinger_cluster.policy_interface.protocol.names import RUN_JOB_TASK

from .robot_worker import RobotWorker
from .settings import WorkerSettings

log = logging.getLogger(__name__)


class QueueWorkerProcess:
    """What one Celery worker process holds: its settings and, from the worker's start
    on, its :class:`RobotWorker`."""

    def __init__(self, settings: WorkerSettings) -> None:
        self.settings = settings
        self._lock = threading.Lock()
        self._worker: RobotWorker | None = None

    @property
    def worker(self) -> RobotWorker | None:
        with self._lock:
            return self._worker

    def start(self) -> RobotWorker:
        """Create the robot's worker (once), register the robot, start its heartbeat."""
        with self._lock:
            if self._worker is None:
                # one line per heartbeat would drown the job's events
                logging.getLogger("httpx").setLevel(logging.WARNING)
                self._worker = RobotWorker.create(self.settings)
            worker = self._worker
        worker.start()
        return worker

    def stop(self) -> None:
        worker = self.worker
        if worker is not None:
            worker.stop()

    def run_job(self, job_id: int) -> None:
        """The body of the ``trifinger.run_job`` task: claim the job through the API and
        run it; a refused claim does nothing."""
        worker = self.worker or self.start()
        worker.run_claimed_job(job_id)


def wire(app: Celery, settings: WorkerSettings) -> QueueWorkerProcess:
    """Register the task and the start/shutdown handlers of ``app``'s worker."""
    process = QueueWorkerProcess(settings)

    def run_job(job_id: int) -> None:
        process.run_job(int(job_id))

    def on_ready(sender: Any = None, **_kwargs: Any) -> None:
        if getattr(sender, "app", app) is app:
            process.start()

    def on_shutdown(sender: Any = None, **_kwargs: Any) -> None:
        if getattr(sender, "app", app) is app:
            process.stop()

    app.task(name=RUN_JOB_TASK, ignore_result=True, acks_late=True)(run_job)
    worker_ready.connect(on_ready, weak=False)
    worker_shutdown.connect(on_shutdown, weak=False)
    return process
