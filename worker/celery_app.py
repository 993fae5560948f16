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

The app is built from a :class:`~.settings.WorkerSettings` passed to
:func:`build_celery_app` (``trifinger-worker serve`` passes its own); nothing is read
from the environment at import time. The server sends the task by name and imports
none of this.
"""

from __future__ import annotations

from typing import Any

from celery import Celery

from . import queue_worker
from .settings import WorkerSettings

#: Above the longest job (its wall time, 1 h by default, plus reset and self-test).
VISIBILITY_TIMEOUT_S = 4 * 3600


def transport_options_for(broker_url: str) -> dict[str, Any]:
    """``visibility_timeout`` for the brokers that redeliver unacked messages after it
    (Redis, SQS). Not for others: the SQLAlchemy transport passes every option it does not
    know to ``create_engine()``, which refuses ``visibility_timeout``."""
    scheme = broker_url.split("://", 1)[0].lower()
    if scheme in {"redis", "rediss", "redis+socket", "sentinel", "sqs"}:
        return {"visibility_timeout": VISIBILITY_TIMEOUT_S}
    return {}


def celery_config(broker_url: str) -> dict[str, Any]:
    """The worker's Celery configuration (the module docstring says why each)."""
    return {
        "broker_url": broker_url,
        "broker_connection_retry_on_startup": True,
        "broker_connection_retry": True,
        #: None: retry forever (the default, 100, makes the worker exit after ~45 minutes)
        "broker_connection_max_retries": None,
        "broker_transport_options": transport_options_for(broker_url),
        "task_serializer": "json",
        "result_serializer": "json",
        "accept_content": ["json"],
        "task_ignore_result": True,
        "task_acks_late": True,
        "task_reject_on_worker_lost": True,
        "worker_prefetch_multiplier": 1,
        "worker_concurrency": 1,
        "worker_pool": "solo",
        "worker_cancel_long_running_tasks_on_connection_loss": True,
        "worker_hijack_root_logger": True,
        "task_track_started": False,
    }


def build_celery_app(settings: WorkerSettings) -> Celery:
    """The robot worker's Celery app for ``settings``: its broker, its one task, and
    the robot's worker started when Celery's worker is ready."""
    app = Celery("trifinger_worker", set_as_current=False)
    app.conf.update(celery_config(settings.broker_url))
    queue_worker.wire(app, settings)
    return app


#: For Celery's own command line only (``celery -A trifinger_cluster.worker.celery_app
#: inspect ping``, the containers' health check): the same configuration, its broker
#: from ``TRIFINGER_BROKER_URL`` when the configuration is first used; no task.
app = Celery("trifinger_worker", set_as_current=False)
app.add_defaults(lambda: celery_config(WorkerSettings().broker_url))
