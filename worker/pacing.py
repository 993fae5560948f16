"""Real-time pacing: a wrapper around any robot backend (timing safety lives here).

A real robot ticks at 1 kHz whatever the software does. The simulator ticks when it
is told to, so on the ``realtime`` clock this wrapper holds every tick back until its
slot on the wall clock, and counts the ticks it could not deliver on time.
"""

from __future__ import annotations

import time

import numpy as np

from trifinger_cluster.policy_interface.tasks import TICKS_PER_SECOND

from .backend import Action, CameraObservation, RobotBackend, RobotObservation

TICK_PERIOD_S = 1.0 / TICKS_PER_SECOND
#: Below this much remaining time we spin instead of sleeping (sleep overshoots).
_SPIN_THRESHOLD_S = 0.0003
#: A tick that starts more than this after its slot is counted as overrun.
OVERRUN_TOLERANCE_S = 0.0005


class PacedRobot:
    """Delays each ``append_desired_action`` until the tick's wall-clock slot."""

    def __init__(self, robot: RobotBackend) -> None:
        self.robot = robot
        self.robot_id = robot.robot_id
        self._origin_s: float | None = None
        self._origin_tick = 0
        self.overruns = 0
        self.ticks = 0

    def due_time(self, t: int) -> float:
        """Wall-clock time (perf_counter) at which tick ``t`` is applied."""
        if self._origin_s is None:
            return float(time.perf_counter())
        return float(self._origin_s + (t - self._origin_tick) * TICK_PERIOD_S)

    def restart_clock(self) -> None:
        """Re-anchor the schedule (between episodes: resets need not keep pace)."""
        self._origin_s = None

    def append_desired_action(self, action: Action) -> int:
        # The previous tick's physics runs in the slack before this slot, not inside it,
        # where the observation of this tick would wait for it.
        self.robot.finish_tick()
        next_tick = self._current_or_zero() + 1
        if self._origin_s is None:
            self._origin_s = time.perf_counter()
            self._origin_tick = next_tick
        due = self.due_time(next_tick)
        while True:
            remaining = due - time.perf_counter()
            if remaining <= 0:
                break
            if remaining > _SPIN_THRESHOLD_S:
                time.sleep(remaining - _SPIN_THRESHOLD_S)
        if time.perf_counter() - due > OVERRUN_TOLERANCE_S:
            self.overruns += 1
        self.ticks += 1
        return self.robot.append_desired_action(action)

    def _current_or_zero(self) -> int:
        try:
            return self.robot.get_current_timeindex()
        except ValueError:
            return -1

    def get_current_timeindex(self) -> int:
        return self.robot.get_current_timeindex()

    def get_robot_observation(self, t: int) -> RobotObservation:
        return self.robot.get_robot_observation(t)

    def get_camera_observation(self, t: int) -> CameraObservation:
        return self.robot.get_camera_observation(t)

    def forward_kinematics(
        self, position: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        return self.robot.forward_kinematics(position, velocity)

    def set_camera_images(self, enabled: bool) -> None:
        self.robot.set_camera_images(enabled)

    def finish_tick(self) -> None:
        self.robot.finish_tick()

    def get_error(self) -> str | None:
        return self.robot.get_error()

    def shutdown(self) -> None:
        self.robot.shutdown()
