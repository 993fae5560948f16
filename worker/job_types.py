"""What a job is, apart from running it: its order and spec, how its policy is launched,
what observes it, and its outcome; and the names of its output files.

Immutable: a :class:`JobOrder` is the job as asked, before its policy is known; a
:class:`JobSpec` adds the policy class. A job of a repository gets its spec from its
preparation (:class:`Prepared`), once the checkout's ``trifinger.toml`` named the class.
The runner (``job.py``) returns one complete :class:`JobOutcome`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any, Protocol

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import Task

from .control_loop import DEFAULT_WARM_UP_CALLS, ClockMode, StepProgress
from .faults import Fault
from .policy_process import (
    DEFAULT_FIRST_ACTION_TIMEOUT_S,
    DEFAULT_STARTUP_TIMEOUT_S,
    DEFAULT_STEP_TIMEOUT_S,
)

INFO_FILE = "info.json"
BUILD_OUTPUT_FILE = "build_output.txt"
USER_STDOUT_FILE = "user_stdout.txt"
USER_STDERR_FILE = "user_stderr.txt"
RESULTS_FILE = "results.json"
EPISODES_FILE = EPISODE_LOG_FILE
REWARD_PLOT_FILE = "reward.png"
REPORT_FILE = "report.json"


@dataclass(frozen=True)
class JobOrder:
    """A job as asked: everything but the policy class, which its repository names."""

    task: Task
    robot_id: int
    n_episodes: int
    clock: ClockMode = ClockMode.REALTIME
    charge_policy_time: bool = True
    #: steps per episode; None is the task's (750 Push, 1500 Lift)
    episode_length: int | None = None
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S
    #: how long the robot holds still for each episode's first action
    first_action_timeout_s: float = DEFAULT_FIRST_ACTION_TIMEOUT_S
    #: calls on the first observation before the first episode, actions discarded
    warm_up_calls: int = DEFAULT_WARM_UP_CALLS
    faults: Sequence[Fault] = ()
    #: the whole job's wall time (policy start, episodes); past it the episodes stop,
    #: the robot is reset and self-tested, and the job is timed_out
    wall_time_s: float | None = None
    #: self-test and cube re-centring after the episodes; off only for the local
    #: validator, whose simulated robot is discarded
    post_job_checks: bool = True
    #: episode i meets the robot's goal number goal_offset + i: 0 for a benchmark's
    #: fixed goals, further along for a data-collection job (fresh goals per job)
    goal_offset: int = 0
    #: Gaussian noise added to the policy's actions before they are applied
    #: (weak-policy datasets); the episode log keeps the policy's actions too
    action_noise: ActionNoise | None = None
    #: record the cameras' images in the episode log (fast clock only)
    record_images: bool = False
    #: repository, commit, user, ... copied into info.json
    info: Mapping[str, Any] = field(default_factory=dict)

    def with_policy(self, policy_class: str, info: Mapping[str, Any] | None = None) -> JobSpec:
        """The spec that runs ``policy_class``; ``info`` is added to the order's."""
        values = {f.name: getattr(self, f.name) for f in fields(JobOrder)}
        values["info"] = {**self.info, **(info or {})}
        return JobSpec(**values, policy_class=policy_class)


@dataclass(frozen=True, kw_only=True)
class JobSpec(JobOrder):
    """What the job runner runs: the order and the policy class to start."""

    policy_class: str


@dataclass
class PolicyLaunch:
    """How to start the policy process: which Python, inside which sandbox."""

    python_path: Sequence[Path] = ()
    python: str | None = None
    env: dict[str, str] | None = None
    cwd: Path | None = None
    #: turns the policy command into the sandboxed command line (and its preexec_fn)
    wrap_command: Callable[[list[str]], tuple[list[str], Callable[[], None] | None]] | None = None
    #: the job's limits (memory, processes, disk, inodes): a message naming the limit the
    #: job's processes exceeded, or None; once exceeded, the job ends failed with it
    limits_exceeded: Callable[[], str | None] | None = None


class PreparationFailed(Exception):
    """Fetching, checking or building the policy failed; the job ends with ``status``."""

    def __init__(self, status: JobStatus, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


@dataclass(frozen=True)
class Prepared:
    launch: PolicyLaunch
    #: the order with the policy class the repository names and what preparing found
    #: (resolved commit, ...) in its info
    spec: JobSpec


#: Fetch and build a policy into a launchable form; runs as the job's first stage.
Preparer = Callable[[], Prepared]


class JobObserver(Protocol):
    def on_status(self, status: JobStatus, message: str) -> None: ...

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None: ...

    def on_step(self, progress: StepProgress) -> None: ...

    def on_episode_end(self, summary: dict[str, Any]) -> None: ...


class SilentObserver:
    def on_status(self, status: JobStatus, message: str) -> None:
        pass

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        pass

    def on_step(self, progress: StepProgress) -> None:
        pass

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        pass


@dataclass(frozen=True)
class Artifact:
    """One output file of a job, as ``report.json`` lists it."""

    name: str
    sha256: str
    size: int


@dataclass(frozen=True)
class JobOutcome:
    """Everything a job's end is: nothing of it needs to be read back from the files.

    ``report`` is the document written to ``report.json``; the other fields are the
    facts a caller reports (the commit comes from the job's preparation).
    """

    status: JobStatus
    message: str
    report: Mapping[str, Any]
    out_dir: Path
    #: the commit the job ran; None when it never got that far (or a local folder ran)
    commit: str | None = None
    #: the metrics over the episodes (``results.json``'s ``aggregate``); None when that
    #: file could not be written
    aggregate: Mapping[str, Any] | None = None
    #: ``SelfTestReport.to_dict()`` when the self-test ran
    self_test: Mapping[str, Any] | None = None
    #: the output files (``report.json`` itself not among them), by name
    artifacts: tuple[Artifact, ...] = ()

    @property
    def files(self) -> tuple[str, ...]:
        """The names of every output file to hand over: the artifacts and the report."""
        return (*(a.name for a in self.artifacts), REPORT_FILE)
