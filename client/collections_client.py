"""The client's data-collection calls: collections, and their datasets built on the
server and downloaded as a tar, unpacked and checked file by file."""

from __future__ import annotations

import hashlib
import shutil
import tarfile
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any
from urllib.parse import quote

import httpx

from trifinger_cluster.policy_interface.protocol.collection_api import (
    CollectionJob,
    CollectionPublic,
    CollectionSummary,
    DatasetBuildState,
    DatasetPublic,
)
from trifinger_cluster.policy_interface.protocol.job_options import ActionNoise
from trifinger_cluster.policy_interface.protocol.names import ClockMode, TaskName

from .http import HttpClient

_CHUNK = 1 << 20


class DatasetBuildFailed(Exception):
    """The server's build of a collection's dataset ended failed."""

    def __init__(self, name: str, error: str | None) -> None:
        super().__init__(f"the dataset of {name!r} failed to build: {error or 'no reason given'}")
        self.error = error


class DatasetMismatch(Exception):
    """An unpacked file differs from the server's file list."""


@dataclass(frozen=True)
class DatasetDownload:
    folder: Path
    files: int
    size: int


def _path(name: str, suffix: str = "") -> str:
    return f"/collections/{quote(name, safe='')}{suffix}"


def _sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with path.open("rb") as file:
        while chunk := file.read(_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


class CollectionsClient:
    """Mixed into ``TrifingerClient``: needs its ``http``."""

    http: HttpClient

    def create_collection(
        self,
        name: str,
        repository: str,
        ref: str,
        task: TaskName,
        *,
        target_episodes: int | None = None,
        target_hours: float | None = None,
        robots: list[str] | None = None,
        episodes_per_job: int | None = None,
        episode_length: int | None = None,
        clock: ClockMode = ClockMode.REALTIME,
        action_noise: ActionNoise | None = None,
        record_images: bool = False,
    ) -> CollectionPublic:
        """Record episodes of the policy until the target (episodes or hours of robot
        time) is reached (sent once)."""
        body: dict[str, Any] = {
            "name": name,
            "repository": repository,
            "ref": ref,
            "task": task,
            "clock": clock,
            "record_images": record_images,
        }
        optional = {
            "target_episodes": target_episodes,
            "target_hours": target_hours,
            "robots": robots,
            "episodes_per_job": episodes_per_job,
            "episode_length": episode_length,
            "action_noise": None if action_noise is None else action_noise.model_dump(),
        }
        body.update({k: v for k, v in optional.items() if v is not None})
        response = self.http.request("POST", "/collections", json=body)
        return CollectionPublic.model_validate(response.json())

    def list_collections(self) -> list[CollectionSummary]:
        document = self.http.request("GET", "/collections").json()
        return [CollectionSummary.model_validate(c) for c in document]

    def get_collection(self, name: str) -> CollectionPublic:
        response = self.http.request("GET", _path(name))
        return CollectionPublic.model_validate(response.json())

    def collection_jobs(
        self, name: str, before_id: int | None = None, limit: int = 100
    ) -> list[CollectionJob]:
        """A page of the collection's jobs, newest first; the next page: ``before_id`` =
        the last one's ``job_id``."""
        params: dict[str, int] = {"limit": limit}
        if before_id is not None:
            params["before_id"] = before_id
        response = self.http.request("GET", _path(name, "/jobs"), params=params)
        return [CollectionJob.model_validate(j) for j in response.json()]

    def all_collection_jobs(self, name: str) -> list[CollectionJob]:
        """Every job of the collection, newest first, page by page."""
        found: list[CollectionJob] = []
        while page := self.collection_jobs(name, found[-1].job_id if found else None):
            found += page
        return found

    def cancel_collection(self, name: str) -> CollectionPublic:
        response = self.http.request("POST", _path(name, "/cancel"))
        return CollectionPublic.model_validate(response.json())

    # -- its dataset ----------------------------------------------------------------------

    def build_dataset(
        self, name: str, *, include_failed_self_test: bool = False, minari: bool = True
    ) -> DatasetPublic:
        """Ask the server to merge the collection's episodes; returns at once (building)."""
        body = {"include_failed_self_test": include_failed_self_test, "minari": minari}
        response = self.http.request("POST", _path(name, "/dataset"), json=body)
        return DatasetPublic.model_validate(response.json())

    def get_dataset(self, name: str) -> DatasetPublic:
        response = self.http.request("GET", _path(name, "/dataset"))
        return DatasetPublic.model_validate(response.json())

    def wait_dataset(
        self,
        name: str,
        timeout: float | None = None,
        poll_s: float = 2.0,
        on_poll: Callable[[DatasetPublic], None] | None = None,
    ) -> DatasetPublic:
        """Wait until the build is ready; raises :class:`DatasetBuildFailed` if it
        failed, ``TimeoutError`` past ``timeout``."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while True:
            dataset = self.get_dataset(name)
            if on_poll is not None:
                on_poll(dataset)
            if dataset.state is DatasetBuildState.READY:
                return dataset
            if dataset.state is DatasetBuildState.FAILED:
                raise DatasetBuildFailed(name, dataset.error)
            if dataset.state is DatasetBuildState.NONE:
                raise DatasetBuildFailed(name, "no build was requested")
            if deadline is not None and time.monotonic() > deadline:
                raise TimeoutError(f"the dataset of {name!r} is not built after {timeout:g} s")
            time.sleep(poll_s)

    def download_dataset(self, name: str, out: Path | str) -> DatasetDownload:
        """Download the built dataset into the folder ``out`` and check every file's size
        and SHA-256 against the server's list. Files of the same name in ``out`` are
        replaced only once the whole dataset arrived and checked."""
        dataset = self.get_dataset(name)
        if not dataset.files:
            raise DatasetBuildFailed(name, f"no build has completed (it is {dataset.state})")
        out = Path(out)
        out.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryDirectory(prefix=".dataset-download-", dir=out) as scratch:
            staging = Path(scratch) / "files"
            archive = Path(scratch) / f"{name}.tar"
            with (
                self.http.stream(
                    "GET",
                    _path(name, "/dataset/archive"),
                    timeout=httpx.Timeout(30.0, connect=5.0, read=300.0),
                ) as response,
                archive.open("wb") as handle,
            ):
                for chunk in response.iter_bytes(_CHUNK):
                    handle.write(chunk)
            with tarfile.open(archive) as tar:
                # "data": no absolute paths, no links out, no devices
                tar.extractall(staging, filter="data")
            archive.unlink()
            for entry in dataset.files:
                path = staging / entry.name
                if not path.is_file() or path.stat().st_size != entry.size:
                    raise DatasetMismatch(f"{entry.name}: missing or of the wrong size")
                if _sha256(path) != entry.sha256:
                    raise DatasetMismatch(f"{entry.name}: its SHA-256 differs from the server's")
            for top in sorted(staging.iterdir()):
                target = out / top.name
                if target.is_dir():
                    shutil.rmtree(target)
                elif target.exists():
                    target.unlink()
                top.rename(target)
        return DatasetDownload(out, len(dataset.files), sum(f.size for f in dataset.files))
