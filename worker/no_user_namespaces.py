"""A seccomp filter that refuses new user namespaces to everything in a sandbox.

Why: as root the sandbox makes no user namespace of its own (see ``sandbox.py``: it would
map the inside uid onto host root), so the policy, running as an unprivileged host uid,
could make one where the kernel allows unprivileged user namespaces. Inside it the
policy holds every capability of that namespace and can mount file systems: the first
step of most kernel privilege escalations. bubblewrap's own ``--disable-userns`` needs a
user namespace of the sandbox's; this filter needs none.

What: loaded between fork and exec of bubblewrap (``preexec_fn``) and inherited by
everything that follows (bwrap, ``setpriv``, the policy and all it starts; a seccomp
filter cannot be removed):

- ``unshare`` and ``clone`` with ``CLONE_NEWUSER`` fail with ``EPERM``;
- ``clone3``, whose flags lie in memory a filter cannot read, fails with ``ENOSYS``, so
  that the C library falls back to ``clone`` (as container runtimes' default filters do);
- on x86_64, the x32 system call numbers (the same calls under other numbers) fail with
  ``ENOSYS``: no 64-bit program uses them, and they would bypass the rules above;
- everything else is allowed: the sandbox's namespaces, mounts and limits do the rest.

The filter is a classic BPF program of ten instructions, built once per worker process;
loading it is one ``prctl`` (plain system calls, as the rest of the ``preexec_fn``).
"""

from __future__ import annotations

import ctypes
import errno
import os
import struct
from dataclasses import dataclass

#: ``linux/audit.h``: the architecture a system call came from
_AUDIT_ARCH = {"x86_64": 0xC000003E, "aarch64": 0xC00000B7}
#: (unshare, clone, clone3) per architecture (``asm/unistd.h``)
_SYSCALLS = {"x86_64": (272, 56, 435), "aarch64": (97, 220, 435)}
#: x86_64's x32 ABI marks its system call numbers with this bit
_X32_SYSCALL_BIT = 0x40000000
CLONE_NEWUSER = 0x10000000

# classic BPF (``linux/filter.h``, ``linux/bpf_common.h``) and seccomp (``linux/seccomp.h``)
_BPF_LD_W_ABS = 0x20  # BPF_LD | BPF_W | BPF_ABS
_BPF_JEQ_K = 0x15  # BPF_JMP | BPF_JEQ | BPF_K
_BPF_JGE_K = 0x35  # BPF_JMP | BPF_JGE | BPF_K
_BPF_JSET_K = 0x45  # BPF_JMP | BPF_JSET | BPF_K
_BPF_RET_K = 0x06  # BPF_RET | BPF_K
_SECCOMP_RET_ALLOW = 0x7FFF0000
_SECCOMP_RET_ERRNO = 0x00050000
#: ``struct seccomp_data``: int nr; u32 arch; u64 instruction_pointer; u64 args[6]
_NR_OFFSET, _ARCH_OFFSET, _ARG0_LOW_OFFSET = 0, 4, 16
_PR_SET_SECCOMP = 22
_SECCOMP_MODE_FILTER = 2


class SockFilter(ctypes.Structure):
    _fields_ = [
        ("code", ctypes.c_ushort),
        ("jt", ctypes.c_ubyte),
        ("jf", ctypes.c_ubyte),
        ("k", ctypes.c_uint32),
    ]


class SockFprog(ctypes.Structure):
    _fields_ = [("len", ctypes.c_ushort), ("filter", ctypes.POINTER(SockFilter))]


class FilterUnavailable(RuntimeError):
    """This machine's architecture has no filter here: the sandbox cannot refuse user
    namespaces by itself (the host's ``user.max_user_namespaces=0`` still can)."""


def program(machine: str) -> list[tuple[int, int, int, int]]:
    """The filter's instructions ``(code, jt, jf, k)`` for ``machine`` (``uname -m``)."""
    if machine not in _AUDIT_ARCH:
        raise FilterUnavailable(f"no user-namespace filter for {machine}")
    unshare, clone, clone3 = _SYSCALLS[machine]
    eperm = _SECCOMP_RET_ERRNO | errno.EPERM
    enosys = _SECCOMP_RET_ERRNO | errno.ENOSYS
    # jumps count the instructions skipped: 0 is the next one
    return [
        (_BPF_LD_W_ABS, 0, 0, _ARCH_OFFSET),
        (_BPF_JEQ_K, 1, 0, _AUDIT_ARCH[machine]),  # another ABI (e.g. i386): refused
        (_BPF_RET_K, 0, 0, enosys),
        (_BPF_LD_W_ABS, 0, 0, _NR_OFFSET),
        (_BPF_JGE_K, 6, 0, _X32_SYSCALL_BIT),  # -> ENOSYS
        (_BPF_JEQ_K, 5, 0, clone3),  # -> ENOSYS
        (_BPF_JEQ_K, 1, 0, unshare),  # -> the flags
        (_BPF_JEQ_K, 0, 2, clone),  # else -> ALLOW
        (_BPF_LD_W_ABS, 0, 0, _ARG0_LOW_OFFSET),
        (_BPF_JSET_K, 2, 0, CLONE_NEWUSER),  # -> EPERM
        (_BPF_RET_K, 0, 0, _SECCOMP_RET_ALLOW),
        (_BPF_RET_K, 0, 0, enosys),
        (_BPF_RET_K, 0, 0, eperm),
    ]


@dataclass
class UserNamespaceFilter:
    """The compiled filter; :meth:`load` installs it in the calling process."""

    _instructions: ctypes.Array[SockFilter]
    _program: SockFprog

    @classmethod
    def build(cls, machine: str | None = None) -> UserNamespaceFilter:
        steps = program(machine or os.uname().machine)
        instructions = (SockFilter * len(steps))(*(SockFilter(*step) for step in steps))
        return cls(instructions, SockFprog(len(steps), instructions))

    def load(self) -> None:
        """Install the filter for this process and all it starts (no way back)."""
        libc = ctypes.CDLL(None, use_errno=True)
        result = libc.prctl(
            _PR_SET_SECCOMP, _SECCOMP_MODE_FILTER, ctypes.byref(self._program), 0, 0
        )
        if result != 0:
            code = ctypes.get_errno()
            raise OSError(code, f"loading the seccomp filter: {os.strerror(code)}")

    def as_bytes(self) -> bytes:
        """The program as the kernel reads it (for a test, or ``bwrap --seccomp``)."""
        return b"".join(struct.pack("=HBBI", s.code, s.jt, s.jf, s.k) for s in self._instructions)
