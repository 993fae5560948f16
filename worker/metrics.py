"""Reward and success, exactly as the seed (``SimTriFingerCubeEnv``) computes them."""

from __future__ import annotations

from typing import Any

import numpy as np
import quaternion  # numpy-quaternion: the same arithmetic as the reference

from trifinger_cluster.policy_interface.tasks import (
    CUBE_WIDTH_M,
    N_KEYPOINTS,
    REWARD_KERNEL_OFFSET,
    REWARD_KERNEL_SCALE,
    REWARD_KERNEL_WEIGHT,
    SUCCESS_ANGLE_THRESHOLD_DEG,
    SUCCESS_POSITION_THRESHOLD_M,
    Task,
)

# Corner i of the cube in its own frame: bit j of i (MSB first) picks the sign of
# axis 2 - j, half a width from the centre; the order of the reference's keypoints.
_LOCAL_CORNERS = np.array(
    [
        [(1.0 if format(i, "03b")[j] == "0" else -1.0) * 0.5 * CUBE_WIDTH_M for j in range(3)][::-1]
        for i in range(N_KEYPOINTS)
    ]
)


def _as_quaternion(xyzw: np.ndarray) -> Any:
    return quaternion.quaternion(xyzw[3], xyzw[0], xyzw[1], xyzw[2])


def keypoints(position: np.ndarray, orientation: np.ndarray) -> np.ndarray:
    """The 8 cube corners in world coordinates, (8, 3) float32."""
    rotation = _as_quaternion(orientation)
    corners = quaternion.from_vector_part(_LOCAL_CORNERS)
    rotated = rotation * corners * rotation.conjugate()
    world = np.asarray(position, dtype=np.float64) + quaternion.as_vector_part(rotated)
    result: np.ndarray = world.astype(np.float32)
    return result


def kernel_reward(achieved: np.ndarray, desired: np.ndarray) -> float:
    """``4 * mean(1 / (exp(30 d) + 2 + exp(-30 d)))`` over points (rows) or one point."""
    distance = np.linalg.norm(achieved - desired, axis=-1)
    scaled = REWARD_KERNEL_SCALE * distance
    return float(
        REWARD_KERNEL_WEIGHT
        * np.mean(1.0 / (np.exp(scaled) + REWARD_KERNEL_OFFSET + np.exp(-scaled)))
    )


def reward(
    task: Task, achieved_goal: dict[str, np.ndarray], desired_goal: dict[str, np.ndarray]
) -> float:
    key = "object_keypoints" if task.checks_orientation else "object_position"
    return kernel_reward(achieved_goal[key], desired_goal[key])


def orientation_error_rad(desired_xyzw: np.ndarray, achieved_xyzw: np.ndarray) -> float:
    product = _as_quaternion(desired_xyzw) * _as_quaternion(achieved_xyzw).conjugate()
    norm = min(float(np.linalg.norm([product.x, product.y, product.z])), 1.0)
    return 2.0 * float(np.arcsin(norm))


def has_achieved(
    task: Task,
    achieved_position: np.ndarray,
    achieved_orientation: np.ndarray,
    goal_position: np.ndarray,
    goal_orientation: np.ndarray,
) -> bool:
    """Position within 2 cm; for Lift also orientation within 22 degrees."""
    position_ok = bool(
        np.linalg.norm(goal_position - achieved_position) < SUCCESS_POSITION_THRESHOLD_M
    )
    if not task.checks_orientation:
        return position_ok
    angle = orientation_error_rad(goal_orientation, achieved_orientation)
    return position_ok and angle < 2.0 * np.pi * SUCCESS_ANGLE_THRESHOLD_DEG / 360.0
