"""Robots (as every user sees them) and health."""

from __future__ import annotations

from fastapi import APIRouter, HTTPException

from .. import fleet
from ..errors import refusals
from ..schemas import RobotPublic, RobotsPublic
from .deps import CurrentUser, DatabaseDep, SessionDep
from .inputs import StrictJSONRoute

router = APIRouter(tags=["robots"], route_class=StrictJSONRoute)


def _robot_public(row: fleet.FleetRow) -> RobotPublic:
    robot, last = row.robot, row.last_self_test
    return RobotPublic(
        name=robot.name,
        backend=robot.backend,
        state=robot.state.value,
        state_reason=robot.state_reason,
        current_job_id=robot.current_job_id,
        last_heartbeat_at=robot.last_heartbeat_at,
        last_self_test=None if last is None else fleet.self_test_brief(last),
    )


@router.get(
    "/robots", response_model=RobotsPublic, operation_id="list_robots", responses=refusals(401)
)
def list_robots(session: SessionDep, _user: CurrentUser) -> RobotsPublic:
    data = [_robot_public(row) for row in fleet.load_fleet(session)]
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
