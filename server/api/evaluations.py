"""Evaluation routes."""

from __future__ import annotations

from fastapi import APIRouter, status

from .. import evaluations as service
from ..errors import refusals
from ..models import User
from ..schemas import EvaluationCreate, EvaluationPublic
from .deps import CurrentUser, SessionDep, SettingsDep, WriteSessionDep
from .inputs import Id, StrictJSONRoute

router = APIRouter(
    prefix="/evaluations",
    tags=["evaluations"],
    route_class=StrictJSONRoute,
    responses=refusals(401),
)


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=EvaluationPublic,
    operation_id="create_evaluation",
    responses=refusals(413, 422, 429),
)
def create_evaluation(
    body: EvaluationCreate, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> EvaluationPublic:
    owner = session.get(User, user.id)
    assert owner is not None
    evaluation = service.create_evaluation(session, owner, body, settings)
    session.flush()
    return service.evaluation_public(session, evaluation, settings)


@router.get(
    "/{evaluation_id}",
    response_model=EvaluationPublic,
    operation_id="get_evaluation",
    responses=refusals(404, 422),
)
def get_evaluation(
    evaluation_id: Id, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> EvaluationPublic:
    evaluation = service.get_evaluation(session, user, evaluation_id)
    return service.evaluation_public(session, evaluation, settings)
