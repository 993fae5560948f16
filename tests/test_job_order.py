"""The job order of the seed with policies that really move the cube.

After every episode, the last one included, the cube is moved off the barrier; only
then the self-test runs, then the cube is re-centred (on a real robot; a simulated
robot's world ends with the job). A healthy robot passes its
self-test whatever the policy did: the bundled scripted Push policy (pushes the cube to
the goal) and a random-torque policy (knocks it about), on every robot id 1-8.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest
from policies import (
    RANDOM_TORQUE,
    SCRIPTED_PUSH_CLASS,
    SCRIPTED_PUSH_DIR,
    write_policy,
)

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.control_loop import ClockMode, StepProgress
from trifinger_cluster.worker.job import (
    JobOutcome,
    JobSpec,
    PolicyLaunch,
    run_job,
)
from trifinger_cluster.worker.resets import CUBE_RESET_STRIDE, CUBE_RESET_TRAJECTORY_LENGTH
from trifinger_cluster.worker.sim_backend import SimRobot

CUBE_RESET_TICKS = CUBE_RESET_TRAJECTORY_LENGTH // CUBE_RESET_STRIDE


#: Where :class:`Recorder` puts the cube at each episode's end when asked to: a face
#: against the barrier (arena radius 0.195 m, half side 0.0325 m). From there the cube
#: reset brings it to ~0.075 m from the centre, with either OpenBLAS kernel.
CUBE_AT_BARRIER = (0.16, 0.0, 0.0325)
#: Off the barrier: the cube's centre this close to the arena's centre.
OFF_THE_BARRIER_M = 0.12


def cube_xy_distance(robot: SimRobot) -> float:
    position, _ = robot.platform.cube.get_state()
    return float(np.linalg.norm(np.asarray(position)[:2]))


class Recorder:
    """Observer and robot factory in one: when did what happen, in robot ticks.

    With ``cube_to_barrier``, each episode's end puts the cube against the barrier, so
    that what the reset does is seen whatever the policy did (a contact-rich push ends
    differently on another CPU or BLAS kernel)."""

    def __init__(self, cube_to_barrier: bool = False) -> None:
        self.robot: SimRobot | None = None
        self.events: list[tuple[str, int]] = []
        self.cube_to_barrier = cube_to_barrier
        #: the cube's distance from the centre, in m, at each event that looks at it
        self.cube_distance: dict[str, float] = {}

    def factory(self, robot_id: int, render_cameras: bool) -> SimRobot:
        self.robot = SimRobot(robot_id, render_cameras=render_cameras)
        return self.robot

    def _tick(self) -> int:
        try:
            return -1 if self.robot is None else self.robot.get_current_timeindex()
        except ValueError:  # no action sent yet
            return -1

    def on_status(self, status: JobStatus, message: str) -> None:
        self.events.append((f"status:{status.value}", self._tick()))
        if status is JobStatus.SELF_TEST:
            assert self.robot is not None
            self.cube_distance["self_test"] = cube_xy_distance(self.robot)

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.events.append((f"episode_start:{episode_index}", self._tick()))
        assert self.robot is not None
        self.cube_distance[f"episode_start:{episode_index}"] = cube_xy_distance(self.robot)

    def on_step(self, progress: StepProgress) -> None:
        pass

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        name = f"episode_end:{summary['episode_index']}"
        self.events.append((name, self._tick()))
        if self.cube_to_barrier:
            assert self.robot is not None
            self.robot.platform.cube.set_state(CUBE_AT_BARRIER, (0.0, 0.0, 0.0, 1.0))
            self.cube_distance[name] = cube_xy_distance(self.robot)


def run_moving_job(
    out: Path,
    robot_id: int = 1,
    n_episodes: int = 1,
    episode_length: int = 300,
    policy: str = "scripted",
    recorder: Recorder | None = None,
) -> JobOutcome:
    if policy == "scripted":
        class_path, path = SCRIPTED_PUSH_CLASS, SCRIPTED_PUSH_DIR
    else:
        written = write_policy(out.parent, RANDOM_TORQUE, name=f"random-{robot_id}")
        class_path, path = written.class_path, written.path
    spec = JobSpec(
        task=PUSH,
        robot_id=robot_id,
        policy_class=class_path,
        n_episodes=n_episodes,
        clock=ClockMode.FAST,
        # uncharged: what the cube does must not depend on how busy this machine is
        charge_policy_time=False,
        episode_length=episode_length,
    )
    kwargs: dict[str, Any] = {}
    if recorder is not None:
        kwargs = {"observer": recorder, "robot_factory": recorder.factory}
    return run_job(spec, out, launch=PolicyLaunch(python_path=[path]), **kwargs)


def assert_healthy_success(outcome: JobOutcome) -> None:
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    assert outcome.report["self_test"]["passed"], outcome.report["self_test"]["summary"]


def test_cube_moved_off_the_barrier_after_every_episode_then_self_test(tmp_path: Path) -> None:
    recorder = Recorder(cube_to_barrier=True)
    outcome = run_moving_job(tmp_path / "out", n_episodes=2, episode_length=750, recorder=recorder)
    assert_healthy_success(outcome)
    names = [name for name, _ in recorder.events]
    ticks = dict(recorder.events)
    assert names.index("episode_end:0") < names.index("episode_start:1")
    assert names.index("episode_end:1") < names.index("status:self_test")
    # the reset trajectory ran between the episodes *and* after the last one
    assert ticks["episode_start:1"] - ticks["episode_end:0"] >= CUBE_RESET_TICKS
    assert ticks["status:self_test"] - ticks["episode_end:1"] >= CUBE_RESET_TICKS
    # each episode left the cube against the barrier; the reset moved it off, before the
    # next episode and before the self-test
    distance = recorder.cube_distance
    assert distance["episode_end:0"] > OFF_THE_BARRIER_M < distance["episode_end:1"]
    assert distance["episode_start:1"] < OFF_THE_BARRIER_M, distance
    assert distance["self_test"] < OFF_THE_BARRIER_M, distance


@pytest.mark.parametrize("robot_id", range(1, 9))
def test_scripted_push_job_succeeds_on_every_robot(tmp_path: Path, robot_id: int) -> None:
    outcome = run_moving_job(tmp_path / "out", robot_id=robot_id)
    assert_healthy_success(outcome)


def test_random_torque_job_leaves_a_healthy_robot(tmp_path: Path) -> None:
    outcome = run_moving_job(tmp_path / "out", n_episodes=2, episode_length=250, policy="random")
    assert_healthy_success(outcome)
