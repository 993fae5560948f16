"""The policy process contained as a submitted job's is (shared by the benchmarks).

:func:`contained_policy` sets up what ``worker/repository_job.py`` sets up for a job and
hands back how to start the policy inside it:

* ``JobLimits.acquire(settings.job_limit_config(), JOB/sandbox)``: a leased sandbox uid
  (its keyrings cleared), the job's cgroup (memory, pids, CPU bandwidth) and the size-
  and inode-capped tmpfs workspace at ``JOB/sandbox`` with its ``/tmp``;
* the bench policy package copied into the workspace as the job's checkout
  (``JOB/sandbox/repo``) and a job venv (``JOB/sandbox/venv``) layered on the runtime;
* ``Sandbox.create(runtime_paths=..., uid=lease uid, gid=lease gid)`` and the run spec of
  ``RepositoryPreparer._sandbox_spec``: job folder, runtime read-only, ``sandbox_env()``
  plus ``PYTHONPATH`` of the checkout, ``settings.sandbox_limits()``, cwd the job
  folder, ``tmp_dir`` and ``cgroup`` of the limits.

On exit ``JobLimits.close()`` kills what is left, unmounts the workspace, removes the
cgroup and releases the uid. Needs a root worker (as a robot's), like the worker itself.
"""

from __future__ import annotations

import contextlib
import shutil
import tempfile
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import _common

from trifinger_cluster.worker.job_limits import JobLimits
from trifinger_cluster.worker.repository_job import sandbox_env
from trifinger_cluster.worker.runtime import PolicyRuntime, create_job_venv
from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec
from trifinger_cluster.worker.settings import WorkerSettings

WrapCommand = Callable[[list[str]], tuple[list[str], Callable[[], None] | None]]


@dataclass(frozen=True)
class ContainedLaunch:
    """What ``PolicyProcess.start`` gets for a contained policy."""

    python: str
    wrap_command: WrapCommand
    #: the runner's stop predicate: the job's wall time (never reached here)
    should_stop: Callable[[], bool]
    limits: JobLimits
    #: seconds for acquire + checkout copy + venv (not part of any timed figure)
    setup_s: float

    def describe(self) -> str:
        config = self.limits.config
        return (
            f"job limits: uid {self.limits.uid}, cgroup {self.limits.cgroup.name} "
            f"(memory {config.memory_bytes / 1024**3:g} GiB, pids {config.max_processes}, "
            f"cpus {config.cpus:g}), workspace {config.disk_bytes / 1024**3:g} GiB / "
            f"{config.inodes} inodes; set up in {self.setup_s:.2f} s"
        )

    def report(self) -> str:
        """Call while the policy runs: the job cgroup's memory peak, each of its processes'
        VmHWM (the policy process's pid is bwrap's) and CPU bandwidth throttling."""
        group = self.limits.cgroup
        memory = group.dirs["memory"]
        peak = memory / "memory.max_usage_in_bytes"  # v1; v2: memory.peak
        if not peak.exists():
            peak = memory / "memory.peak"
        lines = [f"job cgroup memory peak: {int(peak.read_text()) / 1024**2:.1f} MiB"]
        for pid in group.pids():
            with contextlib.suppress(OSError):
                comm = Path(f"/proc/{pid}/comm").read_text().strip()
                lines.append(
                    f"  job process {pid} ({comm}) peak RSS (VmHWM): "
                    f"{_common.proc_peak_rss_mib(pid):.1f} MiB"
                )
        with contextlib.suppress(OSError):
            text = (group.dirs["cpu"] / "cpu.stat").read_text()
            stat: dict[str, str] = dict(line.split() for line in text.splitlines())
            if "throttled_usec" in stat:  # v2
                throttled_ns = int(stat["throttled_usec"]) * 1000
            else:
                throttled_ns = int(stat.get("throttled_time", "0"))
            lines.append(
                f"job cgroup CPU bandwidth: {stat.get('nr_throttled', '?')} of "
                f"{stat.get('nr_periods', '?')} periods throttled, "
                f"{throttled_ns / 1e6:.1f} ms throttled"
            )
        return "\n".join(lines)


@contextmanager
def contained_policy(policy_dir: Path) -> Iterator[ContainedLaunch]:
    """A job's containment (limits, workspace, leased uid, sandbox) for ``policy_dir``."""
    settings = WorkerSettings()
    started = time.perf_counter()
    # root-owned 0700, as the worker's work_dir/JOB
    job_dir = Path(tempfile.mkdtemp(prefix="trifinger-bench-job-"))
    sandbox_dir = job_dir / "sandbox"
    limits = JobLimits.acquire(settings.job_limit_config(), sandbox_dir)
    try:
        repo_dir = sandbox_dir / "repo"
        shutil.copytree(policy_dir, repo_dir)
        runtime = PolicyRuntime.current()
        venv_python = create_job_venv(runtime, sandbox_dir / "venv")
        sandbox = Sandbox.create(
            runtime_paths=list(runtime.read_only_paths), uid=limits.uid, gid=limits.gid
        )
        spec = SandboxSpec(
            job_dir=sandbox_dir,
            read_only=runtime.read_only_paths,
            env={**sandbox_env(), "PYTHONPATH": str(repo_dir)},
            limits=settings.sandbox_limits(),
            cwd=sandbox_dir,
            tmp_dir=limits.tmp_dir,
            cgroup=limits.cgroup,
        )

        def wrap(command: list[str]) -> tuple[list[str], Callable[[], None] | None]:
            wrapped: tuple[list[str], Callable[[], None]] = sandbox.wrap(spec, command)
            return wrapped

        deadline = time.monotonic() + settings.job_wall_time_s
        yield ContainedLaunch(
            python=str(venv_python),
            wrap_command=wrap,
            should_stop=lambda: time.monotonic() > deadline,
            limits=limits,
            setup_s=time.perf_counter() - started,
        )
        hit = limits.exceeded()
        if hit is not None:
            raise RuntimeError(f"the benchmark's policy hit a job limit: {hit}")
    finally:
        limits.close()
        shutil.rmtree(job_dir, ignore_errors=True)
