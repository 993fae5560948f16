"""A submitted job: fetch the repository at a pinned commit, build it, run it sandboxed.

Folder of one job::

    JOB/sandbox/      what user code may see and write (bound into bubblewrap): the
                      job's capped tmpfs workspace (job_limits.py), also its HOME
        repo/         the checkout
        venv/         the job venv, layered on the policy runtime
        tmp/          the sandbox's /tmp
    JOB/output/       the artifacts; never visible to user code, so it cannot forge them

Which failures are whose: a repository that is missing, too large or badly configured,
a build that fails, a policy that breaks, a job-wide limit exceeded are the user's
(``failed``); a sandbox or job limits that cannot be set up, or git failing for reasons
of ours, are ``host_error``.

The job's limits (:class:`~.job_limits.JobLimits`: its uid, cgroup and workspace) are
acquired before anything is fetched and released after the runner wrote the report;
``PolicyLaunch.limits_exceeded`` hands their check to the runner.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import shutil
import subprocess
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.protocol.names import JobStatus, RobotBackendName
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)

from .backend import RobotBackend
from .build import PIP_FLAGS, BuildError, BuildResult, build_repository
from .build_cache import BuildCache, CachedBuild, build_key
from .fetch import FetchError, fetch_repository, resolve_commit
from .job import (
    BUILD_OUTPUT_FILE,
    JobObserver,
    JobOrder,
    JobOutcome,
    JobRunner,
    PolicyLaunch,
    PreparationFailed,
    Prepared,
)
from .job_limits import JobLimits, JobLimitsUnavailable, startup_check, warn_without_limits
from .kinematic_backend import KinematicRobot
from .runtime import PolicyRuntime, create_job_venv, job_venv_python
from .sandbox import Sandbox, SandboxSpec, SandboxUnavailable
from .settings import WorkerSettings

log = logging.getLogger(__name__)

#: Fetch failures that are ours to retry elsewhere, not the user's to fix.
_HOST_FETCH_REASONS = frozenset({"timeout", "git_failed"})


@dataclass(frozen=True)
class RepositoryJobRequest:
    repository: str
    ref: str
    #: the job as asked; the policy class comes from the checkout's ``trifinger.toml``
    order: JobOrder
    submodules: bool = False
    #: validator only: copy this local folder instead of fetching ``repository``
    local_source: Path | None = None
    extra_info: dict[str, Any] = field(default_factory=dict)


def sandbox_env() -> dict[str, str]:
    # One thread per policy, as on a robot PC; keeps timing honest and reproducible.
    return {"OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1"}


class RepositoryPreparer:
    """Fetch, check and build; returns how to launch the policy in the sandbox."""

    def __init__(
        self,
        request: RepositoryJobRequest,
        job_dir: Path,
        settings: WorkerSettings,
        sandbox: Sandbox,
        runtime: PolicyRuntime,
        limits: JobLimits | None = None,
        background: bool = False,
    ) -> None:
        self.request = request
        self.job_dir = job_dir
        self.settings = settings
        self.sandbox = sandbox
        self.runtime = runtime
        #: None only with the development setting allow_without_job_limits
        self.limits = limits
        #: a prefetch's build: idle priority, off the control loop's CPU
        self.background = background
        self.sandbox_dir = job_dir / "sandbox"
        self.output_dir = job_dir / "output"
        self.cache = settings.build_cache()
        #: the build cache's key of this job, once its commit is known
        self.cache_key: str | None = None
        self._cached_build: CachedBuild | None = None

    def _key(self, url: str, commit: str) -> str:
        identity = self.runtime.identity()
        return build_key(url, commit, identity, PIP_FLAGS, self.request.submodules)

    def _from_cache(self, cache: BuildCache, url: str, ref: str) -> dict[str, Any] | None:
        """The job's info when its build came from the cache (files restored), else None."""
        try:
            commit = resolve_commit(url, ref, self.settings.repository_policy())
        except FetchError:
            return None  # the fetch says what is wrong
        if commit is None:
            return None
        self.cache_key = self._key(url, commit)
        cached = cache.restore(self.cache_key, self.sandbox_dir)
        if cached is None:
            return None
        self._cached_build = cached
        log.info("event=build_cache_hit key=%s commit=%s", self.cache_key[:16], commit)
        return {"repository": url, "ref": ref, "commit": commit, **cached.info}

    def _limit_hit(self) -> str | None:
        return self.limits.exceeded() if self.limits is not None else None

    def __call__(self) -> Prepared:
        request, settings = self.request, self.settings
        if request.local_source is not None:
            return self._prepare(self._copy_local(request.local_source))
        try:
            url = check_repository_url(request.repository, settings.repository_policy())
            ref = check_ref(request.ref)
        except RepositoryUrlError as error:
            raise PreparationFailed(JobStatus.FAILED, str(error)) from None
        self.sandbox_dir.mkdir(parents=True, exist_ok=True)
        if self.cache is not None:
            restored = self._from_cache(self.cache, url, ref)
            if restored is not None:
                return self._prepare({**restored, **request.extra_info})
        repo_dir = self.sandbox_dir / "repo"
        try:
            fetched = fetch_repository(
                url,
                ref,
                repo_dir,
                settings.repository_policy(),
                settings.fetch_limits(),
                submodules=request.submodules,
            )
        except FetchError as error:
            hit = self._limit_hit()
            if hit is not None:  # e.g. a checkout larger than the job's workspace
                raise PreparationFailed(
                    JobStatus.FAILED, f"fetching the repository failed: {hit}"
                ) from None
            status = (
                JobStatus.HOST_ERROR if error.reason in _HOST_FETCH_REASONS else JobStatus.FAILED
            )
            raise PreparationFailed(status, f"fetching the repository failed: {error}") from None
        info: dict[str, Any] = {
            "repository": url,
            "ref": ref,
            "commit": fetched.commit,
            "repository_bytes": fetched.size_bytes,
            "repository_files": fetched.n_files,
            **request.extra_info,
        }
        self.cache_key = self._key(url, fetched.commit)
        return self._prepare(info)

    def _copy_local(self, source: Path) -> dict[str, Any]:
        repo_dir = self.sandbox_dir / "repo"
        self.sandbox_dir.mkdir(parents=True, exist_ok=True)
        try:
            shutil.copytree(
                source,
                repo_dir,
                symlinks=True,
                ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__"),
            )
        except (OSError, shutil.Error):
            hit = self._limit_hit()
            if hit is None:
                raise
            raise PreparationFailed(JobStatus.FAILED, f"copying the policy failed: {hit}") from None
        return {"repository": str(source.resolve()), "ref": None, "commit": None}

    def _prepare(self, info: dict[str, Any]) -> Prepared:
        repo_dir = self.sandbox_dir / "repo"
        try:
            config = load_experiment_config(repo_dir)
            policy_class = config.policy_for(self.request.order.task)
        except ExperimentConfigError as error:
            raise PreparationFailed(JobStatus.FAILED, str(error)) from None
        venv_python = job_venv_python(self.sandbox_dir / "venv")
        if self._cached_build is not None:
            build = self._restored_build(self._cached_build)
            info["build_cache"] = "hit"
        else:
            build = self._build(repo_dir, info)
            info["build_cache"] = "off" if self.cache is None else "miss"
        env = sandbox_env()
        if build.python_path:
            env["PYTHONPATH"] = ":".join(str(p) for p in build.python_path)
        run_spec = self._sandbox_spec(cwd=self.sandbox_dir, env=env)

        def wrap(command: list[str]) -> tuple[list[str], Callable[[], None] | None]:
            return self.sandbox.wrap(run_spec, command)

        launch = PolicyLaunch(
            python=str(venv_python),
            wrap_command=wrap,
            limits_exceeded=self.limits.exceeded if self.limits is not None else None,
        )
        info["build_duration_s"] = round(build.duration_s, 3)
        return Prepared(launch=launch, spec=self.request.order.with_policy(policy_class, info))

    def _restored_build(self, cached: CachedBuild) -> BuildResult:
        if self.cache is not None and self.cache_key is not None:
            kept = self.cache.build_output(self.cache_key)
            target = self.output_dir / BUILD_OUTPUT_FILE
            target.parent.mkdir(parents=True, exist_ok=True)
            note = (
                "build cache hit: this commit was built on this robot PC by an earlier "
                f"job ({cached.built_in_s:.1f} s); its build output follows\n\n"
            )
            with contextlib.suppress(OSError):
                target.write_bytes(note.encode() + kept.read_bytes())
        python_path = tuple(self.sandbox_dir / p for p in cached.python_path)
        return BuildResult(cached.installed, python_path, 0.0)

    def _build(self, repo_dir: Path, info: dict[str, Any]) -> BuildResult:
        """Venv and build, then kept in the build cache for the next job of the commit."""
        settings = self.settings
        venv_dir = self.sandbox_dir / "venv"
        try:
            venv_python = create_job_venv(self.runtime, venv_dir)
        except (OSError, subprocess.CalledProcessError):
            hit = self._limit_hit()  # the checkout filled the workspace
            if hit is None:
                raise
            raise PreparationFailed(
                JobStatus.FAILED, f"creating the job venv failed: {hit}"
            ) from None
        spec = self._sandbox_spec(cwd=repo_dir)
        self.output_dir.mkdir(parents=True, exist_ok=True)  # a prefetch has no runner
        try:
            build = build_repository(
                repo_dir,
                venv_python,
                self.sandbox,
                spec,
                self.output_dir / BUILD_OUTPUT_FILE,
                timeout_s=settings.build_timeout_s,
                cap_bytes=settings.output_cap_bytes,
                background=self.background,
            )
        except SandboxUnavailable as error:
            raise PreparationFailed(JobStatus.HOST_ERROR, f"sandbox unavailable: {error}") from None
        except BuildError as error:
            hit = self._limit_hit()
            if hit is not None:
                raise PreparationFailed(JobStatus.FAILED, f"build failed: {hit}") from None
            raise PreparationFailed(JobStatus.FAILED, f"build failed: {error}") from None
        finally:
            if self.limits is not None:
                # nothing the build started may live on into the policy's run
                self.limits.kill_processes()
        if self.cache is not None and self.cache_key is not None:
            # kept before the policy runs: the entry is the build's result, nothing else
            kept_info: dict[str, int] = {
                k: int(info[k]) for k in ("repository_bytes", "repository_files") if k in info
            }
            self.cache.store(
                self.cache_key,
                self.sandbox_dir,
                self.output_dir / BUILD_OUTPUT_FILE,
                build.installed,
                build.python_path,
                build.duration_s,
                kept_info,
            )
        return build

    def _sandbox_spec(self, cwd: Path, env: dict[str, str] | None = None) -> SandboxSpec:
        return SandboxSpec(
            job_dir=self.sandbox_dir,
            read_only=self.runtime.read_only_paths,
            env=env or sandbox_env(),
            limits=self.settings.sandbox_limits(),
            cwd=cwd,
            tmp_dir=self.limits.tmp_dir if self.limits is not None else None,
            cgroup=self.limits.cgroup if self.limits is not None else None,
        )


def check_worker_host(settings: WorkerSettings) -> bool:
    """Run once when a worker starts, before its first job: removes what dead workers
    left (cgroups, workspace mounts, processes of free sandbox uids) and checks that every
    per-job limit works here. Raises :class:`JobLimitsUnavailable` (its ``reason`` says
    what is missing and what to do) unless ``settings.allow_without_job_limits``, in
    which case it logs loudly and returns False. True: jobs run with their limits."""
    return startup_check(
        settings.job_limit_config(),
        settings.work_dir,
        allow_without=settings.allow_without_job_limits,
    )


def run_repository_job(
    request: RepositoryJobRequest,
    job_dir: Path,
    settings: WorkerSettings,
    observer: JobObserver | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    keep_sandbox_dir: bool = False,
    await_robot: Callable[[], bool] | None = None,
) -> JobOutcome:
    """Run one submitted job; outputs land in ``job_dir/output``. ``await_robot``: a job
    claimed ahead, prepared while the robot's current job ends (``JobRunner``); its build
    runs in the background (idle priority, off the loop's CPU) like a prefetch's."""
    job_dir.mkdir(parents=True, exist_ok=True)
    output_dir = job_dir / "output"
    runtime = PolicyRuntime.current()
    # the order as this worker runs it: its settings' timeouts, and for queue scale tests
    # (no physics, so no meaningful self-test either) no post-job checks
    order = dataclasses.replace(
        request.order,
        info={"repository": request.repository, "ref": request.ref, **request.order.info},
        wall_time_s=(
            settings.job_wall_time_s
            if request.order.wall_time_s is None
            else request.order.wall_time_s
        ),
        startup_timeout_s=settings.startup_timeout_s,
        step_timeout_s=settings.step_timeout_s,
        first_action_timeout_s=settings.first_action_timeout_s,
        post_job_checks=request.order.post_job_checks
        and settings.robot_backend != RobotBackendName.KINEMATIC,
    )
    request = dataclasses.replace(request, order=order)
    limits: JobLimits | None = None
    refusal: str | None = None
    try:
        limits = JobLimits.acquire(settings.job_limit_config(), job_dir / "sandbox")
    except JobLimitsUnavailable as error:
        if settings.allow_without_job_limits:
            warn_without_limits(error.reason)
        else:
            refusal = f"this worker refuses to run jobs without per-job limits: {error.reason}"
    try:
        identity = {} if limits is None else {"uid": limits.uid, "gid": limits.gid}
        sandbox = Sandbox.create(
            allow_unsandboxed=settings.allow_unsandboxed,
            runtime_paths=list(runtime.read_only_paths),
            **identity,
        )
        preparer: Callable[[], Prepared] = RepositoryPreparer(
            request, job_dir, settings, sandbox, runtime, limits, background=await_robot is not None
        )
    except SandboxUnavailable as error:
        refusal = f"this worker refuses to run jobs: {error}"
    if refusal is not None:
        message = refusal

        def refuse() -> Prepared:
            raise PreparationFailed(JobStatus.HOST_ERROR, message)

        preparer = refuse
    robot_factory = None
    if settings.robot_backend == RobotBackendName.KINEMATIC:

        def robot_factory(robot_id: int, _render_cameras: bool) -> RobotBackend:
            return KinematicRobot(robot_id)

    runner = JobRunner(
        order,
        output_dir,
        observer=observer,
        should_stop=should_stop,
        prepare=preparer,
        output_cap_bytes=settings.output_cap_bytes,
        robot_factory=robot_factory,
        await_robot=await_robot,
        realtime_gate_file=settings.realtime_gate_file,
    )
    try:
        return runner.run()
    finally:
        sandbox_dir = job_dir / "sandbox"
        if limits is not None:
            # the workspace is a tmpfs: keeping it means copying it to the disk first
            kept = job_dir / "sandbox.kept" if keep_sandbox_dir else None
            limits.close(keep_copy=kept)
            if kept is not None and kept.exists():
                shutil.rmtree(sandbox_dir, ignore_errors=True)
                kept.rename(sandbox_dir)
        if not keep_sandbox_dir:
            shutil.rmtree(sandbox_dir, ignore_errors=True)


def prebuild(request: RepositoryJobRequest, job_dir: Path, settings: WorkerSettings) -> str:
    """Fetch and build ``request`` into the build cache only, in the background (idle
    priority, off the control loop's CPU): the prefetch of a job expected next. Its own
    sandbox uid, cgroup and workspace, like any job's, released before returning; nothing
    runs but the build. Returns what happened: "cached" (built and kept), "already"
    (the cache held it), or why not ("failed: ...", "unavailable: ...")."""
    if settings.build_cache() is None:
        return "unavailable: no build cache"
    runtime = PolicyRuntime.current()
    limits: JobLimits | None = None
    try:
        limits = JobLimits.acquire(settings.job_limit_config(), job_dir / "sandbox")
    except JobLimitsUnavailable as error:
        if not settings.allow_without_job_limits:
            return f"unavailable: {error.reason}"
    try:
        identity = {} if limits is None else {"uid": limits.uid, "gid": limits.gid}
        sandbox = Sandbox.create(
            allow_unsandboxed=settings.allow_unsandboxed,
            runtime_paths=list(runtime.read_only_paths),
            **identity,
        )
        preparer = RepositoryPreparer(
            request, job_dir, settings, sandbox, runtime, limits, background=True
        )
        prepared = preparer()
        return "already" if prepared.spec.info.get("build_cache") == "hit" else "cached"
    except SandboxUnavailable as error:
        return f"unavailable: {error}"
    except PreparationFailed as error:
        return f"failed: {error}"
    finally:
        if limits is not None:
            limits.close()
        shutil.rmtree(job_dir, ignore_errors=True)
