"""The renderer process: one job's episode videos, rendered at idle priority, off the
fast clock's CPU, and paused while a realtime episode runs on the host.

``python -m trifinger_cluster.worker.video_render LOG OUT_DIR --gate FILE [--fps 10]
[--priority idle|normal]`` prints one line per video written (and on stderr, when a
frame waits for realtime episodes). The worker starts it for every ended job whose
videos were asked for (``video_spool.py``); it is a process of its own so that its
scheduling class (``SCHED_IDLE``: it runs only on a CPU nothing else wants), its
memory and a crash of the renderer stay apart from the worker.
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from .cpu_affinity import background_cpus
from .episode_video import DEFAULT_FPS, render_episode_videos
from .realtime_gate import RenderGate

#: "normal": at the worker's priority (tests on a shared machine, where an idle process
#: may wait for minutes)
PRIORITIES = ("idle", "normal")


_PR_SET_PDEATHSIG = 1  # linux/prctl.h


def die_with(parent: int) -> None:
    """Killed when ``parent`` (the worker) dies, even by SIGKILL: a restarted worker
    renders the job again, and two renderers must never write the same videos."""
    with contextlib.suppress(OSError, AttributeError):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent:  # it died before the signal was armed
        sys.exit(f"the worker (pid {parent}) is gone")


def place(cpus: set[int], priority: str) -> None:
    """On ``cpus`` only; for "idle", in the idle scheduling class (below any nice
    level: it waits while the PC has anything else to do)."""
    os.sched_setaffinity(0, cpus)
    if priority != "idle":
        return
    with contextlib.suppress(OSError):  # a kernel without SCHED_IDLE: the lowest nice
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    with contextlib.suppress(OSError):
        os.nice(19)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("log", type=Path, help="the job's episodes.hdf5")
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--gate", type=Path, required=True, help="the host's realtime gate")
    parser.add_argument("--fps", type=float, default=DEFAULT_FPS)
    parser.add_argument("--priority", choices=PRIORITIES, default="idle")
    parser.add_argument("--parent", type=int, default=None, help="die with this process")
    args = parser.parse_args(argv)
    if args.parent is not None:
        die_with(args.parent)
    place(background_cpus(), args.priority)

    def waiting() -> None:
        print("event=render_waits_for_realtime", file=sys.stderr, flush=True)

    with RenderGate(args.gate, on_wait=waiting) as gate:
        for path in render_episode_videos(
            args.log, args.out_dir, args.fps, before_frame=gate.before_frame
        ):
            print(path.name, flush=True)
    print(f"waited_s={gate.waited_s:.1f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
