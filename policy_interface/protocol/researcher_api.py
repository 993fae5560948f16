"""The researcher-facing HTTP API (``/api/v1``): jobs, their events and artifacts,
evaluations and the robots.

The server validates requests with these classes and serves its answers as them; the
researcher's client parses the answers with the very same classes
(``trifinger_cluster.client.api``). Answers accept fields a newer server adds
(pydantic's default ``extra="ignore"``) and are frozen; requests refuse unknown fields
(``extra="forbid"``), so that a misspelt option is a 422 rather than silently ignored.
"""

from __future__ import annotations

import enum
from datetime import datetime
from typing import Any

from pydantic import BaseModel, ConfigDict, Field

from ..tasks import MAX_EPISODE_STEPS
from .job_options import ActionNoise
from .names import ClockMode, JobStatus, RobotState, TaskName, VideoState
from .robot_api import StoredText


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


# -- requests -----------------------------------------------------------------------


class JobCreate(_Request):
    """``POST /jobs``: run a policy repository's commit on one robot."""

    repository: StoredText = Field(min_length=1, max_length=2048, description="Git URL (https)")
    ref: StoredText = Field(min_length=1, max_length=255, description="Branch, tag or commit")
    task: TaskName
    n_episodes: int | None = Field(default=None, ge=1, le=100)
    robot: StoredText | None = Field(default=None, max_length=64, description="Run on this robot")
    #: steps per episode (short drills); None is the task's
    episode_length: int | None = Field(default=None, ge=1, le=MAX_EPISODE_STEPS)
    clock: ClockMode = ClockMode.REALTIME
    #: Gaussian noise the robot's worker adds to the policy's actions (weak datasets)
    action_noise: ActionNoise | None = None
    #: record the three cameras' images in the episode log (fast clock only: rendering
    #: them costs more than a realtime step has)
    record_images: bool = False
    #: episode videos, rendered by the robot after the job; None: yes for jobs of at most
    #: ``job_options.VIDEO_DEFAULT_MAX_EPISODES`` episodes
    video: bool | None = None


class EvaluationCreate(_Request):
    """``POST /evaluations``: one submission on ``n_robots`` robots, each with its goals."""

    repository: StoredText = Field(min_length=1, max_length=2048)
    ref: StoredText = Field(min_length=1, max_length=255)
    task: TaskName
    n_robots: int = Field(default=6, ge=1, le=32)
    episode_length: int | None = Field(default=None, ge=1, le=MAX_EPISODE_STEPS)
    clock: ClockMode = ClockMode.REALTIME


# -- jobs ---------------------------------------------------------------------------


class JobSubmitted(_Answer):
    id: int
    state: JobStatus
    queue_position: int


class Progress(_Answer):
    episode: int
    n_episodes: int
    step: int
    episode_length: int


class AttemptPublic(_Answer):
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


class JobPublic(_Answer):
    id: int
    user: str
    state: JobStatus
    task: TaskName
    repository: str
    ref: str
    commit: str | None
    robot: str | None
    #: the robot the job must run on (an evaluation's, or ``robot`` at submission)
    requested_robot: str | None
    n_episodes: int
    episode_length: int | None
    clock: ClockMode
    attempt: int
    progress: Progress
    queue_position: int | None
    #: why a queued job is not starting, e.g. "waiting for sim-2, out of service since ..."
    waiting_reason: str | None
    #: the current (or final) attempt's error only; earlier attempts' are in ``attempts``
    error: str | None
    #: every attempt, oldest first (only a host error starts another one)
    attempts: list[AttemptPublic]
    #: the aggregate over the job's episodes (``results.json`` has each episode's)
    results: dict[str, Any] | None
    evaluation_id: int | None
    created_at: datetime
    started_at: datetime | None
    finished_at: datetime | None
    action_noise: ActionNoise | None = None
    record_images: bool = False
    #: the data-collection campaign it collects for
    collection_id: int | None = None
    #: the episode videos (artifacts ``episode-000.mp4``, ...), which come after the job
    #: has ended
    video_state: VideoState = VideoState.OFF
    #: why there is no video, or how far rendering is
    video_message: str | None = None

    @property
    def is_finished(self) -> bool:
        """The job has ended for good (``host_error`` has not: it is retried)."""
        return self.state.is_final


class JobsPublic(_Answer):
    """``GET /jobs``: one page, newest first."""

    data: list[JobPublic]
    #: how many jobs match in all (every page)
    count: int
    #: ask for ``before_id=<this>`` to get the next (older) page; None on the last page.
    #: Unlike an offset, this skips or repeats no job when new ones arrive meanwhile.
    next_before_id: int | None = None


class EventPublic(_Answer):
    """One event of a job: ``kind`` is ``state`` (data: from, to, reason, attempt: the
    attempt it belongs to), ``progress`` (episode, step, episode_length, episode_return,
    summary when an episode ended) or ``log`` (line). The event stream ends with an
    ``end`` event (data: state) that has no ``id``."""

    id: int | None
    kind: str
    created_at: datetime | None = None
    data: dict[str, Any]


class TimelineEntry(_Answer):
    """One state a job went through (``kind`` "state"), or a step of its videos
    (``kind`` "video", after the job's end)."""

    kind: str
    #: the job's state (a ``JobStatus``) or the videos' (a ``VideoState``)
    state: str
    attempt: int
    at: datetime
    #: how long the job was in this state; for the current state, until now
    duration_s: float | None
    #: the state the job is in now (its duration still grows)
    current: bool = False
    #: why the job got here (a failure's reason), or the videos' message
    message: str | None = None
    robot: str | None = None


class JobTimeline(_Answer):
    """``GET /jobs/{id}/timeline``: queued -> ... -> final, oldest first."""

    job_id: int
    state: JobStatus
    entries: list[TimelineEntry]


class ArtifactPublic(_Answer):
    name: str
    size: int
    sha256: str
    attempt: int
    #: where to download it (relative to the server's root)
    url: str


class ArtifactsPublic(_Answer):
    data: list[ArtifactPublic]
    count: int


# -- the robots -----------------------------------------------------------------------


class RobotPublic(_Answer):
    name: str
    backend: str
    #: ``idle``, ``busy``, ``draining``, ``deactivated`` or ``offline``
    state: RobotState
    state_reason: str | None
    current_job_id: int | None
    last_heartbeat_at: datetime | None
    last_self_test: dict[str, Any] | None


class RobotsPublic(_Answer):
    data: list[RobotPublic]
    count: int


# -- evaluations --------------------------------------------------------------------


class MetricSummary(_Answer):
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
    #: the job ended failed or timed_out: shown, not in the aggregate
    FAILED = "failed"
    #: its owner cancelled the job: no result (a campaign's resume runs it again)
    CANCELLED = "cancelled"
    #: the robot's side failed every attempt (``max_host_errors``): no result, nothing
    #: of the policy's went wrong (a campaign's resume runs it again)
    HOST_ERROR = "host_error"
    #: its robot stayed out of service past ``evaluation_robot_wait_s``: no result
    MISSING = "missing"


class EvaluationState(enum.StrEnum):
    RUNNING = "running"
    #: every job of it has ended
    FINISHED = "finished"


class TrialPublic(_Answer):
    robot: str
    job_id: int
    status: TrialStatus
    #: the job's error, or why it waits
    reason: str | None


class EvaluationPublic(_Answer):
    id: int
    task: TaskName
    repository: str
    ref: str
    n_robots: int
    jobs: list[JobPublic]
    #: one per robot, in the order of ``jobs``
    trials: list[TrialPublic]
    state: EvaluationState
    #: episodes in the aggregate (of the succeeded trials)
    n_trials: int
    #: robots in the aggregate (their trial succeeded)
    n_counted: int
    #: success, transient_success, mean_momentary_success, return: mean ± std over the
    #: robots whose trial succeeded; failed and missing trials are not in it
    aggregate: dict[str, MetricSummary]
    #: why the evaluation is not finishing, while a trial waits for its robot
    waiting_reason: str | None

    @property
    def is_finished(self) -> bool:
        return self.state is EvaluationState.FINISHED

    def robots_with(self, status: TrialStatus) -> list[str]:
        """The robots whose trial is in ``status``, in the order of ``trials``."""
        return [t.robot for t in self.trials if t.status == status]

    @property
    def aggregate_scope(self) -> str:
        """What the aggregate is over: "over 5 of 6 robots; 1 failed (sim-3), 0 missing"."""
        apart = []
        for status in (
            TrialStatus.FAILED,
            TrialStatus.CANCELLED,
            TrialStatus.HOST_ERROR,
            TrialStatus.MISSING,
        ):
            robots = self.robots_with(status)
            if status in (TrialStatus.CANCELLED, TrialStatus.HOST_ERROR) and not robots:
                continue  # named only when it happened
            named = f" ({', '.join(robots)})" if robots else ""
            apart.append(f"{len(robots)} {status}{named}")
        return f"over {self.n_counted} of {self.n_robots} robots; {', '.join(apart)}"
