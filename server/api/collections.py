"""Data-collection routes: create, list, read, cancel (``data_collection.py``), and the
collection's dataset: build, read, download (``collection_dataset.py``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Depends, Query, Request, status
from fastapi.responses import FileResponse, StreamingResponse

from trifinger_cluster.policy_interface.protocol.collection_api import (
    CollectionCreate,
    CollectionJob,
    CollectionPublic,
    CollectionSummary,
    DatasetBuildRequest,
    DatasetPublic,
)

from .. import collection_dataset as datasets
from .. import data_collection as service
from ..dispatch import lock_round
from ..errors import NotFound, refusals
from ..models import DatasetBuild, User
from .deps import CurrentUser, DatabaseDep, SessionDep, SettingsDep, WriteSessionDep
from .inputs import BeforeId, LabelPath, StrictJSONRoute

router = APIRouter(
    prefix="/collections",
    tags=["collections"],
    route_class=StrictJSONRoute,
    responses=refusals(401),
)


def _owner(session: SessionDep, user: User) -> User:
    owner = session.get(User, user.id)
    assert owner is not None
    return owner


def _api_instance(request: Request) -> str:
    """This API process (``api_liveness.py``): a build records who runs it."""
    liveness = getattr(request.app.state, "api_liveness", None)
    return "unknown" if liveness is None else str(liveness.instance)


ApiInstanceDep = Annotated[str, Depends(_api_instance)]


@router.post(
    "",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=CollectionPublic,
    operation_id="create_collection",
    responses=refusals(409, 413, 422),
)
def create_collection(
    body: CollectionCreate, session: WriteSessionDep, user: CurrentUser, settings: SettingsDep
) -> CollectionPublic:
    collection = service.create_collection(session, _owner(session, user), body, settings)
    session.flush()
    # its first jobs now, as a dispatch round would queue them (under the round's lock)
    lock_round(session)
    service.top_up_one(session, collection, settings)
    session.flush()
    return service.collection_public(session, collection)


@router.get("", response_model=list[CollectionSummary], operation_id="list_collections")
def list_collections(session: SessionDep, user: CurrentUser) -> list[CollectionSummary]:
    return [service.collection_summary(session, c) for c in service.list_collections(session, user)]


@router.get(
    "/{name}",
    response_model=CollectionPublic,
    operation_id="get_collection",
    responses=refusals(404, 422),
)
def get_collection(name: LabelPath, session: SessionDep, user: CurrentUser) -> CollectionPublic:
    return service.collection_public(session, service.get_collection(session, user, name))


@router.get(
    "/{name}/jobs",
    response_model=list[CollectionJob],
    operation_id="list_collection_jobs",
    responses=refusals(404, 422),
)
def list_collection_jobs(
    name: LabelPath,
    session: SessionDep,
    user: CurrentUser,
    before_id: BeforeId = None,
    limit: Annotated[int, Query(ge=1, le=service.COLLECTION_JOBS_SHOWN)] = (
        service.COLLECTION_JOBS_SHOWN
    ),
) -> list[CollectionJob]:
    """The collection's jobs, newest first, a page at a time: pass the last ``job_id``
    of a page as ``before_id`` for the next."""
    collection = service.get_collection(session, user, name)
    return [j.public() for j in service.newest_jobs(session, collection, limit, before_id)]


@router.post(
    "/{name}/cancel",
    response_model=CollectionPublic,
    operation_id="cancel_collection",
    responses=refusals(404, 409, 422),
)
def cancel_collection(
    name: LabelPath, session: WriteSessionDep, user: CurrentUser
) -> CollectionPublic:
    collection = service.cancel_collection(session, _owner(session, user), name)
    session.flush()
    return service.collection_public(session, collection)


# -- its dataset ----------------------------------------------------------------------


@router.post(
    "/{name}/dataset",
    status_code=status.HTTP_202_ACCEPTED,
    response_model=DatasetPublic,
    operation_id="build_dataset",
    responses=refusals(404, 409, 422),
)
def build_dataset(
    name: LabelPath,
    body: DatasetBuildRequest,
    db: DatabaseDep,
    user: CurrentUser,
    settings: SettingsDep,
    instance: ApiInstanceDep,
) -> DatasetPublic:
    """Merge the recorded episodes (again); ``GET`` shows when the build is ready."""
    with db.write() as session:
        build = datasets.request_build(session, user, name, body, instance, settings)
        collection_id = build.collection_id
        answer = datasets.dataset_public(service.get_collection(session, user, name), build)
    # after the commit: the build's thread reads what this request wrote
    datasets.start_build(db, settings, collection_id)
    return answer


@router.get(
    "/{name}/dataset",
    response_model=DatasetPublic,
    operation_id="get_dataset",
    responses=refusals(404, 422),
)
def get_dataset(name: LabelPath, session: SessionDep, user: CurrentUser) -> DatasetPublic:
    collection = service.get_collection(session, user, name)
    return datasets.dataset_public(collection, session.get(DatasetBuild, collection.id))


@router.get(
    "/{name}/dataset/archive",
    operation_id="download_dataset",
    response_class=StreamingResponse,
    responses={
        **refusals(404, 409, 422),
        200: {"content": {"application/x-tar": {}}, "description": "the dataset as a tar"},
    },
)
def download_dataset(
    name: LabelPath, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> StreamingResponse:
    ready = datasets.ready_dataset(session, user, name, settings)
    size = sum(int(f["size"]) for f in ready.files)
    return StreamingResponse(
        datasets.tar_stream(datasets.open_build(ready)),
        media_type="application/x-tar",
        headers={
            "Content-Disposition": f'attachment; filename="{ready.name}.tar"',
            "X-Dataset-Bytes": str(size),
        },
    )


@router.get(
    "/{name}/dataset/files/{path:path}",
    operation_id="get_dataset_file",
    response_class=FileResponse,
    responses=refusals(404, 422),
)
def get_dataset_file(
    name: LabelPath, path: str, session: SessionDep, user: CurrentUser, settings: SettingsDep
) -> FileResponse:
    """One file of the built dataset, e.g. ``card/README.md`` or a card's figure."""
    ready = datasets.ready_dataset(session, user, name, settings)
    # only names the build listed: never a path the caller made up
    if path not in {f["name"] for f in ready.files}:
        raise NotFound(f"the dataset of {name!r} has no file {path!r}")
    return FileResponse(ready.folder / path, filename=path.rsplit("/", 1)[-1])
