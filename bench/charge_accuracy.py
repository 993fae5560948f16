"""Fast clock charging check: is a slow policy's compute time fully charged?

A policy that busy-waits B ms per get_action on FastClock(charge_policy_time=True)
must be charged at least ceil(B) ticks per step, i.e. on Push (delay 10) with B = 15
every step must be late by >= 5 ticks. This script counts the steps charged less, and
how long send_observation blocked (time the loop's latency measurement leaves out).

    python bench/charge_accuracy.py [--busy-ms 15] [--steps 150]
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections import Counter
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.control_loop import ControlLoop, FastClock
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.resets import move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--busy-ms", type=float, default=15.0)
    parser.add_argument("--steps", type=int, default=150)
    args = parser.parse_args()
    root = _common.make_policy_dir()
    env = dict(os.environ, BENCH_BUSY_WAIT_S=repr(args.busy_ms / 1000))
    policy = PolicyProcess.start(PUSH, _common.BUSY_POLICY, args.steps, python_path=[root], env=env)
    sends = _common.time_sends(policy)
    robot = SimRobot(1)
    load = _common.MachineLoad()
    try:
        loop = ControlLoop(PUSH, robot, policy, FastClock(True), episode_length=args.steps)
        previous = move_fingers_to_initial(robot)
        policy.reset(0)
        sends.clear()
        load.start()
        load.track(policy.process.pid)
        record = loop.run_episode(0, goal_for(PUSH, 1, 0), previous)
        load_text = load.report(load.sample_tracked())
    finally:
        policy.shutdown()
        robot.shutdown()
    expected_late = max(0, math.ceil(args.busy_ms) - PUSH.obs_action_delay)
    late = record.late_ticks
    under = int((late < expected_late).sum())
    lat = record.policy_latency_s * 1e3
    print(
        f"Push, FastClock(charge_policy_time=True), policy busy-waits {args.busy_ms:g} ms, "
        f"{len(late)} steps; every step should be late by >= {expected_late} ticks"
    )
    print(
        f"steps charged less than the busy wait: {under} of {len(late)} "
        f"({'OK' if under == 0 else 'UNDER-CHARGED'})"
    )
    print(
        "late_ticks histogram: "
        + ", ".join(f"{k}: {v}" for k, v in sorted(Counter(int(x) for x in late).items()))
    )
    print(
        f"recorded policy_latency_s ms: min {lat.min():.3f}  p50 {np.percentile(lat, 50):.3f}"
        f"  max {lat.max():.3f}"
    )
    print(_common.describe_sends(sends))
    print(load_text)
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
