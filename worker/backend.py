"""The robot backend contract, shared by the simulated and the real TriFinger.

Mapping to robot_interfaces: what we call a *robot backend* here is their *driver*
(initialise, apply an action, report observations, shut down); our control loop
(:mod:`.control_loop`) plays the part of their *backend* that calls the driver at
1 kHz. The method names mirror ``robot_fingers.TriFingerPlatformWithObjectFrontend``
and ``trifinger_simulation.TriFingerPlatform`` so that the real adapter is thin.

Time index ``t`` counts robot ticks (1 kHz). ``append_desired_action(a)`` returns the
index ``t`` at which ``a`` is applied; ``get_robot_observation(t)`` is the joint state
at ``t`` (before ``a`` acts), ``get_camera_observation(t)`` the latest object pose from
the 10 Hz tracker (delayed by its processing time)::

    t:            t-1        t          t+1
    action        a(t-1)     a(t)       ...      append_desired_action(a(t)) -> t
    observation              obs(t)              state when a(t) starts acting
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class Action:
    """Joint torques, or a joint position target tracked by the robot's PD controller."""

    torque: np.ndarray | None = None
    position: np.ndarray | None = None


@dataclass
class RobotObservation:
    position: np.ndarray  # (9,) rad
    velocity: np.ndarray  # (9,) rad/s
    torque: np.ndarray  # (9,) Nm, as applied
    tip_force: np.ndarray  # (3,) fingertip push sensors, 0..1


@dataclass
class ObjectPose:
    position: np.ndarray  # (3,) m
    orientation: np.ndarray  # (4,) quaternion x, y, z, w
    confidence: float


@dataclass
class CameraObservation:
    object_pose: ObjectPose
    #: capture time of the frame the pose was computed from, in seconds of robot time
    timestamp_s: float
    #: (3, 270, 270, 3) uint8 RGB images, or None when cameras are not rendered
    images: np.ndarray | None


class RobotError(RuntimeError):
    """The robot itself failed (driver error, hardware fault): a host error."""


class RobotBackend(Protocol):
    """What the control loop, the resets and the self-test need from a robot."""

    robot_id: int

    def append_desired_action(self, action: Action) -> int: ...

    def get_current_timeindex(self) -> int: ...

    def get_robot_observation(self, t: int) -> RobotObservation: ...

    def get_camera_observation(self, t: int) -> CameraObservation: ...

    def forward_kinematics(
        self, position: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Fingertip positions (3, 3) and velocities (3, 3) in the world frame."""
        ...

    def set_camera_images(self, enabled: bool) -> None:
        """Whether camera observations carry images. Rendering them is costly in the
        simulator (~0.3 s a frame), so resets and the self-test switch it off; a real
        robot's cameras always run and it ignores this."""
        ...

    def finish_tick(self) -> None:
        """Finish the last tick's work now. The simulator defers a tick's physics step
        until it is needed; the realtime pacing calls this in the slack before the next
        tick's slot, so that the step is not taken inside the slot, where the next
        observation waits for it. A real robot ticks by itself and ignores this."""
        ...

    def get_error(self) -> str | None:
        """A driver error message, or None while the robot is healthy."""
        ...

    def shutdown(self) -> None: ...


def zero_torque() -> Action:
    """The safe action: what the robot gets whenever the policy cannot be trusted."""
    return Action(torque=np.zeros(9))
