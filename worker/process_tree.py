"""Who is still running inside a sandbox: read from ``/proc``, not guessed.

bubblewrap runs the command under an init process of its own (pid 1 of the sandbox's PID
namespace): ``bwrap -> init -> command``. A process the command left behind (a daemon
that ``setup.py`` started) is re-parented to that init. The build uses this to tell
"pip is still working" from "pip only waits for a process the user left running".
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class _Proc:
    ppid: int
    state: str
    start_ticks: int


def _processes() -> dict[int, _Proc]:
    found: dict[int, _Proc] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", "rb") as handle:
                text = handle.read().decode(errors="replace")
        except OSError:
            continue
        # the command name may hold spaces and parentheses: fields start after the last ')'
        fields = text[text.rindex(")") + 2 :].split()
        found[int(entry)] = _Proc(int(fields[1]), fields[0], int(fields[19]))
    return found


def _live_children(procs: dict[int, _Proc], pid: int) -> list[int]:
    return [p for p, proc in procs.items() if proc.ppid == pid and proc.state != "Z"]


def left_behind(bwrap_pid: int) -> list[int]:
    """Processes left running beside the sandbox's command while the command itself has
    nothing of its own running any more; empty when the command is still at work."""
    procs = _processes()
    inits = _live_children(procs, bwrap_pid)
    if len(inits) != 1:
        return []
    below_init = _live_children(procs, inits[0])
    if len(below_init) < 2:
        return []
    # the command is the first process init started; the others came to init as orphans
    command = min(below_init, key=lambda p: (procs[p].start_ticks, p))
    if _live_children(procs, command):
        return []
    return [p for p in below_init if p != command]


class ProcessesSurvive(RuntimeError):
    def __init__(self, pids: list[int]) -> None:
        super().__init__(f"{pids[:10]} survive SIGKILL")
        self.pids = pids


def kill_until_gone(find: Callable[[], list[int]], timeout_s: float, pause_s: float) -> int:
    """SIGKILL whatever ``find`` lists until it lists nothing; returns how many signals
    were sent. A process can fork between the listing and the kill, hence the loop.
    Raises :class:`ProcessesSurvive` past ``timeout_s``."""
    killed = 0
    deadline = time.monotonic() + timeout_s
    while True:
        pids = find()
        if not pids:
            return killed
        if time.monotonic() > deadline:
            raise ProcessesSurvive(pids)
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
                killed += 1
        time.sleep(pause_s)


def descendants(pid: int) -> list[int]:
    """``pid`` and every process below it (``/proc/PID/task/TID/children``)."""
    found, todo = [], [pid]
    while todo:
        current = todo.pop()
        found.append(current)
        for children in Path(f"/proc/{current}/task").glob("*/children"):
            with contextlib.suppress(OSError, ValueError):
                todo.extend(int(child) for child in children.read_text().split())
    return found


def thread_children(tid: int) -> list[int]:
    """The processes that thread ``tid`` of this process started and that still run."""
    with contextlib.suppress(OSError, ValueError):
        text = Path(f"/proc/self/task/{tid}/children").read_text()
        return [int(child) for child in text.split()]
    return []


def to_foreground(pid: int) -> None:
    """Normal priority for ``pid`` and all below it: a background build (or a job's
    preparation) the robot now waits for. Best effort: a process that just ended or a
    kernel that refuses is no error."""
    for process in descendants(pid):
        with contextlib.suppress(OSError):
            os.sched_setscheduler(process, os.SCHED_OTHER, os.sched_param(0))
            os.setpriority(os.PRIO_PROCESS, process, 0)
