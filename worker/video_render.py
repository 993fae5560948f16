"""The renderer process: one job's episode videos, rendered at idle priority, off the
fast clock's CPU, and paused while a realtime episode runs on the host.

``python -m trifinger_cluster.worker.video_render LOG OUT_DIR --gate FILE [--fps 10]``
prints one line per video written. The worker starts it for every ended job whose
videos were asked for (``video_spool.py``); it is a process of its own so that its
scheduling class (``SCHED_IDLE``: it runs only on a CPU nothing else wants), its
memory and a crash of the renderer stay apart from the worker.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

from .cpu_affinity import background_cpus
from .episode_video import DEFAULT_FPS, render_episode_videos
from .realtime_gate import RenderGate


def become_idle(cpus: set[int]) -> None:
    """Idle scheduling class (below any nice level), on ``cpus`` only."""
    os.sched_setaffinity(0, cpus)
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
    args = parser.parse_args(argv)
    become_idle(background_cpus())
    with RenderGate(args.gate) as gate:
        for path in render_episode_videos(
            args.log, args.out_dir, args.fps, before_frame=gate.before_frame
        ):
            print(path.name, flush=True)
    print(f"waited_s={gate.waited_s:.1f}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
