"""Faults a simulated robot can be given, for drills and tests of the self-test."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class WeakJoint:
    """The motor of ``joint`` delivers only ``torque_scale`` of the commanded torque."""

    joint: int
    torque_scale: float = 0.1


@dataclass(frozen=True)
class StuckJoint:
    """``joint`` does not move, whatever torque it gets."""

    joint: int


@dataclass(frozen=True)
class CameraDropout:
    """The cameras deliver no new frames: the object pose goes stale."""


@dataclass(frozen=True)
class LostTracking:
    """Frames arrive but the tracker cannot find the cube (confidence 0)."""


Fault = WeakJoint | StuckJoint | CameraDropout | LostTracking


def parse_fault(text: str) -> Fault:
    """Parse ``weak_joint:3[:0.1]``, ``stuck_joint:4``, ``camera_dropout``, ``lost_tracking``."""
    name, *args = text.strip().split(":")
    try:
        if name == "weak_joint":
            return WeakJoint(int(args[0]), float(args[1]) if len(args) > 1 else 0.1)
        if name == "stuck_joint":
            return StuckJoint(int(args[0]))
        if name == "camera_dropout" and not args:
            return CameraDropout()
        if name == "lost_tracking" and not args:
            return LostTracking()
    except (IndexError, ValueError):
        pass
    raise ValueError(
        f"bad fault {text!r}; use weak_joint:J[:SCALE], stuck_joint:J, camera_dropout or "
        "lost_tracking (J = joint 0..8)"
    )
