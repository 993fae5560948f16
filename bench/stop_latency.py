"""How fast a cancel or the wall time stops a hanging policy (the worker aims at 1 s).

Each case runs a real job in this process (``JobRunner``, simulator, fast clock) with a
policy process that hangs, and stops it:

- ``reset``: ``reset()`` hangs, cancelled 2 s after the episode started;
- ``step``: ``get_action`` hangs at step 3, cancelled 1 s later;
- ``startup``: the constructor hangs, cancelled 3 s after the job started;
- ``wall_time``: the constructor hangs, the job's wall time is 3 s.

It prints, per case, the seconds from the stop being due to the policy's processes being
gone (p50, max over ``--reps``), and the CPU others used meanwhile. ``--hog`` keeps one
core busy with a spinning process of its own during the runs (the loaded machine on
which the tests' old 1.5 s bound failed).

    python bench/stop_latency.py [--reps 5] [--hog] [--cases reset step startup wall_time]
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import textwrap
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from _common import MachineLoad, print_footer

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.control_loop import ClockMode
from trifinger_cluster.worker.job import JobRunner, JobSpec, PolicyLaunch

_POLICIES = """
import time
from pathlib import Path

import numpy as np

from trifinger_cluster.policy_interface.policy_base import PolicyBase, PolicyConfig

HANG_S = 10**6


class Base(PolicyBase):
    def __init__(self, action_space, observation_space, episode_length):
        self.step = 0

    @staticmethod
    def get_policy_config():
        return PolicyConfig()

    def reset(self):
        self.step = 0

    def get_action(self, observation):
        self.step += 1
        return np.zeros(9)


class HangingReset(Base):
    def reset(self):
        time.sleep(HANG_S)


class HangingStep(Base):
    def get_action(self, observation):
        if self.step == 3:
            part = Path(__file__).with_name("hanging.part")
            part.write_text(str(time.monotonic()))
            part.replace(part.with_name("hanging"))  # whole when it appears
            time.sleep(HANG_S)
        return super().get_action(observation)


class HangingStartup(Base):
    def __init__(self, action_space, observation_space, episode_length):
        time.sleep(HANG_S)
"""


def _policy_children() -> list[int]:
    me = os.getpid()
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_bytes()
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes()
        except OSError:
            continue
        ppid = int(stat[stat.rindex(b")") + 2 :].split()[1])
        if ppid == me and b"policy_host" in cmdline:
            found.append(int(entry))
    return found


class Observer:
    def __init__(self) -> None:
        self.started = time.monotonic()
        self.episode_started: float | None = None

    def on_status(self, status: JobStatus, message: str) -> None:
        pass

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.episode_started = self.episode_started or time.monotonic()

    def on_step(self, progress: Any) -> None:
        pass

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        pass


def _watch_gone(done: threading.Event, gone: list[float]) -> None:
    seen = False
    while not done.is_set():
        if _policy_children():
            seen = True
        elif seen:
            gone.append(time.monotonic())
            return
        time.sleep(0.002)


def run_case(case: str, root: Path, out: Path) -> tuple[float, str]:
    """Seconds from the stop being due to the policy processes being gone, and the end."""
    observer = Observer()
    due: list[float] = []
    hanging = root / "bench_stop" / "hanging"
    hanging.unlink(missing_ok=True)

    def after_episode_start(delay_s: float) -> Callable[[], bool]:
        def should_stop() -> bool:
            if not due and observer.episode_started is not None:
                due.append(observer.episode_started + delay_s)
            return bool(due) and time.monotonic() >= due[0]

        return should_stop

    def after_hang(delay_s: float) -> Callable[[], bool]:
        def should_stop() -> bool:
            if not due and hanging.exists():
                due.append(float(hanging.read_text()) + delay_s)
            return bool(due) and time.monotonic() >= due[0]

        return should_stop

    def after_start(delay_s: float) -> Callable[[], bool]:
        due.append(observer.started + delay_s)
        return lambda: time.monotonic() >= due[0]

    policy, spec_kwargs, should_stop = {
        "reset": ("HangingReset", {"startup_timeout_s": 120.0}, after_episode_start(2.0)),
        "step": ("HangingStep", {"step_timeout_s": 120.0}, after_hang(1.0)),
        "startup": ("HangingStartup", {}, after_start(3.0)),
        "wall_time": ("HangingStartup", {"wall_time_s": 3.0}, lambda: False),
    }[case]
    if case == "wall_time":
        due.append(observer.started + 3.0)
    spec = JobSpec(
        task=PUSH,
        robot_id=1,
        policy_class=f"bench_stop.policies.{policy}",
        n_episodes=1,
        clock=ClockMode.FAST,
        episode_length=300,
        **spec_kwargs,
    )
    done = threading.Event()
    gone: list[float] = []
    watcher = threading.Thread(target=_watch_gone, args=(done, gone), daemon=True)
    watcher.start()
    runner = JobRunner(
        spec,
        out,
        launch=PolicyLaunch(python_path=[root]),
        observer=observer,
        should_stop=should_stop,
    )
    outcome = runner.run()
    returned = time.monotonic()
    done.set()
    watcher.join(5)
    end = gone[0] if gone else returned
    return end - due[0], f"{outcome.status.value}: {outcome.message}"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=5)
    parser.add_argument("--hog", action="store_true", help="keep one core busy meanwhile")
    parser.add_argument("--cases", nargs="+", default=["reset", "step", "startup", "wall_time"])
    args = parser.parse_args()

    root = Path(tempfile.mkdtemp(prefix="bench-stop-"))
    package = root / "bench_stop"
    package.mkdir()
    (package / "__init__.py").write_text("")
    (package / "policies.py").write_text(textwrap.dedent(_POLICIES))
    hog = None
    if args.hog:
        hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    load = MachineLoad()
    try:
        print(f"stop latency, {args.reps} reps per case{', one core kept busy' if hog else ''}")
        print(f"{'case':<10} {'p50 s':>7} {'max s':>7}  outcome")
        for case in args.cases:
            latencies = []
            outcome = ""
            for rep in range(args.reps):
                seconds, outcome = run_case(case, root, root / f"out-{case}-{rep}")
                latencies.append(seconds)
            print(
                f"{case:<10} {statistics.median(latencies):7.3f} {max(latencies):7.3f}  {outcome}"
            )
        print("target: each stop acts within 1 s of being due (the worker's aim)")
        print(load.report())
    finally:
        if hog is not None:
            hog.kill()
            hog.wait()
    print_footer()


if __name__ == "__main__":
    main()
