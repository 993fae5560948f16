"""Observation and action spaces, dict observations and their flattening.

The layout is bit-identical to ``trifinger_rl_datasets.SimTriFingerCubeEnv`` (dict)
and ``TriFingerDatasetEnv`` (flat): keys sorted at every level, 97 floats for Push and
139 for Lift. The flat vector is float64 because gymnasium flattens a Dict whose
leaves mix float32 with the int64 ``robot_id`` into their common type.

Only numpy and gymnasium are imported here: this module runs inside the policy
process, next to untrusted user code, and in researchers' own environments.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from .tasks import N_JOINTS, N_KEYPOINTS, TORQUE_LIMIT_NM, Task

N_FINGERS = 3
MAX_FINGERTIP_VELOCITY = 5.0
MAX_JOINT_VELOCITY = 10.0
JOINT_POSITION_LOW = np.array([-0.33, 0.0, -2.7] * N_FINGERS, dtype=np.float32)
JOINT_POSITION_HIGH = np.array([1.0, 1.57, 0.0] * N_FINGERS, dtype=np.float32)
#: Camera images as the policy sees them: (camera, channel, height, width), uint8.
N_CAMERAS = 3
IMAGE_SHAPE = (N_CAMERAS, 3, 270, 270)

FlatObservation = np.ndarray
DictObservation = dict[str, Any]


def action_space() -> gym.spaces.Box:
    return gym.spaces.Box(
        low=np.full(N_JOINTS, -TORQUE_LIMIT_NM, dtype=np.float32),
        high=np.full(N_JOINTS, TORQUE_LIMIT_NM, dtype=np.float32),
    )


def _box(
    low: Any, high: Any, shape: tuple[int, ...] | None = None, dtype: Any = np.float32
) -> gym.spaces.Box:
    # Casting here gives the same Box gymnasium builds from float64 bounds, minus its
    # "precision lowered" warning on every construction.
    if shape is None:
        low, high = np.asarray(low, dtype=dtype), np.asarray(high, dtype=dtype)
    return gym.spaces.Box(low=low, high=high, shape=shape, dtype=dtype)


def _sorted_dict(spaces: dict[str, gym.Space[Any]]) -> gym.spaces.Dict:
    # The order of keys decides the flat layout; the reference sorts them.
    return gym.spaces.Dict({k: spaces[k] for k in sorted(spaces)})


def observation_space(task: Task, image_obs: bool = False) -> gym.spaces.Dict:
    """The dict observation space of ``task``, as the reference environment builds it."""
    torque = action_space()
    robot = _sorted_dict(
        {
            "position": _box(JOINT_POSITION_LOW, JOINT_POSITION_HIGH),
            "velocity": _box(
                np.full(N_JOINTS, -MAX_JOINT_VELOCITY, dtype=np.float32),
                np.full(N_JOINTS, MAX_JOINT_VELOCITY, dtype=np.float32),
            ),
            "torque": torque,
            "fingertip_force": _box(np.zeros(N_FINGERS), np.ones(N_FINGERS)),
            "fingertip_position": _box(
                np.array([[-0.6, -0.6, 0.0]] * N_FINGERS), np.array([[0.6, 0.6, 0.6]] * N_FINGERS)
            ),
            "fingertip_velocity": _box(
                np.array([[-MAX_FINGERTIP_VELOCITY] * 3] * N_FINGERS),
                np.array([[MAX_FINGERTIP_VELOCITY] * 3] * N_FINGERS),
            ),
            "robot_id": _box(0, 20, shape=(1,), dtype=np.int_),
        }
    )
    camera_spaces: dict[str, gym.Space[Any]] = {
        "object_position": _box(
            np.array([-0.3, -0.3, 0], dtype=np.float32), np.array([0.3, 0.3, 0.3], dtype=np.float32)
        ),
        "object_orientation": _box(-np.ones(4, dtype=np.float32), np.ones(4, dtype=np.float32)),
        "delay": _box(0.0, 0.30, shape=(1,)),
        "confidence": _box(0.0, 1.0, shape=(1,)),
        "object_keypoints": _box(
            np.array([[-0.6, -0.6, 0.0]] * N_KEYPOINTS), np.array([[0.6, 0.6, 0.3]] * N_KEYPOINTS)
        ),
    }
    if image_obs:
        camera_spaces["images"] = _box(0, 255, shape=IMAGE_SHAPE, dtype=np.uint8)
    camera = _sorted_dict(camera_spaces)
    if task.checks_orientation:
        goal = gym.spaces.Dict({"object_keypoints": camera["object_keypoints"]})
    else:
        goal = gym.spaces.Dict({"object_position": camera["object_position"]})
    return _sorted_dict(
        {
            "robot_observation": robot,
            "camera_observation": camera,
            "action": torque,
            "desired_goal": goal,
            "achieved_goal": goal,
        }
    )


#: The key order of the dict observation the reference environment hands to a dict
#: policy (its insertion order, not the sorted order of the space).
_DICT_KEY_ORDER: dict[str, Any] = {
    "robot_observation": (
        "position",
        "velocity",
        "torque",
        "fingertip_force",
        "fingertip_position",
        "fingertip_velocity",
        "robot_id",
    ),
    "camera_observation": (
        "object_position",
        "object_orientation",
        "delay",
        "confidence",
        "images",
        "object_keypoints",
    ),
    "action": None,
    "desired_goal": None,
    "achieved_goal": None,
}


def in_reference_key_order(observation: DictObservation) -> DictObservation:
    """The same dict with its keys in the order the reference environment uses."""
    ordered: DictObservation = {}
    for key, inner_order in _DICT_KEY_ORDER.items():
        value = observation[key]
        if inner_order is not None:
            value = {k: value[k] for k in inner_order if k in value}
        ordered[key] = value
    return ordered


def without_images(space: gym.spaces.Dict) -> gym.spaces.Dict:
    """The space with ``camera_observation/images`` removed (images travel apart)."""
    camera = space["camera_observation"]
    assert isinstance(camera, gym.spaces.Dict)
    stripped = gym.spaces.Dict({k: v for k, v in camera.spaces.items() if k != "images"})
    return gym.spaces.Dict(
        {k: (stripped if k == "camera_observation" else v) for k, v in space.spaces.items()}
    )


def flat_observation_space(task: Task) -> gym.spaces.Box:
    """The flat space a ``flatten_obs`` policy is constructed with (images excluded)."""
    flat = gym.spaces.flatten_space(observation_space(task, image_obs=False))
    assert isinstance(flat, gym.spaces.Box)
    return flat


def policy_observation_space(task: Task, flatten_obs: bool, image_obs: bool) -> gym.Space[Any]:
    """The space passed to the policy's constructor, as ``TriFingerDatasetEnv`` does."""
    if flatten_obs:
        return flat_observation_space(task)
    return observation_space(task, image_obs=image_obs)


def flatten_observation(task: Task, observation: DictObservation) -> FlatObservation:
    """Flatten a dict observation without images into the float64 vector policies get."""
    space = observation_space(task, image_obs=False)
    return np.asarray(gym.spaces.flatten(space, observation))


def flat_size(task: Task) -> int:
    shape = flat_observation_space(task).shape
    assert shape is not None
    return int(shape[0])


class ObservationCodec:
    """Flattens and unflattens observations of one task; caches the spaces."""

    def __init__(self, task: Task) -> None:
        self.task = task
        self.space = observation_space(task, image_obs=False)
        self.size = flat_size(task)

    def flatten(self, observation: DictObservation) -> FlatObservation:
        return np.asarray(gym.spaces.flatten(self.space, observation))

    def unflatten(self, flat: FlatObservation) -> DictObservation:
        result = gym.spaces.unflatten(self.space, flat)
        assert isinstance(result, dict)
        return result
