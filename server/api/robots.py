"""Robots and health."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException
from sqlalchemy import select, text

from ..models import Robot, SelfTestRecord
from ..schemas import RobotPublic, RobotsPublic
from .deps import CurrentUser, DatabaseDep, SessionDep

router = APIRouter(tags=["robots"])


@router.get("/robots", response_model=RobotsPublic, operation_id="list_robots")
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


health = APIRouter(tags=["health"])


@health.get("/healthz", operation_id="healthz")
def healthz() -> dict[str, str]:
    return {"status": "ok"}


@health.get("/readyz", operation_id="readyz")
def readyz(db: DatabaseDep) -> dict[str, str]:
    try:
        with db.read() as session:
            session.execute(text("SELECT 1"))
            session.execute(select(Robot.id).limit(1))
    except Exception as error:
        raise HTTPException(503, detail=f"database not ready: {type(error).__name__}") from None
    return {"status": "ready"}
