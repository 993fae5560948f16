"""The simulated robot: ``trifinger_simulation.TriFingerPlatform`` (PyBullet, TriFingerPro).

Object tracking runs at 10 Hz with ~90 ms delay, as the simulator models it. Faults
from :mod:`.faults` can be injected for drills and self-test tests.

A tick does only what the physics needs (see :class:`SimRobot`): the observation of
tick ``t`` is the world *before* tick ``t``'s physics step, so that step is deferred until
the next tick starts, and the observation is read from the world only when asked for.
``tests/test_sim_fast_path.py`` compares this bit for bit with
``TriFingerPlatform.append_desired_action``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pybullet
import trifinger_rl_datasets
import trifinger_simulation.tasks.move_cube as move_cube
from trifinger_simulation import camera as sim_camera
from trifinger_simulation.sim_finger import SimFinger
from trifinger_simulation.trifinger_platform import TriFingerPlatform

from trifinger_cluster.policy_interface.tasks import CUBE_WIDTH_M, INITIAL_FINGER_POSITION, N_JOINTS

from .backend import Action, CameraObservation, ObjectPose, RobotObservation
from .faults import CameraDropout, Fault, LostTracking, StuckJoint, WeakJoint

_CAMERA_CONFIG_DIR = Path(trifinger_rl_datasets.__file__).resolve().parent / "data"
#: Robots whose camera calibration ships with trifinger_rl_datasets; others use robot 1's.
_CALIBRATED_ROBOTS = (1, 3, 4, 5, 6, 7, 8)
#: SimFinger's private method that sends torques to PyBullet (name-mangled).
_MOTOR_TORQUE_HOOK = "_SimFinger__set_pybullet_motor_torques"
#: SimFinger's private record of the applied torque, which its observations report.
_APPLIED_TORQUE = "_SimFinger__applied_torque"


class _Command:
    """An :class:`Action` as ``SimFinger._set_desired_action`` sees it, converted once,
    as ``SimFinger.Action`` converts it (no torque: zeros; no position: no PD control).

    Our actions carry no gains, so the PD controller runs on the finger's defaults
    (what ``set_gains`` makes of all-NaN gains)."""

    __slots__ = ("position", "position_control", "torque")

    def __init__(self, action: Action) -> None:
        self.torque: np.ndarray = (
            np.zeros(N_JOINTS) if action.torque is None else np.asarray(action.torque)
        )
        self.position: np.ndarray | None = (
            None if action.position is None else np.asarray(action.position)
        )
        self.position_control = self.position is not None and not bool(
            np.isnan(self.position).all()
        )


class _TinyRendererCameras:
    """Calibrated cameras rendered in software (OpenGL needs a display we do not have)."""

    def __init__(self, cameras: Any) -> None:
        self.cameras = cameras

    def get_images(self) -> Any:
        return self.cameras.get_images(pybullet.ER_TINY_RENDERER)


class SimRobot:
    """A simulated TriFingerPro with a cube, one per job (a fresh PyBullet world)."""

    def __init__(self, robot_id: int, render_cameras: bool = False) -> None:
        self.robot_id = robot_id
        self.render_cameras = render_cameras
        initial_pose = move_cube.Pose(  # type: ignore[no-untyped-call]
            # the cube starts centred, a hair above the floor so no keypoint has z < 0
            position=np.array([0.0, 0.0, CUBE_WIDTH_M / 2 + 0.0005]),
            orientation=np.array([0.0, 0.0, 0.0, 1.0]),
        )
        self._platform: Any = TriFingerPlatform(
            visualization=False,
            initial_robot_position=list(INITIAL_FINGER_POSITION),
            initial_object_pose=initial_pose,
            enable_cameras=render_cameras,
        )
        self._own_platform = self._platform
        if render_cameras:
            self._install_calibrated_cameras()
        self._finger: Any = self._platform.simfinger
        # Motor faults act where the simulator hands torques to PyBullet, so they hit
        # torque and position control alike.
        self._set_motor_torques = getattr(self._finger, _MOTOR_TORQUE_HOOK)
        setattr(self._finger, _MOTOR_TORQUE_HOOK, self._faulty_motor_torques)
        self.faults: list[Fault] = []
        self._frozen_camera: CameraObservation | None = None
        self._stuck_positions: dict[int, float] = {}
        self._shut_down = False
        self._last_action: Action | None = None
        self._last_sim_action: Any = None
        self._command: _Command | None = None
        #: tick ``t``'s physics step, not yet taken (see ``append_desired_action``)
        self._step_pending = False
        #: the observation of tick ``t`` once read from the world
        self._observation: Any = None

    @property
    def platform(self) -> Any:
        """The simulator, in the state ``TriFingerPlatform.append_desired_action`` would
        have left it: whoever reaches into the world gets the pending step taken first."""
        self._settle()
        return self._platform

    @platform.setter
    def platform(self, platform: Any) -> None:
        # Someone else's platform may be stepped by its owner between our ticks, so it
        # is stepped as the simulator does it (``_eager_step``).
        self._settle()
        self._platform = platform

    def _settle(self) -> None:
        """Take the pending physics step, keeping the observation of tick t first."""
        if self._step_pending:
            self._read_observation()
            self._step_world()

    def _step_world(self) -> None:
        self._step_pending = False
        pybullet.stepSimulation(physicsClientId=self._finger._pybullet_client_id)
        if self._stuck_positions:
            self._hold_stuck_joints()

    def _read_observation(self) -> Any:
        if self._observation is None:
            self._observation = self._finger._get_latest_observation()
            # what SimFinger.get_observation(t) would return, for callers of the platform
            self._finger._observation_t = self._observation
        return self._observation

    def _install_calibrated_cameras(self) -> None:
        calibrated = self.robot_id if self.robot_id in _CALIBRATED_ROBOTS else 1
        platform = self._platform
        cameras = sim_camera.create_trifinger_camera_array_from_config(
            _CAMERA_CONFIG_DIR,
            calib_filename_pattern=f"r{calibrated}_camera{{id}}.yml",
            pybullet_client_id=platform.simfinger._pybullet_client_id,
        )
        platform.tricamera = _TinyRendererCameras(cameras)
        first = platform._get_current_camera_observation(0)
        platform._delayed_camera_observation = first
        platform._camera_observation_t = first

    # -- faults ------------------------------------------------------------------
    def inject_fault(self, fault: Fault) -> None:
        if isinstance(fault, (WeakJoint, StuckJoint)) and not 0 <= fault.joint < N_JOINTS:
            raise ValueError(f"joint {fault.joint} does not exist; joints are 0..{N_JOINTS - 1}")
        if isinstance(fault, StuckJoint):
            self._settle()
            position = self._joint_state()[0][fault.joint]
            self._stuck_positions[fault.joint] = float(position)
        self.faults.append(fault)

    def clear_faults(self) -> None:
        self.faults.clear()
        self._stuck_positions.clear()
        self._frozen_camera = None

    def _faulty_motor_torques(self, torque: np.ndarray) -> None:
        weak = [f for f in self.faults if isinstance(f, WeakJoint)]
        if not weak:
            self._set_motor_torques(torque)
            return
        scaled = np.array(torque, dtype=np.float64)
        for fault in weak:
            scaled[fault.joint] *= fault.torque_scale
        self._set_motor_torques(scaled)

    def _hold_stuck_joints(self) -> None:
        for joint, position in self._stuck_positions.items():
            pybullet.resetJointState(
                self._finger.finger_id,
                self._finger.pybullet_joint_indices[joint],
                position,
                0.0,
                physicsClientId=self._finger._pybullet_client_id,
            )

    def _joint_state(self) -> tuple[np.ndarray, np.ndarray]:
        states = pybullet.getJointStates(
            self._finger.finger_id,
            self._finger.pybullet_joint_indices,
            physicsClientId=self._finger._pybullet_client_id,
        )
        return np.array([s[0] for s in states]), np.array([s[1] for s in states])

    # -- RobotBackend --------------------------------------------------------------
    def append_desired_action(self, action: Action) -> int:
        # The loop repeats one Action for many ticks; convert it once.
        if action is not self._last_action:
            self._last_action = action
            self._command = _Command(action)
            self._last_sim_action = None
        if self._platform is not self._own_platform:
            if self._last_sim_action is None:
                self._last_sim_action = self._platform.Action(
                    torque=action.torque, position=action.position
                )
            return self._eager_step(self._last_sim_action)
        assert self._command is not None
        return self._tick(self._command)

    def _tick(self, command: _Command) -> int:
        """One tick of ``TriFingerPlatform.append_desired_action``, physics deferred.

        The simulator's tick converts and copies the action three times, reads the
        joint states twice and the fingertip contacts three times for an observation,
        and deep-copies all of it into a log nobody reads (a list of 30,000 entries per
        Lift episode, whose garbage-collector pauses made the realtime clock late). What
        the physics needs is one joint-state read (the torque safety check damps the
        velocity; the PD controller needs the position), the torques, and the step.
        The observation of tick t is the world before its step, so the step waits for
        the next tick (or anyone who reads the world: ``platform``, ``_settle``) and
        the observation is read only when someone asks for it. The order of everything
        that touches the world is the simulator's: the step of t-1 (stuck joints held
        after it), the 10 Hz camera trigger, the torques of t.
        """
        finger = self._finger
        if self._step_pending:
            self._step_world()
        self._observation = None
        platform = self._platform
        camera_triggered = platform._camera_update()
        states = pybullet.getJointStates(
            finger.finger_id,
            finger.pybullet_joint_indices,
            physicsClientId=finger._pybullet_client_id,
        )
        velocity = np.array([state[1] for state in states])
        torque = command.torque.copy()
        if command.position_control:
            assert command.position is not None
            # SimFinger.__compute_pd_control_torques, operation for operation
            position = np.array([state[0] for state in states])
            feedback = finger.position_gains * (command.position - position)
            feedback = feedback - finger.velocity_gains * velocity
            feedback[np.isnan(feedback)] = 0.0
            torque += feedback
        applied = SimFinger._sanitise_torques(
            torque, finger.max_motor_torque, finger.safety_kd, velocity
        )
        self._faulty_motor_torques(applied)
        setattr(finger, _APPLIED_TORQUE, applied)
        t: int = finger._t + 1
        finger._t = t
        self._step_pending = True
        if camera_triggered:
            timestamp_s = platform.get_timestamp_ms(t) / 1000
            for camera in platform._delayed_camera_observation.cameras:
                camera.timestamp = timestamp_s
        return t

    def _eager_step(self, sim_action: Any) -> int:
        """``TriFingerPlatform.append_desired_action`` without its action log, for a
        platform someone else also steps (the compatibility tests hand one in)."""
        platform = self._platform
        camera_triggered = platform._camera_update()
        t = int(platform.simfinger.append_desired_action(sim_action))
        if camera_triggered:
            timestamp_s = platform.get_timestamp_ms(t) / 1000
            for camera in platform._delayed_camera_observation.cameras:
                camera.timestamp = timestamp_s
        if self._stuck_positions:
            self._hold_stuck_joints()
        return t

    def get_current_timeindex(self) -> int:
        return int(self._platform.get_current_timeindex())

    def get_robot_observation(self, t: int) -> RobotObservation:
        if self._platform is not self._own_platform:
            observation = self._platform.get_robot_observation(t)
        elif t == self._finger._t >= 0:
            # from the world before t's step, or kept when someone took that step
            observation = self._read_observation()
        elif t == self._finger._t + 1:
            self._settle()
            observation = self._finger._get_latest_observation()
        else:
            # the simulator's own errors for an index it does not hold
            observation = self._finger.get_observation(t)
        return RobotObservation(
            position=np.asarray(observation.position),
            velocity=np.asarray(observation.velocity),
            torque=np.asarray(observation.torque),
            tip_force=np.asarray(observation.tip_force),
        )

    def _camera_observation_now(self, t: int) -> CameraObservation:
        observation: Any = self._platform.get_camera_observation(t)
        pose = observation.object_pose
        images = None
        if self.render_cameras and observation.cameras[0].image is not None:
            images = np.stack([np.asarray(c.image) for c in observation.cameras])
        return CameraObservation(
            object_pose=ObjectPose(
                position=np.asarray(pose.position),
                orientation=np.asarray(pose.orientation),
                confidence=float(pose.confidence),
            ),
            timestamp_s=float(observation.cameras[0].timestamp),
            images=images,
        )

    def get_camera_observation(self, t: int) -> CameraObservation:
        if self._frozen_camera is not None:
            return self._frozen_camera
        observation = self._camera_observation_now(t)
        if any(isinstance(f, CameraDropout) for f in self.faults):
            # The last frame before the dropout is all the tracker will ever have.
            self._frozen_camera = observation
            return observation
        if any(isinstance(f, LostTracking) for f in self.faults):
            observation.object_pose.confidence = 0.0
        return observation

    def forward_kinematics(
        self, position: np.ndarray, velocity: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        tips, tip_velocities = self._platform.forward_kinematics(position, velocity)
        return np.asarray(tips), np.asarray(tip_velocities)

    def finish_tick(self) -> None:
        # the observation of the last tick is read first, as any reader of the world does
        self._settle()

    def set_camera_images(self, enabled: bool) -> None:
        self._platform.enable_cameras = enabled and self.render_cameras

    def get_error(self) -> str | None:
        return None

    def shutdown(self) -> None:
        if not self._shut_down:
            self._shut_down = True
            client = self._finger._pybullet_client_id
            pybullet.disconnect(physicsClientId=client)
            # PyBullet reuses client ids: without this, SimFinger.__del__ of this robot
            # would later disconnect whichever world got the id next.
            self._finger._pybullet_client_id = -1
            # Likewise the collision objects' __del__ (removeBody): the table of a
            # collected robot would otherwise vanish from the next robot's world.
            self._step_pending = False
            for body in (
                getattr(self._platform, "cube", None),
                getattr(self._finger, "_table_id", None),
            ):
                if body is not None:
                    body._pybullet_client_id = -1
