"""The robot-facing HTTP API (``/api/v1/internal``): what a worker sends and is answered.

The server validates requests with these classes and serves its answers as them; the
worker builds its requests and parses the answers with the very same classes. Answers
accept fields a newer server adds (pydantic's default ``extra="ignore"``); requests
refuse unknown fields (``extra="forbid"``), so that a worker's typo is a 422, not a
silently dropped value.

The bounds on request fields are the database's (an INTEGER column, a text column
without NUL): checking them on the worker's side too only refuses what the server
would refuse.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import AfterValidator, BaseModel, ConfigDict, Field

from ..untrusted_text import safe_text
from .job_options import ActionNoise
from .names import ClockMode, JobStatus, RobotState, TaskName, VideoState

#: The largest value of an INTEGER column: 32 bits on PostgreSQL (SQLite's are 64).
MAX_INT = 2**31 - 1


def _no_nul(value: str) -> str:
    if "\x00" in value:
        raise ValueError("must not contain NUL characters (\\u0000)")
    return value


#: A string stored in a text column: PostgreSQL refuses NUL characters in text. Also
#: used by the researcher-facing requests (:mod:`.researcher_api`).
StoredText = Annotated[str, AfterValidator(_no_nul)]
#: A worker's diagnostic text (an error message, a log line, a self-test summary): the
#: worker makes a policy's and a repository's text safe where it enters
#: (:func:`~trifinger_cluster.policy_interface.untrusted_text.safe_text`); the server does
#: it again, so that no robot's text, also not a stolen token's, reaches a terminal, a
#: page or a webhook with control characters, and a NUL never loses a final report.
ReportText = Annotated[str, AfterValidator(safe_text)]


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


# -- requests (worker -> server) ----------------------------------------------------


class RobotRegister(_Request):
    """``POST /internal/robots/register``: the worker starts."""

    backend: StoredText = Field(default="sim", min_length=1, max_length=16)


class CommandAck(_Request):
    """``POST /internal/robots/commands/{id}/ack``: the worker ran (or refused) it."""

    result: dict[str, Any] | None = None


class StateReport(_Request):
    """``POST /internal/jobs/{id}/state``: the job moved on (repeating one is harmless)."""

    state: JobStatus
    message: ReportText | None = Field(default=None, max_length=20_000)
    commit: StoredText | None = Field(default=None, max_length=64)
    results: dict[str, Any] | None = None


class ProgressReport(_Request):
    """``POST /internal/jobs/{id}/progress``: where the running job is."""

    episode: int = Field(ge=0, le=MAX_INT)
    step: int = Field(ge=0, le=MAX_INT)
    episode_length: int = Field(ge=0, le=MAX_INT)
    episode_return: float | None = Field(default=None, allow_inf_nan=False)
    summary: dict[str, Any] | None = None


class LogReport(_Request):
    """``POST /internal/jobs/{id}/logs``: lines of the job's log, in order."""

    lines: list[ReportText] = Field(max_length=1000)


#: More checks than any self-test has (the seed's has about 30).
MAX_SELF_TEST_CHECKS = 500


class SelfTestCheck(_Request):
    """One check of a self-test, flat: the fields the worker's ``self_test.Check`` has.
    A robot's report is as strictly shaped as a researcher's request: no nesting that
    the pages, the fleet snapshot or the alerts could choke on."""

    name: ReportText = Field(min_length=1, max_length=200)
    passed: bool | None = None
    #: None where the value was not a finite number (the worker's ``json_safe``)
    value: float | None = None
    threshold: float | None = None
    #: "max": the value must stay at or below the threshold; "min": at or above
    bound: Literal["max", "min"] | None = None
    detail: ReportText = Field(default="", max_length=2_000)


class SelfTestReportIn(_Request):
    """``POST /internal/robots/self-test``: after a job, or for an operator's command."""

    passed: bool
    summary: ReportText = Field(max_length=20_000)
    checks: list[SelfTestCheck] = Field(max_length=MAX_SELF_TEST_CHECKS)


# -- answers (server -> worker) -----------------------------------------------------


class HeartbeatAnswer(_Answer):
    """The answer to a registration or a heartbeat."""

    robot: str
    #: the robot's state as the server sees it: ``idle``, ``busy``, ``draining``, ``deactivated``
    state: RobotState
    job_id: int | None
    #: the robot's current job was cancelled by its user: stop it safely
    cancel_requested: bool
    #: the job this robot claimed ahead, to run once ``job_id`` has ended
    next_job_id: int | None = None
    #: that next job was cancelled by its user: do not start it
    next_cancel_requested: bool = False
    #: operator commands not yet acknowledged, oldest first, repeated until acknowledged:
    #: ``{"id": 7, "kind": "selftest", "robot_id": 3}``, ``{"id": 8, "kind":
    #: "inject_fault", "fault": "stuck_joint:4", ...}``, ``{"id": 9, "kind": "clear_faults"}``
    commands: list[dict[str, Any]] = Field(default_factory=list)


class JobClaimed(_Answer):
    """``POST /internal/jobs/{id}/claim``: a job this robot claimed, and what to run."""

    id: int
    task: TaskName
    repository: str
    ref: str
    n_episodes: int
    #: steps per episode; None is the task's
    episode_length: int | None
    clock: ClockMode
    attempt: int
    wall_time_s: float
    robot_id: int
    #: episode i meets the robot's goal number goal_offset + i (0: the benchmark's
    #: fixed goals)
    goal_offset: int = Field(default=0, ge=0)
    #: added by the worker to the policy's actions; the log keeps both
    action_noise: ActionNoise | None = None
    #: record the cameras' images in the episode log
    record_images: bool = False
    #: render the episodes' videos after the job (unless the robot is set not to)
    render_videos: bool = False


class VideoReport(_Request):
    """``POST /internal/jobs/{id}/video``: where the robot's rendering of a job's videos
    stands (``rendering``, ``ready`` or ``unavailable``); accepted after the job's end."""

    attempt: int = Field(ge=1)
    state: VideoState
    message: StoredText = Field(default="", max_length=2000)


class ArtifactStored(_Answer):
    """``PUT /internal/jobs/{id}/artifacts/{name}``: the file the server kept."""

    name: str
    size: int
    sha256: str


class ExpectedJob(_Answer):
    """A queued job the robot is expected to run next: what its worker needs to fetch
    and build it ahead of time."""

    id: int
    task: TaskName
    repository: str
    ref: str


class NextJobClaimed(_Answer):
    """``POST /internal/robots/{name}/claim-next``: the job this busy robot runs after its
    current one, claimed now so that its worker can prepare it; or none, and why."""

    job: JobClaimed | None
    reason: str


class ExpectedJobs(_Answer):
    """``GET /internal/robots/{name}/next``: the queued jobs this robot is expected to
    run next, most likely first; empty when nothing is queued for it. A guess, not a
    reservation: the job is the robot's only once it claimed it."""

    jobs: list[ExpectedJob]
