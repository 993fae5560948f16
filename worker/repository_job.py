"""A submitted job: fetch the repository at a pinned commit, build it, run it sandboxed.

Folder of one job::

    JOB/sandbox/      what user code may see and write (bound into bubblewrap)
        repo/         the checkout
        venv/         the job venv, layered on the policy runtime
    JOB/output/       the artifacts; never visible to user code, so it cannot forge them

Which failures are whose: a repository that is missing, too large or badly configured,
a build that fails, a policy that breaks are the user's (``failed``); a sandbox that
cannot start, or git failing for reasons of ours, are ``host_error``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trifinger_cluster.policy_interface.experiment_config import (
    ExperimentConfigError,
    load_experiment_config,
)
from trifinger_cluster.policy_interface.job_status import JobStatus
from trifinger_cluster.policy_interface.repository_url import (
    RepositoryUrlError,
    check_ref,
    check_repository_url,
)

from .backend import RobotBackend
from .build import BuildError, build_repository
from .fetch import FetchError, fetch_repository
from .job import (
    BUILD_OUTPUT_FILE,
    JobObserver,
    JobOutcome,
    JobRunner,
    JobSpec,
    PolicyLaunch,
    PreparationFailed,
    Prepared,
)
from .kinematic_backend import KinematicRobot
from .runtime import PolicyRuntime, create_job_venv
from .sandbox import Sandbox, SandboxSpec, SandboxUnavailable
from .settings import WorkerSettings

#: Fetch failures that are ours to retry elsewhere, not the user's to fix.
_HOST_FETCH_REASONS = frozenset({"timeout", "git_failed"})


@dataclass
class RepositoryJobRequest:
    repository: str
    ref: str
    spec: JobSpec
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
    ) -> None:
        self.request = request
        self.job_dir = job_dir
        self.settings = settings
        self.sandbox = sandbox
        self.runtime = runtime
        self.sandbox_dir = job_dir / "sandbox"
        self.output_dir = job_dir / "output"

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
            status = (
                JobStatus.HOST_ERROR if error.reason in _HOST_FETCH_REASONS else JobStatus.FAILED
            )
            raise PreparationFailed(status, f"fetching the repository failed: {error}") from None
        info = {
            "repository": url,
            "ref": ref,
            "commit": fetched.commit,
            "repository_bytes": fetched.size_bytes,
            "repository_files": fetched.n_files,
            **request.extra_info,
        }
        return self._prepare(info)

    def _copy_local(self, source: Path) -> dict[str, Any]:
        repo_dir = self.sandbox_dir / "repo"
        self.sandbox_dir.mkdir(parents=True, exist_ok=True)
        shutil.copytree(
            source,
            repo_dir,
            symlinks=True,
            ignore=shutil.ignore_patterns(".git", "build", "*.egg-info", "__pycache__"),
        )
        return {"repository": str(source.resolve()), "ref": None, "commit": None}

    def _prepare(self, info: dict[str, Any]) -> Prepared:
        settings = self.settings
        repo_dir = self.sandbox_dir / "repo"
        try:
            config = load_experiment_config(repo_dir)
            task = self.request.spec.task
            policy_class = config.policy_for(task)
        except ExperimentConfigError as error:
            raise PreparationFailed(JobStatus.FAILED, str(error)) from None
        venv_dir = self.sandbox_dir / "venv"
        venv_python = create_job_venv(self.runtime, venv_dir)
        spec = self._sandbox_spec(cwd=repo_dir)
        try:
            build = build_repository(
                repo_dir,
                venv_python,
                self.sandbox,
                spec,
                self.output_dir / BUILD_OUTPUT_FILE,
                timeout_s=settings.build_timeout_s,
                cap_bytes=settings.output_cap_bytes,
            )
        except SandboxUnavailable as error:
            raise PreparationFailed(JobStatus.HOST_ERROR, f"sandbox unavailable: {error}") from None
        except BuildError as error:
            raise PreparationFailed(JobStatus.FAILED, f"build failed: {error}") from None
        env = sandbox_env()
        if build.python_path:
            env["PYTHONPATH"] = ":".join(str(p) for p in build.python_path)
        run_spec = self._sandbox_spec(cwd=self.sandbox_dir, env=env)

        def wrap(command: list[str]) -> tuple[list[str], Callable[[], None] | None]:
            return self.sandbox.wrap(run_spec, command)

        launch = PolicyLaunch(python=str(venv_python), wrap_command=wrap)
        info["build_duration_s"] = round(build.duration_s, 3)
        return Prepared(launch=launch, policy_class=policy_class, info=info)

    def _sandbox_spec(self, cwd: Path, env: dict[str, str] | None = None) -> SandboxSpec:
        return SandboxSpec(
            job_dir=self.sandbox_dir,
            read_only=self.runtime.read_only_paths,
            env=env or sandbox_env(),
            limits=self.settings.sandbox_limits(),
            cwd=cwd,
        )


def run_repository_job(
    request: RepositoryJobRequest,
    job_dir: Path,
    settings: WorkerSettings,
    observer: JobObserver | None = None,
    should_stop: Callable[[], bool] = lambda: False,
    keep_sandbox_dir: bool = False,
) -> JobOutcome:
    """Run one submitted job; outputs land in ``job_dir/output``."""
    job_dir.mkdir(parents=True, exist_ok=True)
    output_dir = job_dir / "output"
    runtime = PolicyRuntime.current()
    spec = request.spec
    spec.info = {"repository": request.repository, "ref": request.ref, **spec.info}
    if spec.wall_time_s is None:
        spec.wall_time_s = settings.job_wall_time_s
    spec.startup_timeout_s = settings.startup_timeout_s
    spec.step_timeout_s = settings.step_timeout_s
    try:
        sandbox = Sandbox.create(
            allow_unsandboxed=settings.allow_unsandboxed,
            runtime_paths=list(runtime.read_only_paths),
        )
        preparer: Callable[[], Prepared] = RepositoryPreparer(
            request, job_dir, settings, sandbox, runtime
        )
    except SandboxUnavailable as error:
        message = f"this worker refuses to run jobs: {error}"

        def refuse() -> Prepared:
            raise PreparationFailed(JobStatus.HOST_ERROR, message)

        preparer = refuse
    robot_factory = None
    if settings.robot_backend == "kinematic":
        # queue scale tests: no physics, so no meaningful self-test either
        spec.post_job_checks = False

        def robot_factory(robot_id: int, _render_cameras: bool) -> RobotBackend:
            return KinematicRobot(robot_id)

    runner = JobRunner(
        spec,
        output_dir,
        observer=observer,
        should_stop=should_stop,
        prepare=preparer,
        output_cap_bytes=settings.output_cap_bytes,
        robot_factory=robot_factory,
    )
    try:
        return runner.run()
    finally:
        if not keep_sandbox_dir:
            shutil.rmtree(job_dir / "sandbox", ignore_errors=True)
