"""Realtime clock: full episodes on PacedRobot(SimRobot(1)), the loop under SCHED_FIFO.

The policy busy-waits ``--busy-ms`` in get_action, in its own process (default: half
the observation-action delay, 5 ms of Push's 10 ms; ``--task lift --busy-ms 1.5`` is
1.5 ms of Lift's 2 ms). Per clock it reports the steps on time (the action first
applied at t_obs + delay + 1, late_ticks == 0; goal >= 99.9 % Push at 5 ms, >= 99.5 %
Lift at 1.5 ms), the latency the loop adds on top of the policy's own compute (goal
p50 <= 0.1 ms, p99 <= 0.3 ms) split into the observation's and the action's way, the
policy's own compute, the paced robot's overruns and the episode's wall duration.

Loop-added latency of a step: the loop's recorded latency (just before sending the
observation -> the action seen by the loop) minus the policy's compute (get_action
entry -> return, timed inside the policy process; see ``_realtime_timing.py``).

The product runs beside the baseline, the code as it was before, episode by episode in
turn, in one run. Product: the loop blocks on the pipe until 0.3 ms before each tick,
then looks without pause; the policy host's main thread runs SCHED_FIFO just below the
loop; the host looks for each observation without pause around its expected arrival.
Baseline (``sleep-poll``): ``time.sleep(0.0001)`` between non-blocking looks, the
policy at normal priority, the host blocked in read. ``--candidates`` runs every
candidate of ``_realtime_candidates.py`` in turn instead (each change alone and
together, CPU pinning, nice -20, busy polling), for the effect of each.

    python bench/realtime_episode.py [--task push|lift] [--busy-ms 5] [--steps N]
        [--rounds 1] [--candidates]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
from _realtime_candidates import CANDIDATES, CLOCKS, Candidate, placed
from _realtime_timing import (
    TIMED_POLICY,
    PolicyTimings,
    SendTimes,
    Steal,
    StepTimes,
    current_cpu,
    describe,
    step_times,
)

from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.tasks import TICKS_PER_STEP, Task, get_task
from trifinger_cluster.worker.control_loop import ControlLoop
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.pacing import PacedRobot
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.realtime_priority import realtime_priority
from trifinger_cluster.worker.resets import move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot

PRODUCT = Candidate("select+spin", policy_fifo=True, anticipate=True)
BASELINE = Candidate("sleep-poll")


class BlockingPolicyProcess(PolicyProcess):
    """The policy host as it was: it waits for each observation blocked."""

    @staticmethod
    def host_options(cpu: int | None) -> list[str]:
        return ["--no-anticipation"]


class _Policy:
    """A policy process with its timing file and send timestamps."""

    def __init__(self, task: Task, steps: int, busy_s: float, anticipate: bool) -> None:
        self.timings = PolicyTimings(steps)
        kind = PolicyProcess if anticipate else BlockingPolicyProcess
        self.process = kind.start(
            task,
            TIMED_POLICY,
            steps,
            python_path=[self.timings.root],
            env=self.timings.env(busy_s),
        )
        self.sends = SendTimes(self.process)


class Episodes:
    """The policy processes (host anticipating observations or not) and one simulator;
    runs an episode per candidate asked."""

    def __init__(self, task: Task, steps: int, busy_s: float, anticipations: set[bool]) -> None:
        self.task = task
        self.steps = steps
        self.policies = {a: _Policy(task, steps, busy_s, a) for a in sorted(anticipations)}
        self.sim = SimRobot(1)
        self.index = 0

    def pids(self) -> list[int]:
        return [p.process.process.pid for p in self.policies.values()]

    def run(self, candidate: Candidate) -> tuple[StepTimes, int, int, float]:
        """The step times, overruns, ticks and wall seconds of one episode."""
        policy = self.policies[candidate.anticipate]
        paced = PacedRobot(self.sim)
        clock = CLOCKS[candidate.clock](paced)
        loop = ControlLoop(self.task, paced, policy.process, clock, episode_length=self.steps)
        previous = move_fingers_to_initial(paced)
        policy.process.reset(self.index)
        policy.timings.clear()
        policy.sends.clear()
        paced.restart_clock()
        overruns, ticks = paced.overruns, paced.ticks
        start = time.perf_counter()
        # as the job runner does on the realtime clock
        pid = policy.process.process.pid
        with (
            placed(candidate, pid),
            realtime_priority(policy_pid=pid if candidate.policy_fifo else None) as got_priority,
        ):
            loop_cpu = current_cpu()
            policy_fifo = os.sched_getscheduler(pid) & ~os.SCHED_RESET_ON_FORK == os.SCHED_FIFO
            record = loop.run_episode(self.index, goal_for(self.task, 1, self.index), previous)
        wall_s = time.perf_counter() - start
        if not got_priority or policy_fifo != candidate.policy_fifo:
            print(
                f"WARNING {candidate.name}: loop SCHED_FIFO {got_priority}, policy SCHED_FIFO "
                f"{policy_fifo} (needs root or CAP_SYS_NICE; figures are not the product's)"
            )
        assert record.end is EpisodeEnd.COMPLETED, (record.end, record.message)
        self.index += 1
        times = step_times(
            record,
            policy.timings.read(self.steps),
            policy.sends,
            loop_cpu,
            paced,
            self.task.obs_action_delay,
        )
        return times, paced.overruns - overruns, paced.ticks - ticks, wall_s

    def close(self) -> None:
        for policy in self.policies.values():
            policy.process.shutdown()
        self.sim.shutdown()


def merged(runs: list[StepTimes]) -> StepTimes:
    late: dict[int, int] = defaultdict(int)
    for run in runs:
        for k, v in run.late_hist.items():
            late[k] += v
    steps = sum(late.values())
    return StepTimes(
        on_time=late.get(0, 0) / steps,
        late_hist=dict(late),
        compute_ms=np.concatenate([r.compute_ms for r in runs]),
        added_ms=np.concatenate([r.added_ms for r in runs]),
        obs_path_ms=np.concatenate([r.obs_path_ms for r in runs]),
        action_path_ms=np.concatenate([r.action_path_ms for r in runs]),
        send_ms=np.concatenate([r.send_ms for r in runs]),
        obs_after_tick_ms=np.concatenate([r.obs_after_tick_ms for r in runs]),
        slack_ms=np.concatenate([r.slack_ms for r in runs]),
        same_cpu_fraction=float(np.mean([r.same_cpu_fraction for r in runs])),
    )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", choices=("push", "lift"), default="push")
    parser.add_argument(
        "--busy-ms", type=float, default=None, help="default: half the task's delay"
    )
    parser.add_argument("--steps", type=int, default=None, help="per episode; default: the task's")
    parser.add_argument("--rounds", type=int, default=1, help="episodes per clock, in turn")
    parser.add_argument(
        "--candidates", action="store_true", help="every candidate, not product and baseline"
    )
    args = parser.parse_args()

    task = get_task(args.task)
    steps = task.episode_length if args.steps is None else args.steps
    busy_ms = task.obs_action_delay / 2 if args.busy_ms is None else args.busy_ms
    candidates = CANDIDATES if args.candidates else [PRODUCT, BASELINE]
    goal = 0.999 if task.name.value == "push" else 0.995

    episodes = Episodes(task, steps, busy_ms / 1000, {c.anticipate for c in candidates})
    results: dict[Candidate, list[StepTimes]] = defaultdict(list)
    overruns: dict[Candidate, list[int]] = defaultdict(list)
    walls: dict[Candidate, list[float]] = defaultdict(list)
    load = _common.MachineLoad()
    steal = Steal()
    try:
        for pid in episodes.pids():
            load.track(pid)
        for _ in range(args.rounds):
            for candidate in candidates:
                times, overrun, _ticks, wall_s = episodes.run(candidate)
                results[candidate].append(times)
                overruns[candidate].append(overrun)
                walls[candidate].append(wall_s)
        child_peak = max(_common.proc_peak_rss_mib(pid) for pid in episodes.pids())
        load_text = load.report(load.sample_tracked())
        steal_text = steal.report()
    finally:
        episodes.close()

    expected_s = steps * TICKS_PER_STEP / 1000
    print(
        f"task {task.name.value}: {args.rounds} x {steps} steps per clock, delay "
        f"{task.obs_action_delay} ticks, policy busy {busy_ms:g} ms in get_action; "
        f"goal: on time >= {goal * 100:g} %, loop-added latency p50 <= 0.1 ms, p99 <= 0.3 ms"
    )
    for candidate in candidates:
        times = merged(results[candidate])
        role = {PRODUCT: " (product)", BASELINE: " (baseline: the clock before)"}.get(candidate, "")
        wall_error = (np.mean(walls[candidate]) - expected_s) / expected_s
        met = (
            times.on_time >= goal
            and np.percentile(times.added_ms, 50) <= 0.1
            and np.percentile(times.added_ms, 99) <= 0.3
        )
        print(f"{candidate.name}{role}: goals {'MET' if met else 'NOT MET'}")
        for line in describe(times):
            print(line)
        print(
            f"  paced robot overruns (tick > 0.5 ms late): {sum(overruns[candidate])} of "
            f"{len(walls[candidate]) * steps * TICKS_PER_STEP}; episode wall duration error "
            f"{wall_error * 100:+.3f} %"
        )
    print(load_text)
    print(steal_text)
    print(f"policy process peak RSS (VmHWM): {child_peak:.1f} MiB")
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
