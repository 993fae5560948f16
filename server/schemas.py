"""The API's schemas, one family per entity, kept apart from the ORM models."""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import (
    MAX_INT,
    ArtifactStored,
    CommandAck,
    ControlPublic,
    HeartbeatAnswer,
    JobClaimed,
    LogReport,
    ProgressReport,
    ReportText,
    RobotRegister,
    SelfTestReportIn,
    StateReport,
    StoredText,
)

TaskLiteral = Literal["push", "lift"]
ClockLiteral = Literal["realtime", "fast"]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    repository: StoredText = Field(min_length=1, max_length=2048, description="Git URL (https)")
    ref: StoredText = Field(min_length=1, max_length=255, description="Branch, tag or commit")
    task: TaskLiteral
    n_episodes: int | None = Field(default=None, ge=1, le=100)
    robot: StoredText | None = Field(default=None, max_length=64, description="Run on this robot")
    #: steps per episode (short drills); None is the task's
    episode_length: int | None = Field(default=None, ge=1, le=1500)
    clock: ClockLiteral = "realtime"


class Progress(BaseModel):
    episode: int
    n_episodes: int
    step: int
    episode_length: int


class AttemptPublic(BaseModel):
    """One run of a job: the first, or a retry after a host error."""

    attempt: int
    #: the robot that claimed it (None while it has not started)
    robot: str | None
    #: where this attempt stands or how it ended (``host_error``: it was retried)
    state: JobStatus
    #: why this attempt ended, if it ended badly
    error: str | None
    started_at: datetime | None
    ended_at: datetime | None


class JobPublic(BaseModel):
    id: int
    user: str
    state: JobStatus
    task: str
    repository: str
    ref: str
    commit: str | None
    robot: str | None
    #: the robot the job must run on (an evaluation's, or ``robot`` at submission)
    requested_robot: str | None
    n_episodes: int
    episode_length: int | None
    clock: str
    attempt: int
    progress: Progress
    queue_position: int | None
    #: why a queued job is not starting, e.g. "waiting for sim-2, out of service since ..."
    waiting_reason: str | None
    #: the current (or final) attempt's error only; earlier attempts' are in ``attempts``
    error: str | None
    #: every attempt, oldest first (only a host error starts another one)
    attempts: list[AttemptPublic]
    results: dict[str, Any] | None
    evaluation_id: int | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None


class JobSubmitted(BaseModel):
    id: int
    state: JobStatus
    queue_position: int


class JobsPublic(BaseModel):
    data: list[JobPublic]
    count: int


class EventPublic(BaseModel):
    id: int
    kind: str
    created_at: datetime
    data: dict[str, Any]


class ArtifactPublic(BaseModel):
    name: str
    size: int
    sha256: str
    attempt: int
    url: str


class ArtifactsPublic(BaseModel):
    data: list[ArtifactPublic]
    count: int


class RobotPublic(BaseModel):
    name: str
    backend: str
    state: str
    state_reason: str | None
    current_job_id: int | None
    last_heartbeat_at: datetime | None
    last_self_test: dict[str, Any] | None


class RobotsPublic(BaseModel):
    data: list[RobotPublic]
    count: int


class EvaluationCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    repository: StoredText = Field(min_length=1, max_length=2048)
    ref: StoredText = Field(min_length=1, max_length=255)
    task: TaskLiteral
    n_robots: int = Field(default=6, ge=1, le=32)
    episode_length: int | None = Field(default=None, ge=1, le=1500)
    clock: ClockLiteral = "realtime"


class MetricSummary(BaseModel):
    mean: float | None
    std: float | None


class TrialStatus(enum.StrEnum):
    """Where one robot's trial of an evaluation (its job) stands."""

    QUEUED = "queued"
    #: queued for its robot while that robot is out of service
    WAITING = "waiting"
    RUNNING = "running"
    #: the job succeeded: the trial is in the aggregate
    SUCCEEDED = "succeeded"
    #: the job ended failed, timed_out or cancelled: shown, not in the aggregate
    FAILED = "failed"
    #: its robot stayed out of service past ``evaluation_robot_wait_s``: no result
    MISSING = "missing"


class TrialPublic(BaseModel):
    robot: str
    job_id: int
    status: TrialStatus
    #: the job's error, or why it waits
    reason: str | None


class EvaluationPublic(BaseModel):
    id: int
    task: str
    repository: str
    ref: str
    n_robots: int
    jobs: list[JobPublic]
    #: one per robot, in the order of ``jobs``
    trials: list[TrialPublic]
    state: str
    #: episodes in the aggregate (of the succeeded trials)
    n_trials: int
    #: robots in the aggregate (their trial succeeded)
    n_counted: int
    #: success, transient_success, mean_momentary_success, return: mean ± std over the
    #: robots whose trial succeeded; failed and missing trials are not in it
    aggregate: dict[str, MetricSummary]
    #: why the evaluation is not finishing, while a trial waits for its robot
    waiting_reason: str | None


class UserCreated(BaseModel):
    name: str
    role: str
    token: str


# -- refusals (4xx) -----------------------------------------------------------------


class ErrorMessage(BaseModel):
    """A refused request: ``detail`` says what was wrong and what to do."""

    detail: str


class FieldError(BaseModel):
    """One invalid input: where (``loc``), what to fix (``msg``), and the value sent."""

    type: str
    #: e.g. ``["body", "n_episodes"]``, ``["path", "job_id"]``, ``["header", "last-event-id"]``
    loc: list[str | int]
    msg: str
    input: Any = None
    ctx: dict[str, Any] | None = None


class InvalidRequest(BaseModel):
    """422: the field errors of a request that does not match the schema, or one message
    from a check beyond it (an unknown robot, a disallowed host, a wrong attempt, ...)."""

    detail: str | list[FieldError]


__all__ = [  # the robot-facing models are the contract's, served under these names
    "MAX_INT",
    "ArtifactStored",
    "CommandAck",
    "ControlPublic",
    "HeartbeatAnswer",
    "JobClaimed",
    "LogReport",
    "ProgressReport",
    "ReportText",
    "RobotRegister",
    "SelfTestReportIn",
    "StateReport",
    "StoredText",
]
