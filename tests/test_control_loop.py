"""The fixed observation-delay control loop, run with real policy processes on PyBullet.

Checks the tick semantics of ``worker/control_loop.py`` (on time, late, later than one
step), what the robot applies on every tick, reproducibility, observations of every
kind, and how bad actions and dying, hanging or raising policies end an episode.
"""

from __future__ import annotations

import gc
import json
import math
from typing import Any

import numpy as np
import pybullet
import pytest
from policies import DETERMINISTIC, ZERO_TORQUE, write_policy

from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord
from trifinger_cluster.policy_interface.spaces import IMAGE_SHAPE, ObservationCodec
from trifinger_cluster.policy_interface.tasks import (
    CUBE_WIDTH_M,
    LIFT,
    PUSH,
    TICKS_PER_STEP,
    Task,
)
from trifinger_cluster.worker.backend import Action
from trifinger_cluster.worker.control_loop import ControlLoop, FastClock
from trifinger_cluster.worker.goals import goal_for
from trifinger_cluster.worker.resets import hold_position
from trifinger_cluster.worker.sim_backend import SimRobot

#: how long an episode whose policy hangs (a 100 s sleep) may take to end at its step
#: timeout here: a wide margin for a loaded machine, far below the hang; the property is
#: that the timeout acts, not how fast (bench/stop_latency.py times the worker's stops)
TIMED_OUT_WITHIN_S = 20.0


class RecordingRobot:
    """The real SimRobot, plus a log of the action commanded on every tick.

    Not a stand-in: every call goes to the simulator; it only remembers what it passed on.
    """

    def __init__(self, robot: SimRobot) -> None:
        self.robot = robot
        self.robot_id = robot.robot_id
        #: tick -> the action commanded (copied)
        self.commanded: dict[int, Action] = {}

    def append_desired_action(self, action: Action) -> int:
        t = self.robot.append_desired_action(action)
        self.commanded[t] = Action(
            torque=None if action.torque is None else np.array(action.torque, copy=True),
            position=None if action.position is None else np.array(action.position, copy=True),
        )
        return t

    def __getattr__(self, name: str) -> Any:
        return getattr(self.robot, name)


def unflatten(task: Task, flat: np.ndarray) -> dict[str, Any]:
    return ObservationCodec(task).unflatten(np.asarray(flat, dtype=np.float64))


def assert_holds(robot: RecordingRobot, ticks: range, torque: np.ndarray | None) -> None:
    """Every tick in ``ticks`` was commanded ``torque`` (None: the position-hold action)."""
    assert len(ticks) > 0
    for t in ticks:
        action = robot.commanded[t]
        if torque is None:
            assert action.position is not None, f"tick {t}: not the position hold"
        else:
            assert action.position is None, f"tick {t}: position control"
            np.testing.assert_array_equal(action.torque, torque, err_msg=f"tick {t}")


# -- tick semantics on the fast clock, charging off ------------------------------------


@pytest.mark.parametrize("task", [PUSH, LIFT], ids=["push", "lift"])
def test_on_time_steps_follow_the_fixed_delay(tmp_path, run_episodes, task):
    policy = write_policy(tmp_path, ZERO_TORQUE, task=task.name.value)
    (record,) = run_episodes(policy, task=task, episode_length=25)
    assert record.end is EpisodeEnd.COMPLETED, record.message
    assert record.n_steps == 25
    assert np.all(record.late_ticks == 0)
    np.testing.assert_array_equal(record.t_action, record.t_obs + task.obs_action_delay + 1)
    np.testing.assert_array_equal(np.diff(record.t_obs), TICKS_PER_STEP)
    assert np.all(record.policy_latency_s > 0)
    assert record.observations.shape == (25, ObservationCodec(task).size)
    assert record.observations.dtype == np.float32


def test_robot_applies_previous_action_until_the_delay_then_the_new_one(
    tmp_path, make_robot, run_episodes
):
    # a(k) = 0.01 (k + 1) on every joint: each step's torque is distinctive.
    policy = write_policy(tmp_path, "return np.full(9, 0.01 * (self.step + 1))")
    sim, holding = make_robot()
    robot = RecordingRobot(sim)
    (record,) = run_episodes(policy, episode_length=20, robot=robot, holding=holding)
    assert record.end is EpisodeEnd.COMPLETED, record.message
    d = PUSH.obs_action_delay
    for k, t_obs in enumerate(record.t_obs):
        previous = None if k == 0 else np.full(9, 0.01 * k)
        assert_holds(robot, range(t_obs + 1, t_obs + d + 1), previous)
        assert_holds(
            robot, range(t_obs + d + 1, t_obs + TICKS_PER_STEP + 1), np.full(9, 0.01 * (k + 1))
        )
    # What the policy observes at step k+1: the torque the robot applied at that tick,
    # i.e. a(k) minus the simulator's safety damping of the observed joint velocity.
    kd = sim.platform.simfinger.safety_kd
    for k in range(record.n_steps - 1):
        observation = unflatten(PUSH, record.observations[k + 1])
        robot_obs = observation["robot_observation"]
        applied = 0.01 * (k + 1) - kd * robot_obs["velocity"]
        np.testing.assert_allclose(robot_obs["torque"], applied, rtol=0, atol=1e-5)
        np.testing.assert_allclose(observation["action"], 0.01 * (k + 1), rtol=1e-6)
    # Step 0 saw the position hold's torques, not a torque of the policy.
    first = unflatten(PUSH, record.observations[0])
    np.testing.assert_array_equal(first["action"], np.zeros(9))


def test_fast_clock_without_charging_is_bit_reproducible(tmp_path, run_episodes):
    policy = write_policy(tmp_path, DETERMINISTIC)
    first = run_episodes(policy, episode_length=30, n_episodes=2)
    second = run_episodes(policy, episode_length=30, n_episodes=2)
    for a, b in zip(first, second, strict=True):
        assert a.end is b.end is EpisodeEnd.COMPLETED
        np.testing.assert_array_equal(a.observations, b.observations)
        np.testing.assert_array_equal(a.rewards, b.rewards)
        np.testing.assert_array_equal(a.actions, b.actions)
        np.testing.assert_array_equal(a.t_obs, b.t_obs)
        np.testing.assert_array_equal(a.goal.position, b.goal.position)
    # ...and the comparison has teeth: the robot moved, and the episodes differ.
    assert np.ptp(first[0].observations, axis=0).max() > 0.01
    assert not np.array_equal(first[0].observations, first[1].observations)


def test_a_collected_robot_leaves_the_next_robots_world_alone(make_robot):
    # PyBullet reuses client ids; the simulator's objects remove their bodies in
    # __del__, which for a robot shut down earlier and collected later would hit the
    # world that now has its id (it took away the table: the cube sank 1 cm).
    old, _ = make_robot(reset_ticks=10)
    old.shutdown()
    robot, holding = make_robot()
    client = robot.platform.simfinger._pybullet_client_id
    bodies = pybullet.getNumBodies(physicsClientId=client)
    del old
    gc.collect()
    assert pybullet.getNumBodies(physicsClientId=client) == bodies
    hold_position(robot, holding.position, 1000)
    z = robot.get_camera_observation(robot.get_current_timeindex()).object_pose.position[2]
    assert z == pytest.approx(CUBE_WIDTH_M / 2, abs=0.002)


# -- charging the policy's compute time --------------------------------------------


def charged_ticks(record: EpisodeRecord) -> np.ndarray:
    return np.array([math.ceil(s * 1000) for s in record.policy_latency_s])


@pytest.mark.parametrize("sleep_ms", [15, 30])
def test_fast_clock_charges_a_slow_policy_as_ticks(tmp_path, make_robot, run_episodes, sleep_ms):
    policy = write_policy(
        tmp_path, f"time.sleep({sleep_ms / 1000})\nreturn np.full(9, 0.01 * (self.step + 1))"
    )
    sim, holding = make_robot()
    robot = RecordingRobot(sim)
    (record,) = run_episodes(
        policy, episode_length=12, robot=robot, holding=holding, charge_policy_time=True
    )
    assert record.end is EpisodeEnd.COMPLETED, record.message
    d = PUSH.obs_action_delay
    ticks = charged_ticks(record)
    assert np.all(ticks >= sleep_ms)
    # The robot holds still for the first action (robot_interfaces): nothing is charged,
    # the step is on time.
    ticks[0] = d
    # Every step is late by exactly the charged ticks beyond the delay.
    np.testing.assert_array_equal(record.late_ticks, ticks - d)
    assert np.all(record.late_ticks[1:] >= sleep_ms - d)
    np.testing.assert_array_equal(record.t_action, record.t_obs + ticks + 1)
    # The next observation is at t_obs + 20, or right after a later arrival.
    np.testing.assert_array_equal(np.diff(record.t_obs), np.maximum(20, ticks[:-1] + 1))
    if sleep_ms == 15:
        # after step 0 (awaited) the on-time branch is taken too: not on most steps, since
        # a loaded machine makes many a 15 ms sleep plus its round trip cost over 19 ticks
        assert np.any(np.diff(record.t_obs)[1:] == 20), np.diff(record.t_obs)
    else:
        assert np.all(np.diff(record.t_obs)[1:] > 20)
    # The robot held the previous action until the arrival tick, then applied the new one.
    for k, t_obs in enumerate(record.t_obs):
        previous = None if k == 0 else np.full(9, 0.01 * k)
        assert_holds(robot, range(t_obs + 1, t_obs + ticks[k] + 1), previous)
        end = max(t_obs + TICKS_PER_STEP, t_obs + ticks[k] + 1)
        assert_holds(robot, range(t_obs + ticks[k] + 1, end + 1), np.full(9, 0.01 * (k + 1)))


def test_fast_clock_without_charging_never_makes_a_slow_policy_late(tmp_path, run_episodes):
    policy = write_policy(tmp_path, "time.sleep(0.015)\nreturn np.zeros(9)")
    (record,) = run_episodes(policy, episode_length=10, charge_policy_time=False)
    assert record.end is EpisodeEnd.COMPLETED
    assert np.all(record.policy_latency_s >= 0.015)
    assert np.all(record.late_ticks == 0)
    np.testing.assert_array_equal(np.diff(record.t_obs), TICKS_PER_STEP)


def test_lift_charges_against_its_short_delay(tmp_path, run_episodes):
    # 5 ms is far within Push's 10 ticks but beyond Lift's 2.
    policy = write_policy(tmp_path, "time.sleep(0.005)\nreturn np.zeros(9)", task="lift")
    (record,) = run_episodes(policy, task=LIFT, episode_length=10, charge_policy_time=True)
    assert record.end is EpisodeEnd.COMPLETED
    ticks = charged_ticks(record)
    assert record.late_ticks[0] == 0, "the first action is awaited, not charged"
    np.testing.assert_array_equal(record.late_ticks[1:], ticks[1:] - LIFT.obs_action_delay)
    assert np.all(record.late_ticks[1:] >= 3)


def test_realtime_clock_records_a_slow_policy_as_late(tmp_path, run_episodes):
    policy = write_policy(tmp_path, "time.sleep(0.03)\nreturn np.zeros(9)")
    (record,) = run_episodes(policy, episode_length=6, clock="realtime")
    assert record.end is EpisodeEnd.COMPLETED, record.message
    # The robot kept ticking for ~30 ms while the policy slept, from step 1 on; for the
    # first action it held still and the episode's clock started on its arrival.
    assert record.late_ticks[0] == 0
    assert np.all(record.late_ticks[1:] > 0)
    assert np.median(record.late_ticks[1:]) >= 15
    assert np.diff(record.t_obs)[0] == TICKS_PER_STEP
    assert np.all(np.diff(record.t_obs)[1:] > TICKS_PER_STEP)
    np.testing.assert_array_equal(
        record.late_ticks, record.t_action - (record.t_obs + PUSH.obs_action_delay + 1)
    )


def test_should_stop_cancels_the_episode(tmp_path, make_robot, start_policy):
    policy = write_policy(tmp_path, ZERO_TORQUE)
    process = start_policy(policy)
    robot, holding = make_robot()
    calls = []

    def should_stop() -> bool:
        calls.append(1)
        return len(calls) > 5

    loop = ControlLoop(PUSH, robot, process, FastClock(False), 20, should_stop=should_stop)
    process.reset(0)
    record = loop.run_episode(0, goal_for(PUSH, 1, 0), holding)
    assert record.end is EpisodeEnd.CANCELLED
    assert record.message == "cancelled at step 5"
    assert record.n_steps == 5


# -- observations ------------------------------------------------------------------


DESCRIBE_OBSERVATION = """
def describe(value):
    if isinstance(value, dict):
        return {"keys": list(value), "items": {k: describe(v) for k, v in value.items()}}
    if isinstance(value, tuple):
        return {"tuple": [describe(v) for v in value]}
    return {"type": type(value).__name__, "dtype": str(value.dtype), "shape": list(value.shape)}


def flat_leaves(value, prefix=""):
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            out.update(flat_leaves(v, prefix + "/" + k))
        return out
    return {prefix: value}
"""


#: The key order of the reference environment's dict observation (its insertion order,
#: which a policy iterating the dict sees; the spaces and the flat layout are sorted).
TOP_KEYS = ["robot_observation", "camera_observation", "action", "desired_goal", "achieved_goal"]
ROBOT_KEYS = [
    "position",
    "velocity",
    "torque",
    "fingertip_force",
    "fingertip_position",
    "fingertip_velocity",
    "robot_id",
]
CAMERA_KEYS = ["object_position", "object_orientation", "delay", "confidence", "object_keypoints"]
CAMERA_KEYS_WITH_IMAGES = [*CAMERA_KEYS[:4], "images", CAMERA_KEYS[4]]


def test_dict_observations_are_nested_in_reference_order_and_typed(tmp_path, run_episodes):
    body = """
    (POLICY_DIR / f"obs_{self.step}.json").write_text(json.dumps(describe(observation)))
    leaves = flat_leaves(observation)
    np.savez(POLICY_DIR / f"obs_{self.step}.npz", **{k.strip("/"): v for k, v in leaves.items()})
    return np.zeros(9)
    """
    policy = write_policy(
        tmp_path, body, config="PolicyConfig(flatten_obs=False)", extra=DESCRIBE_OBSERVATION
    )
    (record,) = run_episodes(policy, episode_length=3)
    assert record.end is EpisodeEnd.COMPLETED, record.message

    for k in range(3):
        description = json.loads((policy.package_dir / f"obs_{k}.json").read_text())
        assert description["keys"] == TOP_KEYS
        assert description["items"]["robot_observation"]["keys"] == ROBOT_KEYS
        robot = description["items"]["robot_observation"]["items"]
        assert robot["robot_id"]["dtype"] == "int64"
        assert robot["position"] == {"type": "ndarray", "dtype": "float32", "shape": [9]}
        assert robot["fingertip_position"]["shape"] == [3, 3]
        camera = description["items"]["camera_observation"]
        assert camera["keys"] == CAMERA_KEYS
        assert camera["items"]["object_keypoints"]["shape"] == [8, 3]
        assert description["items"]["desired_goal"]["keys"] == ["object_position"]
        leaves = [v for v in camera["items"].values()] + list(robot.values())
        for leaf in leaves:
            assert leaf["dtype"] in ("float32", "int64")
        # The values are what the loop logged for that step.
        received = np.load(policy.package_dir / f"obs_{k}.npz")
        logged = unflatten(PUSH, record.observations[k])
        np.testing.assert_array_equal(
            received["robot_observation/position"], logged["robot_observation"]["position"]
        )
        np.testing.assert_array_equal(
            received["camera_observation/object_position"],
            logged["camera_observation"]["object_position"],
        )
        np.testing.assert_array_equal(
            received["desired_goal/object_position"], goal_for(PUSH, 1, 0).position.astype("f4")
        )
        assert received["robot_observation/robot_id"].tolist() == [1]


def test_lift_dict_observation_has_keypoint_goals(tmp_path, run_episodes):
    body = """
    (POLICY_DIR / f"obs_{self.step}.json").write_text(json.dumps(describe(observation)))
    return np.zeros(9)
    """
    policy = write_policy(
        tmp_path,
        body,
        task="lift",
        config="PolicyConfig(flatten_obs=False)",
        extra=DESCRIBE_OBSERVATION,
    )
    (record,) = run_episodes(policy, task=LIFT, episode_length=2)
    assert record.end is EpisodeEnd.COMPLETED, record.message
    description = json.loads((policy.package_dir / "obs_1.json").read_text())
    for key in ("achieved_goal", "desired_goal"):
        goal = description["items"][key]
        assert goal["keys"] == ["object_keypoints"]
        assert goal["items"]["object_keypoints"]["shape"] == [8, 3]
    assert record.observations.shape == (2, 139)


@pytest.mark.parametrize("flatten_obs", [True, False], ids=["flat", "dict"])
def test_image_observations_on_the_fast_clock(tmp_path, run_episodes, flatten_obs):
    body = """
    (POLICY_DIR / f"obs_{self.step}.json").write_text(json.dumps(describe(observation)))
    if isinstance(observation, tuple):
        images = observation[1]
    else:
        images = observation["camera_observation"]["images"]
    np.save(POLICY_DIR / f"images_{self.step}.npy", images)
    return np.zeros(9)
    """
    policy = write_policy(
        tmp_path,
        body,
        config=f"PolicyConfig(flatten_obs={flatten_obs}, image_obs=True)",
        extra=DESCRIBE_OBSERVATION,
    )
    (record,) = run_episodes(policy, episode_length=3, render_cameras=True)
    assert record.end is EpisodeEnd.COMPLETED, record.message
    image_leaf = {"type": "ndarray", "dtype": "uint8", "shape": list(IMAGE_SHAPE)}
    for k in range(3):
        description = json.loads((policy.package_dir / f"obs_{k}.json").read_text())
        if flatten_obs:
            flat, images = description["tuple"]
            assert flat == {"type": "ndarray", "dtype": "float64", "shape": [97]}
            assert images == image_leaf
        else:
            camera = description["items"]["camera_observation"]
            assert camera["keys"] == CAMERA_KEYS_WITH_IMAGES
            assert camera["items"]["images"] == image_leaf
        images = np.load(policy.package_dir / f"images_{k}.npy")
        assert images.shape == IMAGE_SHAPE and images.dtype == np.uint8
        # Real rendered pictures: not blank, and the three cameras see different things.
        assert images.std() > 5
        assert not np.array_equal(images[0], images[1])


# -- bad actions --------------------------------------------------------------------

BAD_ACTIONS = {
    "nan": (
        "a = np.zeros(9)\nif self.step == 2:\n    a[3] = np.nan\nreturn a",
        EpisodeEnd.INVALID_ACTION,
        2,
        ["step 2", "action[3]", "nan"],
    ),
    "inf": (
        "a = np.zeros(9)\nif self.step == 1:\n    a[0] = -np.inf\nreturn a",
        EpisodeEnd.INVALID_ACTION,
        1,
        ["step 1", "action[0]", "-inf"],
    ),
    "out_of_range": (
        "a = np.zeros(9)\nif self.step == 3:\n    a[5] = 0.5\nreturn a",
        EpisodeEnd.INVALID_ACTION,
        3,
        ["step 3", "action[5] = 0.5 Nm", "0.397"],
    ),
    "barely_out_of_range": (
        "a = np.zeros(9, dtype=np.float32)\nif self.step == 1:\n    a[8] = -0.3971\nreturn a",
        EpisodeEnd.INVALID_ACTION,
        1,
        ["step 1", "action[8] = -0.3971 Nm", "0.397"],
    ),
    "wrong_shape": (
        "return np.zeros(3) if self.step == 1 else np.zeros(9)",
        EpisodeEnd.INVALID_ACTION,
        1,
        ["step 1", "shape (3,)", "(9,)"],
    ),
    "strings": (
        "return np.array(['a'] * 9) if self.step == 2 else np.zeros(9)",
        EpisodeEnd.INVALID_ACTION,
        2,
        ["step 2", "dtype <U1", "float"],
    ),
    "objects": (
        "return np.array([object()] * 9) if self.step == 1 else np.zeros(9)",
        EpisodeEnd.INVALID_ACTION,
        1,
        ["step 1", "dtype object", "float"],
    ),
    "none": (
        "return None if self.step == 1 else np.zeros(9)",
        EpisodeEnd.INVALID_ACTION,
        1,
        ["step 1", "None"],
    ),
}


@pytest.mark.parametrize("case", list(BAD_ACTIONS))
def test_bad_action_ends_the_episode_naming_step_and_value(
    tmp_path, make_robot, run_episodes, case
):
    body, end, step, fragments = BAD_ACTIONS[case]
    policy = write_policy(tmp_path, body)
    sim, holding = make_robot()
    robot = RecordingRobot(sim)
    (record,) = run_episodes(policy, episode_length=10, robot=robot, holding=holding)
    assert record.end is end, record.message
    for fragment in fragments:
        assert fragment in record.message
    # The steps before the bad one are kept; the bad action was never applied.
    assert record.n_steps == step
    assert np.all(np.isfinite(record.actions))
    # The robot ends at zero torque.
    last = max(robot.commanded)
    assert_holds(robot, range(last - TICKS_PER_STEP + 1, last + 1), np.zeros(9))


# -- policies that crash, die or hang ------------------------------------------------


def test_get_action_raising_ends_the_episode_with_the_error(tmp_path, run_episodes):
    body = "if self.step == 2:\n    raise ValueError('the model is confused')\nreturn np.zeros(9)"
    policy = write_policy(tmp_path, body)
    (record,) = run_episodes(policy, episode_length=10)
    assert record.end is EpisodeEnd.POLICY_ERROR
    assert "get_action raised ValueError: the model is confused at step 2" in record.message
    assert "user_stderr.txt" in record.message
    assert record.n_steps == 2
    stderr = (policy.path / "user_stderr.txt").read_text()
    assert "Traceback" in stderr and "the model is confused" in stderr


@pytest.mark.parametrize(
    ("code", "fragment"),
    [("os._exit(3)", "exited with code 3"), ("os.abort()", "killed by SIGABRT")],
    ids=["exit", "abort"],
)
def test_policy_process_dying_ends_the_episode(tmp_path, run_episodes, code, fragment):
    body = f"""
    if self.step == 2:
        import resource
        resource.setrlimit(resource.RLIMIT_CORE, (0, 0))  # no core file for the abort
        {code}
    return np.zeros(9)
    """
    policy = write_policy(tmp_path, body)
    (record,) = run_episodes(policy, episode_length=10)
    assert record.end is EpisodeEnd.POLICY_DIED, record.message
    assert fragment in record.message
    assert "step 2" in record.message
    assert record.n_steps == 2


def test_hanging_policy_times_out(tmp_path, run_episodes):
    policy = write_policy(tmp_path, "if self.step == 1:\n    time.sleep(100)\nreturn np.zeros(9)")
    (record,) = run_episodes(policy, episode_length=10, step_timeout_s=0.5)
    assert record.end is EpisodeEnd.POLICY_TIMEOUT, record.message
    assert "did not answer within 0.5 s" in record.message
    assert "step 1" in record.message
    assert record.n_steps == 1
    assert record.duration_s < TIMED_OUT_WITHIN_S


def test_hanging_policy_times_out_on_the_realtime_clock(tmp_path, run_episodes):
    policy = write_policy(tmp_path, "if self.step == 1:\n    time.sleep(100)\nreturn np.zeros(9)")
    (record,) = run_episodes(policy, episode_length=10, step_timeout_s=0.3, clock="realtime")
    assert record.end is EpisodeEnd.POLICY_TIMEOUT, record.message
    assert "step 1" in record.message
    assert record.n_steps == 1
    assert record.duration_s < TIMED_OUT_WITHIN_S
