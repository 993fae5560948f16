"""Builds the policy's observation from the robot, as ``SimTriFingerCubeEnv`` does.

Same values, same dtypes, same clipping, same quaternion sign continuity: for the same
robot and camera state the dict (and so the flat vector) is identical to the reference.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from trifinger_cluster.datasets.records import Goal
from trifinger_cluster.policy_interface.spaces import DictObservation, observation_space
from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND, Task

from .backend import CameraObservation, RobotBackend
from .metrics import has_achieved, keypoints


def _clip_in_place(observation: dict[str, Any], space: gym.spaces.Dict) -> None:
    for key, subspace in space.spaces.items():
        if isinstance(subspace, gym.spaces.Box):
            np.clip(
                observation[key],
                subspace.low,
                subspace.high,
                dtype=subspace.dtype,
                out=observation[key],
            )
        else:
            assert isinstance(subspace, gym.spaces.Dict)
            _clip_in_place(observation[key], subspace)


class ObservationBuilder:
    """One per episode: it remembers the last orientation to keep the quaternion sign."""

    def __init__(self, task: Task, robot: RobotBackend, goal: Goal) -> None:
        self.task = task
        self.robot = robot
        self.space = observation_space(task, image_obs=False)
        self._previous_orientation: np.ndarray | None = None
        self.goal_position = goal.position.astype(np.float32)
        self.goal_orientation = goal.orientation.astype(np.float32)
        self.goal_keypoints = keypoints(goal.position, goal.orientation)
        #: set by build(): whether the goal is reached at this observation
        self.achieved = False
        #: set by build(): the camera observation used (images travel apart)
        self.camera: CameraObservation | None = None

    def desired_goal(self) -> dict[str, np.ndarray]:
        if self.task.checks_orientation:
            return {"object_keypoints": self.goal_keypoints.copy()}
        return {"object_position": self.goal_position.copy()}

    def build(self, t: int, action: np.ndarray) -> DictObservation:
        robot = self.robot.get_robot_observation(t)
        camera = self.robot.get_camera_observation(t)
        self.camera = camera
        pose = camera.object_pose
        orientation = pose.orientation.astype(np.float32)
        # The tracker's quaternion may flip sign between frames; keep it continuous.
        previous = self._previous_orientation
        if previous is not None and np.linalg.norm(previous + orientation) < 0.2:
            orientation = -orientation
        position = pose.position.astype(np.float32)
        object_keypoints = keypoints(pose.position, pose.orientation)
        camera_obs = {
            "object_position": position,
            "object_orientation": orientation,
            "delay": np.array([t / TICKS_PER_SECOND - camera.timestamp_s], dtype=np.float32),
            "confidence": np.array([pose.confidence], dtype=np.float32),
            "object_keypoints": object_keypoints,
        }
        self._previous_orientation = orientation
        tips, tip_velocities = self.robot.forward_kinematics(robot.position, robot.velocity)
        if self.task.checks_orientation:
            achieved_goal = {"object_keypoints": object_keypoints}
        else:
            achieved_goal = {"object_position": position}
        observation: DictObservation = {
            "robot_observation": {
                "position": robot.position.astype(np.float32),
                "velocity": robot.velocity.astype(np.float32),
                "torque": robot.torque.astype(np.float32),
                "fingertip_force": robot.tip_force.astype(np.float32),
                "fingertip_position": np.array(tips, dtype=np.float32),
                "fingertip_velocity": np.array(tip_velocities, dtype=np.float32),
                "robot_id": np.array([self.robot.robot_id], dtype=np.int_),
            },
            "camera_observation": camera_obs,
            "action": np.asarray(action).astype(np.float32),
            "desired_goal": self.desired_goal(),
            "achieved_goal": achieved_goal,
        }
        _clip_in_place(observation, self.space)
        # Success is judged on the unclipped-goal pose, as the reference does.
        self.achieved = has_achieved(
            self.task, position, orientation, self.goal_position, self.goal_orientation
        )
        return observation
