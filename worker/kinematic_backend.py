"""A trivial kinematic robot, for scale tests of the queue only.

No physics: joints move straight to position targets and drift with torque; the cube
lies still in the centre with perfect tracking. It ticks in microseconds, so hundreds
of "robots" fit on one machine. Results on it mean nothing about a policy.
"""

from __future__ import annotations

import numpy as np

from trifinger_cluster.policy_interface.tasks import CUBE_WIDTH_M, INITIAL_FINGER_POSITION, N_JOINTS

from .backend import Action, CameraObservation, ObjectPose, RobotObservation

#: Camera frames are 100 ms apart, as the real tracker's.
_CAMERA_PERIOD_TICKS = 100
_TORQUE_TO_VELOCITY = 5.0
_DT = 0.001


class KinematicRobot:
    def __init__(self, robot_id: int) -> None:
        self.robot_id = robot_id
        self._t = -1
        self._position = np.array(INITIAL_FINGER_POSITION, dtype=np.float64)
        self._velocity = np.zeros(N_JOINTS)
        self._torque = np.zeros(N_JOINTS)
        self._cube = ObjectPose(
            position=np.array([0.0, 0.0, CUBE_WIDTH_M / 2]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
            confidence=1.0,
        )

    def append_desired_action(self, action: Action) -> int:
        self._t += 1
        if action.position is not None:
            target = np.asarray(action.position, dtype=np.float64)
            self._velocity = (target - self._position) / _DT * 0.1
            self._position = self._position + 0.1 * (target - self._position)
            self._torque = np.zeros(N_JOINTS)
        else:
            torque = np.zeros(N_JOINTS) if action.torque is None else np.asarray(action.torque)
            self._torque = torque.astype(np.float64)
            self._velocity = _TORQUE_TO_VELOCITY * self._torque
            self._position = self._position + _DT * self._velocity
        return self._t

    def get_current_timeindex(self) -> int:
        if self._t < 0:
            raise ValueError("Time index is only available after sending the first action.")
        return self._t

    def get_robot_observation(self, t: int) -> RobotObservation:
        return RobotObservation(
            position=self._position.copy(),
            velocity=self._velocity.copy(),
            torque=self._torque.copy(),
            tip_force=np.zeros(3),
        )

    def get_camera_observation(self, t: int) -> CameraObservation:
        frame_tick = max(0, t - t % _CAMERA_PERIOD_TICKS)
        return CameraObservation(
            object_pose=self._cube, timestamp_s=frame_tick / 1000.0, images=None
        )

    def forward_kinematics(
        self, position: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        # Not the TriFinger's kinematics: a fixed stand-in shape, enough for the loop.
        tips = np.array([[0.05 * np.cos(a), 0.05 * np.sin(a), 0.1] for a in (0.0, 2.1, 4.2)])
        return tips, np.zeros((3, 3))

    def set_camera_images(self, enabled: bool) -> None:
        pass

    def finish_tick(self) -> None:
        pass

    def get_error(self) -> str | None:
        return None

    def shutdown(self) -> None:
        pass
