"""A healthy robot passes its self-test wherever the policy left the cube.

The cube is put where policies leave it (against the barrier, at the centre, under each
finger's test pose, tilted, on an edge, held between the fingertips) and the self-test
runs *without* the barrier reset first: its free-space poses must be out of any resting
cube's reach on their own (``FINGER_CLEARANCE_M``). The job adds the reset on top.

CI runs one placement of each kind; ``bash scripts/test.sh --stress`` (or ``pytest -m stress``)
runs all 200 (about 15 minutes on 2 cores).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import pybullet
import pytest

from trifinger_cluster.policy_interface.tasks import ARENA_RADIUS_M, CUBE_WIDTH_M
from trifinger_cluster.worker.resets import hold_position, move_fingers_to_initial
from trifinger_cluster.worker.self_test import (
    FINGER_CLEARANCE_M,
    MAX_RESTING_CUBE_HEIGHT_M,
    REACHABLE_POSES,
    SAFE_POSE,
    run_self_test,
)
from trifinger_cluster.worker.sim_backend import SimRobot

HALF = CUBE_WIDTH_M / 2
SETTLE_TICKS = 300


@dataclass(frozen=True)
class Placement:
    kind: str
    position: tuple[float, float, float]
    #: quaternion x, y, z, w
    orientation: tuple[float, float, float, float]
    #: close the fingertips on the cube before the self-test
    grasp: bool = False

    def __str__(self) -> str:
        x, y, z = self.position
        return f"{self.kind}@({x:+.3f},{y:+.3f},{z:.3f})"


def _quat(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    x, y, z, w = pybullet.getQuaternionFromEuler([roll, pitch, yaw])
    return (x, y, z, w)


def _tip_positions(joints: tuple[float, float, float]) -> np.ndarray:
    robot = SimRobot(1)
    try:
        tips, _ = robot.forward_kinematics(np.array(joints * 3), np.zeros(9))
        return np.array(tips)
    finally:
        robot.shutdown()


def placements() -> list[Placement]:
    rng = np.random.default_rng(20230501)
    out: list[Placement] = []
    # against the barrier, flat, all round the arena
    barrier_r = ARENA_RADIUS_M - HALF * math.sqrt(2)
    for k in range(60):
        angle = 2 * math.pi * k / 60
        yaw = float(rng.uniform(0, math.pi / 2))
        out.append(
            Placement(
                "barrier",
                (barrier_r * math.cos(angle), barrier_r * math.sin(angle), HALF),
                _quat(0, 0, yaw),
            )
        )
    for _ in range(20):
        xy = rng.uniform(-0.02, 0.02, 2)
        out.append(
            Placement(
                "centre", (float(xy[0]), float(xy[1]), HALF), _quat(0, 0, rng.uniform(0, 1.6))
            )
        )
    # right under each fingertip of every free-space pose
    for joints in (*REACHABLE_POSES, SAFE_POSE):
        for tip in _tip_positions(joints):
            for yaw in (0.0, math.pi / 4):
                out.append(
                    Placement("under_tip", (float(tip[0]), float(tip[1]), HALF), _quat(0, 0, yaw))
                )
    for _ in range(40):
        r, a = rng.uniform(0, 0.15), rng.uniform(0, 2 * math.pi)
        tilt = rng.uniform(0.2, 0.7)
        out.append(
            Placement(
                "tilted",
                (r * math.cos(a), r * math.sin(a), HALF * math.sqrt(2) + 0.01),
                _quat(tilt, rng.uniform(-0.3, 0.3), rng.uniform(0, 1.6)),
            )
        )
    # balanced on an edge: the tallest a resting cube can stand
    for _ in range(25):
        r, a = rng.uniform(0, 0.16), rng.uniform(0, 2 * math.pi)
        out.append(
            Placement(
                "edge",
                (r * math.cos(a), r * math.sin(a), MAX_RESTING_CUBE_HEIGHT_M / 2 + 0.001),
                _quat(math.pi / 4, 0, rng.uniform(0, 1.6)),
            )
        )
    for _ in range(25):
        r, a = rng.uniform(0, 0.05), rng.uniform(0, 2 * math.pi)
        z = rng.uniform(HALF + 0.005, 0.09)
        out.append(
            Placement(
                "held",
                (r * math.cos(a), r * math.sin(a), z),
                _quat(0, 0, rng.uniform(0, 1.6)),
                True,
            )
        )
    return out


ALL = placements()
#: one of each kind, the first
SAMPLE = [next(p for p in ALL if p.kind == kind) for kind in dict.fromkeys(p.kind for p in ALL)]


def _place(robot: SimRobot, placement: Placement) -> None:
    move_fingers_to_initial(robot)
    robot.platform.cube.set_state(list(placement.position), list(placement.orientation))
    if placement.grasp:
        centre = np.array(placement.position)
        # three tips 120 degrees apart, pressing 5 mm into the cube's sides
        tips = [
            centre + (HALF - 0.005) * np.array([math.cos(a), math.sin(a), 0.0])
            for a in (math.pi / 2, math.pi / 2 + 2 * math.pi / 3, math.pi / 2 + 4 * math.pi / 3)
        ]
        current = robot.get_robot_observation(robot.get_current_timeindex()).position
        joints, _ = robot.platform.simfinger.kinematics.inverse_kinematics(tips, current)
        hold_position(robot, np.asarray(joints), SETTLE_TICKS)
    else:
        move_fingers_to_initial(robot, SETTLE_TICKS)


def _check(placement: Placement) -> None:
    robot = SimRobot(1)
    try:
        _place(robot, placement)
        report = run_self_test(robot)
        assert report.passed, f"{placement}: {report.summary()}"
    finally:
        robot.shutdown()


def test_there_are_200_placements_of_every_kind() -> None:
    assert len(ALL) >= 200
    assert {p.kind for p in ALL} == {"barrier", "centre", "under_tip", "tilted", "edge", "held"}


def test_free_space_poses_keep_every_finger_link_above_any_resting_cube() -> None:
    robot = SimRobot(1)
    try:
        finger = robot.platform.simfinger
        client, body = finger._pybullet_client_id, finger.finger_id
        for joints in (*REACHABLE_POSES, SAFE_POSE):
            for index, value in zip(finger.pybullet_joint_indices, joints * 3, strict=True):
                pybullet.resetJointState(body, index, value, physicsClientId=client)
            lowest = min(
                pybullet.getAABB(body, link, physicsClientId=client)[0][2]
                for link in range(pybullet.getNumJoints(body, physicsClientId=client))
                if b"finger" in pybullet.getJointInfo(body, link, physicsClientId=client)[12]
            )
            assert lowest >= FINGER_CLEARANCE_M > MAX_RESTING_CUBE_HEIGHT_M + 0.01, (joints, lowest)
    finally:
        robot.shutdown()


@pytest.mark.parametrize("placement", SAMPLE, ids=str)
def test_self_test_passes_for_each_kind_of_placement(placement: Placement) -> None:
    _check(placement)


@pytest.mark.stress
@pytest.mark.parametrize("placement", ALL, ids=str)
def test_self_test_passes_for_every_placement(placement: Placement) -> None:
    _check(placement)
