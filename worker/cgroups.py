"""One cgroup per job: memory, process count and CPU bounded for all its processes.

Rlimits are per process (``RLIMIT_AS``: three children of 2.5 GiB each pass a 4 GiB
limit) or per uid (``RLIMIT_NPROC``); the kernel's per-group accounting is what bounds a
whole job. Each controller is used where the kernel has it: on the unified (v2)
hierarchy when it is listed in the worker's own group's ``cgroup.controllers``,
otherwise on its v1 hierarchy. Job groups are created *inside the worker's own group*
of each hierarchy (read from ``/proc/self/cgroup``), which is what a delegated or
containerised worker may write.

Per controller:

* memory: ``memory.limit_in_bytes`` and ``memory.memsw.limit_in_bytes`` (v1) or
  ``memory.max`` and ``memory.swap.max = 0`` (v2). Page cache, tmpfs pages the job
  writes and the kernel memory of its inodes and dentries are charged here too
  (measured: 300,000 empty files on a tmpfs charge ~260 MB of kmem to the writer's
  group). Over the limit the kernel OOM-kills inside the group only; ``oom_kill`` in
  ``memory.oom_control`` (v1) or ``memory.events`` (v2) counts it. ``memory.failcnt``
  is not used: it also counts harmless page-cache reclaim at the limit.
* pids: ``pids.max`` counts every task (threads too) of the group, the sandbox's own
  bwrap processes included; a refused fork counts in ``pids.events`` (``max``).
* cpu: CFS bandwidth, ``cpus`` CPUs' worth per 100 ms period
  (``cpu.cfs_quota_us``/``cpu.cfs_period_us`` or ``cpu.max``). Throttling is not a
  failure, so it produces no message.

A process joins the group in the child between fork and exec (:meth:`JobCgroup.preexec`),
before bwrap starts, so everything below it is inside and cannot leave (the sandbox has
no write access to cgroupfs). Afterwards :meth:`JobCgroup.kill_all` SIGKILLs whatever is
left (``cgroup.kill`` on v2) and :meth:`JobCgroup.remove` removes the group. Group names
carry the job's sandbox uid, whose lease (``sandbox_identity``) makes a group left by a
dead worker safe to remove.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from .process_tree import ProcessesSurvive, kill_until_gone

log = logging.getLogger(__name__)

CONTROLLERS = ("memory", "pids", "cpu")
CPU_PERIOD_US = 100_000
_PROC_CGROUP = Path("/proc/self/cgroup")
_MOUNTINFO = Path("/proc/self/mountinfo")


class CgroupsUnavailable(RuntimeError):
    """The kernel's per-group accounting cannot be used here; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class CgroupLimits:
    memory_bytes: int
    max_processes: int
    cpus: float

    def __post_init__(self) -> None:
        if self.memory_bytes <= 0 or self.max_processes <= 0 or self.cpus <= 0:
            raise ValueError(f"cgroup limits must be > 0: {self}")


@dataclass(frozen=True)
class Controller:
    """Where one controller lives: its version and the worker's own group directory."""

    name: str
    version: int
    parent: Path


@dataclass(frozen=True)
class CgroupEvents:
    oom_kills: int = 0
    pids_max: int = 0


def _own_groups(text: str) -> tuple[dict[str, str], str | None]:
    """``/proc/self/cgroup`` -> (v1 controller -> path, v2 path)."""
    v1: dict[str, str] = {}
    v2 = None
    for line in text.splitlines():
        parts = line.split(":", 2)
        if len(parts) != 3:
            continue
        _, controllers, path = parts
        if controllers == "":
            v2 = path
        else:
            for name in controllers.split(","):
                v1[name] = path
    return v1, v2


@dataclass(frozen=True)
class _Mount:
    root: str
    mountpoint: Path
    fstype: str
    super_options: frozenset[str]


def _cgroup_mounts(text: str) -> list[_Mount]:
    mounts = []
    for line in text.splitlines():
        left, sep, right = line.partition(" - ")
        if not sep:
            continue
        fields, tail = left.split(), right.split()
        if len(fields) < 5 or len(tail) < 3 or tail[0] not in ("cgroup", "cgroup2"):
            continue
        mountpoint = fields[4].replace("\\040", " ")
        mounts.append(_Mount(fields[3], Path(mountpoint), tail[0], frozenset(tail[2].split(","))))
    return mounts


def _within(mount: _Mount, path: str) -> Path | None:
    """The directory of cgroup ``path`` under ``mount``, if the mount shows it."""
    root = mount.root.rstrip("/") or "/"
    if root != "/" and path != root and not path.startswith(root + "/"):
        return None
    rel = path[len(root) :].lstrip("/") if root != "/" else path.lstrip("/")
    return mount.mountpoint / rel if rel else mount.mountpoint


def find_controllers(
    proc_cgroup: str | None = None, mountinfo: str | None = None
) -> dict[str, Controller]:
    """memory, pids and cpu, each on v2 if it is there, else on v1; or raise
    :class:`CgroupsUnavailable` naming what is missing."""
    v1_paths, v2_path = _own_groups(
        _PROC_CGROUP.read_text() if proc_cgroup is None else proc_cgroup
    )
    mounts = _cgroup_mounts(_MOUNTINFO.read_text() if mountinfo is None else mountinfo)
    found: dict[str, Controller] = {}
    if v2_path is not None:
        for mount in (m for m in mounts if m.fstype == "cgroup2"):
            own = _within(mount, v2_path)
            if own is None:
                continue
            try:
                available = set((own / "cgroup.controllers").read_text().split())
            except OSError:
                continue
            for name in CONTROLLERS:
                if name in available:
                    found.setdefault(name, Controller(name, 2, own))
            break
    for name in CONTROLLERS:
        if name in found or name not in v1_paths:
            continue
        for mount in mounts:
            if mount.fstype == "cgroup" and name in mount.super_options:
                own = _within(mount, v1_paths[name])
                if own is not None and own.is_dir():
                    found[name] = Controller(name, 1, own)
                    break
    missing = [name for name in CONTROLLERS if name not in found]
    if missing:
        raise CgroupsUnavailable(
            f"cgroup controller(s) {', '.join(missing)} not available to this process "
            "(neither in its cgroup v2 group's cgroup.controllers nor mounted as cgroup v1); "
            "run the worker where it may create child cgroups with these controllers"
        )
    return found


def _write(path: Path, value: str) -> None:
    with open(path, "w", encoding="ascii") as handle:
        handle.write(value)


def _keyed(path: Path) -> dict[str, int]:
    """``key value`` lines (memory.events, pids.events, memory.oom_control)."""
    values: dict[str, int] = {}
    try:
        text = path.read_text()
    except OSError:
        return values
    for line in text.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[1].lstrip("-").isdigit():
            values[parts[0]] = int(parts[1])
    return values


@dataclass
class JobCgroup:
    """The job's group in each hierarchy (one directory per distinct hierarchy)."""

    name: str
    limits: CgroupLimits
    controllers: Mapping[str, Controller]
    dirs: dict[str, Path] = field(default_factory=dict)

    @classmethod
    def create(
        cls,
        name: str,
        limits: CgroupLimits,
        controllers: Mapping[str, Controller] | None = None,
    ) -> JobCgroup:
        """Create the group (removing a stale one of the same name first) and set its
        limits; raise :class:`CgroupsUnavailable` if the kernel refuses."""
        if "/" in name or name in ("", ".", ".."):
            raise ValueError(f"invalid cgroup name {name!r}")
        group = cls(name, limits, controllers or find_controllers())
        group.dirs = {c.name: c.parent / name for c in group.controllers.values()}
        try:
            group.remove()  # a group of this name is a dead worker's: its uid is ours now
            for controller in group.controllers.values():
                directory = group.dirs[controller.name]
                if controller.version == 2:
                    _enable_subtree(controller)
                with contextlib.suppress(FileExistsError):
                    directory.mkdir()
            group._set_limits()
        except OSError as error:
            with contextlib.suppress(OSError, CgroupsUnavailable):
                group.remove()
            raise CgroupsUnavailable(f"cannot create the job cgroup {name}: {error}") from None
        return group

    def _set_limits(self) -> None:
        limits = self.limits
        quota = max(1000, int(limits.cpus * CPU_PERIOD_US))
        for controller in self.controllers.values():
            d = self.dirs[controller.name]
            if controller.name == "memory":
                if controller.version == 1:
                    _write(d / "memory.limit_in_bytes", str(limits.memory_bytes))
                    if (d / "memory.memsw.limit_in_bytes").exists():
                        # memory+swap: no escape into swap (memsw must be >= the limit)
                        _write(d / "memory.memsw.limit_in_bytes", str(limits.memory_bytes))
                else:
                    _write(d / "memory.max", str(limits.memory_bytes))
                    if (d / "memory.swap.max").exists():
                        _write(d / "memory.swap.max", "0")
            elif controller.name == "pids":
                _write(d / "pids.max", str(limits.max_processes))
            elif controller.name == "cpu":
                if controller.version == 1:
                    _write(d / "cpu.cfs_period_us", str(CPU_PERIOD_US))
                    _write(d / "cpu.cfs_quota_us", str(quota))
                else:
                    _write(d / "cpu.max", f"{quota} {CPU_PERIOD_US}")

    def _distinct_dirs(self) -> list[Path]:
        # co-mounted v1 controllers and all of v2 share one directory
        return sorted(set(self.dirs.values()))

    def preexec(self) -> Callable[[], None]:
        """A preexec_fn: the child joins every hierarchy's group before exec."""
        procs = [os.fsencode(d / "cgroup.procs") for d in self._distinct_dirs()]

        def join() -> None:
            # a real-time task may not join a v1 cpu group without RT runtime; user code
            # never gets real-time priority anyway
            if os.sched_getscheduler(0) != os.SCHED_OTHER:
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
            pid = str(os.getpid()).encode()
            for path in procs:
                fd = os.open(path, os.O_WRONLY | os.O_CLOEXEC)
                try:
                    os.write(fd, pid)
                finally:
                    os.close(fd)

        return join

    def pids(self) -> list[int]:
        """Every process in the group (from the pids hierarchy, which holds them all)."""
        found: set[int] = set()
        for d in self._distinct_dirs():
            try:
                text = (d / "cgroup.procs").read_text()
            except FileNotFoundError:
                continue
            found.update(int(p) for p in text.split())
        return sorted(found)

    def kill_all(self, timeout_s: float = 10.0) -> int:
        """SIGKILL every process of the group until it is empty; returns how many."""
        killed = 0
        for controller in self.controllers.values():
            kill_file = self.dirs[controller.name] / "cgroup.kill"
            if controller.version == 2 and kill_file.exists():
                with contextlib.suppress(OSError):
                    _write(kill_file, "1")
        try:
            return killed + kill_until_gone(self.pids, timeout_s, pause_s=0.005)
        except ProcessesSurvive as error:
            raise CgroupsUnavailable(
                f"processes of cgroup {self.name} survive: {error.pids[:10]}"
            ) from None

    def events(self) -> CgroupEvents:
        """What the kernel counted against the limits since the group was created."""
        oom_kills = pids_max = 0
        for controller in self.controllers.values():
            d = self.dirs[controller.name]
            if controller.name == "memory":
                if controller.version == 1:
                    control = _keyed(d / "memory.oom_control")
                    oom_kills = control.get("oom_kill", 0) or control.get("under_oom", 0)
                else:
                    oom_kills = _keyed(d / "memory.events").get("oom_kill", 0)
            elif controller.name == "pids":
                pids_max = _keyed(d / "pids.events").get("max", 0)
        return CgroupEvents(oom_kills=oom_kills, pids_max=pids_max)

    def remove(self, timeout_s: float = 5.0) -> None:
        """Kill what is left and remove the group's directories (a missing one is fine)."""
        if not any(d.exists() for d in self._distinct_dirs()):
            return
        self.kill_all()
        deadline = time.monotonic() + timeout_s
        for d in self._distinct_dirs():
            while True:
                try:
                    d.rmdir()
                    break
                except FileNotFoundError:
                    break
                except OSError as error:
                    # EBUSY while the last killed tasks are being reaped
                    if error.errno != errno.EBUSY or time.monotonic() > deadline:
                        raise CgroupsUnavailable(
                            f"cannot remove the job cgroup {d}: {error}"
                        ) from None
                    self.kill_all()
                    time.sleep(0.01)


def _enable_subtree(controller: Controller) -> None:
    """v2: a child group gets a controller only if its parent delegates it."""
    control = controller.parent / "cgroup.subtree_control"
    if controller.name in control.read_text().split():
        return
    try:
        _write(control, f"+{controller.name}")
    except OSError as error:
        raise CgroupsUnavailable(
            f"cannot enable the {controller.name} controller for child groups of "
            f"{controller.parent} ({error}); in cgroup v2 a group holding processes cannot "
            "delegate controllers: start the worker in a leaf group of a delegated subtree"
        ) from None


def probe(controllers: Mapping[str, Controller] | None = None) -> None:
    """Raise :class:`CgroupsUnavailable` unless a job group can be created, limited and
    removed here."""
    name = f"trifinger-probe-{os.getpid()}"
    group = JobCgroup.create(name, CgroupLimits(64 * 1024**2, 16, 0.5), controllers)
    group.remove()
