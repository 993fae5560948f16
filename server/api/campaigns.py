"""Campaign routes: create, list, read, cancel, resume (``campaigns.py``)."""

from __future__ import annotations

from fastapi import APIRouter, status

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    CampaignCreate,
    CampaignPublic,
    CampaignSummary,
)

from .. import campaigns as service
from ..errors import refusals
from ..models import User
from .deps import CurrentUser, SessionDep, SettingsDep, WriteSessionDep
from .inputs import LabelPath, StrictJSONRoute

router = APIRouter(
    prefix="/campaigns",
    tags=["campaigns"],
    route_class=StrictJSONRoute,
    responses=refusals(401),
)


def _owner(session: SessionDep, user: User) -> User:
    owner = session.get(User, user.id)
    assert owner is not None
    return owner


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=CampaignPublic,
    operation_id="create_campaign",
    responses=refusals(409, 413, 422, 429),
)
def create_campaign(
    body: CampaignCreate, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> CampaignPublic:
    campaign = service.create_campaign(session, _owner(session, user), body, settings)
    session.flush()
    return service.campaign_public(session, campaign, settings)


@router.get("", response_model=list[CampaignSummary], operation_id="list_campaigns")
def list_campaigns(session: SessionDep, user: CurrentUser) -> list[CampaignSummary]:
    campaigns = service.list_campaigns(session, user)
    trials = service.campaign_trials(session, campaigns)
    return [service.campaign_summary(c, trials.get(c.id, [])) for c in campaigns]


@router.get(
    "/{name}",
    response_model=CampaignPublic,
    operation_id="get_campaign",
    responses=refusals(404, 422),
)
def get_campaign(
    name: LabelPath, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> CampaignPublic:
    campaign = service.get_campaign(session, user, name)
    return service.campaign_public(session, campaign, settings)


@router.post(
    "/{name}/cancel",
    response_model=CampaignPublic,
    operation_id="cancel_campaign",
    responses=refusals(404, 409, 422),
)
def cancel_campaign(
    name: LabelPath, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> CampaignPublic:
    campaign = service.cancel_campaign(session, _owner(session, user), name)
    session.flush()
    return service.campaign_public(session, campaign, settings)


@router.post(
    "/{name}/resume",
    response_model=CampaignPublic,
    operation_id="resume_campaign",
    responses=refusals(404, 409, 422),
)
def resume_campaign(
    name: LabelPath, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> CampaignPublic:
    campaign = service.resume_campaign(session, _owner(session, user), name, settings)
    session.flush()
    return service.campaign_public(session, campaign, settings)
