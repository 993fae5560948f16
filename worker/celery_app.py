"""The robot worker's Celery app: one task, ``trifinger.run_job(job_id)``.

One worker process per robot, consuming only its robot's queue (``robot.NAME``):

- ``--pool solo -c 1``: the job runs in the worker's own process, beside the heartbeat
  thread, so a ``kill -9`` of the worker stops both and the server's reaper notices;
- prefetch 1 and late acks: a message is acknowledged only once its job has ended, and a
  lost worker's message goes back to the queue (``task_reject_on_worker_lost``); a
  redelivered message is harmless, as the claim refuses a job that already started;
- a broker visibility timeout above the longest job, so Redis does not hand a running
  job's message to another consumer;
- JSON only: nothing but the job id crosses the broker; no pickle;
- the broker may be down for any length of time (docs/job-outcomes.md, "When the broker
  is down"): the worker retries connecting forever (Celery's default gives up after 100
  retries, some 45 minutes, and the worker would exit, so the robot would go offline for
  an outage of the broker); its heartbeats and reports go to the API, not the broker, so
  a running job runs on and reports its end; only the acknowledgement of its message
  fails, the message is restored to the queue on reconnection, and the claim refuses it.

The server sends the task by name and imports none of this.
"""

from __future__ import annotations

import os
from typing import Any

from celery import Celery
from celery.signals import worker_ready, worker_shutdown

from trifinger_cluster.policy_interface.protocol.names import RUN_JOB_TASK

from . import queue_worker

DEFAULT_BROKER_URL = "redis://127.0.0.1:6379/0"
#: Above the longest job (its wall time, 1 h by default, plus reset and self-test).
VISIBILITY_TIMEOUT_S = 4 * 3600


def broker_url_from_env() -> str:
    return os.environ.get("TRIFINGER_BROKER_URL", DEFAULT_BROKER_URL)


def transport_options_for(broker_url: str) -> dict[str, Any]:
    """``visibility_timeout`` for the brokers that redeliver unacked messages after it
    (Redis, SQS). Not for others: the SQLAlchemy transport passes every option it does not
    know to ``create_engine()``, which refuses ``visibility_timeout``."""
    scheme = broker_url.split("://", 1)[0].lower()
    if scheme in {"redis", "rediss", "redis+socket", "sentinel", "sqs"}:
        return {"visibility_timeout": VISIBILITY_TIMEOUT_S}
    return {}


_BROKER_URL = broker_url_from_env()
app = Celery("trifinger_worker")
app.conf.update(
    broker_url=_BROKER_URL,
    broker_connection_retry_on_startup=True,
    broker_connection_retry=True,
    #: None: retry forever (the default, 100, makes the worker exit after ~45 minutes)
    broker_connection_max_retries=None,
    broker_transport_options=transport_options_for(_BROKER_URL),
    task_serializer="json",
    result_serializer="json",
    accept_content=["json"],
    task_ignore_result=True,
    task_acks_late=True,
    task_reject_on_worker_lost=True,
    worker_prefetch_multiplier=1,
    worker_concurrency=1,
    worker_pool="solo",
    worker_cancel_long_running_tasks_on_connection_loss=True,
    worker_hijack_root_logger=True,
    task_track_started=False,
)


def _run_job(job_id: int) -> None:
    """Claim job ``job_id`` through the API and run it; a refused claim does nothing."""
    queue_worker.run_claimed_job(int(job_id))


def _start_heartbeat(**_kwargs: Any) -> None:
    # Register the robot and keep it alive while idle, not only during jobs.
    queue_worker.start_worker()


def _stop_heartbeat(**_kwargs: Any) -> None:
    queue_worker.stop_worker()


run_job = app.task(name=RUN_JOB_TASK, ignore_result=True, acks_late=True)(_run_job)
worker_ready.connect(_start_heartbeat, weak=False)
worker_shutdown.connect(_stop_heartbeat, weak=False)
