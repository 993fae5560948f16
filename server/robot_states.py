"""The robot state machine: the allowed transitions, and the one function that writes a
robot's state (as ``job_states`` does for jobs).

::

    offline --heartbeat--> idle <--job ends / job starts--> busy
       ^                    |  \\                            |
       |                    |   `--drain--> draining <--drain-'  (finishes its job, takes
       `--no heartbeat------+                |                    no new one; resume -> idle)
                            |                |
                            `--self-test failed / operator--> deactivated
                                                              | resume: self-test first,
                                                              `-> idle only if it passes

``deactivated`` records the reason, who and when (a failed self-test, or an operator);
a further failed self-test while deactivated records the new values (deactivated ->
deactivated). A deactivated robot that goes silent stays deactivated: its reason matters
more than its silence.
"""

from __future__ import annotations

from typing import Any

from sqlalchemy.orm import Session, object_session

from .models import Robot, RobotEvent, RobotState, utcnow

R = RobotState
ALLOWED_TRANSITIONS: dict[RobotState, frozenset[RobotState]] = {
    R.OFFLINE: frozenset({R.IDLE, R.BUSY, R.DRAINING, R.DEACTIVATED}),
    R.IDLE: frozenset({R.BUSY, R.DRAINING, R.DEACTIVATED, R.OFFLINE}),
    R.BUSY: frozenset({R.IDLE, R.DRAINING, R.DEACTIVATED, R.OFFLINE}),
    R.DRAINING: frozenset({R.IDLE, R.BUSY, R.DEACTIVATED, R.OFFLINE}),
    R.DEACTIVATED: frozenset({R.IDLE, R.BUSY, R.DEACTIVATED}),
}
#: States in which a robot is given no new job.
UNAVAILABLE = frozenset({R.DRAINING, R.DEACTIVATED, R.OFFLINE})


class IllegalRobotTransition(ValueError):
    def __init__(self, robot: str, current: RobotState, target: RobotState) -> None:
        super().__init__(f"robot {robot}: {current.value} -> {target.value} is not allowed")
        self.current = current
        self.target = target


def can_transition(current: RobotState, target: RobotState) -> bool:
    return target in ALLOWED_TRANSITIONS[current]


def set_state(
    robot: Robot,
    target: RobotState,
    *,
    reason: str | None,
    by: str,
    session: Session | None = None,
    data: dict[str, Any] | None = None,
) -> None:
    """Move ``robot`` to ``target``: state, reason, who and when, plus a ``state`` event.

    The only writer of ``Robot.state``. Refuses a move the map does not allow. Uses the
    caller's session (``session`` or the robot's own) and does not commit it.
    """
    current = robot.state
    if current is None:  # a robot row not flushed yet: its column default
        current = RobotState.OFFLINE
    if not can_transition(current, target):
        raise IllegalRobotTransition(robot.name, current, target)
    robot.state = target
    robot.state_reason = reason
    robot.state_changed_at = utcnow()
    robot.state_changed_by = by
    session = session or object_session(robot)
    if session is None or robot.id is None:
        return  # not in the database yet: nothing to attach the event to
    event: dict[str, Any] = {"from": current.value, "to": target.value}
    if data:
        event.update(data)
    session.add(RobotEvent(robot_id=robot.id, kind="state", by=by, reason=reason, data=event))


def record_event(
    session: Session,
    robot: Robot,
    kind: str,
    *,
    by: str | None,
    reason: str | None = None,
    data: dict[str, Any] | None = None,
) -> RobotEvent:
    """Another entry of the robot's history (a command, a host error)."""
    event = RobotEvent(robot_id=robot.id, kind=kind, by=by, reason=reason, data=data or {})
    session.add(event)
    return event
