"""Import the robot's third-party modules without their import-time noise.

Two of them write to the terminal the moment they are first imported:

- ``pybullet``'s C extension prints ``pybullet build time: <date>`` in its module init,
  from C, below Python's ``sys.stdout``/``sys.stderr`` (to file descriptor 2 in the
  3.2.7 wheel; builds that use ``printf`` write it to fd 1);
- ``gym`` 0.26 (imported by ``trifinger_simulation.trifinger_platform``, so by
  ``trifinger_rl_datasets`` too) ends ``gym/__init__.py`` with
  ``print(gym_notices.notices.notices.get(__version__), file=sys.stderr)``: "Gym has
  been unmaintained since 2022 ...".

:func:`install` puts a finder at the front of ``sys.meta_path`` that loads exactly those
two modules in a quiet way, whenever and by whomever they are first imported (the
worker, or a user's ``from trifinger_rl_datasets import PolicyBase``); a process that
never imports them pays nothing. Only the two messages are dropped:

- while pybullet's extension initialises, fds 1 and 2 go to a scratch file, which is
  then written back to them without the one banner line;
- while gym's ``__init__`` runs, ``gym_notices``' table of notices is empty.

Warnings, anything else a module prints and every import error are left alone: an
import that fails raises as it would have (after its output has been written back).
This module imports nothing heavy itself: the policy interface stays light.
"""

from __future__ import annotations

import contextlib
import importlib
import os
import re
import sys
import tempfile
from collections.abc import Callable, Iterator, Sequence
from importlib.abc import Loader, MetaPathFinder
from importlib.machinery import ModuleSpec
from types import ModuleType
from typing import Any

#: The C banner pybullet prints when it is first imported.
PYBULLET_BANNER = re.compile(rb"pybullet build time: [^\n]*\n?")


def install() -> None:
    """Load pybullet and gym quietly from now on in this process (idempotent).

    Call it before anything imports them; a module already imported stays as it is.
    """
    if not any(isinstance(finder, QuietFinder) for finder in sys.meta_path):
        sys.meta_path.insert(0, QuietFinder())


@contextlib.contextmanager
def pybullet_banner_dropped() -> Iterator[None]:
    """Capture fds 1 and 2 meanwhile; then write back all of it but pybullet's banner."""
    with contextlib.ExitStack() as stack:
        _flush_all()
        for fd in (1, 2):
            stack.enter_context(_fd_without_banner(fd))
        try:
            yield
        finally:
            _flush_all()  # C stdio buffers too (fd 1 is a file now: printf buffers it)


@contextlib.contextmanager
def gym_notice_hidden() -> Iterator[None]:
    """gym prints ``gym_notices.notices.notices.get(gym.__version__)``: an empty table
    while gym is imported, and it prints nothing."""
    try:
        notices: Any = importlib.import_module("gym_notices.notices")
        table = notices.notices
    except Exception:  # not installed or another layout: gym prints nothing either way
        yield
        return
    notices.notices = {}
    try:
        yield
    finally:
        notices.notices = table


#: top-level module -> what its loading runs inside
QUIETERS: dict[str, Callable[[], contextlib.AbstractContextManager[None]]] = {
    "pybullet": pybullet_banner_dropped,
    "gym": gym_notice_hidden,
}


class QuietFinder(MetaPathFinder):
    """Finds pybullet and gym with the finders behind it and wraps their loaders."""

    def find_spec(
        self,
        fullname: str,
        path: Sequence[str] | None,
        target: ModuleType | None = None,
    ) -> ModuleSpec | None:
        quieter = QUIETERS.get(fullname)
        if quieter is None:
            return None
        for finder in sys.meta_path:
            find = getattr(finder, "find_spec", None)
            if finder is self or isinstance(finder, QuietFinder) or find is None:
                continue
            spec: ModuleSpec | None = find(fullname, path, target)
            if spec is not None:
                break
        else:
            return None
        if spec.loader is not None and hasattr(spec.loader, "exec_module"):
            spec.loader = _QuietLoader(spec.loader, quieter)
        return spec


class _QuietLoader(Loader):
    """Runs the real loader's create_module and exec_module inside ``quieter``, then
    hands the module its real loader back (for importlib.resources, reload, ...)."""

    def __init__(
        self, loader: Any, quieter: Callable[[], contextlib.AbstractContextManager[None]]
    ) -> None:
        self.loader = loader
        self.quieter = quieter

    def create_module(self, spec: ModuleSpec) -> ModuleType | None:
        with self.quieter():
            module: ModuleType | None = self.loader.create_module(spec)
        return module

    def exec_module(self, module: ModuleType) -> None:
        try:
            with self.quieter():
                self.loader.exec_module(module)
        finally:
            if module.__spec__ is not None:
                module.__spec__.loader = self.loader
            module.__loader__ = self.loader


@contextlib.contextmanager
def _fd_without_banner(fd: int) -> Iterator[None]:
    """Send ``fd`` to a scratch file meanwhile; then write it back without the banner."""
    try:
        scratch = _scratch_fd()
    except OSError:  # no descriptors to spare: better a banner than no import
        yield
        return
    try:
        saved = os.dup(fd)
    except OSError:  # fd is closed: nothing to keep clean
        os.close(scratch)
        yield
        return
    os.dup2(scratch, fd)
    try:
        yield
    finally:
        os.dup2(saved, fd)
        os.close(saved)
        captured = _read_all(scratch)
        os.close(scratch)
        with contextlib.suppress(OSError):
            _write_all(fd, PYBULLET_BANNER.sub(b"", captured, count=1))


def _scratch_fd() -> int:
    if hasattr(os, "memfd_create"):
        with contextlib.suppress(OSError):
            return os.memfd_create("quiet-imports", os.MFD_CLOEXEC)
    handle, path = tempfile.mkstemp(prefix="quiet-imports-")
    os.unlink(path)
    return handle


def _flush_all() -> None:
    for stream in (sys.stdout, sys.stderr):
        if stream is not None:
            with contextlib.suppress(Exception):
                stream.flush()
    with contextlib.suppress(Exception):
        import ctypes

        ctypes.CDLL(None).fflush(None)  # every C stdio stream


def _read_all(fd: int) -> bytes:
    os.lseek(fd, 0, os.SEEK_SET)
    chunks = []
    while chunk := os.read(fd, 1 << 16):
        chunks.append(chunk)
    return b"".join(chunks)


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]
