"""Named robot sets, defined by operators: a campaign on a named set runs on exactly
those robots (e.g. the benchmark's hold-out robot, one not used for data collection),
and its results form a leaderboard of their own."""

from __future__ import annotations

from sqlalchemy import select
from sqlalchemy.orm import Session

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    STANDARD_ROBOT_SET,
    RobotSetDefine,
    RobotSetPublic,
)
from trifinger_cluster.policy_interface.protocol.names import API_PREFIX

from .errors import Invalid, NotFound
from .models import Robot, RobotSet, utcnow
from .upsert import upsert


def define_robot_set(session: Session, name: str, request: RobotSetDefine) -> RobotSet:
    if name == STANDARD_ROBOT_SET:
        raise Invalid(
            f"{STANDARD_ROBOT_SET!r} is the name of a campaign's default robots; "
            "choose another name"
        )
    names = list(dict.fromkeys(request.robots))
    known = set(session.scalars(select(Robot.name).where(Robot.name.in_(names))))
    unknown = [n for n in names if n not in known]
    if unknown:
        raise Invalid(
            f"robot {', '.join(map(repr, unknown))} does not exist; "
            f"GET {API_PREFIX}/robots lists them"
        )
    upsert(
        session,
        RobotSet,
        {
            "name": name,
            "robots": sorted(names),
            "description": request.description,
            "updated_at": utcnow(),
        },
    )
    return get_robot_set(session, name)


def get_robot_set(session: Session, name: str) -> RobotSet:
    robot_set = session.get(RobotSet, name)
    if robot_set is None:
        raise NotFound(f"robot set {name!r} not found")
    return robot_set


def list_robot_sets(session: Session) -> list[RobotSet]:
    return list(session.scalars(select(RobotSet).order_by(RobotSet.name)).all())


def robot_set_public(robot_set: RobotSet) -> RobotSetPublic:
    return RobotSetPublic(
        name=robot_set.name, robots=list(robot_set.robots), description=robot_set.description
    )
