"""Moves between episodes: fingers to the start pose, cube away from the barrier."""

from __future__ import annotations

from collections.abc import Callable, Hashable
from pathlib import Path

import numpy as np
import trifinger_rl_datasets

from trifinger_cluster.policy_interface.tasks import INITIAL_FINGER_POSITION

from .backend import Action, RobotBackend, RobotObservation

#: Ticks of position control to bring the fingers to the start pose and let the cube
#: settle (the seed's ``Evaluation._reset_time``).
FINGER_RESET_TICKS = 500
#: The seed's pre-recorded finger trajectory that pushes the cube off the barrier
#: towards the centre; it plays the first 18,700 ticks at double speed.
_CUBE_RESET_TRAJECTORY = (
    Path(trifinger_rl_datasets.__file__).resolve().parent
    / "data"
    / "trifingerpro_shuffle_cube_trajectory_fast.npy"
)
CUBE_RESET_TRAJECTORY_LENGTH = 18700
CUBE_RESET_STRIDE = 2


def hold_position(robot: RobotBackend, position: np.ndarray, ticks: int) -> Action:
    action = Action(position=np.asarray(position, dtype=np.float64))
    for _ in range(ticks):
        robot.append_desired_action(action)
    return action


#: How often :func:`hold_until_settled` looks at the joints, in ticks.
SETTLE_LOOK_TICKS = 50
#: At rest: no joint faster than this at two looks in a row...
SETTLED_VELOCITY_RAD_S = 0.01
#: ...and the joints moved at most this far between them (norm over all joints).
SETTLED_MOTION_RAD = 0.001

#: ``verdict(observation, drift_rad)``: what a check concludes from ``observation``, or
#: None if the joints moving ``drift_rad`` further could change that conclusion.
Verdict = Callable[[RobotObservation, float], Hashable | None]


def _at_rest(observation: RobotObservation) -> bool:
    return bool(np.max(np.abs(observation.velocity)) <= SETTLED_VELOCITY_RAD_S)


def hold_until_settled(
    robot: RobotBackend,
    position: np.ndarray,
    max_ticks: int,
    verdict: Verdict | None = None,
) -> tuple[RobotObservation, int]:
    """Hold ``position`` for ``max_ticks``, or less once holding longer cannot change
    what the caller will conclude; returns the observation then and the ticks held.

    Stops early only when the joints are at rest at two looks ``SETTLE_LOOK_TICKS``
    apart (see the constants) and ``verdict`` draws the same conclusion at both, with
    the drift the joints could still make in the remaining ticks at the rate they moved
    between the looks (a linear bound; settling motion only slows down). Without
    ``verdict`` rest is enough. Joints that creep, sag or oscillate, or a reading close
    to a threshold, are held the full ``max_ticks``, where the reading is the one a
    plain ``hold_position`` of ``max_ticks`` gives."""
    action = Action(position=np.asarray(position, dtype=np.float64))
    ticks = 0
    resting: RobotObservation | None = None
    while True:
        look = min(SETTLE_LOOK_TICKS, max_ticks - ticks)
        for _ in range(look):
            robot.append_desired_action(action)
        ticks += look
        observation = robot.get_robot_observation(robot.get_current_timeindex())
        if ticks >= max_ticks:
            return observation, ticks
        if not _at_rest(observation):
            resting = None
            continue
        if resting is not None:
            motion = float(np.linalg.norm(observation.position - resting.position))
            if motion <= SETTLED_MOTION_RAD:
                if verdict is None:
                    return observation, ticks
                drift = motion * (max_ticks - ticks) / look
                concluded = verdict(observation, drift)
                if concluded is not None and concluded == verdict(resting, drift):
                    return observation, ticks
        resting = observation


#: Ticks the cameras need to deliver a frame rendered after they were switched on: one
#: 10 Hz trigger period (100 ticks) plus the 90 ms delay until a frame is ready.
CAMERA_IMAGE_FILL_TICKS = 200


def move_fingers_to_initial(
    robot: RobotBackend, ticks: int = FINGER_RESET_TICKS, camera_images: bool = False
) -> Action:
    """Position control to [0, 0.9, -2.0] x 3; returns the action the robot now holds.

    With ``camera_images`` the images are switched on for the last
    ``CAMERA_IMAGE_FILL_TICKS``, so the frame the episode's first observation shows was
    rendered when it was captured, as on a robot whose cameras always run."""
    position = np.array(INITIAL_FINGER_POSITION)
    if not camera_images:
        return hold_position(robot, position, ticks)
    hold_position(robot, position, max(ticks - CAMERA_IMAGE_FILL_TICKS, 0))
    robot.set_camera_images(True)
    return hold_position(robot, position, CAMERA_IMAGE_FILL_TICKS)


def load_cube_reset_trajectory() -> np.ndarray:
    trajectory = np.load(_CUBE_RESET_TRAJECTORY)
    return np.asarray(trajectory[:CUBE_RESET_TRAJECTORY_LENGTH:CUBE_RESET_STRIDE], dtype=np.float64)


def reset_cube(robot: RobotBackend, trajectory: np.ndarray | None = None) -> Action:
    """Replay the recorded finger trajectory that moves the cube off the barrier."""
    positions = load_cube_reset_trajectory() if trajectory is None else trajectory
    action = Action(position=positions[0])
    for position in positions:
        action = Action(position=position)
        robot.append_desired_action(action)
    return action
