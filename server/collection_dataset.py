"""A collection's dataset: its recorded episodes merged on the server, then downloaded.

A build takes the episode log (``episodes.hdf5``) of the last attempt of every counted
job of the collection, in job order, and streams them through ``datasets.merge`` into a
fresh folder ``<artifact_dir>/datasets/<name>/build-<n>``: the Zarr/LMDB store the
field's loader reads, the D4RL HDF5 file, the Minari dataset and the card. Jobs whose
robot then failed its self-test are left out unless the request includes them (their
episodes are then flagged in the provenance). A build runs in a thread of the API
process that was asked; its row says which process, so a build whose process died is
not waited for. The previous build stays downloadable until the next one is ready.

The download is a tar stream of the build's folder, written file by file as it is sent
(no second copy on disk, memory bounded); the build's file list carries each file's size
and SHA-256, which the client checks after unpacking. A download opens every file of its
build when it starts (``open_build``), so a build removed meanwhile (two newer builds
finished) is still sent whole: its files live on until the download closes them.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import tarfile
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.merge import EpisodeSource, merge
from trifinger_cluster.policy_interface.protocol.collection_api import (
    CollectionJobUse,
    DatasetBuildRequest,
    DatasetBuildState,
    DatasetFile,
    DatasetPublic,
)

from .api_liveness import instance_serving
from .artifacts import ArtifactStore
from .data_collection import collected_jobs, get_collection
from .db import Database
from .errors import Conflict, NotFound
from .models import Collection, DatasetBuild, User, utcnow
from .settings import ServerSettings

log = logging.getLogger(__name__)

#: the card's numbers kept with the build (the paper's statistics row)
STATISTICS = ("duration_h", "success_rate", "mean_return", "transient_success_rate")
CARD_STATS = "card/stats.json"
_READ_CHUNK = 1 << 20
_TAR_BLOCK = 512


def datasets_root(settings: ServerSettings) -> Path:
    return Path(settings.artifact_dir) / "datasets"


def build_folder(settings: ServerSettings, collection: Collection, number: int) -> Path:
    return datasets_root(settings) / collection.name / f"build-{number}"


def dataset_public(collection: Collection, build: DatasetBuild | None) -> DatasetPublic:
    if build is None:
        return DatasetPublic(
            collection=collection.name,
            state=DatasetBuildState.NONE,
            requested_at=None,
            finished_at=None,
            error=None,
            include_failed_self_test=False,
            episodes=0,
            transitions=0,
            files=[],
        )
    return DatasetPublic(
        collection=collection.name,
        state=DatasetBuildState(build.state),
        requested_at=build.requested_at,
        finished_at=build.finished_at,
        error=build.error,
        include_failed_self_test=build.include_failed_self_test,
        episodes=build.n_episodes,
        transitions=build.n_transitions,
        statistics=dict(build.statistics or {}),
        files=[DatasetFile(**f) for f in build.files],
    )


def request_build(
    session: Session,
    user: User,
    name: str,
    request: DatasetBuildRequest,
    instance: str,
    settings: ServerSettings,
) -> DatasetBuild:
    """Record a new build of the collection's dataset, to be run by ``run_build``."""
    collection = get_collection(session, user, name)
    counted = [
        j
        for j in collected_jobs(session, collection)
        if j.use is CollectionJobUse.COUNTED
        or (request.include_failed_self_test and j.use is CollectionJobUse.SELF_TEST_FAILED)
    ]
    if not counted:
        raise Conflict(
            f"collection {name!r} has recorded no episode yet: build its dataset once a "
            "job has completed episodes (trifinger-submit collect status shows them)"
        )
    building = Conflict(f"the dataset of {name!r} is being built already; wait for it")
    build = session.get(DatasetBuild, collection.id, with_for_update=True)
    if build is None:
        build = DatasetBuild(collection_id=collection.id, number=0, files=[], statistics={})
    elif build.state == DatasetBuildState.BUILDING and instance_serving(
        session, build.builder, settings
    ):
        raise building
    build.number += 1
    build.state = DatasetBuildState.BUILDING.value
    build.include_failed_self_test = request.include_failed_self_test
    build.minari = request.minari
    build.requested_at = utcnow()
    build.finished_at = None
    build.builder = instance
    build.error = None
    try:
        # a savepoint: the first build of a collection asked twice at once inserts the
        # row twice; the second insert waits for the first and fails (a 409, not a 500)
        with session.begin_nested():
            session.add(build)
    except IntegrityError:
        raise building from None
    return build


def _sources(
    session: Session, collection: Collection, build: DatasetBuild, store: ArtifactStore
) -> list[EpisodeSource]:
    sources = []
    for collected in collected_jobs(session, collection):
        if collected.use is CollectionJobUse.SELF_TEST_FAILED:
            if not build.include_failed_self_test:
                continue
        elif collected.use is not CollectionJobUse.COUNTED:
            continue
        job = collected.job
        path = store.path(job.id, job.attempt, EPISODE_LOG_FILE)
        if not path.is_file():
            raise FileNotFoundError(
                f"job {job.id} completed {collected.n_completed} episodes but its "
                f"{EPISODE_LOG_FILE} was never uploaded"
            )
        sources.append(
            EpisodeSource(
                path=path,
                job_id=job.id,
                robot=collected.robot or "",
                commit=job.commit or "",
                self_test_passed=collected.self_test_passed is not False,
            )
        )
    return sources


def _metadata(collection: Collection, build: DatasetBuild) -> dict[str, Any]:
    return {
        "collection": collection.name,
        "owner": collection.user.name,
        "task": collection.task,
        "repository": collection.repository,
        "ref": collection.ref,
        "episodes_per_job": collection.episodes_per_job,
        "episode_length": collection.episode_length,
        "clock": collection.clock,
        "action_noise": collection.action_noise,
        "record_images": collection.record_images,
        "include_failed_self_test": build.include_failed_self_test,
    }


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        while chunk := file.read(_READ_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


def _file_list(folder: Path) -> list[dict[str, Any]]:
    return [
        {"name": p.relative_to(folder).as_posix(), "size": p.stat().st_size, "sha256": _sha256(p)}
        for p in sorted(folder.rglob("*"))
        if p.is_file()
    ]


def run_build(db: Database, settings: ServerSettings, collection_id: int) -> None:
    """Merge the episodes into the build's folder and record the result; never raises."""
    store = ArtifactStore(settings.artifact_dir)
    number: int | None = None
    folder: Path | None = None
    try:
        with db.read() as session:
            collection = session.get(Collection, collection_id)
            build = session.get(DatasetBuild, collection_id)
            assert collection is not None and build is not None
            number = build.number
            sources = _sources(session, collection, build, store)
            metadata = _metadata(collection, build)
            folder = build_folder(settings, collection, number)
            name, minari = collection.name, build.minari
        shutil.rmtree(folder, ignore_errors=True)
        folder.mkdir(parents=True)
        stats = merge(
            sources,
            folder,
            name,
            minari=minari,
            description=(
                f"{metadata['task']} episodes of {metadata['repository']}@{metadata['ref']}, "
                f"recorded by the trifinger-cluster collection {name}"
            ),
            author=str(metadata["owner"]),
            code_permalink=f"{metadata['repository']}@{metadata['ref']}",
            metadata=metadata,
        )
        files = _file_list(folder)
        card = json.loads((folder / CARD_STATS).read_text(encoding="utf-8"))
        statistics = {key: card.get(key) for key in STATISTICS}
    except Exception as error:
        log.exception("event=dataset_build_failed collection=%s", collection_id)
        _finish(db, collection_id, number, error=str(error) or type(error).__name__)
        if folder is not None:  # a failure before the merge made none
            shutil.rmtree(folder, ignore_errors=True)
        return
    previous = _finish(
        db,
        collection_id,
        number,
        files=files,
        counts=(stats.n_episodes, stats.n_transitions),
        statistics=statistics,
    )
    # the build before stays (a download may start from it yet); older ones go, and a
    # download of them under way reads the files it opened
    keep = {folder.name, f"build-{previous}"}
    for old in folder.parent.glob("build-*"):
        if old.name not in keep:
            shutil.rmtree(old, ignore_errors=True)
    log.info("event=dataset_built collection=%s episodes=%s", collection_id, stats.n_episodes)


def _finish(
    db: Database,
    collection_id: int,
    number: int | None,
    files: list[dict[str, Any]] | None = None,
    counts: tuple[int, int] = (0, 0),
    statistics: dict[str, float | None] | None = None,
    error: str | None = None,
) -> int | None:
    """Record the build's end; returns the number of the build it replaced."""
    with db.write() as session:
        build = session.get(DatasetBuild, collection_id)
        if build is None or (number is not None and build.number != number):
            return None  # a newer build replaced this one
        build.finished_at = utcnow()
        if error is not None:
            # the last ready build, if any, stays the one served
            build.state = DatasetBuildState.FAILED.value
            build.error = error
            return None
        previous = build.ready_number
        build.state = DatasetBuildState.READY.value
        build.ready_number = number
        build.files = files or []
        build.n_episodes, build.n_transitions = counts
        build.statistics = statistics or {}
        return previous


def start_build(db: Database, settings: ServerSettings, collection_id: int) -> threading.Thread:
    thread = threading.Thread(
        target=run_build,
        args=(db, settings, collection_id),
        name=f"dataset-build-{collection_id}",
        daemon=True,
    )
    thread.start()
    return thread


@dataclass(frozen=True)
class ReadyDataset:
    """The last build that completed: what downloads serve, also while a rebuild runs."""

    name: str
    folder: Path
    files: list[dict[str, Any]]


def ready_dataset(
    session: Session, user: User, name: str, settings: ServerSettings
) -> ReadyDataset:
    collection = get_collection(session, user, name)
    build = session.get(DatasetBuild, collection.id)
    if build is None or build.ready_number is None:
        raise NotFound(
            f"collection {name!r} has no built dataset; build it first "
            f"(trifinger-submit dataset build {name} --out DIR)"
        )
    folder = build_folder(settings, collection, build.ready_number)
    return ReadyDataset(collection.name, folder, list(build.files))


def open_build(ready: ReadyDataset) -> list[tuple[dict[str, Any], BinaryIO]]:
    """Every file of the build, opened now: a download reads what it opened, so a
    rebuild that removes the build's folder meanwhile (two more builds) cannot cut it
    short. Conflict when the folder went before the files were opened."""
    opened: list[tuple[dict[str, Any], BinaryIO]] = []
    try:
        for entry in ready.files:
            opened.append((entry, (ready.folder / entry["name"]).open("rb")))
    except FileNotFoundError:
        for _, file in opened:
            file.close()
        raise Conflict(
            f"the dataset of {ready.name!r} was rebuilt during the request; ask again"
        ) from None
    return opened


def tar_stream(opened: list[tuple[dict[str, Any], BinaryIO]]) -> Iterator[bytes]:
    """The opened build's files as an uncompressed tar, file by file in bounded chunks;
    each file is closed once sent (all of them when the download stops early)."""
    try:
        for entry, file in opened:
            info = tarfile.TarInfo(entry["name"])
            info.size = int(entry["size"])
            info.mode = 0o644
            info.mtime = int(os.fstat(file.fileno()).st_mtime)
            yield info.tobuf(format=tarfile.PAX_FORMAT)
            while chunk := file.read(_READ_CHUNK):
                yield chunk
            file.close()
            yield b"\0" * (-info.size % _TAR_BLOCK)
        yield b"\0" * (2 * _TAR_BLOCK)
    finally:
        for _, file in opened:
            file.close()
