"""The data-collection API (``/api/v1/collections``): campaigns that record a dataset.

A *collection* runs one policy (a repository and commit) on a set of robots, job after
job of a few episodes each, until a target number of episodes is recorded, the way the
TriFinger offline-RL datasets were made. Its jobs are ordinary jobs of its owner and
share the queue fairly with everybody's. Its *dataset* merges the recorded episodes into
the store ``trifinger_rl_datasets`` reads, a D4RL HDF5 file, a Minari dataset and a
dataset card (``docs/datasets.md``).
"""

from __future__ import annotations

import enum
from datetime import datetime

from pydantic import BaseModel, ConfigDict, Field, model_validator

from ..tasks import MAX_EPISODE_STEPS
from .benchmark_api import Label
from .job_options import ActionNoise
from .names import ClockMode, JobStatus, TaskName
from .robot_api import StoredText

#: the largest target: well above the paper's largest dataset (3,840 episodes)
MAX_TARGET_EPISODES = 100_000
MAX_TARGET_HOURS = 1_000.0


class _Request(BaseModel):
    model_config = ConfigDict(extra="forbid")


class _Answer(BaseModel):
    model_config = ConfigDict(extra="ignore", frozen=True)


class CollectionCreate(_Request):
    """``POST /collections``: record episodes of a policy until the target is reached.
    Give the target in episodes or in hours of robot time (episode steps × 20 ms)."""

    name: Label
    repository: StoredText = Field(min_length=1, max_length=2048, description="Git URL (https)")
    ref: StoredText = Field(min_length=1, max_length=255, description="Commit, tag or branch")
    task: TaskName
    target_episodes: int | None = Field(default=None, ge=1, le=MAX_TARGET_EPISODES)
    target_hours: float | None = Field(default=None, gt=0.0, le=MAX_TARGET_HOURS)
    #: run on these robots (default: every robot in service at creation)
    robots: list[Label] | None = Field(default=None, min_length=1, max_length=32)
    #: episodes per job; None is the task's (the paper's 8 for Push, 6 for Lift)
    episodes_per_job: int | None = Field(default=None, ge=1, le=100)
    #: steps per episode (short drills); None is the task's
    episode_length: int | None = Field(default=None, ge=1, le=MAX_EPISODE_STEPS)
    clock: ClockMode = ClockMode.REALTIME
    action_noise: ActionNoise | None = None
    #: record the cameras' images too (fast clock only)
    record_images: bool = False

    @model_validator(mode="after")
    def _one_target(self) -> CollectionCreate:
        if (self.target_episodes is None) == (self.target_hours is None):
            raise ValueError("give the target either in episodes or in hours, not both")
        return self


class CollectionState(enum.StrEnum):
    #: jobs are queued or running until the target is reached
    RUNNING = "running"
    #: the target is reached and every job has ended
    FINISHED = "finished"
    #: cancelled by its owner: no further jobs; what was recorded stays
    CANCELLED = "cancelled"
    #: the policy failed job after job without recording an episode: stopped
    FAILED = "failed"


class CollectionJobUse(enum.StrEnum):
    """What a collection's job contributes to its dataset."""

    #: its completed episodes are in the dataset
    COUNTED = "counted"
    #: still queued or running
    PENDING = "pending"
    #: ended by host errors: left out, the episodes are collected again
    HOST_ERROR = "host_error"
    #: its robot failed the self-test after it: flagged, and dropped by default
    SELF_TEST_FAILED = "self_test_failed"
    #: ended without a completed episode (cancelled, or the policy failed at once)
    EMPTY = "empty"


class CollectionJob(_Answer):
    job_id: int
    robot: str | None
    state: JobStatus
    commit: str | None
    use: CollectionJobUse
    #: completed episodes (those a dataset takes)
    n_completed: int
    #: the post-job self-test of its robot, None before it ran
    self_test_passed: bool | None
    error: str | None


class CollectionProgress(_Answer):
    target_episodes: int
    #: completed episodes of counted jobs: what the dataset will hold
    episodes: int
    transitions: int
    #: robot time of those episodes (steps × 20 ms)
    hours: float
    #: episodes the queued and running jobs will add when they complete
    episodes_pending: int
    #: completed episodes left out: their jobs ended in host errors
    episodes_host_error: int
    #: completed episodes flagged because the robot failed its next self-test
    episodes_self_test_failed: int
    jobs_counted: int
    jobs_pending: int
    #: at the rate collected so far; None before the first job ended or once finished
    eta_s: float | None


class CollectionSummary(_Answer):
    name: str
    owner: str
    task: TaskName
    state: CollectionState
    created_at: datetime
    progress: CollectionProgress


class CollectionPublic(CollectionSummary):
    """``GET /collections/{name}``."""

    repository: str
    ref: str
    robots: list[str]
    episodes_per_job: int
    episode_length: int | None
    clock: ClockMode
    action_noise: ActionNoise | None
    record_images: bool
    target_hours: float | None
    finished_at: datetime | None
    cancelled_at: datetime | None
    #: why it stopped (failed), or why its jobs wait
    reason: str | None
    #: its newest jobs (at most 100), oldest first; older ones are paged with
    #: ``GET /collections/{name}/jobs?before_id=``
    jobs: list[CollectionJob]
    #: all its jobs, shown or not
    jobs_total: int


# -- its dataset ----------------------------------------------------------------------


class DatasetBuildRequest(_Request):
    """``POST /collections/{name}/dataset``: merge the recorded episodes (again)."""

    #: also take the episodes of jobs whose robot then failed its self-test (flagged)
    include_failed_self_test: bool = False
    #: write the Minari dataset too
    minari: bool = True


class DatasetBuildState(enum.StrEnum):
    NONE = "none"
    BUILDING = "building"
    READY = "ready"
    FAILED = "failed"


class DatasetFile(_Answer):
    #: path inside the dataset directory, e.g. ``card/README.md``
    name: str
    size: int
    sha256: str


class DatasetPublic(_Answer):
    """``GET /collections/{name}/dataset``: the state of the last build asked for, and
    the dataset of the last build that completed (its counts, statistics and files:
    what the downloads serve, also while a rebuild runs or after it failed)."""

    collection: str
    state: DatasetBuildState
    requested_at: datetime | None
    finished_at: datetime | None
    error: str | None
    include_failed_self_test: bool
    episodes: int
    transitions: int
    #: the paper's statistics row of the dataset: duration_h, success_rate, mean_return,
    #: transient_success_rate (empty before a build is ready)
    statistics: dict[str, float | None] = {}
    #: what ``GET .../dataset/archive`` sends, as a tar of the dataset's folder
    files: list[DatasetFile]
