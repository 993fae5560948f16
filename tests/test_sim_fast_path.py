"""SimRobot's tick (physics step deferred, observation read on demand) against the
simulator's own ``TriFingerPlatform.append_desired_action``: bit for bit.

Two robots start from the same world; one ticks through ``SimRobot``, the other through
the simulator's unmodified tick (``SimulatorTicks``). Whatever is asked of both, at
whichever ticks, the answers must be byte-identical, and so must the worlds.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from policies import DETERMINISTIC, write_policy

from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.tasks import INITIAL_FINGER_POSITION
from trifinger_cluster.worker.backend import Action, CameraObservation, RobotObservation
from trifinger_cluster.worker.resets import load_cube_reset_trajectory, move_fingers_to_initial
from trifinger_cluster.worker.sim_backend import SimRobot


class SimulatorTicks:
    """A SimRobot's world ticked by ``TriFingerPlatform.append_desired_action`` itself
    (with its log and its per-tick observation), read through the platform's getters."""

    def __init__(self, robot: SimRobot) -> None:
        self.sim = robot
        self.robot_id = robot.robot_id
        self.world = robot._platform

    def append_desired_action(self, action: Action) -> int:
        sim_action = self.world.Action(torque=action.torque, position=action.position)
        return int(self.world.append_desired_action(sim_action))

    def get_robot_observation(self, t: int) -> RobotObservation:
        observation = self.world.get_robot_observation(t)
        return RobotObservation(
            position=np.asarray(observation.position),
            velocity=np.asarray(observation.velocity),
            torque=np.asarray(observation.torque),
            tip_force=np.asarray(observation.tip_force),
        )

    def __getattr__(self, name: str) -> Any:
        # camera conversion, kinematics, time index: read-only, as SimRobot does them
        return getattr(self.sim, name)


def assert_same_robot(a: RobotObservation, b: RobotObservation, where: str) -> None:
    for name in ("position", "velocity", "torque", "tip_force"):
        x, y = getattr(a, name), getattr(b, name)
        assert x.dtype == y.dtype and x.tobytes() == y.tobytes(), f"{where}: {name} {x} != {y}"


def assert_same_camera(a: CameraObservation, b: CameraObservation, where: str) -> None:
    assert a.timestamp_s == b.timestamp_s, where
    assert a.object_pose.confidence == b.object_pose.confidence, where
    assert a.object_pose.position.tobytes() == b.object_pose.position.tobytes(), where
    assert a.object_pose.orientation.tobytes() == b.object_pose.orientation.tobytes(), where


def assert_same_world(fast: SimRobot, reference: SimulatorTicks, where: str) -> None:
    """The worlds themselves: cube state and joint states (the pending step taken)."""
    ours, theirs = fast.platform.cube.get_state(), reference.world.cube.get_state()
    for x, y in zip(ours, theirs, strict=True):
        assert np.asarray(x).tobytes() == np.asarray(y).tobytes(), where
    for x, y in zip(fast._joint_state(), reference.sim._joint_state(), strict=True):
        assert x.tobytes() == y.tobytes(), where


@pytest.fixture
def pair() -> Any:
    fast, other = SimRobot(1), SimRobot(1)
    yield fast, SimulatorTicks(other)
    fast.shutdown()
    other.shutdown()


def drive(
    robots: tuple[SimRobot, SimulatorTicks],
    action: Action,
    ticks: int,
    read_every: int,
    finish_ticks: bool = False,
):
    """Both robots get ``action`` for ``ticks``; every ``read_every``-th tick both are
    asked for their observations, which must agree. With ``finish_ticks`` each tick's
    physics is taken right after the tick, as the realtime pacing does between slots
    (and the observation read after it). Returns how many were compared."""
    compared = 0
    for i in range(ticks):
        t_fast, t_ref = (robot.append_desired_action(action) for robot in robots)
        assert t_fast == t_ref
        if finish_ticks:
            robots[0].finish_tick()
        if read_every and i % read_every == read_every - 1:
            where = f"tick {t_fast}"
            fast_obs, ref_obs = (robot.get_robot_observation(t_fast) for robot in robots)
            assert_same_robot(fast_obs, ref_obs, where)
            cameras = [robot.get_camera_observation(t_fast) for robot in robots]
            assert_same_camera(*cameras, where)
            compared += 1
    return compared


def test_every_observation_and_the_world_match_the_simulators_own_tick(pair) -> None:
    fast, reference = pair
    rng = np.random.default_rng(7)
    home = Action(position=np.array(INITIAL_FINGER_POSITION))
    assert drive(pair, home, 300, read_every=1) == 300
    # torques, float64 and float32, observed every tick, every step, or never
    for read_every in (1, 20, 0):
        for dtype in (np.float64, np.float32):
            torque = rng.uniform(-0.397, 0.397, size=9).astype(dtype)
            drive(pair, Action(torque=torque), 120, read_every)
    # fingertips pressed into the floor: contacts, tip forces, the PD controller at work
    floor = Action(position=np.zeros(9))
    assert drive(pair, floor, 400, read_every=25) == 16
    assert np.max(fast.get_robot_observation(fast.get_current_timeindex()).tip_force) > 0.2
    # a partial position target (NaN joints get no PD torque) on top of a torque
    partial = Action(torque=np.full(9, 0.05), position=np.array([np.nan, 0.9, -1.7] * 3))
    drive(pair, partial, 150, read_every=10)
    # the cube reset trajectory (a new action every tick) pushes the cube about
    trajectory = load_cube_reset_trajectory()[:1500]
    for i, position in enumerate(trajectory):
        drive(pair, Action(position=position), 1, read_every=1 if i % 100 == 0 else 0)
    assert_same_world(fast, reference, "after the trajectory")
    # reaching into the world between ticks (as tests do) sees the simulator's state...
    for robot in (fast.platform, reference.world):
        robot.cube.set_state([0.05, 0.02, 0.0330], [0.0, 0.0, 0.0, 1.0])
    t = fast.get_current_timeindex()
    # ...and the observation of the tick before it stays that tick's
    assert_same_robot(
        fast.get_robot_observation(t), reference.get_robot_observation(t), "after set_state"
    )
    # the observation of t + 1 (the world after t's step), as SimFinger gives it
    assert_same_robot(
        fast.get_robot_observation(t + 1), reference.get_robot_observation(t + 1), "at t + 1"
    )
    drive(pair, home, 400, read_every=50)
    # the realtime pacing finishes every tick between slots: still the same answers
    for read_every in (1, 20):
        torque = rng.uniform(-0.397, 0.397, size=9)
        drive(pair, Action(torque=torque), 120, read_every, finish_ticks=True)
    assert_same_world(fast, reference, "at the end")
    # the comparison has teeth: the cube and the fingers really moved
    assert np.linalg.norm(np.asarray(fast.platform.cube.get_state()[0])[:2]) > 0.01


def test_an_episode_of_the_control_loop_is_bit_identical(tmp_path, pair, run_episodes) -> None:
    fast, reference = pair
    policy = write_policy(tmp_path, DETERMINISTIC)
    records = []
    for robot in (fast, reference):
        holding = move_fingers_to_initial(robot)
        (record,) = run_episodes(policy, episode_length=40, robot=robot, holding=holding)
        assert record.end is EpisodeEnd.COMPLETED, record.message
        records.append(record)
    ours, theirs = records
    assert ours.observations.tobytes() == theirs.observations.tobytes()
    assert ours.rewards.tobytes() == theirs.rewards.tobytes()
    np.testing.assert_array_equal(ours.t_obs, theirs.t_obs)
    assert np.ptp(ours.observations, axis=0).max() > 0.01
    assert_same_world(fast, reference, "after the episode")
