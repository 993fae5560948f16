"""What the benchmark's operators set up: named robot sets (the hold-out robot) and the
datasets' reference values (the leaderboards' 'data' column). Everyone signed in reads
them; operators and admins write them."""

from __future__ import annotations

from fastapi import APIRouter

from trifinger_cluster.policy_interface.protocol.benchmark_api import (
    DatasetReferencePublic,
    DatasetReferenceSet,
    RobotSetDefine,
    RobotSetPublic,
)
from trifinger_cluster.policy_interface.protocol.names import TaskName

from .. import dataset_references as references
from .. import robot_sets
from ..errors import refusals
from .deps import CurrentUser, OperatorUser, SessionDep, WriteSessionDep
from .inputs import LabelPath, StrictJSONRoute

router = APIRouter(tags=["benchmark"], route_class=StrictJSONRoute, responses=refusals(401))


@router.get("/robot-sets", response_model=list[RobotSetPublic], operation_id="list_robot_sets")
def list_robot_sets(session: SessionDep, user: CurrentUser) -> list[RobotSetPublic]:
    return [robot_sets.robot_set_public(s) for s in robot_sets.list_robot_sets(session)]


@router.get(
    "/robot-sets/{name}",
    response_model=RobotSetPublic,
    operation_id="get_robot_set",
    responses=refusals(404, 422),
)
def get_robot_set(name: LabelPath, session: SessionDep, user: CurrentUser) -> RobotSetPublic:
    return robot_sets.robot_set_public(robot_sets.get_robot_set(session, name))


@router.put(
    "/robot-sets/{name}",
    response_model=RobotSetPublic,
    operation_id="define_robot_set",
    responses=refusals(403, 422),
)
def define_robot_set(
    name: LabelPath, body: RobotSetDefine, session: WriteSessionDep, user: OperatorUser
) -> RobotSetPublic:
    return robot_sets.robot_set_public(robot_sets.define_robot_set(session, name, body))


@router.get(
    "/datasets/{task}/{dataset}/reference",
    response_model=DatasetReferencePublic,
    operation_id="get_dataset_reference",
    responses=refusals(404, 422),
)
def get_dataset_reference(
    task: TaskName, dataset: LabelPath, session: SessionDep, user: CurrentUser
) -> DatasetReferencePublic:
    return references.reference_public(references.get_reference(session, task.value, dataset))


@router.put(
    "/datasets/{task}/{dataset}/reference",
    response_model=DatasetReferencePublic,
    operation_id="set_dataset_reference",
    responses=refusals(403, 422),
)
def set_dataset_reference(
    task: TaskName,
    dataset: LabelPath,
    body: DatasetReferenceSet,
    session: WriteSessionDep,
    user: OperatorUser,
) -> DatasetReferencePublic:
    row = references.set_reference(session, user.name, task.value, dataset, body)
    return references.reference_public(row)
