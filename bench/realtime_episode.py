"""Realtime clock: one full episode on PacedRobot(SimRobot(1)) with RealtimeClock.

The policy busy-waits a fraction of its budget (the observation-action delay: 10 ms
Push, 2 ms Lift) in get_action, in its own process. Reports the episode's wall
duration (target: episode_length x 20 ms +- 1 %), the fraction of steps whose action
was first applied exactly at t_obs + delay + 1 (late_ticks == 0; target >= 99.5 %),
the paced robot's overruns and the policy latency distribution.

    python bench/realtime_episode.py [--task push|lift] [--budget-fraction 0.5]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

from trifinger_cluster.policy_interface.tasks import TICKS_PER_STEP, get_task
from trifinger_cluster.worker.control_loop import ControlLoop, RealtimeClock
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.pacing import PacedRobot
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.realtime_priority import realtime_priority
from trifinger_cluster.worker.records import EpisodeEnd
from trifinger_cluster.worker.resets import move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=("push", "lift"), default="push")
    parser.add_argument(
        "--budget-fraction",
        type=float,
        default=0.5,
        help="busy-wait this fraction of the delay in get_action",
    )
    parser.add_argument("--steps", type=int, default=None, help="default: the task's")
    args = parser.parse_args()

    task = get_task(args.task)
    steps = task.episode_length if args.steps is None else args.steps
    busy_s = args.budget_fraction * task.obs_action_delay / 1000.0
    expected_s = steps * TICKS_PER_STEP / 1000.0

    root = _common.make_policy_dir()
    env = dict(os.environ, BENCH_BUSY_WAIT_S=repr(busy_s))
    policy = PolicyProcess.start(task, _common.BUSY_POLICY, steps, python_path=[root], env=env)
    sends = _common.time_sends(policy)
    sim = SimRobot(1)
    load = _common.MachineLoad()
    try:
        paced = PacedRobot(sim)
        loop = ControlLoop(task, paced, policy, RealtimeClock(paced), episode_length=steps)
        previous = move_fingers_to_initial(paced)
        policy.reset(0)
        paced.restart_clock()
        sends.clear()
        load.start()
        load.track(policy.process.pid)
        overruns_before, ticks_before = paced.overruns, paced.ticks
        t_start = sim.get_current_timeindex()
        start = time.perf_counter()
        # as the job runner does on the realtime clock
        with realtime_priority() as got_priority:
            record = loop.run_episode(0, goal_for(task, 1, 0), previous)
        print(f"loop ran with real-time priority (SCHED_FIFO): {got_priority}")
        wall_s = time.perf_counter() - start
        overruns = paced.overruns - overruns_before
        ticks = paced.ticks - ticks_before
        t_end = sim.get_current_timeindex()
        child_peak = _common.proc_peak_rss_mib(policy.process.pid)
        load_text = load.report(load.sample_tracked())
    finally:
        policy.shutdown()
        sim.shutdown()

    assert record.end is EpisodeEnd.COMPLETED, (record.end, record.message)
    late = record.late_ticks
    on_time = float(np.mean(late == 0))
    latency_ms = record.policy_latency_s * 1e3
    p50, p90, p99, p999 = np.percentile(latency_ms, [50, 90, 99, 99.9])
    error = (wall_s - expected_s) / expected_s
    print(
        f"task {task.name.value}: {steps} steps, delay {task.obs_action_delay} ticks, policy "
        f"busy-waits {busy_s * 1e3:g} ms ({args.budget_fraction:g} of the budget)"
    )
    print(
        f"episode wall duration: {wall_s:.4f} s (record.duration_s {record.duration_s:.4f} s); "
        f"expected {expected_s:.3f} s; error {error * 100:+.3f} %  "
        f"(target +-1 %: {'MET' if abs(error) <= 0.01 else 'NOT MET'})"
    )
    print(f"robot ticks in the episode: {t_end - t_start} (paced appends {ticks})")
    print(
        f"steps with late_ticks == 0: {on_time * 100:.2f} % ({int((late == 0).sum())} of "
        f"{len(late)})  (target >= 99.5 %: {'MET' if on_time >= 0.995 else 'NOT MET'})"
    )
    counts = Counter(int(x) for x in late)
    print("late_ticks histogram: " + ", ".join(f"{k}: {v}" for k, v in sorted(counts.items())))
    print(f"paced robot overruns (> 0.5 ms late tick) in the episode: {overruns} of {ticks} ticks")
    print(
        f"policy latency (send -> action seen by the loop) ms: p50 {p50:.3f}  p90 {p90:.3f}  "
        f"p99 {p99:.3f}  p99.9 {p999:.3f}  max {latency_ms.max():.3f}  "
        f"min {latency_ms.min():.3f}"
    )
    overhead = latency_ms - busy_s * 1e3
    print(
        f"latency minus busy wait ms: p50 {np.percentile(overhead, 50):.3f}  "
        f"p99 {np.percentile(overhead, 99):.3f}  max {overhead.max():.3f}"
    )
    step_ticks = np.diff(record.t_obs)
    print(f"ticks between observations: min {step_ticks.min()} max {step_ticks.max()}")
    print(_common.describe_sends(sends))
    print(
        f"steps whose recorded latency < busy wait ({busy_s * 1e3:g} ms), i.e. the policy "
        f"ran while send_observation blocked: {int((latency_ms < busy_s * 1e3).sum())}"
    )
    print(load_text)
    print(f"policy process peak RSS (VmHWM): {child_peak:.1f} MiB")
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
