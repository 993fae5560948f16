"""Bit-identical compatibility with the reference package ``trifinger_rl_datasets``.

Everything here is compared against the real reference code (``SimTriFingerCubeEnv``,
``TriFingerDatasetEnv``, ``utils.get_keypoints_from_pose``, ``PolicyBase``), with exact
equality: same keys in the same order, same dtypes, same bytes.
"""

from __future__ import annotations

import copy
import dataclasses
import inspect
import socket
import sys
import types
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pybullet
import pytest
import trifinger_rl_datasets
import trifinger_simulation.tasks.move_cube as move_cube
from scipy.spatial.transform import Rotation
from trifinger_rl_datasets import SimTriFingerCubeEnv
from trifinger_rl_datasets import evaluate_sim as ref_evaluate_sim
from trifinger_rl_datasets.utils import get_keypoints_from_pose

from trifinger_cluster.datasets.records import Goal
from trifinger_cluster.policy_interface import policy_base, spaces
from trifinger_cluster.policy_interface.policy_host import PolicyHost, load_policy_class
from trifinger_cluster.policy_interface.tasks import (
    LIFT,
    PUSH,
    TORQUE_LIMIT_NM,
    Task,
)
from trifinger_cluster.policy_interface.wire import FLAG_IMAGES
from trifinger_cluster.worker import metrics
from trifinger_cluster.worker.backend import (
    Action,
    CameraObservation,
    ObjectPose,
    RobotObservation,
)
from trifinger_cluster.worker.goals import goal_for, goal_seed
from trifinger_cluster.worker.observation import ObservationBuilder
from trifinger_cluster.worker.sim_backend import SimRobot

TASKS = [pytest.param(PUSH, id="push"), pytest.param(LIFT, id="lift")]
FLAT_SIZES = {PUSH.name: 97, LIFT.name: 139}


# --------------------------------------------------------------------------------------
# helpers
# --------------------------------------------------------------------------------------
def ref_kwargs(task: Task) -> dict[str, Any]:
    """The reference's own constructor arguments of the task's environment."""
    return dict(trifinger_rl_datasets.task_params[task.name.value]["trifinger_kwargs"])


def ref_env(task: Task, **extra: Any) -> SimTriFingerCubeEnv:
    return SimTriFingerCubeEnv(**ref_kwargs(task), **extra)


def dataset_name(task: Task) -> str:
    return f"trifinger-cube-{task.name.value}-sim-expert-v0"


def assert_spaces_identical(ours: gym.Space[Any], ref: gym.Space[Any], path: str = "") -> None:
    """Exact recursive comparison (gymnasium's Box.__eq__ uses allclose, so not that)."""
    where = path or "<root>"
    assert type(ours) is type(ref), f"{where}: {type(ours).__name__} vs {type(ref).__name__}"
    if isinstance(ref, gym.spaces.Dict):
        assert isinstance(ours, gym.spaces.Dict)
        assert list(ours.spaces) == list(ref.spaces), f"{where}: key order differs"
        for key in ref.spaces:
            assert_spaces_identical(ours.spaces[key], ref.spaces[key], f"{path}/{key}")
        return
    assert isinstance(ref, gym.spaces.Box), f"{where}: unexpected space {ref!r}"
    assert isinstance(ours, gym.spaces.Box)
    assert ours.shape == ref.shape, f"{where}: shape {ours.shape} vs {ref.shape}"
    assert ours.dtype == ref.dtype, f"{where}: dtype {ours.dtype} vs {ref.dtype}"
    for name in ("low", "high", "bounded_below", "bounded_above"):
        a, b = getattr(ours, name), getattr(ref, name)
        assert a.dtype == b.dtype, f"{where}.{name}: dtype {a.dtype} vs {b.dtype}"
        assert a.shape == b.shape, f"{where}.{name}: shape {a.shape} vs {b.shape}"
        assert a.tobytes() == b.tobytes(), f"{where}.{name}: {a} vs {b}"


def assert_leaves_identical(ours: Any, ref: Any, path: str = "") -> None:
    """Same keys in the same order; every leaf an ndarray with equal dtype, shape, bytes."""
    where = path or "<root>"
    if isinstance(ref, dict):
        assert isinstance(ours, dict), f"{where}: {type(ours).__name__} is not a dict"
        assert list(ours) == list(ref), f"{where}: keys {list(ours)} vs {list(ref)}"
        for key in ref:
            assert_leaves_identical(ours[key], ref[key], f"{path}/{key}")
        return
    assert isinstance(ours, np.ndarray), f"{where}: {type(ours).__name__} is not an ndarray"
    assert isinstance(ref, np.ndarray)
    assert ours.dtype == ref.dtype, f"{where}: dtype {ours.dtype} vs {ref.dtype}"
    assert ours.shape == ref.shape, f"{where}: shape {ours.shape} vs {ref.shape}"
    # tobytes also tells -0.0 from 0.0, which np.array_equal does not
    assert np.array_equal(ours, ref) and ours.tobytes() == ref.tobytes(), (
        f"{where}: {ours!r} vs {ref!r}"
    )


def sort_order(d: dict[str, Any]) -> dict[str, Any]:
    """``d`` with keys sorted at every level: the order of the space (and of unflatten)."""
    return {k: sort_order(v) if isinstance(v, dict) else v for k, v in sorted(d.items())}


@pytest.fixture
def restore_random_state() -> Iterator[None]:
    """Tests seed the global generators the reference samples from; put them back."""
    np_state = np.random.get_state()
    cube_state = move_cube.random.get_state()
    yield
    np.random.set_state(np_state)
    move_cube.random.set_state(cube_state)


# --------------------------------------------------------------------------------------
# 1. spaces
# --------------------------------------------------------------------------------------
def test_task_constants_match_reference_task_params() -> None:
    for task in (PUSH, LIFT):
        kwargs = ref_kwargs(task)
        assert kwargs["episode_length"] == task.episode_length
        assert kwargs["difficulty"] == task.difficulty
        assert kwargs["obs_action_delay"] == task.obs_action_delay
        assert kwargs["keypoint_obs"] is True


@pytest.mark.parametrize("image_obs", [False, True], ids=["no_images", "images"])
@pytest.mark.parametrize("task", TASKS)
def test_observation_space_identical(task: Task, image_obs: bool) -> None:
    extra = {"image_obs": True, "camera_config_robot": 1} if image_obs else {}
    reference = ref_env(task, **extra).observation_space
    assert_spaces_identical(spaces.observation_space(task, image_obs), reference)


@pytest.mark.parametrize("task", TASKS)
def test_flat_observation_space_identical(task: Task) -> None:
    reference = gym.spaces.flatten_space(ref_env(task).observation_space)
    ours = spaces.flat_observation_space(task)
    assert_spaces_identical(ours, reference)
    assert ours.shape == (FLAT_SIZES[task.name],)
    assert ours.dtype == np.float64
    assert spaces.flat_size(task) == FLAT_SIZES[task.name]
    assert spaces.ObservationCodec(task).size == FLAT_SIZES[task.name]


@pytest.fixture
def no_network(monkeypatch: pytest.MonkeyPatch) -> None:
    """Constructing the dataset environment must not download anything."""

    def refuse(*args: Any, **kwargs: Any) -> None:
        raise AssertionError(f"network access attempted: {args!r}")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket, "create_connection", refuse)


def make_dataset_env(task: Task, data_dir: Path, **kwargs: Any) -> Any:
    env = gym.make(dataset_name(task), disable_env_checker=True, data_dir=data_dir, **kwargs)
    assert list(data_dir.iterdir()) == [], "the dataset env wrote files on construction"
    return env


@pytest.mark.parametrize(
    ("flatten_obs", "image_obs"),
    [(True, False), (True, True), (False, False), (False, True)],
    ids=["flat", "flat+images", "dict", "dict+images"],
)
@pytest.mark.parametrize("task", TASKS)
def test_policy_observation_space_is_the_dataset_envs(
    task: Task, flatten_obs: bool, image_obs: bool, tmp_path: Path, no_network: None
) -> None:
    """What a policy's constructor gets, vs what the reference's evaluate_sim gives it."""
    env = make_dataset_env(task, tmp_path, flatten_obs=flatten_obs, image_obs=image_obs)
    ours = spaces.policy_observation_space(task, flatten_obs, image_obs)
    assert_spaces_identical(ours, env.observation_space)
    if flatten_obs:
        assert_spaces_identical(spaces.flat_observation_space(task), env.observation_space)
        assert env.observation_space.shape == (FLAT_SIZES[task.name],)
    assert_spaces_identical(spaces.action_space(), env.action_space)
    if image_obs:
        # the dict the flat vector is unflattened into: images travel apart
        assert_spaces_identical(
            spaces.without_images(spaces.observation_space(task, image_obs=True)),
            env.unwrapped._unflattening_space,
        )


@pytest.mark.parametrize("task", TASKS)
def test_action_space_identical(task: Task) -> None:
    env = ref_env(task)
    assert_spaces_identical(spaces.action_space(), env.action_space)
    assert np.float32(TORQUE_LIMIT_NM) == env.action_space.high[0]


# --------------------------------------------------------------------------------------
# 2. observation identity for the same robot / camera state
# --------------------------------------------------------------------------------------
class PlatformBackend:
    """RobotBackend over a ``trifinger_simulation.TriFingerPlatform`` (the reference's)."""

    def __init__(self, platform: Any, robot_id: int = 0) -> None:
        self.platform = platform
        self.robot_id = robot_id

    def append_desired_action(self, action: Action) -> int:
        sim_action = self.platform.Action(torque=action.torque, position=action.position)
        return int(self.platform.append_desired_action(sim_action))

    def get_current_timeindex(self) -> int:
        return int(self.platform.get_current_timeindex())

    def get_robot_observation(self, t: int) -> RobotObservation:
        observation = self.platform.get_robot_observation(t)
        return RobotObservation(
            position=np.asarray(observation.position),
            velocity=np.asarray(observation.velocity),
            torque=np.asarray(observation.torque),
            tip_force=np.asarray(observation.tip_force),
        )

    def get_camera_observation(self, t: int) -> CameraObservation:
        observation = self.platform.get_camera_observation(t)
        pose = observation.object_pose
        return CameraObservation(
            object_pose=ObjectPose(
                position=np.asarray(pose.position),
                orientation=np.asarray(pose.orientation),
                confidence=float(pose.confidence),
            ),
            timestamp_s=float(observation.cameras[0].timestamp),
            images=None,
        )

    def forward_kinematics(
        self, position: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        tips, tip_velocities = self.platform.forward_kinematics(position, velocity)
        return np.asarray(tips), np.asarray(tip_velocities)

    def finish_tick(self) -> None:
        pass  # the reference platform steps within each tick

    def get_error(self) -> str | None:
        return None

    def shutdown(self) -> None:
        pass


BackendFactory = Callable[[Any], tuple[Any, Callable[[], None]]]


def adapter_backend(platform: Any) -> tuple[Any, Callable[[], None]]:
    return PlatformBackend(platform, robot_id=0), lambda: None


def sim_robot_backend(platform: Any) -> tuple[Any, Callable[[], None]]:
    """The project's own SimRobot, reading the reference's platform (its conversions)."""
    robot = SimRobot(robot_id=0)
    own = robot.platform

    def cleanup() -> None:
        robot.platform = own  # shutdown must only disconnect SimRobot's own world
        robot.shutdown()

    robot.platform = platform
    return robot, cleanup


class FlippingCamera:
    """Wraps ``platform.get_camera_observation`` to negate the tracker's quaternion on
    demand (the same rotation, opposite sign), as a real tracker may. Both the reference
    and the backend read the camera through the platform, so both see the flip."""

    def __init__(self, platform: Any) -> None:
        self.original = platform.get_camera_observation
        self.flip = False
        platform.get_camera_observation = self

    def __call__(self, t: int) -> Any:
        observation = self.original(t)
        if not self.flip:
            return observation
        observation = copy.deepcopy(observation)
        pose = observation.object_pose
        pose.orientation = -np.asarray(pose.orientation)
        return observation


N_IDENTITY_STEPS = 30
FLIP_STEPS = range(6, 12)
#: the cube is held in the air (above the 0.3 m clipping bound) during these steps,
#: then released: exercises clipping, a moving cube, and tracker updates
HOLD_STEPS = range(13, 19)
#: the cube is then held at the goal pose: the goal is reached at some observations
GOAL_STEPS = range(23, 27)


def hold_cube(platform: Any, position: Any, orientation: np.ndarray) -> None:
    cube = platform.cube
    cube.set_state(position, orientation)
    pybullet.resetBaseVelocity(
        cube._object_id, [0, 0, 0], [0, 0, 0], physicsClientId=cube._pybullet_client_id
    )


def run_identity(
    task: Task, make_backend: BackendFactory, seed: int, dict_host: PolicyHost | None = None
) -> dict[str, int]:
    """Step the reference env and build our observation from the same platform state."""
    np.random.seed(seed)  # the reference samples the initial cube pose from np.random
    move_cube.random.seed(seed)  # ... and the goal from move_cube.random
    rng = np.random.default_rng(seed)
    env = ref_env(task)
    reference_obs, _ = env.reset(preappend_actions=False)
    platform = env.platform
    camera = FlippingCamera(platform)
    backend, cleanup = make_backend(platform)
    held_orientation = Rotation.random(random_state=seed).as_quat()
    stats = {"clipped_z": 0, "orientation_changes": 0, "achieved": 0}
    try:
        goal = Goal(position=env.active_goal.position, orientation=env.active_goal.orientation)
        builder = ObservationBuilder(task, backend, goal)
        codec = spaces.ObservationCodec(task)
        action = env._initial_action
        reward = None
        previous_orientation = None
        for step in range(N_IDENTITY_STEPS + 1):
            if step > 0:
                camera.flip = step in FLIP_STEPS
                if step in HOLD_STEPS:
                    hold_cube(platform, [0.05, -0.04, 0.34], held_orientation)
                if step in GOAL_STEPS:
                    hold_cube(platform, goal.position, goal.orientation)
                # float64 and float32 actions both occur in practice
                action = rng.uniform(-TORQUE_LIMIT_NM, TORQUE_LIMIT_NM, size=9)
                if step % 2:
                    action = action.astype(np.float32)
                reference_obs, reward, *_ = env.step(action, preappend_actions=False)
            t = env.t_obs
            assert backend.get_current_timeindex() == t
            ours = builder.build(t, action)
            where = f"{task.name} step {step} (t={t})"
            # the reference's observation as step() returned it, and built again now
            # (a second call at the same t is idempotent in the reference)
            again, again_info = env._create_observation(t, action)
            for reference in (reference_obs, again):
                try:
                    # even the dicts' own key order (a dict policy may iterate it) is
                    # the reference's, which is insertion order, not the space's sorted
                    assert_leaves_identical(ours, reference)
                except AssertionError as error:
                    raise AssertionError(f"{where}: {error}") from None
            assert builder.achieved == again_info["has_achieved"], where
            stats["achieved"] += builder.achieved
            # flat vectors: byte-identical
            flat = spaces.flatten_observation(task, ours)
            reference_flat = np.asarray(gym.spaces.flatten(env.observation_space, reference_obs))
            assert flat.dtype == reference_flat.dtype == np.float64, where
            assert flat.shape == (FLAT_SIZES[task.name],), where
            assert flat.tobytes() == reference_flat.tobytes(), where
            assert codec.flatten(ours).tobytes() == reference_flat.tobytes(), where
            assert_leaves_identical(codec.unflatten(flat), sort_order(ours), where)
            if dict_host is not None:
                # what a dict policy gets through the policy process: the same leaves
                # in the same key order
                policy_obs = dict_host.observation_from(0, flat.tobytes())
                assert_leaves_identical(policy_obs, reference_obs, where)
            # reward of this observation, as the reference's step computed it
            ours_reward = metrics.reward(task, ours["achieved_goal"], ours["desired_goal"])
            assert ours_reward == env.compute_reward(
                again["achieved_goal"], again["desired_goal"], {}
            ), where
            if reward is not None:
                assert ours_reward == reward, where
            orientation = ours["camera_observation"]["object_orientation"]
            if previous_orientation is not None and not np.array_equal(
                orientation, previous_orientation
            ):
                stats["orientation_changes"] += 1
            previous_orientation = orientation
            if ours["camera_observation"]["object_position"][2] == np.float32(0.3):
                stats["clipped_z"] += 1
            # what step(preappend_actions=True) does: keep applying the action during
            # the observation-action delay; through the backend this time
            for i in range(task.obs_action_delay):
                applied = backend.append_desired_action(Action(torque=np.asarray(action)))
                assert applied == t + 1 + i
    finally:
        cleanup()
    return stats


@pytest.mark.parametrize(
    "make_backend",
    [pytest.param(adapter_backend, id="adapter"), pytest.param(sim_robot_backend, id="SimRobot")],
)
@pytest.mark.parametrize("task", TASKS)
def test_observation_identical_to_reference(
    task: Task, make_backend: BackendFactory, restore_random_state: None, policy_module: str
) -> None:
    host = PolicyHost(channel=None)  # type: ignore[arg-type]  # observation_from does not talk
    host.start(
        {
            "task": task.name.value,
            "class_path": f"{policy_module}.OurDictPolicy",
            "episode_length": task.episode_length,
        }
    )
    stats = run_identity(task, make_backend, seed=1234 + task.difficulty, dict_host=host)
    # the scenario did exercise what it meant to: clipping and a moving cube
    assert stats["clipped_z"] >= 1, stats
    assert stats["orientation_changes"] >= 2, stats
    assert stats["achieved"] >= 1, stats


# --------------------------------------------------------------------------------------
# 3. metrics
# --------------------------------------------------------------------------------------
def random_poses(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    positions = rng.uniform([-0.3, -0.3, 0.0], [0.3, 0.3, 0.3], size=(n, 3))
    orientations = Rotation.random(n, random_state=rng.integers(2**31)).as_quat()
    return positions, orientations


def test_keypoints_identical_on_random_poses() -> None:
    rng = np.random.default_rng(7)
    positions, orientations = random_poses(rng, 10_000)
    # also inputs the reference sees in practice: float32 goals, sign-flipped and
    # slightly unnormalised quaternions
    orientations[::7] *= -1
    orientations[::11] *= 1.0 + 1e-4
    for i in range(positions.shape[0]):
        position, orientation = positions[i], orientations[i]
        if i % 5 == 0:
            position, orientation = position.astype(np.float32), orientation.astype(np.float32)
        pose = move_cube.Pose(position=position, orientation=orientation)
        ours = metrics.keypoints(position, orientation)
        reference = get_keypoints_from_pose(pose)
        assert ours.dtype == reference.dtype == np.float32
        assert ours.shape == reference.shape == (8, 3)
        assert ours.tobytes() == reference.tobytes(), f"pose {i}: {position}, {orientation}"


@pytest.mark.parametrize("task", TASKS)
def test_reward_identical_on_random_poses(task: Task) -> None:
    env = ref_env(task)
    rng = np.random.default_rng(11 + task.difficulty)
    n = 3000
    goal_positions, goal_orientations = random_poses(rng, n)
    # achieved poses from far away to very close, so all of the kernel's range is used
    scale = 10.0 ** rng.uniform(-5, 0, size=(n, 1))
    positions = goal_positions + scale * rng.normal(size=(n, 3)) * 0.1
    orientations = Rotation.random(n, random_state=3).as_quat()
    near = rng.random(n) < 0.5
    orientations[near] = goal_orientations[near] + 1e-3 * rng.normal(size=(near.sum(), 4))
    rewards = []
    for i in range(n):
        achieved_kp = metrics.keypoints(positions[i], orientations[i])
        desired_kp = metrics.keypoints(goal_positions[i], goal_orientations[i])
        achieved = {
            "object_position": positions[i].astype(np.float32),
            "object_keypoints": achieved_kp,
        }
        desired = {
            "object_position": goal_positions[i].astype(np.float32),
            "object_keypoints": desired_kp,
        }
        ours = metrics.reward(task, achieved, desired)
        reference = env.compute_reward(achieved, desired, {"time_index": i})
        assert ours == reference, f"pair {i}: {ours!r} vs {reference!r}"
        rewards.append(ours)
    assert min(rewards) < 0.01 and max(rewards) > 0.99  # the whole range was covered


def rotation_about_random_axis(rng: np.random.Generator, angle_rad: float) -> Rotation:
    axis = rng.normal(size=3)
    return Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle_rad)


def check_has_achieved(
    env: SimTriFingerCubeEnv,
    task: Task,
    achieved_position: np.ndarray,
    achieved_orientation: np.ndarray,
    goal_position: np.ndarray,
    goal_orientation: np.ndarray,
) -> bool:
    reference = env.has_achieved(
        {"object_position": achieved_position, "object_orientation": achieved_orientation},
        {"object_position": goal_position, "object_orientation": goal_orientation},
    )
    ours = metrics.has_achieved(
        task, achieved_position, achieved_orientation, goal_position, goal_orientation
    )
    assert type(ours) is bool
    assert ours == reference, (
        f"{task.name}: ours {ours} vs reference {reference} for achieved "
        f"{achieved_position!r} {achieved_orientation!r}, goal {goal_position!r} "
        f"{goal_orientation!r}"
    )
    return bool(reference)


@pytest.mark.parametrize("task", TASKS)
def test_has_achieved_identical_on_random_pairs(task: Task) -> None:
    env = ref_env(task)
    rng = np.random.default_rng(21 + task.difficulty)
    goal_positions, goal_orientations = random_poses(rng, 3000)
    outcomes = set()
    for i in range(goal_positions.shape[0]):
        direction = rng.normal(size=3)
        distance = rng.uniform(0.0, 0.04)
        position = goal_positions[i] + direction / np.linalg.norm(direction) * distance
        rotation = rotation_about_random_axis(rng, np.deg2rad(rng.uniform(0.0, 44.0)))
        orientation = (Rotation.from_quat(goal_orientations[i]) * rotation).as_quat()
        if i % 3 == 0:
            orientation = -orientation
        args = (position, orientation, goal_positions[i], goal_orientations[i])
        if i % 2:  # as in the observation pipeline: float32 achieved and goal
            args = tuple(a.astype(np.float32) for a in args)  # type: ignore[assignment]
        outcomes.add(check_has_achieved(env, task, *args))
    assert outcomes == {True, False}


@pytest.mark.parametrize("task", TASKS)
def test_has_achieved_identical_at_thresholds(task: Task) -> None:
    env = ref_env(task)
    rng = np.random.default_rng(31 + task.difficulty)
    identity = np.array([0.0, 0.0, 0.0, 1.0])
    results: dict[str, set[bool]] = {"pos_under": set(), "pos_over": set()}
    results.update({"angle_under": set(), "angle_over": set()})
    # exactly 2 cm along an axis: not "< 2 cm"
    goal = np.array([0.0, 0.0, 0.05])
    exactly = goal + np.array([0.02, 0.0, 0.0])
    assert np.linalg.norm(exactly - goal) == 0.02
    assert not check_has_achieved(env, task, exactly, identity, goal, identity)
    for _ in range(200):
        goal_position, goal_orientation = (a[0] for a in random_poses(rng, 1))
        direction = rng.normal(size=3)
        direction /= np.linalg.norm(direction)
        for name, factor in (("pos_under", 1 - 1e-9), ("pos_over", 1 + 1e-9)):
            position = goal_position + direction * 0.02 * factor
            results[name].add(
                check_has_achieved(
                    env, task, position, goal_orientation, goal_position, goal_orientation
                )
            )
        for name, degrees in (("angle_under", 22.0 - 1e-6), ("angle_over", 22.0 + 1e-6)):
            rotation = rotation_about_random_axis(rng, np.deg2rad(degrees))
            orientation = (Rotation.from_quat(goal_orientation) * rotation).as_quat()
            position = goal_position + direction * 0.005
            results[name].add(
                check_has_achieved(
                    env, task, position, orientation, goal_position, goal_orientation
                )
            )
    # the boundary cases fall on the intended sides (so the comparison above is sharp)
    assert results["pos_under"] == {True}
    assert results["pos_over"] == {False}
    assert results["angle_under"] == {True}
    assert results["angle_over"] == ({False} if task.checks_orientation else {True})


# --------------------------------------------------------------------------------------
# 4. goals
# --------------------------------------------------------------------------------------
def goal_key(goal: Goal) -> tuple[float, ...]:
    return (*goal.position.tolist(), *goal.orientation.tolist())


@pytest.mark.parametrize("task", TASKS)
def test_goals_deterministic_and_distinct(task: Task, restore_random_state: None) -> None:
    first = goal_for(task, 3, 2)
    move_cube.random.seed(999)  # the module's state must not matter
    np.random.seed(999)
    second = goal_for(task, 3, 2)
    assert first.position.tobytes() == second.position.tobytes()
    assert first.orientation.tobytes() == second.orientation.tobytes()
    # the returned arrays are fresh: changing one does not change the next
    second.position[:] = 0.0
    assert goal_for(task, 3, 2).position.tobytes() == first.position.tobytes()
    # different robot or different episode: different goal
    goals = {goal_key(goal_for(task, r, i)) for r in range(9) for i in range(8)}
    assert len(goals) == 9 * 8
    positions = {g[:3] for g in goals}
    assert len(positions) == 9 * 8


@pytest.mark.parametrize("task", TASKS)
def test_goals_in_seed_distribution(task: Task) -> None:
    half_width = move_cube._CUBE_WIDTH / 2
    assert half_width == 0.0325
    for robot_id in range(8):
        for episode in range(16):
            goal = goal_for(task, robot_id, episode)
            assert goal.position.shape == (3,) and goal.position.dtype == np.float64
            assert goal.orientation.shape == (4,) and goal.orientation.dtype == np.float64
            radius = np.linalg.norm(goal.position[:2])
            assert radius <= move_cube._max_cube_com_distance_to_center
            # the reference's own validation (arena, height, corners above the floor)
            move_cube.validate_goal(
                move_cube.Pose(position=goal.position, orientation=goal.orientation)
            )
            if task.checks_orientation:
                # difficulty 4 draws z from [cube 3D radius, 0.1] ⊂ [0.0325, 0.1]
                assert move_cube._cube_3d_radius <= goal.position[2] <= move_cube._max_height
                assert 0.0325 <= goal.position[2] <= 0.1
                # as_quat normalises in float64: unit up to rounding
                assert abs(np.linalg.norm(goal.orientation) - 1.0) < 1e-12
            else:
                assert goal.position[2] == half_width
                assert goal.orientation.tolist() == [0.0, 0.0, 0.0, 1.0]
            # exactly the seed's sampler, with the seed derived from (robot, episode)
            saved = move_cube.random
            move_cube.random = np.random.RandomState(goal_seed(robot_id, episode))
            try:
                expected = move_cube.sample_goal(difficulty=task.difficulty)
            finally:
                move_cube.random = saved
            assert np.array_equal(goal.position, expected.position)
            assert np.array_equal(goal.orientation, expected.orientation)


def test_goals_do_not_disturb_move_cube_random() -> None:
    sampler = move_cube.random
    before = copy.deepcopy(sampler.get_state())
    twin = copy.deepcopy(sampler)
    np_before = copy.deepcopy(np.random.get_state())
    for task in (PUSH, LIFT):
        for episode in range(5):
            goal_for(task, 1, episode)
    assert move_cube.random is sampler
    after = sampler.get_state()
    assert before[0] == after[0]
    assert np.array_equal(before[1], after[1])
    assert before[2:] == after[2:]
    np_after = np.random.get_state()
    assert np.array_equal(np_before[1], np_after[1]) and np_before[2:] == np_after[2:]
    # and what the module draws next is what it would have drawn anyway
    assert move_cube.random.random_sample(5).tobytes() == twin.random_sample(5).tobytes()


# --------------------------------------------------------------------------------------
# 5. PolicyBase compatibility
# --------------------------------------------------------------------------------------
class _Recording:
    def __init__(
        self, action_space: gym.Space[Any], observation_space: gym.Space[Any], episode_length: int
    ) -> None:
        self.constructed_with = (action_space, observation_space, episode_length)

    def get_action(self, observation: Any) -> np.ndarray:
        return np.zeros(9)


class RefFlatPolicy(_Recording, trifinger_rl_datasets.PolicyBase):
    pass


class RefDictImagePolicy(_Recording, trifinger_rl_datasets.PolicyBase):
    @staticmethod
    def get_policy_config() -> trifinger_rl_datasets.PolicyConfig:
        return trifinger_rl_datasets.PolicyConfig(flatten_obs=False, image_obs=True)


class OurFlatPolicy(_Recording, policy_base.PolicyBase):
    pass


class OurDictPolicy(_Recording, policy_base.PolicyBase):
    @staticmethod
    def get_policy_config() -> policy_base.PolicyConfig:
        return policy_base.PolicyConfig(flatten_obs=False)


class OurFlatImagePolicy(_Recording, policy_base.PolicyBase):
    @staticmethod
    def get_policy_config() -> policy_base.PolicyConfig:
        return policy_base.PolicyConfig(image_obs=True)


POLICY_CLASSES = [
    RefFlatPolicy,
    RefDictImagePolicy,
    OurFlatPolicy,
    OurDictPolicy,
    OurFlatImagePolicy,
]
POLICY_MODULE = "_trifinger_compat_policies"


@pytest.fixture
def policy_module(monkeypatch: pytest.MonkeyPatch) -> str:
    """A user package, importable by class path as in trifinger.toml."""
    module = types.ModuleType(POLICY_MODULE)
    for cls in POLICY_CLASSES:
        setattr(module, cls.__name__, cls)
    monkeypatch.setitem(sys.modules, POLICY_MODULE, module)
    return POLICY_MODULE


def test_policy_config_defaults_identical() -> None:
    def describe(cls: type) -> list[tuple[str, Any]]:
        return [(f.name, f.default) for f in dataclasses.fields(cls)]

    assert describe(policy_base.PolicyConfig) == describe(trifinger_rl_datasets.PolicyConfig)
    assert dataclasses.asdict(policy_base.PolicyConfig()) == dataclasses.asdict(
        trifinger_rl_datasets.PolicyConfig()
    )


def test_policy_base_interface_identical() -> None:
    ours, ref = policy_base.PolicyBase, trifinger_rl_datasets.PolicyBase
    for name in ("__init__", "reset", "get_action"):
        ours_params = list(inspect.signature(getattr(ours, name)).parameters)
        ref_params = list(inspect.signature(getattr(ref, name)).parameters)
        assert ours_params == ref_params, name
    assert isinstance(inspect.getattr_static(ours, "get_policy_config"), staticmethod)
    assert isinstance(inspect.getattr_static(ref, "get_policy_config"), staticmethod)
    assert ours.__abstractmethods__ == ref.__abstractmethods__ == frozenset({"get_action"})


@pytest.mark.parametrize("cls", POLICY_CLASSES, ids=lambda c: c.__name__)
@pytest.mark.parametrize("task", TASKS)
def test_policy_host_loads_like_reference_evaluate_sim(
    task: Task, cls: type, policy_module: str, tmp_path: Path, no_network: None
) -> None:
    class_path = f"{policy_module}.{cls.__name__}"
    assert load_policy_class(class_path) is cls
    assert ref_evaluate_sim.load_policy_class(class_path) is cls
    config = cls.get_policy_config()  # type: ignore[attr-defined]

    host = PolicyHost(channel=None)  # type: ignore[arg-type]  # start() does not talk
    host.start(
        {"task": task.name.value, "class_path": class_path, "episode_length": task.episode_length}
    )
    assert type(host.policy) is cls
    assert (host.flatten_obs, host.image_obs) == (config.flatten_obs, config.image_obs)

    # what trifinger_rl_datasets.evaluate_sim constructs the same class with
    env = make_dataset_env(
        task, tmp_path, flatten_obs=config.flatten_obs, image_obs=config.image_obs
    )
    action_space, observation_space, episode_length = host.policy.constructed_with
    assert_spaces_identical(action_space, env.action_space)
    assert_spaces_identical(observation_space, env.observation_space)
    assert episode_length == env.unwrapped.sim_env.episode_length
    assert type(episode_length) is int


@pytest.mark.parametrize("task", TASKS)
def test_dict_policy_key_order_is_the_references(
    task: Task, policy_module: str, restore_random_state: None
) -> None:
    np.random.seed(5)
    env = ref_env(task)
    reference_obs, _ = env.reset()
    host = PolicyHost(channel=None)  # type: ignore[arg-type]
    host.start(
        {
            "task": task.name.value,
            "class_path": f"{policy_module}.OurDictPolicy",
            "episode_length": task.episode_length,
        }
    )
    flat = gym.spaces.flatten(env.observation_space, reference_obs)
    policy_obs = host.observation_from(0, np.asarray(flat).tobytes())
    assert_leaves_identical(policy_obs, reference_obs)  # and in the reference's key order


@pytest.mark.parametrize(
    ("cls", "flatten_obs", "image_obs"),
    [
        (OurFlatPolicy, True, False),
        (OurFlatImagePolicy, True, True),
        (OurDictPolicy, False, False),
        (RefDictImagePolicy, False, True),
    ],
    ids=["flat", "flat+images", "dict", "dict+images"],
)
@pytest.mark.parametrize("task", TASKS)
def test_policy_gets_what_the_reference_dataset_env_gives(
    task: Task,
    cls: type,
    flatten_obs: bool,
    image_obs: bool,
    policy_module: str,
    tmp_path: Path,
    no_network: None,
    restore_random_state: None,
) -> None:
    """The observation a policy receives through the host, vs the reference's own
    ``TriFingerDatasetEnv._process_obs`` of the same raw observation (synthetic images:
    rendering is too slow for this file)."""
    np.random.seed(17)
    raw, _ = ref_env(task).reset()
    images = np.random.default_rng(3).integers(0, 256, size=spaces.IMAGE_SHAPE, dtype=np.uint8)
    if image_obs:
        camera = raw["camera_observation"]
        # where the reference env puts it: before object_keypoints
        keypoints = camera.pop("object_keypoints")
        camera["images"] = images.copy()
        camera["object_keypoints"] = keypoints
    dataset_env = make_dataset_env(task, tmp_path, flatten_obs=flatten_obs, image_obs=image_obs)
    reference = dataset_env.unwrapped._process_obs(copy.deepcopy(raw))

    host = PolicyHost(channel=None)  # type: ignore[arg-type]  # observation_from does not talk
    host.start(
        {
            "task": task.name.value,
            "class_path": f"{policy_module}.{cls.__name__}",
            "episode_length": task.episode_length,
        }
    )
    no_images = copy.deepcopy(raw)
    no_images["camera_observation"].pop("images", None)
    payload = spaces.flatten_observation(task, no_images).tobytes()
    flags = 0
    if image_obs:
        payload += images.tobytes()
        flags = FLAG_IMAGES
    ours = host.observation_from(flags, payload)
    if flatten_obs and image_obs:
        assert isinstance(ours, tuple) and isinstance(reference, tuple)
        assert len(ours) == len(reference) == 2
        for a, b in zip(ours, reference, strict=True):
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()
    elif flatten_obs:
        assert ours.dtype == reference.dtype == np.float64
        assert ours.tobytes() == reference.tobytes()
    else:
        assert_leaves_identical(ours, reference)
