"""Limits per job: the uid lease, the cgroup and the capped workspace of one job.

:meth:`JobLimits.acquire` leases a sandbox uid (``sandbox_identity``), creates the job's
cgroup (``cgroups``) and mounts its workspace (``workspace``), all tagged with that uid;
:meth:`JobLimits.close` undoes it in reverse. :meth:`JobLimits.exceeded` turns what the
kernel counted into the message the job fails with. :func:`startup_check` is what a
worker runs before its first job: it sweeps what dead workers left and refuses to go on
when a mechanism is missing, unless the development flag allows running without.
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from . import cgroups, workspace
from .cgroups import CgroupLimits, CgroupsUnavailable, JobCgroup
from .sandbox_identity import (
    DEFAULT_LOCK_DIR,
    DEFAULT_UID_COUNT,
    DEFAULT_UID_FIRST,
    SandboxIdentityError,
    UidLease,
    UidPool,
    kill_uid_processes,
)
from .workspace import Workspace, WorkspaceUnavailable

log = logging.getLogger(__name__)

GROUP_PREFIX = "trifinger-sandbox-"


class JobLimitsUnavailable(RuntimeError):
    """Per-job limits cannot be had here; ``reason`` says which mechanism and what to do."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


def format_bytes(n: int) -> str:
    """``4 GiB``, ``200 MiB``, ``1.5 GiB``: the unit a person would write the limit in."""
    for unit, size in (("GiB", 1024**3), ("MiB", 1024**2), ("KiB", 1024)):
        if n >= size:
            value = n / size
            return f"{value:.0f} {unit}" if value == int(value) else f"{value:.1f} {unit}"
    return f"{n} bytes"


@dataclass(frozen=True)
class JobLimitConfig:
    memory_bytes: int = 4 * 1024**3
    max_processes: int = 256
    cpus: float = 1.0
    disk_bytes: int = 2 * 1024**3
    inodes: int = 100_000
    uid_first: int = DEFAULT_UID_FIRST
    uid_count: int = DEFAULT_UID_COUNT
    lock_dir: Path = DEFAULT_LOCK_DIR

    @property
    def pool(self) -> UidPool:
        return UidPool(self.uid_first, self.uid_count, self.lock_dir)

    @property
    def cgroup_limits(self) -> CgroupLimits:
        return CgroupLimits(self.memory_bytes, self.max_processes, self.cpus)


def _name(uid: int) -> str:
    return f"{GROUP_PREFIX}{uid}"


@dataclass
class JobLimits:
    """What bounds one job; ``exceeded`` is what ``PolicyLaunch.limits_exceeded`` calls."""

    config: JobLimitConfig
    lease: UidLease
    cgroup: JobCgroup
    workspace: Workspace
    #: messages of limits hit so far: once hit, a limit stays hit for the job
    _hits: dict[str, str] = field(default_factory=dict)

    @property
    def uid(self) -> int:
        return self.lease.uid

    @property
    def gid(self) -> int:
        return self.lease.gid

    @property
    def tmp_dir(self) -> Path:
        return self.workspace.tmp_dir

    @classmethod
    def acquire(cls, config: JobLimitConfig, workspace_dir: Path) -> JobLimits:
        """Lease a uid, create its cgroup, mount the workspace at ``workspace_dir``."""
        if os.geteuid() != 0:
            raise JobLimitsUnavailable(
                "per-job limits need a root worker (per-job uids, cgroups, capped mounts)"
            )
        try:
            lease = config.pool.acquire()
        except (SandboxIdentityError, OSError) as error:
            raise JobLimitsUnavailable(str(error)) from None
        group: JobCgroup | None = None
        try:
            group = JobCgroup.create(_name(lease.uid), config.cgroup_limits)
            space = Workspace.mount(
                workspace_dir, _name(lease.uid), config.disk_bytes, config.inodes
            )
        except (CgroupsUnavailable, WorkspaceUnavailable, OSError) as error:
            with contextlib.suppress(Exception):
                if group is not None:
                    group.remove()
            with contextlib.suppress(Exception):
                lease.release()
            reason = getattr(error, "reason", None) or str(error)
            raise JobLimitsUnavailable(reason) from None
        log.info(
            "event=job_limits uid=%d memory=%d processes=%d cpus=%g disk=%d inodes=%d",
            lease.uid,
            config.memory_bytes,
            config.max_processes,
            config.cpus,
            config.disk_bytes,
            config.inodes,
        )
        return cls(config, lease, group, space)

    def exceeded(self) -> str | None:
        """A message naming every limit the job hit (value included), or None."""
        config = self.config
        events = self.cgroup.events()
        if events.oom_kills:
            self._hits.setdefault(
                "memory",
                f"memory limit {format_bytes(config.memory_bytes)} exceeded by the job's "
                "processes (files the job writes count too: they live in memory)",
            )
        if events.pids_max:
            self._hits.setdefault(
                "pids",
                f"process limit {config.max_processes} exceeded by the job's processes "
                "(threads count too)",
            )
        if self.workspace.mounted:
            try:
                usage = self.workspace.usage()
            except OSError:
                usage = None
            if usage is not None and usage.bytes_full:
                self._hits.setdefault(
                    "disk",
                    f"disk limit {format_bytes(config.disk_bytes)} exceeded by the job's "
                    "files (the job folder and /tmp share it)",
                )
            if usage is not None and usage.inodes_full:
                self._hits.setdefault(
                    "inodes",
                    f"inode limit {config.inodes} (files and folders) exceeded by the "
                    "job's files (the job folder and /tmp share it)",
                )
        if not self._hits:
            return None
        return "; ".join(self._hits.values())

    def kill_processes(self) -> None:
        """SIGKILL every process of the job (between build and policy, and at the end)."""
        self.cgroup.kill_all()

    def close(self, keep_copy: Path | None = None) -> None:
        """Kill the job's processes, optionally copy the workspace to ``keep_copy``,
        unmount it, remove the cgroup, scrub the uid and drop its lease. Every step runs
        even if an earlier one fails; failures are logged (the next holder of the uid
        cleans up what is left)."""
        started = time.monotonic()
        steps: list[tuple[str, Callable[[], object]]] = [
            ("kill", self.cgroup.kill_all),
            ("keep", lambda: self._keep(keep_copy)),
            ("unmount", self.workspace.unmount),
            ("cgroup", self.cgroup.remove),
            ("uid", self.lease.release),
        ]
        for name, step in steps:
            try:
                step()
            except Exception:
                log.exception("event=job_limits_cleanup_failed step=%s uid=%d", name, self.uid)
        elapsed = time.monotonic() - started
        log.info("event=job_limits_closed uid=%d duration_s=%.4f", self.uid, elapsed)

    def _keep(self, target: Path | None) -> None:
        if target is None or not self.workspace.mounted:
            return
        shutil.copytree(self.workspace.path, target, symlinks=True, dirs_exist_ok=True)


def sweep_stale(config: JobLimitConfig) -> int:
    """Remove the cgroups, mounts and processes dead workers left for uids nobody
    holds now; returns how many uids had leftovers."""
    pool = config.pool
    cleaned = 0
    try:
        controllers = cgroups.find_controllers()
    except CgroupsUnavailable:
        controllers = None
    for uid, fd in pool.free_uids():
        try:
            dirty = bool(workspace.unmount_stale(_name(uid)))
            if controllers is not None:
                group = JobCgroup(_name(uid), config.cgroup_limits, controllers)
                group.dirs = {c.name: c.parent / group.name for c in controllers.values()}
                if any(d.exists() for d in group.dirs.values()):
                    group.remove()
                    dirty = True
            if kill_uid_processes(uid):
                dirty = True
            if dirty:
                cleaned += 1
                log.warning("event=stale_job_resources_removed uid=%d", uid)
        except Exception:
            log.exception("event=stale_job_resources_failed uid=%d", uid)
        finally:
            os.close(fd)
    return cleaned


def startup_check(config: JobLimitConfig, work_dir: Path, allow_without: bool = False) -> bool:
    """Before the first job: sweep what dead workers left, then check that every
    mechanism works (per-job uids, cgroups, capped workspaces). Returns True when jobs
    run with limits; raises :class:`JobLimitsUnavailable` otherwise, unless
    ``allow_without`` (development only) says to warn loudly and return False."""
    try:
        if os.geteuid() != 0:
            raise JobLimitsUnavailable(
                "per-job limits need a root worker (per-job uids, cgroups, capped mounts)"
            )
        try:
            config.pool.check()
            sweep_stale(config)
            cgroups.probe()
            work_dir.mkdir(parents=True, exist_ok=True, mode=0o700)
            workspace.probe(work_dir)
        except (SandboxIdentityError, CgroupsUnavailable, WorkspaceUnavailable) as error:
            raise JobLimitsUnavailable(error.args[0]) from None
        except OSError as error:
            raise JobLimitsUnavailable(str(error)) from None
    except JobLimitsUnavailable as error:
        if not allow_without:
            raise
        warn_without_limits(error.reason)
        return False
    return True


def warn_without_limits(reason: str) -> None:
    log.warning(
        "event=job_limits_disabled JOBS RUN WITHOUT PER-JOB LIMITS (development setting "
        "allow_without_job_limits): %s. One job can exhaust this host's memory, "
        "processes and disk; never use this on a robot",
        reason,
    )
