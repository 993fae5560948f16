"""Episode videos beside a realtime episode: the renderer must not change its on-time figure.

Full realtime Push episodes (bench/realtime_episode.py's product: PacedRobot(SimRobot(1)),
the loop SCHED_FIFO, its policy busy-waiting ``--busy-ms`` per step under SCHED_FIFO one
below), in turn, episode by episode, in one run, under these conditions:

* A: alone, no renderer running;
* B: the product: the renderer process (``worker/video_render.py``: SCHED_IDLE, nice 19,
  off the fast clock's CPU, the host's gate taken before every frame) rendering a real
  Push job's log, the reset and episode holding the gate as the worker's JobRunner does
  (``realtime_episodes(gate)``);
* C: the same renderer, but the episode does not take the gate (idle priority alone);
* D: a renderer at normal priority on every CPU, without the gate: the worst case.

A renderer that is not in the current condition is stopped (SIGSTOP), so A runs alone
and each condition has exactly its own renderer. Before every episode ``--gap-s``
seconds pass with that condition's renderer free to render (the pause between two jobs).

Per condition: steps on time (late_ticks == 0), late steps, loop-added latency and the
policy's own compute p50/p99 (as realtime_episode.py defines them), and for the
renderers the frames drawn during the reset + episode, counted exactly from a record
each frame writes (its start and end, see _video_beside.py), beside the renderer's CPU
time over the same window from /proc/PID/stat (all its threads), and the frames drawn in
the gap before. For B also the time the episode's start waited to enter the gate, and
whether a frame was being drawn when it asked. Then peak RSS, the other processes' CPU
meanwhile and the command. The gate file is a private one under a temporary directory.

    python bench/video_beside_realtime.py [--rounds 2] [--steps 750] [--busy-ms 5]
        [--gap-s 2] [--conditions ABCD] [--log PATH] [--log-episodes 1] [--log-steps 750]
        [--details]
"""

from __future__ import annotations

import argparse
import resource
import shutil
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
from _realtime_timing import Steal, StepTimes, describe
from _video_beside import Renderer, write_push_log
from realtime_episode import PRODUCT, Episodes, merged

from trifinger_cluster.policy_interface.tasks import get_task
from trifinger_cluster.worker.realtime_gate import realtime_episodes

CONDITIONS = {
    "A": "alone (no renderer)",
    "B": "renderer, episode holds the gate (product)",
    "C": "renderer SCHED_IDLE, no gate",
    "D": "renderer normal priority, no gate",
}
#: the renderer process each condition runs beside
RENDERER_OF = {"B": "idle", "C": "idle", "D": "normal"}
#: the realtime goal of bench/realtime_episode.py for Push at 5 ms
PUSH_ON_TIME_GOAL = 0.999


@dataclass
class Measured:
    """One episode of one condition."""

    times: StepTimes
    #: perf_counter window of the reset + episode (after the gate was entered)
    window: tuple[float, float]
    #: the other processes' CPU over the window, in cores
    others_cores: float
    frames_during: int = 0
    renderer_cpu_s: float = 0.0
    frames_in_gap: int = 0
    gate_wait_s: float | None = None
    frame_under_way: bool | None = None


class Bench:
    """The policy process, the simulator and the renderers of the whole run; :meth:`run`
    runs one episode of a condition, after its gap."""

    def __init__(self, args: argparse.Namespace, work: Path, log: Path) -> None:
        task = get_task("push")
        self.steps = task.episode_length if args.steps is None else args.steps
        self.gap_s = args.gap_s
        self.gate = work / "realtime.lock"
        self.episodes = Episodes(task, self.steps, args.busy_ms / 1000, {PRODUCT.anticipate})
        self.renderers: dict[str, Renderer] = {}
        if "B" in args.conditions or "C" in args.conditions:
            self.renderers["idle"] = Renderer("idle", log, work, self.gate, args.fps, False)
        if "D" in args.conditions:
            # its own gate file, which no episode takes
            other_gate = work / "unheld.lock"
            self.renderers["normal"] = Renderer("normal", log, work, other_gate, args.fps, True)
        for renderer in self.renderers.values():
            renderer.wait_for_frames(2, timeout_s=120)
            renderer.pause()

    def pids(self) -> list[int]:
        return self.episodes.pids() + [r.pid for r in self.renderers.values()]

    def _renderer_of(self, condition: str) -> Renderer | None:
        name = RENDERER_OF.get(condition)
        return None if name is None else self.renderers[name]

    def run(self, condition: str) -> Measured:
        renderer = self._renderer_of(condition)
        for other in self.renderers.values():
            if other is not renderer:
                other.pause()
        if renderer is not None:
            renderer.resume()
        gap_start = time.perf_counter()
        time.sleep(self.gap_s)
        asked = time.perf_counter()
        if condition == "B":
            with realtime_episodes(self.gate):
                measured = self._episode(renderer)
            measured.gate_wait_s = measured.window[0] - asked
            assert renderer is not None
            measured.frame_under_way = renderer.frames.being_drawn_at(asked)
        else:
            measured = self._episode(renderer)
        if renderer is not None:
            measured.frames_in_gap = renderer.frames.drawn_within(gap_start, asked)
            measured.frames_during = renderer.frames.drawn_within(*measured.window)
        return measured

    def _ours_cpu_s(self) -> float:
        """CPU seconds of this process, its policy process and the renderers."""
        own = resource.getrusage(resource.RUSAGE_SELF)
        return own.ru_utime + own.ru_stime + sum(_common.process_cpu_s(p) for p in self.pids())

    def _episode(self, renderer: Renderer | None) -> Measured:
        cpu0 = renderer.cpu_s() if renderer is not None else 0.0
        busy0, ours0 = _common._machine_cpu_s()[0], self._ours_cpu_s()
        start = time.perf_counter()
        times, _overruns, _ticks, _wall = self.episodes.run(PRODUCT)
        end = time.perf_counter()
        busy1, ours1 = _common._machine_cpu_s()[0], self._ours_cpu_s()
        cpu1 = renderer.cpu_s() if renderer is not None else 0.0
        others = max(0.0, (busy1 - busy0) - (ours1 - ours0)) / (end - start)
        return Measured(times, (start, end), others, renderer_cpu_s=cpu1 - cpu0)

    def close(self) -> None:
        for renderer in self.renderers.values():
            renderer.close()
        self.episodes.close()


def _late_steps(times: StepTimes) -> int:
    return sum(n for late, n in times.late_hist.items() if late != 0)


def _pct(values: np.ndarray, q: float) -> float:
    return float(np.percentile(values, q))


def report(results: dict[str, list[Measured]], bench: Bench) -> list[str]:
    lines = [
        f"{'condition':<45} {'on time':>8} {'late':>5} {'added p50/p99 ms':>17} "
        f"{'compute p50/p99 ms':>19} {'frames in ep.':>13} {'renderer CPU-s':>14} "
        f"{'frames in gaps':>14} {'others, cores':>13}"
    ]
    for condition, runs in results.items():
        times = merged([m.times for m in runs])
        steps = len(times.added_ms)
        has_renderer = condition != "A"
        lines.append(
            f"{condition} {CONDITIONS[condition]:<43} {times.on_time * 100:7.2f}% "
            f"{_late_steps(times):>5} "
            f"{_pct(times.added_ms, 50):8.3f}/{_pct(times.added_ms, 99):<8.3f} "
            f"{_pct(times.compute_ms, 50):9.3f}/{_pct(times.compute_ms, 99):<9.3f} "
            + (
                f"{sum(m.frames_during for m in runs):>13} "
                f"{sum(m.renderer_cpu_s for m in runs):>14.2f} "
                f"{sum(m.frames_in_gap for m in runs):>14}"
                if has_renderer
                else f"{'-':>13} {'-':>14} {'-':>14}"
            )
            + f" {max(m.others_cores for m in runs):>13.2f}"
            + f"   {len(runs)} x {steps // len(runs)} steps, on time "
            + ", ".join(f"{m.times.on_time * 100:.2f}" for m in runs)
        )
    if "B" in results:
        waits = np.array([m.gate_wait_s for m in results["B"]], dtype=float) * 1000
        under_way = sum(bool(m.frame_under_way) for m in results["B"])
        lines.append(
            f"B: an episode's start waited for the gate p50 {_pct(waits, 50):.0f} ms, max "
            f"{waits.max():.0f} ms; a frame was being drawn when it asked in {under_way} of "
            f"{len(waits)} starts"
        )
    for name, renderer in bench.renderers.items():
        windows = [m.window for runs in results.values() for m in runs]
        draws = renderer.frames.draw_times_s(windows) * 1000
        total = renderer.frames.count()
        if len(draws):
            lines.append(
                f"renderer {name} ({renderer.scheduling()}): {total} frames drawn in all; "
                f"one frame's drawing outside the episodes takes p50 {_pct(draws, 50):.0f} "
                f"ms, p99 {_pct(draws, 99):.0f} ms, max {draws.max():.0f} ms of wall time "
                f"(the longest a starting episode can wait for the gate, plus encoding)"
            )
        else:
            lines.append(f"renderer {name}: {total} frames drawn in all")
    lines.append(
        "frames in ep.: frames whose drawing overlapped the reset + episode (exact, from "
        "the frame record); renderer CPU-s: its /proc/PID/stat utime+stime over that window; "
        "others, cores: the other processes' CPU over the reset + episode (the most of the "
        "condition's episodes; /proc/stat busy time minus this benchmark's processes')"
    )
    return lines


def verdict(results: dict[str, list[Measured]]) -> list[str]:
    if "A" not in results or "B" not in results:
        return []
    alone = merged([m.times for m in results["A"]])
    lines = []
    for condition in [c for c in results if c != "A"]:
        times = merged([m.times for m in results[condition]])
        lines.append(
            f"{condition} - A: on time {(times.on_time - alone.on_time) * 100:+.2f} pp, late "
            f"steps {_late_steps(times) - _late_steps(alone):+d}, loop-added p99 "
            f"{_pct(times.added_ms, 99) - _pct(alone.added_ms, 99):+.3f} ms"
        )
    gated = merged([m.times for m in results["B"]])
    frames = sum(m.frames_during for m in results["B"])
    cpu_s = sum(m.renderer_cpu_s for m in results["B"])
    lines.append(
        f"target: the renderer draws nothing during B's episodes, so it cannot change their "
        f"on-time figure: {frames} frames, {cpu_s:.2f} CPU-s: {'MET' if frames == 0 else 'NOT MET'}"
    )
    lines.append(
        f"realtime goal (Push, {PUSH_ON_TIME_GOAL * 100:g} % on time): A "
        f"{'met' if alone.on_time >= PUSH_ON_TIME_GOAL else 'not met'}, B "
        f"{'met' if gated.on_time >= PUSH_ON_TIME_GOAL else 'not met'}; a late step of B "
        f"while the renderer drew nothing is the machine's (see the load), as A's are"
    )
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=2, help="episodes per condition, in turn")
    parser.add_argument("--steps", type=int, default=None, help="per episode; default 750")
    parser.add_argument("--busy-ms", type=float, default=5.0, help="policy compute per step")
    parser.add_argument("--gap-s", type=float, default=2.0, help="pause before each episode")
    parser.add_argument("--conditions", default="ABCD", help="any of A, B, C, D, in this order")
    parser.add_argument("--fps", type=float, default=10.0, help="of the rendered videos")
    parser.add_argument("--log", type=Path, default=None, help="render this log instead")
    parser.add_argument("--log-episodes", type=int, default=1)
    parser.add_argument("--log-steps", type=int, default=750)
    parser.add_argument(
        "--details", action="store_true", help="realtime_episode.py's full figures per condition"
    )
    args = parser.parse_args()
    conditions = [c for c in "ABCD" if c in args.conditions.upper()]
    args.conditions = "".join(conditions)

    work = Path(tempfile.mkdtemp(prefix="trifinger-bench-video-rt-"))
    try:
        log = args.log
        if log is None:
            started = time.perf_counter()
            log = write_push_log(work, args.log_episodes, args.log_steps)
            print(
                f"log to render: a real {args.log_episodes}-episode Push job of "
                f"{args.log_steps} steps (scripted policy, fast clock), written in "
                f"{time.perf_counter() - started:.0f} s"
            )
        bench = Bench(args, work, log)
        results: dict[str, list[Measured]] = {c: [] for c in conditions}
        load = _common.MachineLoad()
        steal = Steal()
        try:
            for pid in bench.pids():
                load.track(pid)
            for _ in range(args.rounds):
                for condition in conditions:
                    results[condition].append(bench.run(condition))
            peaks = {name: r.peak_rss_mib() for name, r in bench.renderers.items()}
            policy_peak = max(_common.proc_peak_rss_mib(p) for p in bench.episodes.pids())
            load_text = load.report(load.sample_tracked())
            steal_text = steal.report()
            for renderer in bench.renderers.values():
                renderer.pause()
            lines = report(results, bench)
        finally:
            bench.close()
    finally:
        shutil.rmtree(work, ignore_errors=True)

    print(
        f"realtime Push: {args.rounds} round(s) of {''.join(conditions)} in turn, "
        f"{bench.steps} steps each, policy busy {args.busy_ms:g} ms per step, loop and "
        f"policy SCHED_FIFO; {args.gap_s:g} s before each episode with its renderer free"
    )
    for line in lines:
        print(line)
    if args.details:
        for condition, runs in results.items():
            print(f"{condition} {CONDITIONS[condition]}:")
            for line in describe(merged([m.times for m in runs])):
                print(line)
    for line in verdict(results):
        print(line)
    print(load_text)
    print(steal_text)
    print(
        "peak RSS (VmHWM): policy process "
        f"{policy_peak:.0f} MiB; "
        + "; ".join(f"renderer {name} {mib:.0f} MiB" for name, mib in peaks.items())
    )
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
