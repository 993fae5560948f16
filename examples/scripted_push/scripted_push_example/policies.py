"""Scripted (untrained) policies for the TriFinger Push and Lift tasks.

The Push policy is a fingertip-space impedance controller: two fingers go round the cube
at a safe height, come down behind it (seen from the goal) and push it towards the goal;
the third finger stays up, out of the way. Torques are ``J^T F + g(q)``, with Jacobians
and gravity from Pinocchio on the robot's own URDF (``robot_properties_fingers``, which
``trifinger_simulation`` depends on, so the robot's runtime has it).

All torques are clipped to the +-0.397 Nm limit inside the policy: the cluster refuses
out-of-range actions rather than clipping them.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
import pinocchio
import robot_properties_fingers
from trifinger_rl_datasets import PolicyBase, PolicyConfig

TORQUE_LIMIT = 0.397
N_FINGERS = 3
#: Joint positions the fingers start each episode in (as in the reference environment).
INITIAL_JOINT_POSITION = np.array([0.0, 0.9, -2.0] * N_FINGERS)
TIP_LINKS = ("finger_tip_link_0", "finger_tip_link_120", "finger_tip_link_240")
UPPER_JOINTS = (
    "finger_base_to_upper_joint_0",
    "finger_base_to_upper_joint_120",
    "finger_base_to_upper_joint_240",
)

CUBE_HALF_WIDTH = 0.0325
#: Radius of the fingertip sphere around the tip frame, plus a little clearance.
TIP_RADIUS = 0.01
#: Tip height while travelling: well above the cube (6.5 cm); lower travel knocks it.
TRAVEL_HEIGHT = 0.10
#: Tip height while pushing: below the cube's centre so the push does not tip it over.
PUSH_HEIGHT = 0.025
#: Sideways offset of the two pushing fingers from the push line: two contacts keep the
#: cube from spinning away as a single point contact would.
LATERAL_OFFSET = 0.02
#: Distance behind the cube's face at which a finger comes down (cube may be rotated,
#: its corners reach up to 4.6 cm from the centre).
APPROACH_GAP = 0.03
#: Fingertips are kept within this radius of the arena centre: the barrier is at
#: 0.195 m, and near it the fingers run into joint limits.
REACH_RADIUS = 0.165
#: Goal distance under which the policy stops pushing (success needs < 2 cm).
GOAL_TOLERANCE = 0.008


def _urdf_path() -> Path:
    return Path(robot_properties_fingers.__file__).parent / "urdf" / "pro" / "trifingerpro.urdf"


class TriFingerModel:
    """Pinocchio model of the TriFingerPro: tip positions, Jacobians and gravity."""

    def __init__(self) -> None:
        self.model = pinocchio.buildModelFromUrdf(str(_urdf_path()))
        self.data = self.model.createData()
        self.tip_frames = [self.model.getFrameId(name) for name in TIP_LINKS]
        pinocchio.forwardKinematics(self.model, self.data, INITIAL_JOINT_POSITION)
        joints = [self.model.getJointId(name) for name in UPPER_JOINTS]
        #: xy of each finger's mount, used to pick the fingers best placed to push.
        self.base_xy = np.array([self.data.oMi[j].translation[:2] for j in joints])

    def update(self, q: np.ndarray) -> tuple[np.ndarray, list[np.ndarray], np.ndarray]:
        """Tip positions (3, 3), per-finger 3x9 Jacobians and gravity torques at q."""
        pinocchio.computeJointJacobians(self.model, self.data, q)
        pinocchio.updateFramePlacements(self.model, self.data)
        tips = np.array([self.data.oMf[f].translation for f in self.tip_frames])
        jacobians = [
            pinocchio.getFrameJacobian(
                self.model, self.data, f, pinocchio.ReferenceFrame.LOCAL_WORLD_ALIGNED
            )[:3]
            for f in self.tip_frames
        ]
        gravity = pinocchio.computeGeneralizedGravity(self.model, self.data, q)
        return tips, jacobians, np.asarray(gravity)


def _within_reach(xy: np.ndarray) -> np.ndarray:
    radius = float(np.linalg.norm(xy))
    return xy if radius <= REACH_RADIUS else xy * (REACH_RADIUS / radius)


def clip_torque(torque: np.ndarray) -> np.ndarray:
    # float64 clipped to exactly 0.397: passes a float64 check against 0.397 as well as
    # the reference environment's float32 one (float32(0.397) is slightly above 0.397).
    return np.clip(np.asarray(torque, dtype=np.float64), -TORQUE_LIMIT, TORQUE_LIMIT)


class ScriptedPushPolicy(PolicyBase):
    """Push the cube to the goal with a two-finger fingertip impedance controller.

    Needs no training. Works on the dict observation (``flatten_obs=False``); reads the
    joint state, the (delayed, 10 Hz) tracked cube position and the goal position.
    """

    #: Fingertip stiffness (N/m) and damping (N s/m) of the impedance controller.
    kp = 60.0
    kd = 1.5
    #: Cap on the position error the stiffness acts on: bounds the force, so the tips
    #: travel at a moderate speed instead of slamming into the cube or the barrier.
    max_error = 0.04
    #: Joint damping (Nm s/rad) on top of the tip damping: calms the null motions.
    joint_kd = 0.01

    def __init__(
        self,
        action_space: gym.Space,
        observation_space: gym.Space,
        episode_length: int,
    ) -> None:
        super().__init__(action_space, observation_space, episode_length)
        self.kin = TriFingerModel()
        self.reset()

    @staticmethod
    def get_policy_config() -> PolicyConfig:
        return PolicyConfig(flatten_obs=False, image_obs=False)

    def reset(self) -> None:
        self.pushers: tuple[int, int] = (0, 1)
        self.pushing = np.zeros(N_FINGERS, dtype=bool)
        self.direction = np.array([1.0, 0.0])
        self.home_tips: np.ndarray | None = None

    def _choose_pushers(self, push_dir: np.ndarray) -> tuple[int, int]:
        # The fingers whose mounts lie most behind the cube push "forward", away from
        # their base, where they are strong and do not reach over the cube.
        score = -(self.kin.base_xy @ push_dir)
        first, second = np.argsort(-score)[:2]
        return (int(first), int(second))

    def get_action(self, observation: Any) -> np.ndarray:
        robot = observation["robot_observation"]
        q = np.asarray(robot["position"], dtype=np.float64)
        dq = np.asarray(robot["velocity"], dtype=np.float64)
        tip_vel = np.asarray(robot["fingertip_velocity"], dtype=np.float64)
        cube = np.asarray(observation["camera_observation"]["object_position"], dtype=np.float64)
        goal = np.asarray(observation["desired_goal"]["object_position"], dtype=np.float64)

        tips, jacobians, gravity = self.kin.update(q)
        if self.home_tips is None:
            # Where the idle finger waits: straight above its first position.
            self.home_tips = tips.copy()
            self.home_tips[:, 2] = np.maximum(self.home_tips[:, 2], TRAVEL_HEIGHT)

        to_goal = goal[:2] - cube[:2]
        goal_distance = float(np.linalg.norm(to_goal))
        if goal_distance > 1e-3:
            new_direction = to_goal / goal_distance
            # Re-plan who pushes only while nobody is in contact: swapping fingers in
            # mid-push would drag a finger through the cube.
            if not self.pushing.any() or new_direction @ self.direction < 0.5:
                self.pushers = self._choose_pushers(new_direction)
                self.pushing[:] = False
            self.direction = new_direction
        u = self.direction
        side = np.array([-u[1], u[0]])

        targets = self.home_tips.copy()
        for rank, finger in enumerate(self.pushers):
            offset = LATERAL_OFFSET if rank == 0 else -LATERAL_OFFSET
            # Put the finger on the side of the push line its mount is on, so the two
            # fingers never cross each other.
            if (self.kin.base_xy[finger] - cube[:2]) @ side < (
                self.kin.base_xy[self.pushers[1 - rank]] - cube[:2]
            ) @ side:
                offset = -abs(offset)
            else:
                offset = abs(offset)
            rel = tips[finger, :2] - cube[:2]
            along, across = rel @ u, rel @ side
            behind_face = -(CUBE_HALF_WIDTH + TIP_RADIUS)
            contact_xy = cube[:2] + u * behind_face + side * offset
            approach_xy = cube[:2] + u * (behind_face - APPROACH_GAP) + side * offset
            # Near the barrier the point behind the cube is out of reach (the tips
            # would stall against a joint limit): aim for the nearest reachable point.
            # A cube right at the barrier then stays there; this policy cannot get it
            # off (a dragging or flicking move would be needed).
            approach_xy = _within_reach(approach_xy)
            contact_xy = _within_reach(contact_xy)

            if self.pushing[finger]:
                # Lost the cube (it turned away or the finger slipped past): go round.
                if (
                    abs(across - offset) > 0.035
                    or along > -CUBE_HALF_WIDTH * 0.5
                    or along < behind_face - 2 * APPROACH_GAP
                ):
                    self.pushing[finger] = False
            elif (
                np.linalg.norm(tips[finger, :2] - approach_xy) < 0.015
                and tips[finger, 2] < PUSH_HEIGHT + 0.015
            ):
                self.pushing[finger] = True

            if self.pushing[finger]:
                # Aim a little into the cube: the stiffness turns that into a push whose
                # strength falls off as the cube nears the goal (delayed tracking would
                # otherwise make it overshoot).
                depth = 0.0 if goal_distance < GOAL_TOLERANCE else min(0.025, goal_distance)
                xy = contact_xy + u * depth
                targets[finger] = (xy[0], xy[1], PUSH_HEIGHT)
            elif np.linalg.norm(tips[finger, :2] - approach_xy) < 0.02 or (
                along < behind_face - 0.5 * APPROACH_GAP and abs(across - offset) < 0.03
            ):
                # Above (or already behind) the approach point: come down.
                targets[finger] = (approach_xy[0], approach_xy[1], PUSH_HEIGHT)
            elif tips[finger, 2] < TRAVEL_HEIGHT - 0.02:
                # Low and in the wrong place: rise first so as not to sweep the cube.
                targets[finger] = (tips[finger, 0], tips[finger, 1], TRAVEL_HEIGHT)
            else:
                targets[finger] = (approach_xy[0], approach_xy[1], TRAVEL_HEIGHT)

        torque = gravity - self.joint_kd * dq
        for finger in range(N_FINGERS):
            error = targets[finger] - tips[finger]
            norm = float(np.linalg.norm(error))
            if norm > self.max_error:
                error *= self.max_error / norm
            force = self.kp * error - self.kd * tip_vel[finger]
            torque += jacobians[finger].T @ force
        return clip_torque(torque)


class HoldStillLiftPolicy(PolicyBase):
    """Placeholder for Lift: holds the fingers still in their initial pose.

    A joint-space PD controller with gravity compensation; it does not try to lift the
    cube. It exists so that ``trifinger.toml`` can name a Lift policy.
    """

    kp = 3.0
    kd = 0.05

    def __init__(
        self,
        action_space: gym.Space,
        observation_space: gym.Space,
        episode_length: int,
    ) -> None:
        super().__init__(action_space, observation_space, episode_length)
        self.kin = TriFingerModel()

    @staticmethod
    def get_policy_config() -> PolicyConfig:
        return PolicyConfig(flatten_obs=False, image_obs=False)

    def get_action(self, observation: Any) -> np.ndarray:
        robot = observation["robot_observation"]
        q = np.asarray(robot["position"], dtype=np.float64)
        dq = np.asarray(robot["velocity"], dtype=np.float64)
        _, _, gravity = self.kin.update(q)
        torque = gravity + self.kp * (INITIAL_JOINT_POSITION - q) - self.kd * dq
        return clip_torque(torque)
