"""A host uid of its own for every concurrent sandbox, and its keyrings cleared.

Why: ``RLIMIT_NPROC`` and the kernel's user keyrings belong to a host uid. Two sandboxes
sharing one uid share one process budget (one job's fork bomb starves the other) and one
user keyring (a key one job adds is readable by the next, for as long as the host runs).

How: a pool of uids (``first`` .. ``first + count - 1``). A job leases one by taking an
exclusive ``flock`` on ``LOCK_DIR/uid-N.lock``; the directory is host-wide, so workers of
other clusters and other test sessions on this host never lease the same uid while the
lock is held. The kernel drops the lock when the holder dies (the descriptor is
close-on-exec, so no sandboxed process inherits it), so a crashed worker never strands a
uid. The lease is also what makes everything else tagged with the uid (its cgroup, its
workspace mount) safe to clean up: whoever holds the lock owns them.

On lease and on release: every process still running as the uid is killed (a leftover of
a dead worker) and the uid's user, user-session and persistent keyrings are cleared.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import logging
import os
import pwd
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from .process_tree import ProcessesSurvive, kill_until_gone

log = logging.getLogger(__name__)

DEFAULT_UID_FIRST = 70000
DEFAULT_UID_COUNT = 64
#: host-wide: all workers (and test sessions) of this host must agree on it
DEFAULT_LOCK_DIR = Path("/run/lock/trifinger-sandbox-uids")

# x86_64 and aarch64 syscall numbers differ; keyctl has a libc-independent number per arch
_SYS_KEYCTL = {"x86_64": 250, "aarch64": 219, "i686": 288, "armv7l": 311}
_KEYCTL_CLEAR = 7
_KEYCTL_GET_PERSISTENT = 22
_KEY_SPEC_PROCESS_KEYRING = -2
_KEY_SPEC_USER_KEYRING = -4
_KEY_SPEC_USER_SESSION_KEYRING = -5

_libc = ctypes.CDLL(None, use_errno=True)


class SandboxIdentityError(RuntimeError):
    """No uid could be leased or prepared; the job is the host's problem, not the user's."""


#: resolved here, not in the forked child, which should do as little as possible
_KEYCTL_NR = _SYS_KEYCTL.get(os.uname().machine)


def _keyctl(*args: int) -> int:
    assert _KEYCTL_NR is not None
    return int(_libc.syscall(_KEYCTL_NR, *(ctypes.c_long(a) for a in args)))


def _clear_keyrings_in_child() -> None:
    """preexec_fn run as the sandbox uid (``subprocess`` switched it already): clear the
    keyrings that outlive a process. Reports through the exit code and stderr, since an
    exception in a preexec_fn loses its message."""
    failures = []
    rings = (("user", _KEY_SPEC_USER_KEYRING), ("user-session", _KEY_SPEC_USER_SESSION_KEYRING))
    for name, ring in rings:
        if _keyctl(_KEYCTL_CLEAR, ring) != 0:
            failures.append(f"{name}: {os.strerror(ctypes.get_errno())}")
    # linked into this helper's process keyring, which dies with it
    persistent = _keyctl(_KEYCTL_GET_PERSISTENT, -1, _KEY_SPEC_PROCESS_KEYRING)
    if persistent >= 0:
        if _keyctl(_KEYCTL_CLEAR, persistent) != 0:
            failures.append(f"persistent: {os.strerror(ctypes.get_errno())}")
    elif ctypes.get_errno() not in (errno.EOPNOTSUPP, errno.ENOSYS):
        failures.append(f"persistent: {os.strerror(ctypes.get_errno())}")
    if failures:
        os.write(2, ("; ".join(failures)).encode())
        os._exit(1)


def clear_keyrings(uid: int, gid: int | None = None) -> None:
    """Clear ``uid``'s user, user-session and persistent keyrings (root only)."""
    if _KEYCTL_NR is None:
        raise SandboxIdentityError(f"keyctl syscall number unknown for {os.uname().machine}")
    gid = uid if gid is None else gid
    true = "/bin/true" if os.path.exists("/bin/true") else "/usr/bin/true"
    try:
        done = subprocess.run(
            [true],
            user=uid,
            group=gid,
            extra_groups=[],
            preexec_fn=_clear_keyrings_in_child,
            stdin=subprocess.DEVNULL,
            capture_output=True,
            timeout=10,
            check=False,
        )
    except (OSError, subprocess.SubprocessError) as error:
        raise SandboxIdentityError(f"clearing the keyrings of uid {uid} failed: {error}") from None
    if done.returncode != 0:
        detail = done.stderr.decode(errors="replace").strip() or f"exit {done.returncode}"
        raise SandboxIdentityError(f"clearing the keyrings of uid {uid} failed: {detail}")


def pids_of_uid(uid: int) -> list[int]:
    """Host pids whose real uid is ``uid``."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status", encoding="ascii", errors="replace") as handle:
                for line in handle:
                    if line.startswith("Uid:"):
                        if int(line.split()[1]) == uid:
                            found.append(int(entry))
                        break
        except (OSError, ValueError):
            continue
    return found


def kill_uid_processes(uid: int, timeout_s: float = 10.0) -> int:
    """SIGKILL every process running as ``uid`` until none is left; returns how many."""

    def live() -> list[int]:
        return [p for p in pids_of_uid(uid) if not _is_zombie(p)]

    try:
        return kill_until_gone(live, timeout_s, pause_s=0.01)
    except ProcessesSurvive as error:
        raise SandboxIdentityError(
            f"processes of uid {uid} survive SIGKILL: {error.pids[:10]}"
        ) from None


def _is_zombie(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as handle:
            return handle.read().rsplit(")", 1)[1].split()[0] in ("Z", "X")
    except (OSError, IndexError):
        return True


@dataclass
class UidLease:
    """One uid, exclusively ours while ``fd`` (its flock'd lock file) stays open."""

    uid: int
    gid: int
    _fd: int | None = field(default=None, repr=False)

    @property
    def held(self) -> bool:
        return self._fd is not None

    def scrub(self) -> None:
        """Kill leftover processes of the uid and clear its keyrings."""
        killed = kill_uid_processes(self.uid)
        if killed:
            log.warning("event=sandbox_uid_leftovers_killed uid=%d n=%d", self.uid, killed)
        clear_keyrings(self.uid, self.gid)

    def release(self) -> None:
        """Scrub the uid and drop the lock (the lock is dropped even if scrubbing fails)."""
        if self._fd is None:
            return
        try:
            self.scrub()
        finally:
            os.close(self._fd)
            self._fd = None

    def __enter__(self) -> UidLease:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()


@dataclass(frozen=True)
class UidPool:
    """The configured range of sandbox uids and the host-wide lock directory."""

    first: int = DEFAULT_UID_FIRST
    count: int = DEFAULT_UID_COUNT
    lock_dir: Path = DEFAULT_LOCK_DIR

    def __post_init__(self) -> None:
        if self.first <= 0 or self.count <= 0 or self.first + self.count > 2**31 - 1:
            raise ValueError(f"invalid sandbox uid range {self.first}+{self.count}")

    @property
    def uids(self) -> range:
        return range(self.first, self.first + self.count)

    def check(self) -> None:
        """Refuse a range that overlaps a real account or this process's own uid."""
        for uid in self.uids:
            if uid == os.getuid():
                raise SandboxIdentityError(f"sandbox uid range includes the worker's uid {uid}")
            try:
                user = pwd.getpwuid(uid)
            except KeyError:
                continue
            raise SandboxIdentityError(
                f"sandbox uid {uid} belongs to the account {user.pw_name!r}: pick a range "
                "(TRIFINGER_WORKER_SANDBOX_UID_FIRST/COUNT) no account uses"
            )
        self._ensure_lock_dir()

    def _ensure_lock_dir(self) -> None:
        try:
            self.lock_dir.mkdir(mode=0o700, parents=True, exist_ok=True)
        except OSError as error:
            raise SandboxIdentityError(
                f"cannot create the sandbox uid lock directory {self.lock_dir}: {error}"
            ) from None

    def _try_lock(self, uid: int) -> int | None:
        path = self.lock_dir / f"uid-{uid}.lock"
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        return fd

    def acquire(self) -> UidLease:
        """Lease the first free uid, scrubbed; raise if every uid is in use."""
        self._ensure_lock_dir()
        for uid in self.uids:
            fd = self._try_lock(uid)
            if fd is None:
                continue
            lease = UidLease(uid, uid, fd)
            try:
                lease.scrub()
            except BaseException:
                os.close(fd)
                raise
            return lease
        raise SandboxIdentityError(
            f"all {self.count} sandbox uids from {self.first} are leased by running jobs "
            f"(locks in {self.lock_dir}); raise TRIFINGER_WORKER_SANDBOX_UID_COUNT"
        )

    def free_uids(self) -> list[tuple[int, int]]:
        """``(uid, lock fd)`` for every uid nobody holds, locked now: for sweeping what
        dead workers left behind. The caller closes the descriptors."""
        self._ensure_lock_dir()
        held = []
        for uid in self.uids:
            fd = self._try_lock(uid)
            if fd is not None:
                held.append((uid, fd))
        return held
