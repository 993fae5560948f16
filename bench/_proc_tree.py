"""The processes below a policy process (shared by the benchmarks; not a benchmark).

A sandboxed policy process is bwrap; the policy's Python runs below it. What the
benchmarks say about "the policy process" (its peak RSS, its CPU time, which is not
"other processes'" CPU) must cover those descendants too.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol


class Tracker(Protocol):
    def track(self, pid: int) -> None: ...


def descendants(pid: int) -> list[int]:
    """Every live process below ``pid`` (from ``/proc/PID/task/TID/children``)."""
    found: list[int] = []
    todo = [pid]
    while todo:
        parent = todo.pop()
        try:
            tasks = [p.name for p in Path(f"/proc/{parent}/task").iterdir()]
        except OSError:
            continue
        for tid in tasks:
            try:
                children = Path(f"/proc/{parent}/task/{tid}/children").read_text().split()
            except OSError:
                continue
            for child in map(int, children):
                found.append(child)
                todo.append(child)
    return found


def track_descendants(load: Tracker, pid: int) -> None:
    """Count the CPU time of the processes below ``pid`` as the benchmark's own."""
    for child in descendants(pid):
        try:
            load.track(child)
        except OSError:  # gone meanwhile
            continue


def peak_lines(pid: int) -> list[str]:
    """``  policy process child PID (COMM) peak RSS (VmHWM): X MiB`` per descendant;
    call before the policy process exits."""
    lines = []
    for child in descendants(pid):
        try:
            comm = Path(f"/proc/{child}/comm").read_text().strip()
            status = Path(f"/proc/{child}/status").read_text().splitlines()
        except OSError:
            continue
        for line in status:
            if line.startswith("VmHWM:"):
                mib = int(line.split()[1]) / 1024
                lines.append(
                    f"  policy process child {child} ({comm}) peak RSS (VmHWM): {mib:.1f} MiB"
                )
    return lines
