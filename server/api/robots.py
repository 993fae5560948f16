"""Robots and health."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy import select

from ..errors import refusals
from ..models import Robot, SelfTestRecord
from ..schemas import RobotPublic, RobotsPublic
from .deps import CurrentUser, DatabaseDep, SessionDep
from .inputs import StrictJSONRoute

router = APIRouter(tags=["robots"], route_class=StrictJSONRoute)


@router.get(
    "/robots", response_model=RobotsPublic, operation_id="list_robots", responses=refusals(401)
)
def list_robots(session: SessionDep, user: CurrentUser) -> RobotsPublic:
    robots = session.scalars(select(Robot).order_by(Robot.name)).all()
    data = []
    for robot in robots:
        last = session.scalar(
            select(SelfTestRecord)
            .where(SelfTestRecord.robot_id == robot.id)
            .order_by(SelfTestRecord.id.desc())
            .limit(1)
        )
        data.append(
            RobotPublic(
                name=robot.name,
                backend=robot.backend,
                state=robot.state.value,
                state_reason=robot.state_reason,
                current_job_id=robot.current_job_id,
                last_heartbeat_at=robot.last_heartbeat_at,
                last_self_test=None
                if last is None
                else {
                    "passed": last.passed,
                    "summary": last.summary,
                    "at": last.created_at.isoformat(),
                    "job_id": last.job_id,
                },
            )
        )
    return RobotsPublic(data=data, count=len(data))


health = APIRouter(tags=["health"], route_class=StrictJSONRoute)


@health.get("/healthz", operation_id="healthz")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@health.get(
    "/readyz",
    operation_id="readyz",
    responses={503: {"description": "Not ready: the reason is in `detail`."}},
)
def readyz(db: DatabaseDep) -> dict[str, str]:
    """200 when the database serves what the hot path needs: reads of jobs, events,
    robots and tokens, a write transaction on robots and jobs, and (SQLite) a sound file
    by ``PRAGMA quick_check``, rerun at most every ``Database.integrity_max_age_s``."""
    problem = db.not_ready()
    if problem is not None:
        raise HTTPException(503, detail=f"database not ready: {problem}")
    return {"status": "ready"}
