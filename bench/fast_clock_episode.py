"""Fast clock: wall time of a 750-step Push episode, ours vs the reference simulator.

Ours: ControlLoop on SimRobot(1) with FastClock(charge_policy_time=True), a zero
policy in its own process (PolicyProcess, wire protocol). Reference:
trifinger_rl_datasets.SimTriFingerCubeEnv(episode_length=750, difficulty=1,
keypoint_obs=True, obs_action_delay=10) stepping the same policy in-process.
Reset/startup is excluded everywhere: only the 750 steps are timed. Repetitions
alternate (ours, reference, ...) in one run; medians and the ratio are reported.
The physical floor is 15,000 raw PyBullet ticks.

--job-limits runs our policy process as a submitted job's policy runs: sandboxed
(bubblewrap) as the job's leased uid, inside the job's cgroup (memory, pids, CPU
bandwidth) with its capped tmpfs workspace, from a job venv, and the loop looks at the
job's stop predicate (``_job_containment.py``, as ``worker/repository_job.py``).

    python bench/fast_clock_episode.py [--reps 3] [--profile cprofile|pyinstrument]
        [--no-floor] [--job-limits] [--eager]
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import pstats
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import warnings

import _common
import _proc_tree
import gymnasium as gym
import pybullet
import trifinger_simulation
from _job_containment import ContainedLaunch, contained_policy
from trifinger_rl_datasets import SimTriFingerCubeEnv

from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.tasks import (
    CUBE_WIDTH_M,
    INITIAL_FINGER_POSITION,
    PUSH,
)
from trifinger_cluster.worker.control_loop import ControlLoop, FastClock
from trifinger_cluster.worker.cpu_affinity import pinned, shared_cpu
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.resets import move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot

STEPS = 750
TICKS = STEPS * 20


class _PhysicsTimer:
    """Wraps pybullet.stepSimulation to separate physics time from everything else.

    The wrapper costs two perf_counter calls per tick (~3 ms per episode), equally
    for ours and the reference.
    """

    def __init__(self) -> None:
        self.total_s = 0.0
        self.calls = 0
        self._step = pybullet.stepSimulation

    def install(self) -> None:
        step = self._step
        clock = time.perf_counter

        def timed_step(*args, **kwargs):  # type: ignore[no-untyped-def]
            t0 = clock()
            result = step(*args, **kwargs)
            self.total_s += clock() - t0
            self.calls += 1
            return result

        pybullet.stepSimulation = timed_step

    def take(self) -> tuple[float, int]:
        value = (self.total_s, self.calls)
        self.total_s, self.calls = 0.0, 0
        return value


PHYSICS = _PhysicsTimer()


def _never() -> bool:
    return False


def run_ours(policy: PolicyProcess, profiler=None, should_stop=_never, eager=False):  # type: ignore[no-untyped-def]
    robot = SimRobot(1)
    world = None
    if eager:
        # "before": SimRobot ticking a world it did not create takes the simulator's own
        # per-tick path (SimFinger.append_desired_action: observation read every tick)
        world = SimRobot(1)
        robot.platform = world.platform
    try:
        loop = ControlLoop(PUSH, robot, policy, FastClock(True), should_stop=should_stop)
        previous = move_fingers_to_initial(robot)
        policy.reset(0)
        goal = goal_for(PUSH, 1, 0)
        t0_tick = robot.get_current_timeindex()
        if profiler is not None:
            profiler.start()
        PHYSICS.take()
        start = time.perf_counter()
        with pinned(shared_cpu()):
            record = loop.run_episode(0, goal, previous)
        elapsed = time.perf_counter() - start
        physics_s, _ = PHYSICS.take()
        if profiler is not None:
            profiler.stop()
        ticks = robot.get_current_timeindex() - t0_tick
        assert record.end is EpisodeEnd.COMPLETED, (record.end, record.message)
        assert len(record.rewards) == STEPS
        return elapsed, ticks, physics_s, record
    finally:
        if world is not None:
            robot.platform = robot._own_platform
            world.shutdown()
        robot.shutdown()


def run_reference(zero_policy_class, flatten: bool, profiler=None):  # type: ignore[no-untyped-def]
    env = SimTriFingerCubeEnv(
        episode_length=STEPS, difficulty=1, keypoint_obs=True, obs_action_delay=10
    )
    policy = zero_policy_class(env.action_space, env.observation_space, STEPS)
    # The reference draws the initial cube pose from numpy's global RNG: the same pose
    # every repetition keeps its physics cost comparable between repetitions.
    np.random.seed(0)
    obs, _ = env.reset()
    policy.reset()
    space = env.observation_space
    t0_tick = env.platform.get_current_timeindex()
    PHYSICS.take()
    if profiler is not None:
        profiler.start()
    start = time.perf_counter()
    for _ in range(STEPS):
        policy_obs = gym.spaces.flatten(space, obs) if flatten else obs
        action = policy.get_action(policy_obs)
        obs, _, _, _, _ = env.step(action)
    elapsed = time.perf_counter() - start
    if profiler is not None:
        profiler.stop()
    physics_s, _ = PHYSICS.take()
    ticks = env.platform.get_current_timeindex() - t0_tick
    del env.platform
    return elapsed, ticks, physics_s


def _fresh_platform():  # type: ignore[no-untyped-def]
    return trifinger_simulation.TriFingerPlatform(
        visualization=False,
        initial_robot_position=np.array(INITIAL_FINGER_POSITION),
        initial_object_pose=trifinger_simulation.tasks.move_cube.Pose(
            position=np.array([0.0, 0.0, CUBE_WIDTH_M / 2 + 0.0005]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        ),
    )


def run_floor():  # type: ignore[no-untyped-def]
    platform = _fresh_platform()
    action = platform.Action(torque=np.zeros(9))
    start = time.perf_counter()
    for _ in range(TICKS):
        platform.append_desired_action(action)
    append_s = time.perf_counter() - start
    client = platform.simfinger._pybullet_client_id
    raw_step = PHYSICS._step
    start = time.perf_counter()
    for _ in range(TICKS):
        raw_step(physicsClientId=client)
    step_s = time.perf_counter() - start
    pybullet.disconnect(physicsClientId=client)
    platform.simfinger._pybullet_client_id = -1
    platform.cube._pybullet_client_id = -1
    return append_s, step_s


def _start_policy(
    stack: contextlib.ExitStack, root: Path, cpu: int | None, job_limits: bool
) -> tuple[PolicyProcess, ContainedLaunch | None]:
    """Our policy process (shut down by ``stack``); with ``job_limits`` contained as a
    submitted job's policy (see _job_containment.py), whose containment is returned too."""
    launch: dict[str, Any] = {}
    job = None
    if job_limits:
        job = stack.enter_context(contained_policy(root))
        print(job.describe())
        launch.update(python=job.python, wrap_command=job.wrap_command, should_stop=job.should_stop)
    policy = PolicyProcess.start(
        PUSH, _common.ZERO_POLICY, STEPS, python_path=[root], cpu=cpu, **launch
    )
    stack.callback(policy.shutdown)  # runs before the job's limits are closed
    return policy, job


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument(
        "--profile",
        choices=("none", "cprofile", "pyinstrument"),
        default="none",
        help="profile one extra episode of ours",
    )
    parser.add_argument("--no-floor", action="store_true")
    parser.add_argument(
        "--eager",
        action="store_true",
        help="also run ours on the simulator's own tick (the observation read every "
        "tick, as before the deferred step): before/after in one run",
    )
    parser.add_argument(
        "--job-limits",
        action="store_true",
        help="run our policy process as a job's: sandboxed as a leased uid, inside the "
        "job's cgroup and capped workspace (needs root)",
    )
    args = parser.parse_args()
    warnings.filterwarnings("ignore", module="gymnasium")

    PHYSICS.install()
    root = _common.make_policy_dir()
    policies = _common.import_policies(root)
    # as the worker on the fast clock: loop and policy share one CPU
    cpu = shared_cpu()
    ours, ref_flat, ref_dict, eager = [], [], [], []
    rest: dict[str, list[float]] = {"ours": [], "flat": [], "dict": [], "eager": []}

    def show(rep: int, name: str, s: float, ticks: int, physics: float) -> None:
        print(
            f"rep {rep}: {name:15s} {s:7.3f} s  ({ticks} ticks; stepSimulation "
            f"{physics:.3f} s, everything else {s - physics:.3f} s)",
            flush=True,
        )

    with contextlib.ExitStack() as stack:
        policy, job = _start_policy(stack, root, cpu, args.job_limits)
        # the runner's stop predicate (cancel, wall time), looked at by the loop
        should_stop = job.should_stop if job is not None else _never
        load = _common.MachineLoad()
        load.track(policy.process.pid)
        _proc_tree.track_descendants(load, policy.process.pid)  # sandboxed: below bwrap
        for rep in range(args.reps):
            s, ticks, physics, record = run_ours(policy, should_stop=should_stop)
            ours.append(s)
            rest["ours"].append(s - physics)
            show(rep, "ours", s, ticks, physics)
            latency_us = record.policy_latency_s * 1e6
            print(
                f"rep {rep}: ours policy latency (observation sent -> action back) p50 "
                f"{np.percentile(latency_us, 50):.1f} us, p99 {np.percentile(latency_us, 99):.1f}"
                f" us, sum {latency_us.sum() / 1e6:.3f} s",
                flush=True,
            )
            if args.eager:
                s, ticks, physics, _ = run_ours(policy, should_stop=should_stop, eager=True)
                eager.append(s)
                rest["eager"].append(s - physics)
                show(rep, "ours, eager tick", s, ticks, physics)
            s, ticks, physics = run_reference(policies.ZeroPolicy, flatten=True)
            ref_flat.append(s)
            rest["flat"].append(s - physics)
            show(rep, "reference+flat", s, ticks, physics)
            s, ticks, physics = run_reference(policies.ZeroPolicy, flatten=False)
            ref_dict.append(s)
            rest["dict"].append(s - physics)
            show(rep, "reference(dict)", s, ticks, physics)
        if args.profile != "none":
            profile_ours(policy, args.profile, policies.ZeroPolicy)
        load_text = load.report(load.sample_tracked())
        child_peak = _common.proc_peak_rss_mib(policy.process.pid)
        job_report = job.report() if job is not None else None

    print(load_text)
    if job_report is not None:
        print("our policy process: sandboxed, contained as a job (limits, uid, workspace)")
        print(f"policy process peak RSS (VmHWM): {child_peak:.1f} MiB (bwrap)")
        print(job_report)
    else:
        print(f"policy process peak RSS (VmHWM): {child_peak:.1f} MiB")
    if not ours:
        _common.print_footer()
        return 0
    m_ours = statistics.median(ours)
    m_flat = statistics.median(ref_flat)
    m_dict = statistics.median(ref_dict)
    print()
    print(f"median ours            : {m_ours:.3f} s  ({m_ours / TICKS * 1e6:.1f} us/tick)")
    if eager:
        m_eager = statistics.median(eager)
        print(
            f"median ours, eager tick: {m_eager:.3f} s  (before the deferred step; "
            f"outside stepSimulation {statistics.median(rest['eager']):.3f} s)"
        )
    print(
        f"median reference+flat  : {m_flat:.3f} s  (policy gets gym.spaces.flatten(obs), "
        "as a flatten_obs policy needs)"
    )
    print(f"median reference(dict) : {m_dict:.3f} s  (policy gets the dict, no flatten)")
    ratio = m_ours / m_flat
    print(
        f"ratio ours/reference+flat : {ratio:.3f}  (target <= 1.10: "
        f"{'MET' if ratio <= 1.10 else 'NOT MET'})"
    )
    print(f"ratio ours/reference(dict): {m_ours / m_dict:.3f}")
    r_ours, r_flat, r_dict = (statistics.median(rest[k]) for k in ("ours", "flat", "dict"))
    print(
        f"median time outside pybullet.stepSimulation: ours {r_ours:.3f} s, "
        f"reference+flat {r_flat:.3f} s, reference(dict) {r_dict:.3f} s "
        f"(ours - reference+flat = {r_ours - r_flat:+.3f} s per episode, "
        f"{(r_ours - r_flat) / STEPS * 1e6:+.0f} us per step)"
    )
    if not args.no_floor:
        append_s, step_s = run_floor()
        print(
            f"floor: {TICKS} x TriFingerPlatform.append_desired_action(zero torque): "
            f"{append_s:.3f} s ({append_s / TICKS * 1e6:.1f} us/tick)"
        )
        print(
            f"floor: {TICKS} x pybullet.stepSimulation: {step_s:.3f} s "
            f"({step_s / TICKS * 1e6:.1f} us/tick)"
        )
        print(f"ours / append floor: {m_ours / append_s:.3f}")
    _common.print_footer()
    return 0


def profile_ours(policy: PolicyProcess, which: str, zero_policy_class) -> None:  # type: ignore[no-untyped-def]
    """Profile one episode of ours, then one of the reference (+flatten)."""
    if which == "pyinstrument":
        from pyinstrument import Profiler

        profiler = Profiler(interval=0.0005)
        s, _, _, _ = run_ours(policy, profiler)
        print(f"\nprofiled episode of ours (pyinstrument): {s:.3f} s")
        print(profiler.output_text(unicode=False, color=False, show_all=False))
        profiler = Profiler(interval=0.0005)
        s, _, _ = run_reference(zero_policy_class, True, profiler)
        print(f"\nprofiled episode of the reference+flat (pyinstrument): {s:.3f} s")
        print(profiler.output_text(unicode=False, color=False, show_all=False))
        return

    class _CP:
        def __init__(self) -> None:
            self.p = cProfile.Profile()

        def start(self) -> None:
            self.p.enable()

        def stop(self) -> None:
            self.p.disable()

    cp = _CP()
    s, _, _, _ = run_ours(policy, cp)
    print(f"\nprofiled episode (cProfile, inflated by the profiler): {s:.3f} s")
    out = io.StringIO()
    stats = pstats.Stats(cp.p, stream=out)
    stats.sort_stats("tottime").print_stats(25)
    stats.sort_stats("cumulative").print_stats(40)
    print(out.getvalue())


if __name__ == "__main__":
    sys.exit(main())
