"""Job states, shared by the worker (which reports them) and the server (which stores them)."""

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
    def is_finished(self) -> bool:
        return self in FINISHED_STATES


FINISHED_STATES = frozenset(
    {
        JobStatus.SUCCEEDED,
        JobStatus.FAILED,
        JobStatus.HOST_ERROR,
        JobStatus.CANCELLED,
        JobStatus.TIMED_OUT,
    }
)
