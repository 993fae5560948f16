"""Fixtures for the robot-side tests: real simulated robots and real policy processes.

Every robot and every policy process a test starts is shut down after it, also when the
test fails; outputs go to the test's own ``tmp_path``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from typing import IO, Any

import pytest

# Defined once for the whole session: one PostgreSQL server, not one per test module.
from pg import cluster_database_url, postgres_server, postgres_url  # noqa: F401
from policies import PolicyDir
from server_fixtures import cluster, database_url, make_cluster  # noqa: F401

# The run's own report: test-times.json, the skipped tests, CI=true failing on a missing part.
from suite_report import (  # noqa: F401
    pytest_collectreport,
    pytest_make_collect_report,
    pytest_runtest_logreport,
    pytest_runtest_makereport,
    pytest_sessionfinish,
    pytest_terminal_summary,
)

from trifinger_cluster.datasets.records import EpisodeRecord
from trifinger_cluster.policy_interface.tasks import PUSH, Task
from trifinger_cluster.worker.backend import Action
from trifinger_cluster.worker.control_loop import ControlLoop, FastClock, RealtimeClock
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.pacing import PacedRobot
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.resets import hold_position, move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot

RobotFactory = Callable[..., tuple[SimRobot, Action]]

PolicyStarter = Callable[..., PolicyProcess]


def pytest_configure(config: pytest.Config) -> None:
    """With pytest-xdist, each worker process and all it starts keep to one CPU of their
    own, as on a machine of their own. Otherwise every fast-clock job of every worker
    would pin itself to the same CPU (``cpu_affinity.shared_cpu``: the last one) and
    leave the others idle. Tests that need the machine's CPUs are marked ``serial`` and
    run without xdist (scripts/test.sh)."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if worker is None:
        return
    allowed = sorted(os.sched_getaffinity(0))
    os.sched_setaffinity(0, {allowed[int(worker.removeprefix("gw")) % len(allowed)]})


#: The modules that take longest (module seconds of the parallel phase, BENCHMARKS.md
#: "Issue 27"), longest first. pytest-xdist hands each worker process modules in
#: collection order as it finishes others: these come first, longest first, so that the
#: short modules at the end fill the last minutes of both workers (longest processing
#: time first). Spread over the run instead, one of them started 28 minutes in and kept
#: one worker busy 72 s after the other had finished. A stale list only costs time.
SLOWEST_MODULES = (
    "test_api_outage.py",
    "test_api_fuzz.py",
    "test_collection_live.py",
    "test_run_job.py",
    "test_campaign_live.py",
    "test_broker_outage.py",
    "test_video_live.py",
    "test_cluster_faults.py",
    "test_hostile_policies.py",
    "test_job_order.py",
    "test_claim_ahead_worker.py",
    "test_robot_worker.py",
    "test_policy_pipes.py",
    "test_db_backup.py",
    "test_submit_cli.py",
    "test_cluster_up.py",
    "test_user_mistakes.py",
    "test_collections_server.py",
)


def slowest_first(modules: list[str]) -> list[str]:
    """``modules`` with :data:`SLOWEST_MODULES` first, in that order."""
    slow = [name for name in SLOWEST_MODULES if name in modules]
    return slow + [name for name in modules if name not in slow]


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    modules = slowest_first(list(dict.fromkeys(item.path.name for item in items)))
    rank = {name: i for i, name in enumerate(modules)}
    items.sort(key=lambda item: rank[item.path.name])  # stable: a module's order is kept


@pytest.fixture
def make_robot() -> Iterator[RobotFactory]:
    """``make_robot(robot_id=1, render_cameras=False, faults=(), reset_ticks=500)`` gives a
    fresh SimRobot with the fingers at the start pose and the action it holds."""
    robots: list[SimRobot] = []

    def make(
        robot_id: int = 1,
        render_cameras: bool = False,
        faults: tuple[Any, ...] = (),
        reset_ticks: int = 500,
    ) -> tuple[SimRobot, Action]:
        robot = SimRobot(robot_id, render_cameras=render_cameras)
        robots.append(robot)
        for fault in faults:
            robot.inject_fault(fault)
        holding = move_fingers_to_initial(robot, reset_ticks)
        return robot, holding

    yield make
    for robot in robots:
        robot.shutdown()


@pytest.fixture
def start_policy() -> Iterator[PolicyStarter]:
    """``start_policy(policy_dir, task=PUSH, episode_length=20, **PolicyProcess.start
    kwargs)``: a running policy process whose stdout/stderr go to ``user_stdout.txt`` /
    ``user_stderr.txt`` in the policy directory."""
    processes: list[PolicyProcess] = []
    files: list[IO[bytes]] = []

    def start(
        policy: PolicyDir, task: Task = PUSH, episode_length: int = 20, **kwargs: Any
    ) -> PolicyProcess:
        stdout = (policy.path / "user_stdout.txt").open("wb")
        stderr = (policy.path / "user_stderr.txt").open("wb")
        files.extend((stdout, stderr))
        process = PolicyProcess.start(
            task,
            policy.class_path,
            episode_length,
            python_path=[policy.path],
            stdout=stdout,
            stderr=stderr,
            **kwargs,
        )
        processes.append(process)
        return process

    yield start
    for process in processes:
        process.shutdown()
    for handle in files:
        handle.close()


@pytest.fixture
def run_episodes(
    make_robot: RobotFactory, start_policy: PolicyStarter
) -> Callable[..., list[EpisodeRecord]]:
    """Run ``n_episodes`` of a policy on a fresh robot through the real control loop.

    ``clock`` is ``"fast"`` (charging as given), or ``"realtime"``. The fingers go back
    to the start pose before every episode, as the job runner does (no cube reset)."""

    def run(
        policy: PolicyDir,
        task: Task = PUSH,
        episode_length: int = 20,
        n_episodes: int = 1,
        clock: str = "fast",
        charge_policy_time: bool = False,
        robot: SimRobot | None = None,
        holding: Action | None = None,
        render_cameras: bool = False,
        step_timeout_s: float = 10.0,
    ) -> list[EpisodeRecord]:
        process = start_policy(policy, task, episode_length, step_timeout_s=step_timeout_s)
        if robot is None:
            # With cameras every 100 ticks cost a rendered frame: a short settle is enough.
            robot, holding = make_robot(
                render_cameras=render_cameras, reset_ticks=1 if render_cameras else 500
            )
        assert holding is not None
        records = []
        for index in range(n_episodes):
            if index:
                holding = hold_position(robot, holding.position, 500)
            process.reset(index)
            if clock == "fast":
                loop = ControlLoop(
                    task, robot, process, FastClock(charge_policy_time), episode_length
                )
            else:
                paced = PacedRobot(robot)
                loop = ControlLoop(task, paced, process, RealtimeClock(paced), episode_length)
            records.append(loop.run_episode(index, goal_for(task, robot.robot_id, index), holding))
        return records

    return run
