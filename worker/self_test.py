"""The robot's self-test after every job.

Checks and thresholds follow ``robot_fingers``' ``trifingerpro_post_submission``:
joints must reach test poses within 0.2 (norm over all joints, rad) with fingertip
sensors below 0.2 in free space, and must *not* reach poses behind the end stops
(fingers against the floor or each other), where the sensors must report contact.
The object tracker must see the cube (confidence) lying on the ground, with fresh
camera frames. Every check keeps its value and threshold so operators can watch a
joint degrade over days.

A healthy robot never fails it, whatever the policy did: the job moves the cube off the
barrier before it (see ``job.py``), and the free-space poses keep every finger link above
any cube lying in the arena, so the cube cannot block them (``FINGER_CLEARANCE_M``).
The end-stop poses need no free space: a cube under a finger only adds contact.

Each pose is held for at most ``POSE_TICKS``, and less once the joints are at rest and
holding on could not change the check's verdict (``resets.hold_until_settled``): a healthy
robot is still within about 500 ticks, a faulty one is held the full time. The report
keeps how long the whole test and each part of it took (``duration_s``, ``parts``).
"""

from __future__ import annotations

import math
import time
from collections.abc import Hashable
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from trifinger_cluster.policy_interface.tasks import CUBE_WIDTH_M, TICKS_PER_SECOND

from .backend import RobotBackend, RobotObservation
from .resets import Verdict, hold_position, hold_until_settled

POSITION_TOLERANCE_RAD = 0.2
PUSH_SENSOR_THRESHOLD = 0.2
POSE_TICKS = 1000
#: The tallest a cube lying on the floor can stand: on an edge, its face diagonal.
MAX_RESTING_CUBE_HEIGHT_M = CUBE_WIDTH_M * math.sqrt(2)
#: Every link of every finger is at least this high in each reachable pose and in the
#: safe pose (PyBullet bounding boxes, checked by ``tests/test_self_test.py``).
FINGER_CLEARANCE_M = 0.11
#: Test poses in the spirit of post_submission (joint 0 out and in, joint 1 low and
#: high, joint 2 bent), chosen so that *no finger link comes lower than
#: FINGER_CLEARANCE_M*: a cube lying anywhere in the arena, flat, on an edge or against
#: the barrier, can never block them or touch a fingertip, whatever the policy left
#: behind. post_submission's own poses (and our earlier (0, 0.9, -1.7)) bring the tips
#: down to 6 cm, where a cube the policy pushed under a finger held it off its pose and
#: drained healthy robots. Stretched poses (joint 2 near 0) with clearance put the tips
#: against the barrier, so joint 2's far range is left to the end-stop checks. Joint 0
#: stays inside the TriFingerPro limits [-0.33, 1.0].
REACHABLE_POSES = (
    (0.75, 1.2, -2.3),
    (0.9, 1.3, -2.5),
    (0.0, 0.6, -2.4),
    (-0.3, 1.2, -2.0),
)
#: Where the fingers wait between checks and while the tracker is sampled: high, clear.
SAFE_POSE = (0.0, 0.9, -2.2)
#: Behind the end stops: fingers straight down into the floor, or stretched flat.
UNREACHABLE_POSES = (
    (0.0, 0.0, 0.0),
    (0.0, 1.5, 0.0),
)
#: These poses press the tips into the floor, where a cube can lie: a finger that lands
#: on the cube touches it with a link and its tip feels nothing. Each has a second pose
#: whose tips land at least 14 cm away from the first one's (measured: (0, 0, 0) lands
#: finger 0 at (0.084, -0.016), (0.5, 0, 0) at (-0.054, -0.063); (0, 1.5, 0) at
#: (0.081, 0.165), (0.6, 1.5, 0) at (-0.082, 0.164)), while a cube blocks a tip only
#: within about 6 cm of its centre (half diagonal 4.6 cm, tip radius 1 cm). So the cube
#: covers at most one of a finger's two spots: a finger that feels no contact at the
#: first tries the second, and only a finger that feels nothing at both fails the check.
ALTERNATIVE_UNREACHABLE_POSES = (
    (0.5, 0.0, 0.0),
    (0.6, 1.5, 0.0),
)
TRACKING_MIN_CONFIDENCE = 0.5
#: The cube must lie on the floor: its centre half a width above it, within this.
CUBE_ON_GROUND_TOLERANCE_M = 0.015
#: Newest camera frame no older than this (the tracker runs at 10 Hz, ~100-200 ms late).
MAX_CAMERA_AGE_S = 0.3
TRACKING_SAMPLES = 10
TRACKING_SAMPLE_TICKS = 100


@dataclass
class Check:
    name: str
    passed: bool
    value: float
    threshold: float
    #: "max" when value must stay at or below threshold, "min" when at or above
    bound: str
    detail: str = ""


@dataclass
class Part:
    """One stage of the test: how long it took, in wall and robot time."""

    name: str
    duration_s: float
    ticks: int


@dataclass
class SelfTestReport:
    checks: list[Check] = field(default_factory=list)
    #: wall time of the whole test
    duration_s: float = 0.0
    #: the stages in order (each pose with its checks, the tracker's samples)
    parts: list[Part] = field(default_factory=list)

    @property
    def passed(self) -> bool:
        return bool(self.checks) and all(c.passed for c in self.checks)

    @property
    def failed_checks(self) -> list[Check]:
        return [c for c in self.checks if not c.passed]

    def summary(self) -> str:
        if self.passed:
            return f"self-test passed ({len(self.checks)} checks)"
        parts = [
            f"{c.name}: {c.value:.3g} ({'≤' if c.bound == 'max' else '≥'} {c.threshold:g} required)"
            for c in self.failed_checks
        ]
        return "self-test failed: " + "; ".join(parts)

    def to_dict(self) -> dict[str, Any]:
        return {
            "passed": self.passed,
            "summary": self.summary(),
            "checks": [asdict(c) for c in self.checks],
            "duration_s": round(self.duration_s, 3),
            "parts": [{**asdict(p), "duration_s": round(p.duration_s, 3)} for p in self.parts],
        }


def _max_check(name: str, value: float, threshold: float, detail: str = "") -> Check:
    return Check(name, bool(value <= threshold), float(value), threshold, "max", detail)


def _min_check(name: str, value: float, threshold: float, detail: str = "") -> Check:
    return Check(name, bool(value >= threshold), float(value), threshold, "min", detail)


def _fmt(values: np.ndarray) -> str:
    return "[" + ", ".join(f"{v:.3f}" for v in values) + "]"


class _Stopwatch:
    """Times the stages of one test into its report."""

    def __init__(self, report: SelfTestReport) -> None:
        self.report = report
        self.started = self.lap = time.perf_counter()
        self.ticks = 0

    def hold(
        self,
        robot: RobotBackend,
        joints: tuple[float, ...] | np.ndarray,
        verdict: Verdict | None = None,
    ) -> RobotObservation:
        observation, ticks = hold_until_settled(robot, np.asarray(joints), POSE_TICKS, verdict)
        self.ticks += ticks
        return observation

    def part(self, name: str) -> None:
        now = time.perf_counter()
        self.report.parts.append(Part(name, now - self.lap, self.ticks))
        self.lap, self.ticks = now, 0
        self.report.duration_s = now - self.started


def _decided(value: float, threshold: float, drift: float) -> bool:
    """Whether ``value`` stays on its side of ``threshold`` if it moves ``drift``."""
    return abs(value - threshold) > drift


def _reach_verdict(goal: np.ndarray) -> Verdict:
    def verdict(observation: RobotObservation, drift: float) -> Hashable | None:
        error = float(np.linalg.norm(goal - observation.position))
        if not _decided(error, POSITION_TOLERANCE_RAD, drift):
            return None
        return error <= POSITION_TOLERANCE_RAD, float(np.max(observation.tip_force)) <= (
            PUSH_SENSOR_THRESHOLD
        )

    return verdict


def _contact_verdict(goal: np.ndarray | None) -> Verdict:
    """End stop (if ``goal``) not reached, and which fingertips feel contact."""

    def verdict(observation: RobotObservation, drift: float) -> Hashable | None:
        contact = tuple(bool(f >= PUSH_SENSOR_THRESHOLD) for f in observation.tip_force)
        if goal is None:
            return contact
        error = float(np.linalg.norm(goal - observation.position))
        if not _decided(error, POSITION_TOLERANCE_RAD, drift):
            return None
        return error >= POSITION_TOLERANCE_RAD, contact

    return verdict


def run_self_test(robot: RobotBackend) -> SelfTestReport:
    report = SelfTestReport()
    watch = _Stopwatch(report)
    error = robot.get_error()
    report.checks.append(
        Check("robot_driver", error is None, 0.0 if error is None else 1.0, 0.0, "max", error or "")
    )
    for i, joints in enumerate(REACHABLE_POSES):
        goal = np.array(joints * 3)
        observation = watch.hold(robot, goal, _reach_verdict(goal))
        joint_error = goal - observation.position
        report.checks.append(
            _max_check(
                f"reach_pose_{i}",
                float(np.linalg.norm(joint_error)),
                POSITION_TOLERANCE_RAD,
                f"per-joint error {_fmt(joint_error)} rad",
            )
        )
        report.checks.append(
            _max_check(
                f"tip_force_free_pose_{i}",
                float(np.max(observation.tip_force)),
                PUSH_SENSOR_THRESHOLD,
                f"tip force {_fmt(observation.tip_force)}",
            )
        )
        watch.part(f"reach_pose_{i}")
    for i, (joints, alternative) in enumerate(
        zip(UNREACHABLE_POSES, ALTERNATIVE_UNREACHABLE_POSES, strict=True)
    ):
        watch.hold(robot, SAFE_POSE * 3)
        goal = np.array(joints * 3)
        observation = watch.hold(robot, goal, _contact_verdict(goal))
        report.checks.append(
            _min_check(
                f"end_stop_{i}",
                float(np.linalg.norm(goal - observation.position)),
                POSITION_TOLERANCE_RAD,
                f"position {_fmt(observation.position)} rad",
            )
        )
        tip_force, detail = _contact_force(robot, watch, observation.tip_force, alternative)
        report.checks.append(
            _min_check(
                f"tip_force_contact_{i}",
                float(np.min(tip_force)),
                PUSH_SENSOR_THRESHOLD,
                f"tip force {_fmt(tip_force)}{detail}",
            )
        )
        watch.part(f"end_stop_{i}")
    watch.hold(robot, SAFE_POSE * 3)
    watch.part("safe_pose")
    watch.ticks = _check_object_tracking(robot, report)
    watch.part("object_tracking")
    return report


def _contact_force(
    robot: RobotBackend,
    watch: _Stopwatch,
    tip_force: np.ndarray,
    alternative: tuple[float, float, float],
) -> tuple[np.ndarray, str]:
    """Per-finger contact force, retrying at the alternative spot where none was felt."""
    missing = np.flatnonzero(tip_force < PUSH_SENSOR_THRESHOLD)
    if missing.size == 0:
        return tip_force, ""
    # Only the fingers that felt nothing move; the others wait in the safe pose.
    safe = np.array(SAFE_POSE * 3)
    watch.hold(robot, safe)
    goal = safe.copy()
    for finger in missing:
        goal[3 * finger : 3 * finger + 3] = alternative
    retried = watch.hold(robot, goal, _contact_verdict(None)).tip_force
    best = tip_force.copy()
    best[missing] = np.maximum(tip_force[missing], retried[missing])
    fingers = ", ".join(str(int(f)) for f in missing)
    return best, f" (finger {fingers} retried at the second spot)"


def _check_object_tracking(robot: RobotBackend, report: SelfTestReport) -> int:
    """The tracker's checks; returns the ticks its samples took."""
    confidences, heights, ages = [], [], []
    hold = np.array(SAFE_POSE * 3)
    for _ in range(TRACKING_SAMPLES):
        hold_position(robot, hold, TRACKING_SAMPLE_TICKS)
        t = robot.get_current_timeindex()
        camera = robot.get_camera_observation(t)
        confidences.append(camera.object_pose.confidence)
        heights.append(float(camera.object_pose.position[2]))
        ages.append(t / TICKS_PER_SECOND - camera.timestamp_s)
    report.checks.append(
        _min_check("tracking_confidence", float(np.mean(confidences)), TRACKING_MIN_CONFIDENCE)
    )
    height_error = abs(float(np.median(heights)) - CUBE_WIDTH_M / 2)
    report.checks.append(
        _max_check(
            "cube_on_ground",
            height_error,
            CUBE_ON_GROUND_TOLERANCE_M,
            f"cube centre at z = {np.median(heights):.4f} m",
        )
    )
    report.checks.append(
        _max_check("camera_frame_age", float(max(ages)), MAX_CAMERA_AGE_S, "seconds")
    )
    return TRACKING_SAMPLES * TRACKING_SAMPLE_TICKS
