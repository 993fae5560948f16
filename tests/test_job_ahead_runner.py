"""A job claimed ahead, at the runner: its policy starts and waits off the CPU of the
episode still running, moves to the loop's CPU when the robot is handed over, and never
moves a robot that is not handed over; the wait does not count in its wall time.

Real parts: the bundled scripted Push policy in its own process, the simulator.
"""

from __future__ import annotations

import os
import threading
from pathlib import Path

import pytest
from policies import SCRIPTED_PUSH_CLASS, SCRIPTED_PUSH_DIR
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.protocol.names import ClockMode, JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.backend import RobotBackend
from trifinger_cluster.worker.cpu_affinity import background_cpus, shared_cpu
from trifinger_cluster.worker.job import JobRunner, JobSpec, PolicyLaunch, sim_robot_factory
from trifinger_cluster.worker.process_tree import thread_children

LOOP_CPU = shared_cpu()
pytestmark = [
    # alone on the machine, with all its CPUs (a parallel run gives each worker one)
    pytest.mark.serial,
    pytest.mark.skipif(
        LOOP_CPU is None, reason=missing_on_host("two CPUs (to place a policy apart)")
    ),
]


def _spec(wall_time_s: float | None = None) -> JobSpec:
    return JobSpec(
        task=PUSH,
        robot_id=1,
        policy_class=SCRIPTED_PUSH_CLASS,
        n_episodes=1,
        clock=ClockMode.FAST,
        episode_length=60,
        wall_time_s=wall_time_s,
    )


def _policy_cpus(before: set[int]) -> set[int]:
    """The CPUs of the policy process the runner (in this thread) started: this thread's
    one child not in ``before`` (what earlier tests of this process left running)."""
    (policy,) = set(thread_children(threading.get_native_id())) - before
    return os.sched_getaffinity(policy)


def test_the_policy_waits_off_the_loop_cpu_and_joins_it_when_handed_over(tmp_path: Path) -> None:
    seen: dict[str, set[int]] = {}
    make_robot = sim_robot_factory()
    before = set(thread_children(threading.get_native_id()))

    def await_robot() -> bool:
        seen["waiting"] = _policy_cpus(before)
        return True

    def robot_factory(robot_id: int, render_cameras: bool) -> RobotBackend:
        seen["handed_over"] = _policy_cpus(before)
        return make_robot(robot_id, render_cameras)

    runner = JobRunner(
        _spec(),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]),
        robot_factory=robot_factory,
        await_robot=await_robot,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    assert seen["waiting"] == background_cpus()
    assert LOOP_CPU not in seen["waiting"]
    assert seen["handed_over"] == {LOOP_CPU}


def test_a_robot_not_handed_over_is_never_touched(tmp_path: Path) -> None:
    robots: list[int] = []

    def robot_factory(robot_id: int, render_cameras: bool) -> RobotBackend:
        robots.append(robot_id)
        return sim_robot_factory()(robot_id, render_cameras)

    runner = JobRunner(
        _spec(),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]),
        robot_factory=robot_factory,
        await_robot=lambda: False,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.CANCELLED
    assert "not handed over" in outcome.message
    assert robots == [] and runner.self_test is None and runner.records == []


#: the job's wall time in the test below: room for the reset and a 60-step episode after
#: the wait also on a loaded machine (8 s was too little once, a CI run in four)
AHEAD_WALL_TIME_S = 15.0


def test_the_wait_for_the_robot_is_not_wall_time(tmp_path: Path) -> None:
    waited = threading.Event()

    def await_robot() -> bool:
        waited.wait(AHEAD_WALL_TIME_S + 1.0)  # longer than the job's whole wall time
        return True

    runner = JobRunner(
        _spec(wall_time_s=AHEAD_WALL_TIME_S),
        tmp_path / "out",
        launch=PolicyLaunch(python_path=[SCRIPTED_PUSH_DIR]),
        await_robot=await_robot,
    )
    outcome = runner.run()
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
