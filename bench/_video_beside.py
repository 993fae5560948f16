"""The renderer beside a realtime episode (bench/video_beside_realtime.py): the product's
renderer process, a per-frame record of when it rendered, and its log to render.

The renderer is ``trifinger_cluster.worker.video_render.main`` in a process of its own,
run as the worker runs it (``SCHED_IDLE``, nice 19, on ``cpu_affinity.background_cpus()``,
the host's gate taken before every frame), in a loop over the same log so that it never
runs out of work. This module is that process's entry point too::

    python bench/_video_beside.py --render LOG OUT_DIR --gate FILE --frames FILE [--normal]

It adds one thing to the product's process: ``ArenaScene.render`` (one call per frame)
writes its start and end time (``time.perf_counter``: CLOCK_MONOTONIC, the same clock in
every process) into a memory-mapped file, two float64 stores per frame, so the parent
counts exactly the frames drawn inside any window of time. ``--normal`` makes the
renderer's own placement calls (``os.sched_setscheduler``, ``os.nice``,
``os.sched_setaffinity``) do nothing in that process, so it renders at the benchmark's
normal priority on every CPU: the worst case, not the product.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

#: frames the record holds: hours of rendering at a few frames per second
_CAPACITY = 200_000


class FrameRecord:
    """Row 0: the number of frames begun; row ``k``: frame ``k``'s (start, end) in
    perf_counter seconds, end 0.0 while it is being drawn."""

    def __init__(self, path: Path, create: bool) -> None:
        if create:
            path.write_bytes(bytes(8 * 2 * (_CAPACITY + 1)))
        self.path = path
        self._rows = np.memmap(path, dtype=np.float64, mode="r+").reshape(-1, 2)

    def begin(self) -> int:
        index = int(self._rows[0, 0]) + 1
        if index <= _CAPACITY:
            self._rows[index] = (time.perf_counter(), 0.0)
            self._rows[0, 0] = index
        return index

    def end(self, index: int) -> None:
        if index <= _CAPACITY:
            self._rows[index, 1] = time.perf_counter()

    def count(self) -> int:
        return int(self._rows[0, 0])

    def frames(self) -> np.ndarray:
        """(start, end) of every frame begun so far; end inf for one still drawn."""
        rows = np.array(self._rows[1 : self.count() + 1])
        rows[rows[:, 1] == 0.0, 1] = np.inf
        return rows

    def drawn_within(self, t0: float, t1: float) -> int:
        """Frames whose drawing overlapped [t0, t1] at all."""
        rows = self.frames()
        return int(np.sum((rows[:, 0] < t1) & (rows[:, 1] > t0)))

    def being_drawn_at(self, t: float) -> bool:
        rows = self.frames()
        return bool(np.any((rows[:, 0] <= t) & (rows[:, 1] > t)))

    def draw_times_s(self, windows: list[tuple[float, float]]) -> np.ndarray:
        """Wall time of each finished frame drawn outside every window in ``windows``."""
        rows = self.frames()
        rows = rows[np.isfinite(rows[:, 1])]
        outside = np.ones(len(rows), dtype=bool)
        for t0, t1 in windows:
            outside &= ~((rows[:, 0] < t1) & (rows[:, 1] > t0))
        return np.asarray(rows[outside, 1] - rows[outside, 0])


class Renderer:
    """One renderer process (this module's ``--render``), paused and resumed by signals
    (SIGSTOP / SIGCONT) so that it runs only in the episodes it is meant for."""

    def __init__(
        self, name: str, log: Path, work: Path, gate: Path, fps: float, normal: bool
    ) -> None:
        self.name = name
        self.gate = gate
        self.frames = FrameRecord(work / f"{name}-frames.bin", create=True)
        self.stderr_path = work / f"{name}-stderr.txt"
        command = [
            sys.executable, __file__, "--render", str(log), str(work / f"{name}-videos"),
            "--gate", str(gate), "--frames", str(self.frames.path), "--fps", str(fps),
        ]  # fmt: skip
        if normal:
            command.append("--normal")
        with self.stderr_path.open("w") as stderr:
            self.process = subprocess.Popen(
                command, stdout=subprocess.DEVNULL, stderr=stderr, start_new_session=True
            )
        self.pid = self.process.pid
        self.paused = False

    def wait_for_frames(self, n: int, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        while self.frames.count() < n:
            if self.process.poll() is not None:
                raise SystemExit(
                    f"renderer {self.name} exited ({self.process.returncode}): "
                    f"{self.stderr_path.read_text()[-2000:]}"
                )
            if time.monotonic() > deadline:
                raise SystemExit(f"renderer {self.name}: no frame {n} in {timeout_s:.0f} s")
            time.sleep(0.05)

    def pause(self) -> None:
        if not self.paused:
            os.kill(self.pid, signal.SIGSTOP)
            self.paused = True

    def resume(self) -> None:
        if self.paused:
            os.kill(self.pid, signal.SIGCONT)
            self.paused = False

    def cpu_s(self) -> float:
        """utime + stime of all its threads (/proc/PID/stat), in seconds."""
        return _common.process_cpu_s(self.pid)

    def scheduling(self) -> str:
        policy = os.sched_getscheduler(self.pid)
        names = {os.SCHED_IDLE: "SCHED_IDLE", os.SCHED_OTHER: "SCHED_OTHER"}
        nice = os.getpriority(os.PRIO_PROCESS, self.pid)
        cpus = ",".join(str(c) for c in sorted(os.sched_getaffinity(self.pid)))
        return f"{names.get(policy, str(policy))}, nice {nice}, CPUs {cpus}"

    def peak_rss_mib(self) -> float:
        return _common.proc_peak_rss_mib(self.pid)

    def close(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGCONT)
            self.process.terminate()
        try:
            self.process.wait(10)
        except subprocess.TimeoutExpired:
            self.process.kill()
            self.process.wait()


def write_push_log(work: Path, episodes: int, steps: int) -> Path:
    """A real Push job's log (scripted policy, simulator, fast clock), written by
    bench/episode_video.py in a child process, as that benchmark gets its own."""
    job_dir = work / "job"
    subprocess.run(
        [sys.executable, str(Path(__file__).resolve().parent / "episode_video.py"),
         "--write-log", str(job_dir), "--episodes", str(episodes), "--steps", str(steps)],
        check=True,
    )  # fmt: skip
    return job_dir / "episodes.hdf5"


def _render_forever(args: argparse.Namespace) -> None:
    from trifinger_cluster.worker import episode_video, video_render

    frames = FrameRecord(args.frames, create=False)
    draw = episode_video.ArenaScene.render

    def recorded(scene: episode_video.ArenaScene) -> list[np.ndarray]:
        index = frames.begin()
        try:
            images: list[np.ndarray] = draw(scene)
            return images
        finally:
            frames.end(index)

    episode_video.ArenaScene.render = recorded
    if args.normal:
        # the renderer's own placement (scheduling class, nice, CPUs) does nothing here
        def unplaced(*args: object) -> None:
            return None

        os.sched_setscheduler = unplaced
        os.nice = unplaced  # type: ignore[assignment]
        os.sched_setaffinity = unplaced
    passes = 0
    while True:  # until the benchmark ends it
        out = args.out_dir / f"pass-{passes % 2}"
        shutil.rmtree(out, ignore_errors=True)
        argv = [str(args.log), str(out), "--gate", str(args.gate), "--fps", str(args.fps)]
        video_render.main(argv)
        passes += 1


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--render", type=Path, dest="log", required=True)
    parser.add_argument("out_dir", type=Path)
    parser.add_argument("--gate", type=Path, required=True)
    parser.add_argument("--frames", type=Path, required=True)
    parser.add_argument("--fps", type=float, default=10.0)
    parser.add_argument("--normal", action="store_true")
    _render_forever(parser.parse_args())


if __name__ == "__main__":
    main()
