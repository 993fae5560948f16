"""The API's schemas, one family per entity, kept apart from the ORM models."""

from __future__ import annotations

from datetime import datetime
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field

from trifinger_cluster.policy_interface.job_status import JobStatus

TaskLiteral = Literal["push", "lift"]
ClockLiteral = Literal["realtime", "fast"]


class JobCreate(BaseModel):
    model_config = ConfigDict(extra="forbid")

    repository: str = Field(min_length=1, max_length=2048, description="Git URL (https)")
    ref: str = Field(min_length=1, max_length=255, description="Branch, tag or commit")
    task: TaskLiteral
    n_episodes: int | None = Field(default=None, ge=1, le=100)
    robot: str | None = Field(default=None, max_length=64, description="Run on this robot")
    #: steps per episode (short drills); None is the task's
    episode_length: int | None = Field(default=None, ge=1, le=1500)
    clock: ClockLiteral = "realtime"


class Progress(BaseModel):
    episode: int
    n_episodes: int
    step: int
    episode_length: int


class JobPublic(BaseModel):
    id: int
    user: str
    state: JobStatus
    task: str
    repository: str
    ref: str
    commit: str | None
    robot: str | None
    n_episodes: int
    episode_length: int | None
    clock: str
    attempt: int
    progress: Progress
    queue_position: int | None
    error: str | None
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

    repository: str = Field(min_length=1, max_length=2048)
    ref: str = Field(min_length=1, max_length=255)
    task: TaskLiteral
    n_robots: int = Field(default=6, ge=1, le=32)
    episode_length: int | None = Field(default=None, ge=1, le=1500)
    clock: ClockLiteral = "realtime"


class MetricSummary(BaseModel):
    mean: float | None
    std: float | None


class EvaluationPublic(BaseModel):
    id: int
    task: str
    repository: str
    ref: str
    n_robots: int
    jobs: list[JobPublic]
    state: str
    n_trials: int
    #: success, transient_success, mean_momentary_success, return: mean ± std over robots
    aggregate: dict[str, MetricSummary]


# -- internal (workers) -------------------------------------------------------------


class RobotRegister(BaseModel):
    model_config = ConfigDict(extra="forbid")
    backend: str = "sim"


class JobClaimed(BaseModel):
    id: int
    task: str
    repository: str
    ref: str
    n_episodes: int
    episode_length: int | None
    clock: ClockLiteral
    attempt: int
    wall_time_s: float
    robot_id: int


class StateReport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    state: JobStatus
    message: str | None = Field(default=None, max_length=20_000)
    commit: str | None = Field(default=None, max_length=64)
    results: dict[str, Any] | None = None


class ProgressReport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    episode: int = Field(ge=0)
    step: int = Field(ge=0)
    episode_length: int = Field(ge=0)
    episode_return: float | None = None
    summary: dict[str, Any] | None = None


class LogReport(BaseModel):
    model_config = ConfigDict(extra="forbid")
    lines: list[str] = Field(max_length=1000)


class SelfTestReportIn(BaseModel):
    model_config = ConfigDict(extra="forbid")
    passed: bool
    summary: str = Field(max_length=20_000)
    checks: list[dict[str, Any]]


class ControlPublic(BaseModel):
    """What the server tells a worker about its job (heartbeat answers)."""

    cancel_requested: bool
    state: JobStatus


class UserCreated(BaseModel):
    name: str
    role: str
    token: str
