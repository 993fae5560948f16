"""Observation-to-action round trip over the wire protocol (Lift, 139 float64).

Ours: PolicyProcess.send_observation + receive_action with a zero policy in the
policy process. Baseline: the same policy's get_action called in-process on the same
observation. Overhead = ours - in-process, per percentile. Floor: a bare pipe round
trip between two processes (os.pipe, os.write/os.read) of a fixed 139-float64 frame
answered by a fixed 9-float64 frame.

--sandbox runs the policy process inside bubblewrap; --job-limits runs it as a
submitted job's policy runs: sandboxed as the job's leased uid, inside the job's
cgroup (memory, pids, CPU bandwidth) with its capped tmpfs workspace, from a job venv
(``_job_containment.py``, as ``worker/repository_job.py`` sets it up).

    python bench/wire_roundtrip.py [--steps 10000] [--warmup 500] [--pin]
        [--sandbox | --job-limits]
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common
import _proc_tree
from _job_containment import ContainedLaunch, contained_policy

from trifinger_cluster.policy_interface.spaces import flat_size
from trifinger_cluster.policy_interface.tasks import LIFT
from trifinger_cluster.worker.cpu_affinity import pinned, shared_cpu
from trifinger_cluster.worker.policy_process import PolicyProcess

OBS_FLOATS = flat_size(LIFT)
assert OBS_FLOATS == 139, OBS_FLOATS


def bench_wire(policy: PolicyProcess, obs: np.ndarray, steps: int, warmup: int) -> np.ndarray:
    clock = time.perf_counter_ns
    samples = np.empty(steps, dtype=np.int64)
    for k in range(warmup):
        policy.send_observation(k, obs, None)
        policy.receive_action(k)
    for i in range(steps):
        k = warmup + i
        t0 = clock()
        policy.send_observation(k, obs, None)
        action = policy.receive_action(k)
        samples[i] = clock() - t0
    assert action.shape == (9,)
    return samples


def bench_in_process(policy, obs: np.ndarray, steps: int, warmup: int) -> np.ndarray:  # type: ignore[no-untyped-def]
    clock = time.perf_counter_ns
    samples = np.empty(steps, dtype=np.int64)
    for _ in range(warmup):
        policy.get_action(obs)
    for i in range(steps):
        t0 = clock()
        policy.get_action(obs)
        samples[i] = clock() - t0
    return samples


def bench_same_process(root: Path, obs: np.ndarray, steps: int, warmup: int) -> np.ndarray:
    """Both ends of the protocol in this process: the CPU cost of the code, no switch.

    Each step runs what the two processes run: the loop's send_observation, the
    host's recv + observation_from + get_action + action_to_wire + send_arrays, and
    the loop's receive_action.
    """
    import subprocess

    from trifinger_cluster.policy_interface.policy_host import PolicyHost, action_to_wire
    from trifinger_cluster.policy_interface.wire import Channel, FrameKind

    a_r, a_w = os.pipe()
    b_r, b_w = os.pipe()
    loop = PolicyProcess(
        subprocess.Popen(["true"]),
        Channel(b_r, a_w),
        10.0,
        10.0,  # process unused
    )
    loop.process.wait()
    host = PolicyHost(Channel(a_r, b_w))
    host.start({"task": LIFT.name.value, "class_path": _common.ZERO_POLICY, "episode_length": 1500})
    clock = time.perf_counter_ns
    samples = np.empty(steps, dtype=np.int64)
    for k in range(warmup + steps):
        t0 = clock()
        loop.send_observation(k, obs, None)
        frame = host.channel.recv()
        observation = host.observation_from(frame.flags, frame.payload)
        action = host.policy.get_action(observation)
        host.channel.send_arrays(FrameKind.ACTION, frame.step, action_to_wire(action))
        loop.receive_action(k)
        if k >= warmup:
            samples[k - warmup] = clock() - t0
    for fd in (a_r, a_w, b_r, b_w):
        os.close(fd)
    return samples


def _read_exact(fd: int, n: int) -> bytes:
    data = os.read(fd, n)
    while len(data) < n:
        more = os.read(fd, n - len(data))
        if not more:
            raise EOFError
        data += more
    return data


def bench_bare_pipe(steps: int, warmup: int, pin: bool) -> np.ndarray:
    request = np.zeros(OBS_FLOATS, dtype=np.float64).tobytes()
    reply = np.zeros(9, dtype=np.float64).tobytes()
    to_child_r, to_child_w = os.pipe()
    to_parent_r, to_parent_w = os.pipe()
    pid = os.fork()
    if pid == 0:  # child: echo a fixed reply for every fixed request
        try:
            os.close(to_child_w)
            os.close(to_parent_r)
            if pin:
                os.sched_setaffinity(0, {1})
            n = len(request)
            for _ in range(steps + warmup):
                _read_exact(to_child_r, n)
                os.write(to_parent_w, reply)
        finally:
            os._exit(0)
    os.close(to_child_r)
    os.close(to_parent_w)
    clock = time.perf_counter_ns
    samples = np.empty(steps, dtype=np.int64)
    m = len(reply)
    for _ in range(warmup):
        os.write(to_child_w, request)
        _read_exact(to_parent_r, m)
    for i in range(steps):
        t0 = clock()
        os.write(to_child_w, request)
        _read_exact(to_parent_r, m)
        samples[i] = clock() - t0
    os.waitpid(pid, 0)
    os.close(to_child_w)
    os.close(to_parent_r)
    return samples


def fmt(name: str, stats: dict[str, float]) -> str:
    return (
        f"{name:28s} p50 {stats['p50']:8.1f} us  p99 {stats['p99']:8.1f} us  "
        f"max {stats['max']:9.1f} us  mean {stats['mean']:8.1f} us"
    )


def _sandbox_wrapper(root: Path):  # type: ignore[no-untyped-def]
    """The policy process inside the same sandbox a job's policy gets."""
    import atexit
    import shutil
    import tempfile

    from trifinger_cluster.worker.repository_job import sandbox_env
    from trifinger_cluster.worker.runtime import PolicyRuntime
    from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec

    # mkdtemp makes 0700 folders; the sandboxed uid must read the policy package
    root.chmod(0o755)
    runtime = PolicyRuntime.current()
    sandbox = Sandbox.create(runtime_paths=list(runtime.read_only_paths))
    job_dir = Path(tempfile.mkdtemp(prefix="trifinger-bench-job-"))
    atexit.register(shutil.rmtree, job_dir, True)
    env = {**sandbox_env(), "PYTHONPATH": str(root)}
    spec = SandboxSpec(job_dir=job_dir, read_only=[*runtime.read_only_paths, root], env=env)
    return lambda command: sandbox.wrap(spec, command)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--warmup", type=int, default=500)
    parser.add_argument(
        "--sandbox",
        action="store_true",
        help="run the policy process inside bubblewrap, as on a robot",
    )
    parser.add_argument(
        "--job-limits",
        action="store_true",
        help="run the policy process as a job's: sandboxed as a leased uid, inside the "
        "job's cgroup and capped workspace (needs root)",
    )
    parser.add_argument(
        "--pin", action="store_true", help="pin this process to CPU 0 and the peer process to CPU 1"
    )
    parser.add_argument(
        "--free",
        action="store_true",
        help="leave placement to the OS instead of sharing one CPU, which is "
        "what the worker does on the fast clock",
    )
    args = parser.parse_args()
    if args.sandbox and args.job_limits:
        parser.error("--job-limits already runs the policy inside bubblewrap")
    cpu = None if (args.pin or args.free) else shared_cpu()

    if args.pin:
        os.sched_setaffinity(0, {0})
    root = _common.make_policy_dir()
    policies = _common.import_policies(root)
    obs = np.random.default_rng(0).standard_normal(OBS_FLOATS)

    with contextlib.ExitStack() as stack:
        launch: dict[str, Any] = {}
        job: ContainedLaunch | None = None
        if args.sandbox:
            launch["wrap_command"] = _sandbox_wrapper(root)
        if args.job_limits:
            job = stack.enter_context(contained_policy(root))
            print(job.describe())
            launch.update(
                python=job.python, wrap_command=job.wrap_command, should_stop=job.should_stop
            )
        policy = PolicyProcess.start(
            LIFT, _common.ZERO_POLICY, 1500, python_path=[root], cpu=cpu, **launch
        )
        stack.callback(policy.shutdown)  # before the job's limits are closed
        load = _common.MachineLoad()
        load.track(policy.process.pid)
        _proc_tree.track_descendants(load, policy.process.pid)  # sandboxed: below bwrap
        if args.pin:
            os.sched_setaffinity(policy.process.pid, {1})
        policy.reset(0)
        with pinned(cpu):
            wire = bench_wire(policy, obs, args.steps, args.warmup)
        child_peak = _common.proc_peak_rss_mib(policy.process.pid)
        job_report = job.report() if job is not None else None
        child_lines = _proc_tree.peak_lines(policy.process.pid) if args.sandbox else []
        load_text = load.report(load.sample_tracked())
    local = bench_in_process(policies.ZeroPolicy(None, None, 1500), obs, args.steps, args.warmup)
    same = bench_same_process(root, obs, args.steps, args.warmup)
    bare = bench_bare_pipe(args.steps, args.warmup, args.pin)
    bare_pinned = None
    if not args.pin:
        saved = os.sched_getaffinity(0)
        os.sched_setaffinity(0, {0})
        try:
            bare_pinned = bench_bare_pipe(args.steps, args.warmup, True)
        finally:
            os.sched_setaffinity(0, saved)

    qs = (50, 99, 99.9)
    s_wire = _common.percentiles_us(wire, qs)
    s_local = _common.percentiles_us(local, qs)
    s_bare = _common.percentiles_us(bare, qs)
    placement = (
        f", loop and policy share CPU {cpu} (as the worker on the fast clock)"
        if cpu is not None
        else ""
    )
    print(
        f"{args.steps} steps after {args.warmup} warm-up, Lift observation of "
        f"{OBS_FLOATS} float64, zero policy{', pinned apart' if args.pin else ''}"
        f"{placement}"
        f"{', policy inside bubblewrap' if args.sandbox else ''}"
        f"{', policy contained as a job (limits, uid, workspace)' if args.job_limits else ''}"
    )
    print(fmt("wire round trip (ours)", s_wire))
    print(fmt("in-process get_action", s_local))
    print(fmt("bare pipe round trip (floor)", s_bare))
    if bare_pinned is not None:
        print(fmt("bare pipe, peers on 2 CPUs", _common.percentiles_us(bare_pinned, qs)))
    print(fmt("protocol code, one process", _common.percentiles_us(same, qs)))
    print(
        f"p99.9: ours {s_wire['p99.9']:.1f} us, in-process {s_local['p99.9']:.1f} us, "
        f"bare pipe {s_bare['p99.9']:.1f} us"
    )
    over = {k: s_wire[k] - s_local[k] for k in ("p50", "p99", "max")}
    print(
        f"overhead ours - in-process: p50 {over['p50']:.1f} us, p99 {over['p99']:.1f} us, "
        f"max {over['max']:.1f} us  (target p99 <= 50 us: "
        f"{'MET' if over['p99'] <= 50 else 'NOT MET'})"
    )
    print(
        f"ours - bare pipe: p50 {s_wire['p50'] - s_bare['p50']:.1f} us, "
        f"p99 {s_wire['p99'] - s_bare['p99']:.1f} us"
    )
    for limit in (100, 500, 1000, 2000):
        n = int((wire > limit * 1000).sum())
        print(f"round trips over {limit:5d} us: {n} of {args.steps}")
    print(f"during the wire measurement: {load_text}")
    print(
        f"policy process peak RSS (VmHWM): {child_peak:.1f} MiB"
        f"{' (bwrap: the sandbox is its child)' if args.sandbox or args.job_limits else ''}"
    )
    for line in child_lines:
        print(line)
    if job_report is not None:
        print(job_report)
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
