"""Keeps background rendering off the robot while a realtime episode runs on the host.

A realtime job holds the gate's lock *shared* for its episodes (several robots of one
host may run at once); a renderer takes it *exclusive* for one frame at a time and
gives it back between frames. So no frame is rendered while any realtime episode of
the host runs, and a starting episode waits for at most the frame being rendered (a
fraction of a second, before its reset) -- never for a whole video. It is a lock file
(``flock``), so it holds across the worker processes of one host and is released by the
kernel when a process dies: a crashed job cannot block rendering for good.

The fast clock takes no part: there nothing is timed against the wall clock.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
import time
from collections.abc import Callable, Iterator
from pathlib import Path

#: the renderer's wait before it asks again while an episode holds the gate
RETRY_S = 0.5
#: after each frame the renderer lets a waiting episode in before it asks again
_HAND_OVER_S = 0.01


def _open(path: Path) -> int:
    path.parent.mkdir(parents=True, exist_ok=True)
    # every worker of the host may use it, whoever created it
    fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
    with contextlib.suppress(OSError):
        os.fchmod(fd, 0o666)
    return fd


@contextlib.contextmanager
def realtime_episodes(path: Path | None) -> Iterator[None]:
    """Held around a realtime job's episodes (no-op for None)."""
    if path is None:
        yield
        return
    fd = _open(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_SH)
        yield
    finally:
        os.close(fd)  # closing releases the lock


def realtime_running(path: Path) -> bool:
    """Whether a realtime episode holds the gate now (for tests and the renderer's log)."""
    fd = _open(path)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        return True
    finally:
        os.close(fd)
    return False


class RenderGate:
    """The renderer's side: :meth:`before_frame` returns once no realtime episode runs,
    holding the gate until the next call (or :meth:`close`)."""

    def __init__(self, path: Path, on_wait: Callable[[], None] | None = None) -> None:
        self.path = path
        #: called when a frame starts waiting for realtime episodes to end
        self.on_wait = on_wait
        self._fd = _open(path)
        self._held = False
        #: seconds spent waiting for realtime episodes, in all
        self.waited_s = 0.0

    def before_frame(self) -> None:
        if self._held:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            self._held = False
            time.sleep(_HAND_OVER_S)
        started = time.monotonic()
        waiting = False
        while True:
            try:
                fcntl.flock(self._fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
                break
            except BlockingIOError:
                if not waiting and self.on_wait is not None:
                    self.on_wait()
                waiting = True
                time.sleep(RETRY_S)
        self._held = True
        self.waited_s += time.monotonic() - started

    def close(self) -> None:
        os.close(self._fd)
        self._held = False

    def __enter__(self) -> RenderGate:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
