"""The job's writable files on one size- and inode-capped tmpfs the worker mounts.

Everything user code may write lives here: the job folder ``JOB/sandbox`` (checkout and
venv, bound into the sandbox at the same path, also its HOME) and the sandbox's ``/tmp``
(the ``tmp`` folder of the mount). ``size=`` caps the bytes and ``nr_inodes=`` the
files, directories and symlinks; a full mount answers ``ENOSPC`` to the writer and
never touches the host's disk.

The ``tmp`` folder is bind-mounted by the worker onto ``JOB/tmp`` before any user code
runs, and the sandbox binds that: the job owns ``JOB/sandbox`` and could replace
``JOB/sandbox/tmp`` by a symlink, which bwrap (running as root) would follow; it cannot
touch the root-owned ``JOB``. Why tmpfs and not a loop-mounted image: it needs nothing
but ``mount(2)`` (no loop devices, which containers rarely get, no mkfs), costs ~0.1 ms
to mount and unmount, and leaves nothing on disk after a crash. Its pages are RAM, and
pages the job's processes write are charged to the job's memory cgroup, so the job's
files and its processes share one memory budget; what the worker itself writes (the
checkout, the venv skeleton) is charged to the worker.

The kernel keeps no count of refused writes, and a refused ``fallocate`` on tmpfs is
rolled back, so "the limit was hit" is judged from what is left: the workspace counts
as full when less than :data:`FULL_FRACTION` of its bytes or inodes is free.

The mount's source is ``trifinger-sandbox-UID`` (the job's sandbox uid), so mounts a
dead worker left behind can be found in ``/proc/self/mountinfo`` and unmounted by the
next holder of that uid's lease.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import os
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

#: below this share of free bytes (or inodes) the workspace counts as full
FULL_FRACTION = 0.05
_MS_NOSUID = 0x2
_MS_NODEV = 0x4
_MS_BIND = 0x1000
_MNT_DETACH = 0x2
_libc = ctypes.CDLL(None, use_errno=True)


class WorkspaceUnavailable(RuntimeError):
    """The worker cannot mount a capped workspace here; ``reason`` says why."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


@dataclass(frozen=True)
class WorkspaceUsage:
    total_bytes: int
    used_bytes: int
    total_inodes: int
    used_inodes: int

    @property
    def bytes_full(self) -> bool:
        return self.total_bytes - self.used_bytes < FULL_FRACTION * self.total_bytes

    @property
    def inodes_full(self) -> bool:
        return self.total_inodes - self.used_inodes < FULL_FRACTION * self.total_inodes


def _mount(source: str | Path, target: Path, fstype: str, flags: int, options: str) -> None:
    if (
        _libc.mount(
            os.fsencode(source),
            os.fsencode(target),
            fstype.encode() or None,
            flags,
            options.encode() or None,
        )
        != 0
    ):
        code = ctypes.get_errno()
        raise OSError(code, f"mount {fstype or 'bind'} on {target}: {os.strerror(code)}")


def _unmount(target: Path) -> None:
    if _libc.umount2(os.fsencode(target), 0) == 0:
        return
    code = ctypes.get_errno()
    if code == errno.EBUSY:
        # something still has it open (a process being reaped): detach, the kernel frees
        # it when the last user is gone
        if _libc.umount2(os.fsencode(target), _MNT_DETACH) == 0:
            return
        code = ctypes.get_errno()
    raise OSError(code, f"umount {target}: {os.strerror(code)}")


def _unescape(field: str) -> str:
    # mountinfo escapes space, tab, newline and backslash as octal
    for raw, char in (("\\040", " "), ("\\011", "\t"), ("\\012", "\n"), ("\\134", "\\")):
        field = field.replace(raw, char)
    return field


def mounts_with_source(source: str) -> list[Path]:
    """Mount points (innermost last) of tmpfs mounts named ``source``."""
    found = []
    with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as handle:
        for line in handle:
            left, sep, right = line.partition(" - ")
            tail = right.split()
            if sep and len(tail) >= 2 and tail[0] == "tmpfs" and tail[1] == source:
                found.append(Path(_unescape(left.split()[4])))
    return found


def is_mount_point(path: Path) -> bool:
    with open("/proc/self/mountinfo", encoding="utf-8", errors="replace") as handle:
        target = str(path)
        return any(_unescape(line.split()[4]) == target for line in handle if len(line.split()) > 4)


@dataclass
class Workspace:
    """A mounted workspace: ``path`` (the job folder) and ``tmp_dir`` (the sandbox's /tmp,
    a bind of ``path/tmp`` at a root-owned path next to ``path``)."""

    path: Path
    source: str
    size_bytes: int
    inodes: int
    mounted: bool = False
    tmp_mounted: bool = False

    @property
    def tmp_dir(self) -> Path:
        return self.path.parent / "tmp"

    @classmethod
    def mount(cls, path: Path, source: str, size_bytes: int, inodes: int) -> Workspace:
        """Mount a fresh tmpfs at ``path`` (created if missing, must be empty) and bind its
        ``tmp`` folder at :attr:`tmp_dir`."""
        if size_bytes <= 0 or inodes <= 0:
            raise ValueError("workspace size and inodes must be > 0")
        unmount_stale(source)
        workspace = cls(path, source, size_bytes, inodes)
        for target in (workspace.tmp_dir, path):
            target.mkdir(parents=True, exist_ok=True)
            while is_mount_point(target):
                _unmount(target)
            if any(target.iterdir()):
                raise WorkspaceUnavailable(f"the job folder {target} is not empty")
        # root-owned 0700 until the sandbox chowns it to the job's uid
        options = f"size={size_bytes},nr_inodes={inodes},mode=0700,uid=0,gid=0"
        try:
            _mount(source, path, "tmpfs", _MS_NOSUID | _MS_NODEV, options)
            workspace.mounted = True
            (path / "tmp").mkdir(mode=0o700)
            _mount(path / "tmp", workspace.tmp_dir, "", _MS_BIND, "")
            workspace.tmp_mounted = True
        except OSError as error:
            with contextlib.suppress(OSError):
                workspace.unmount()
            raise WorkspaceUnavailable(
                f"cannot mount the job's capped tmpfs on {path}: {error.strerror}; the worker "
                "needs CAP_SYS_ADMIN in its mount namespace (root, or a container with "
                "cap_add SYS_ADMIN)"
            ) from None
        return workspace

    def usage(self) -> WorkspaceUsage:
        st = os.statvfs(self.path)
        return WorkspaceUsage(
            total_bytes=st.f_blocks * st.f_frsize,
            used_bytes=(st.f_blocks - st.f_bfree) * st.f_frsize,
            total_inodes=st.f_files,
            used_inodes=st.f_files - st.f_ffree,
        )

    def unmount(self) -> None:
        """Unmount (its files are gone with it) and remove the empty mount points."""
        if self.tmp_mounted:
            _unmount(self.tmp_dir)
            self.tmp_mounted = False
        if self.mounted:
            _unmount(self.path)
            self.mounted = False
        for target in (self.tmp_dir, self.path):
            with contextlib.suppress(FileNotFoundError):
                target.rmdir()


def unmount_stale(source: str) -> int:
    """Unmount every mount named ``source`` (left by a dead worker); returns how many."""
    count = 0
    for target in reversed(mounts_with_source(source)):
        try:
            _unmount(target)
            count += 1
            log.warning("event=stale_workspace_unmounted path=%s source=%s", target, source)
        except OSError as error:
            log.warning("event=stale_workspace_unmount_failed path=%s error=%s", target, error)
    return count


def probe(directory: Path) -> None:
    """Raise :class:`WorkspaceUnavailable` unless a capped tmpfs can be mounted in
    ``directory`` and enforces its caps."""
    target = directory / f".trifinger-workspace-probe-{os.getpid()}" / "sandbox"
    workspace = Workspace.mount(target, f"trifinger-probe-{os.getpid()}", 1024**2, 64)
    try:
        usage = workspace.usage()
        if usage.total_bytes > 2 * 1024**2 or usage.total_inodes > 64:
            raise WorkspaceUnavailable(f"the tmpfs on {target} ignores size= or nr_inodes=")
    finally:
        workspace.unmount()
        with contextlib.suppress(OSError):
            target.parent.rmdir()
