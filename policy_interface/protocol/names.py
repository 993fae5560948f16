"""The vocabulary both sides of every wire use: states, tasks, clocks, routes, queues.

Standard library only: the policy host, the worker, the server and the client all
import this module.
"""

from __future__ import annotations

import enum


class JobStatus(enum.StrEnum):
    QUEUED = "queued"
    PREPARING = "preparing"
    RUNNING = "running"
    SELF_TEST = "self_test"
    SUCCEEDED = "succeeded"
    #: the user's: build error, crash, bad action, too slow
    FAILED = "failed"
    #: ours: robot, self-test, sandbox, worker lost; retried on another robot
    HOST_ERROR = "host_error"
    CANCELLED = "cancelled"
    TIMED_OUT = "timed_out"

    @property
    def is_final(self) -> bool:
        return self in FINAL_STATES

    @property
    def is_attempt_over(self) -> bool:
        return self in ATTEMPT_OVER_STATES


#: States in which a robot is working on the job.
ACTIVE_STATES = frozenset({JobStatus.PREPARING, JobStatus.RUNNING, JobStatus.SELF_TEST})
#: Final from the user's point of view: ``host_error`` is not, the server retries the job
#: on another robot (or fails it after the last attempt).
FINAL_STATES = frozenset(
    {JobStatus.SUCCEEDED, JobStatus.FAILED, JobStatus.CANCELLED, JobStatus.TIMED_OUT}
)
#: States that end one attempt on one robot: the final ones plus ``host_error``. A
#: worker stops reporting on a job once it has sent one of these.
ATTEMPT_OVER_STATES = FINAL_STATES | {JobStatus.HOST_ERROR}


class VideoState(enum.StrEnum):
    """Where a job's episode videos stand. They are rendered by the robot's worker after
    the job has ended (``worker/video_spool.py``), so a final job may still be
    ``pending`` or ``rendering``."""

    #: not asked for (``--no-video``, or more episodes than videos are made for by default)
    OFF = "off"
    #: asked for; the robot has not started rendering (the job may still be running)
    PENDING = "pending"
    RENDERING = "rendering"
    READY = "ready"
    #: no video: the robot does not render them, the job had no steps, or rendering failed
    #: (the message says which)
    UNAVAILABLE = "unavailable"

    @property
    def is_settled(self) -> bool:
        return self in (VideoState.OFF, VideoState.READY, VideoState.UNAVAILABLE)


class RobotState(enum.StrEnum):
    IDLE = "idle"
    BUSY = "busy"
    #: finishes its current job, takes no new one
    DRAINING = "draining"
    #: self-test failed or an operator said so
    DEACTIVATED = "deactivated"
    #: no heartbeat
    OFFLINE = "offline"


class RobotBackendName(enum.StrEnum):
    """What a robot runs its jobs on; its worker registers it (``robot_backend``)."""

    #: the PyBullet TriFingerPro, paced by the worker
    SIM = "sim"
    #: no physics and no self-test: for scale tests of the queue; its results say nothing
    #: about a policy, so no campaign or collection takes such a robot
    KINEMATIC = "kinematic"
    #: a TriFingerPro (named by operators for robots that are; no worker runs one yet)
    REAL = "real"


class TaskName(enum.StrEnum):
    PUSH = "push"
    LIFT = "lift"


class ClockMode(enum.StrEnum):
    """How the robot's time runs: the wall clock (a real robot), or as fast as it can."""

    REALTIME = "realtime"
    FAST = "fast"


#: Every HTTP route of the server lives under this prefix.
API_PREFIX = "/api/v1"
#: The dashboard's page of one job (not under the API prefix): where a researcher lands
#: from ``trifinger-submit submit``.
JOB_PAGE_PATH = "/dashboard/jobs/{job_id}"
#: The one Celery task the dispatcher sends and the robot workers run.
RUN_JOB_TASK = "trifinger.run_job"
#: A robot's own Celery queue is this prefix plus the robot's name.
ROBOT_QUEUE_PREFIX = "robot."


def robot_queue(robot_name: str) -> str:
    """The Celery queue that only ``robot_name``'s worker consumes."""
    return ROBOT_QUEUE_PREFIX + robot_name


def robot_of_queue(queue: str) -> str | None:
    """The robot whose queue ``queue`` is, or None when it is not a robot's queue."""
    if not queue.startswith(ROBOT_QUEUE_PREFIX) or len(queue) <= len(ROBOT_QUEUE_PREFIX):
        return None
    return queue[len(ROBOT_QUEUE_PREFIX) :]
