"""Settings of a robot worker: one validated place, read from ``TRIFINGER_WORKER_*``
(and the broker from ``TRIFINGER_BROKER_URL``, the name the server uses too).

Every part of the worker gets its settings from one :class:`WorkerSettings` passed to
it; nothing hands a setting on through the environment.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Literal

from pydantic import Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy

from .build_cache import DEFAULT_DIR_NAME, BuildCache
from .fetch import FetchLimits
from .job_limits import JobLimitConfig
from .output_capture import DEFAULT_CAP_BYTES
from .policy_process import (
    DEFAULT_FIRST_ACTION_TIMEOUT_S,
    DEFAULT_STARTUP_TIMEOUT_S,
    DEFAULT_STEP_TIMEOUT_S,
)
from .robot_token import ConfigurationError, read_token_file
from .sandbox import SandboxLimits
from .sandbox_identity import DEFAULT_LOCK_DIR, DEFAULT_UID_COUNT, DEFAULT_UID_FIRST

DEFAULT_BROKER_URL = "redis://127.0.0.1:6379/0"


class WorkerSettings(BaseSettings):
    model_config = SettingsConfigDict(
        env_prefix="TRIFINGER_WORKER_", extra="forbid", populate_by_name=True
    )

    # -- the cluster it serves (``trifinger-worker serve``) ----------------------------
    #: The API, e.g. http://server:8000.
    server_url: str = ""
    #: The robot's own token (from an operator: ``trifinger-cluster robots add NAME``).
    robot_token: SecretStr | None = None
    #: Or a file holding it, readable by its owner only (chmod 600).
    robot_token_file: Path | None = None
    #: The Celery broker the dispatcher sends jobs through.
    broker_url: str = Field(default=DEFAULT_BROKER_URL, validation_alias="TRIFINGER_BROKER_URL")
    #: The robot's queue, ``robot.NAME``.
    queue: str = ""
    #: A heartbeat every this many seconds, idle or busy; its answer carries the cancel
    #: flag and the operators' commands.
    heartbeat_interval_s: float = Field(default=2.0, gt=0)
    #: One heartbeat waits at most this long for each of connecting, sending and the
    #: answer, and is never retried (the next beat is): see ``heartbeat_bound_s``.
    heartbeat_timeout_s: float = Field(default=5.0, gt=0)
    #: How long a claim is retried while the server is unreachable.
    claim_patience_s: float = Field(default=60.0, gt=0)
    #: How long a report outside a job (a stale job handed back, an operator command's
    #: answer) is retried.
    control_report_patience_s: float = Field(default=60.0, gt=0)

    # -- the jobs it runs --------------------------------------------------------------

    #: Folder under which each job gets its own folder.
    work_dir: Path = Path("/var/lib/trifinger-worker/jobs")
    #: https hosts policy repositories may come from.
    allowed_hosts: tuple[str, ...] = ("github.com",)
    #: file:// URLs and local paths (development and tests only).
    allow_local_repositories: bool = False
    allow_ssh: bool = False
    clone_timeout_s: float = 300.0
    max_repository_bytes: int = 512 * 1024**2
    max_repository_files: int = 20_000
    build_timeout_s: float = 600.0
    startup_timeout_s: float = DEFAULT_STARTUP_TIMEOUT_S
    step_timeout_s: float = DEFAULT_STEP_TIMEOUT_S
    #: The robot holds still this long for each episode's first action.
    first_action_timeout_s: float = DEFAULT_FIRST_ACTION_TIMEOUT_S
    #: Whole job (build, episodes, resets, self-test); then the job is timed_out.
    job_wall_time_s: float = 3600.0
    #: How long a job's lasting reports (its states, episode summaries, files, self-test
    #: and final state) are retried while the server is unreachable: an API outage up to
    #: this long loses nothing. Past it the job's folder stays on this PC.
    report_patience_s: float = Field(default=900.0, gt=0)
    #: How long a passing report (step progress, log lines) is retried; then dropped.
    live_report_patience_s: float = Field(default=60.0, gt=0)
    output_cap_bytes: int = DEFAULT_CAP_BYTES
    sandbox_address_space_bytes: int = Field(default=4 * 1024**3, gt=0)
    sandbox_cpu_time_s: int = Field(default=7200, gt=0)
    sandbox_max_processes: int = Field(default=256, gt=0)
    sandbox_file_size_bytes: int = Field(default=2 * 1024**3, gt=0)
    # -- limits of the job as a whole (all its processes, all its files; job_limits.py)
    #: memory of all the job's processes together, files it writes included (they live
    #: in RAM on its workspace tmpfs); no swap
    sandbox_memory_bytes: int = Field(default=4 * 1024**3, gt=0)
    #: bytes of the job's workspace (checkout, venv, HOME and /tmp together)
    sandbox_disk_bytes: int = Field(default=2 * 1024**3, gt=0)
    #: files, folders and symlinks of the job's workspace
    sandbox_inodes: int = Field(default=100_000, gt=0)
    #: CPU bandwidth of all the job's processes together, in CPUs
    sandbox_cpus: float = Field(default=1.0, gt=0)
    #: host uids leased to sandboxes, one per concurrent job: first .. first+count-1;
    #: no account may use them
    sandbox_uid_first: int = Field(default=DEFAULT_UID_FIRST, gt=0)
    sandbox_uid_count: int = Field(default=DEFAULT_UID_COUNT, gt=0)
    #: host-wide lock files of the uid leases; every worker of this host must share it
    #: (containers: bind-mount one host folder)
    sandbox_uid_lock_dir: Path = DEFAULT_LOCK_DIR
    #: Development only: run jobs even where per-job limits (cgroups, capped workspace,
    #: per-job uids) cannot be had; logs loudly. Never the default.
    allow_without_job_limits: bool = False
    #: Development only: run user code without bubblewrap. Never the default.
    allow_unsandboxed: bool = False
    #: Builds kept for the next job of the same commit (build_cache.py); default
    #: WORK_DIR/.build-cache. Workers of one PC may share it.
    build_cache_dir: Path | None = None
    #: Its size; least recently used builds beyond it are evicted. 0: no build cache.
    build_cache_bytes: int = Field(default=2 * 1024**3, ge=0)
    #: While a job runs, fetch and build the job the scheduler expects next for this
    #: robot, at idle priority (prefetch.py), so that it starts from the build cache.
    prefetch: bool = True
    #: "idle": the prefetch build runs at SCHED_IDLE (nice 19 where refused) off the
    #: control loop's CPU, so it never delays a job, and waits while the PC is busy.
    #: "normal": at the worker's own priority (a PC whose spare CPUs serve builds; tests)
    prefetch_priority: Literal["idle", "normal"] = "idle"
    #: Claim the next job during the current job's last episode, prepare it and start
    #: its policy, and run it right after the current job's end (claim_ahead.py), so
    #: that the robot does not wait between jobs for a fetch, a build or a policy start.
    claim_ahead: bool = True
    #: Render the episode videos of the jobs that ask for them, after each job, at idle
    #: priority and never beside a realtime episode (video_spool.py). False: this robot
    #: renders none; its jobs' videos are reported unavailable.
    render_videos: bool = True
    #: "idle": the renderer runs at SCHED_IDLE (nice 19 where refused) off the fast
    #: clock's CPU, so it never takes time the robot's jobs want. "normal": at the
    #: worker's own priority (tests on a shared machine).
    video_priority: Literal["idle", "normal"] = "idle"
    #: Frames per second of the videos (the loop runs at 50 steps per second).
    video_fps: float = Field(default=10.0, ge=1.0, le=50.0)
    #: One job's videos may take this long to render (a stuck renderer is stopped).
    video_render_timeout_s: float = Field(default=4 * 3600.0, gt=0)
    #: The video spool's episode logs and rendered videos together stay below this: a
    #: log that would pass it is not spooled, and its videos are reported unavailable.
    video_spool_max_bytes: int = Field(default=4 * 1024**3, gt=0)
    #: Free disk the spool leaves to the robot's next job: no log is spooled (nor
    #: downloaded for an old job's videos) that would leave less.
    video_disk_reserve_bytes: int = Field(default=2 * 1024**3, ge=0)
    #: The host's realtime gate, shared by every worker of this PC (realtime_gate.py):
    #: held by realtime episodes, it pauses the renderers.
    realtime_gate_file: Path = Path(tempfile.gettempdir()) / "trifinger-cluster-realtime.lock"
    #: "sim" (PyBullet TriFingerPro) or "kinematic" (no physics, no self-test: for
    #: scale tests of the queue only; its results mean nothing about a policy). The
    #: robot registers as what it is: the server injects faults only into "sim" robots,
    #: and no campaign or collection takes a "kinematic" one.
    robot_backend: Literal["sim", "kinematic"] = "sim"

    @field_validator("work_dir")
    @classmethod
    def _create_work_dir(cls, work_dir: Path) -> Path:
        """A work_dir that is set (TRIFINGER_WORKER_WORK_DIR) is created here, mode 0700,
        so that a worker that cannot have it refuses to start instead of failing each job
        with a host error. (The default is created by the root worker's start-up check.)"""
        try:
            work_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
        except OSError as error:
            raise ValueError(
                f"TRIFINGER_WORKER_WORK_DIR={work_dir}: cannot create the job folder "
                f"({error.strerror}); create it (owned by the worker's user, mode 0700) or "
                "choose another folder"
            ) from None
        if not os.access(work_dir, os.W_OK | os.X_OK):
            raise ValueError(
                f"TRIFINGER_WORKER_WORK_DIR={work_dir}: not writable by this user (uid "
                f"{os.geteuid()}); make it the worker's (mode 0700) or choose another folder"
            )
        return work_dir

    @property
    def heartbeat_bound_s(self) -> float:
        """The longest a robot that is up goes without reaching the server: the wait
        between two beats plus one beat's request (connect, send, answer, and a
        connection from the pool, each at most ``heartbeat_timeout_s``). It stays below
        the server's heartbeat timeout, so that a slow or silent API never makes the
        server take a working robot for a dead one."""
        return self.heartbeat_interval_s + 4 * self.heartbeat_timeout_s

    def token(self) -> SecretStr:
        """The robot's token, from ``robot_token`` or the file ``robot_token_file``.
        Raises :class:`ConfigurationError` when neither or both are set."""
        token = "" if self.robot_token is None else self.robot_token.get_secret_value().strip()
        if token and self.robot_token_file is not None:
            raise ConfigurationError(
                "both TRIFINGER_WORKER_ROBOT_TOKEN and TRIFINGER_WORKER_ROBOT_TOKEN_FILE "
                "(--robot-token-file) are set; set only one"
            )
        if self.robot_token_file is not None:
            return SecretStr(read_token_file(self.robot_token_file))
        if not token:
            raise ConfigurationError(
                "no robot token: set TRIFINGER_WORKER_ROBOT_TOKEN or pass --robot-token-file "
                "PATH (TRIFINGER_WORKER_ROBOT_TOKEN_FILE); an operator issues it with "
                "'trifinger-cluster robots add NAME'"
            )
        return SecretStr(token)

    def build_cache(self) -> BuildCache | None:
        if self.build_cache_bytes == 0:
            return None
        root = self.build_cache_dir or self.work_dir / DEFAULT_DIR_NAME
        return BuildCache(root, self.build_cache_bytes)

    def repository_policy(self) -> RepositoryPolicy:
        return RepositoryPolicy(
            allowed_hosts=tuple(h.lower() for h in self.allowed_hosts),
            allow_local=self.allow_local_repositories,
            allow_ssh=self.allow_ssh,
        )

    def fetch_limits(self) -> FetchLimits:
        return FetchLimits(
            timeout_s=self.clone_timeout_s,
            max_bytes=self.max_repository_bytes,
            max_files=self.max_repository_files,
        )

    def sandbox_limits(self) -> SandboxLimits:
        return SandboxLimits(
            address_space_bytes=self.sandbox_address_space_bytes,
            cpu_time_s=self.sandbox_cpu_time_s,
            max_processes=self.sandbox_max_processes,
            file_size_bytes=self.sandbox_file_size_bytes,
        )

    def job_limit_config(self) -> JobLimitConfig:
        return JobLimitConfig(
            memory_bytes=self.sandbox_memory_bytes,
            max_processes=self.sandbox_max_processes,
            cpus=self.sandbox_cpus,
            disk_bytes=self.sandbox_disk_bytes,
            inodes=self.sandbox_inodes,
            uid_first=self.sandbox_uid_first,
            uid_count=self.sandbox_uid_count,
            lock_dir=self.sandbox_uid_lock_dir,
        )
