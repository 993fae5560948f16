"""The artifact store: files of each job attempt in a folder, checksummed on arrival.

Nothing half-written is ever listed or served. An upload streams to a temporary file
(``.NAME.*.part``, a name no artifact can have) in the attempt's folder; only a complete
one is fsynced, read back and checked against the checksum, renamed over the artifact's
name, and the folder fsynced; the database row that lists it (and lets it be downloaded)
is written after that, by the caller. A full file system (``ENOSPC``, ``EDQUOT``), or
any other error of the store's disk, is :class:`InsufficientStorage` (HTTP 507): the
temporary file is removed, a file stored before under that name stays as it was, and the
sender keeps its copy and tries again later (the worker does, with backoff). So is a
database with no room left for the row (``up`` keeps both in one folder). A temporary
file a killed server left behind is removed by the next upload of its name.

An upload comes from a robot, whose token can be stolen: a file the server itself reads
later is checked before it is kept (:data:`CONTENT_CHECKS`: the episode log, which the
dataset merge reads, must be an episode log that reads nothing but itself), and one that
fails is refused (422) and not stored.

A stored artifact is never replaced: a robot's retry sends the same bytes (kept as they
are), and other bytes under a stored name are refused (409), also while the job runs. Once
the attempt is over (the job left its active states) a robot may upload only what the
job still waits for, its episode videos (:func:`check_upload`): results, logs and
reports of an ended job stay what its owner was shown. So a listed row and the file it
names always agree.
"""

from __future__ import annotations

import errno
import hashlib
import os
import re
import tempfile
import time
from collections.abc import AsyncIterator, Callable
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE, check_log_file
from trifinger_cluster.policy_interface.protocol.job_options import is_video_name
from trifinger_cluster.policy_interface.protocol.names import ACTIVE_STATES, VideoState

from .errors import Conflict, Invalid, NotFound, ServiceError
from .models import Artifact, Job

#: artifacts the server reads, by name, and the check an upload of it must pass (raises
#: ValueError saying what is wrong) before it is kept
CONTENT_CHECKS: dict[str, Callable[[Path, str], None]] = {EPISODE_LOG_FILE: check_log_file}

#: errors that say the file system has no room (blocks, inodes, or the user's quota)
_NO_ROOM = frozenset({errno.ENOSPC, errno.EDQUOT})
#: read back in pieces this big to verify a stored file
_VERIFY_CHUNK = 1 << 20
#: a temporary file of another name this old is an upload that died with its server
STALE_PART_S = 3600.0


class InsufficientStorage(ServiceError):
    """The store cannot keep the upload now (full disk, or a disk error): 507, retry later."""

    status_code = 507


def _storage_error(name: str, error: OSError) -> InsufficientStorage:
    if error.errno in _NO_ROOM:
        why = f"the server's artifact store is full ({error.strerror})"
    else:
        why = f"the server's artifact store cannot write ({error.strerror})"
    return InsufficientStorage(
        f"artifact {name} not stored: {why}; nothing of it was kept, send it again later"
    )


def storage_full(error: BaseException) -> bool:
    """Whether a database error says its disk is full (SQLite's SQLITE_FULL, PostgreSQL's
    disk_full): the artifact store's disk may be the database's too (``up``'s data folder)."""
    orig = getattr(error, "orig", error)
    return (
        getattr(orig, "sqlite_errorname", None) == "SQLITE_FULL"
        or getattr(orig, "sqlstate", None) == "53100"
    )


def database_full_error(name: str) -> InsufficientStorage:
    return InsufficientStorage(
        f"artifact {name} not stored: the server's database has no room (its disk is full); "
        "send it again later"
    )


def _remove_stale_parts(folder: Path, name: str) -> None:
    """Temporary files a killed server left behind (never listed, but they take room): every
    one of ``name`` (one robot uploads a name, one request at a time: an older request
    still running for it lost its client, and only fails), and of any name after
    :data:`STALE_PART_S`."""
    now = time.time()
    try:
        entries = list(os.scandir(folder))
    except FileNotFoundError:
        return
    for entry in entries:
        if not (entry.name.startswith(".") and entry.name.endswith(".part")):
            continue
        try:
            if entry.name.startswith(f".{name}.") or now - entry.stat().st_mtime > STALE_PART_S:
                os.unlink(entry.path)
        except FileNotFoundError:
            pass


def _write_all(fd: int, data: bytes) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def _fsync_directory(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _sha256_of(path: str) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as handle:
        while chunk := handle.read(_VERIFY_CHUNK):
            digest.update(chunk)
    return digest.hexdigest()


#: Plain file names only: no separators, no leading dot, so no path can escape the store.
_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,127}$")


def check_artifact_name(name: str) -> str:
    if not _NAME.match(name) or ".." in name:
        raise Invalid(
            f"invalid artifact name {name!r}: use letters, digits, '.', '_' and '-' only, "
            "no path separators or '..'"
        )
    return name


class ArtifactStore:
    def __init__(self, root: Path) -> None:
        self.root = Path(root)

    def path(self, job_id: int, attempt: int, name: str) -> Path:
        check_artifact_name(name)
        return self.root / str(job_id) / str(attempt) / name

    async def save(
        self,
        job_id: int,
        attempt: int,
        name: str,
        chunks: AsyncIterator[bytes],
        max_bytes: int,
        expected_sha256: str | None = None,
        expected_size: int | None = None,
        stored_sha256: str | None = None,
    ) -> tuple[int, str]:
        """Stream an upload to disk; returns (size, sha256). Atomic: a broken upload, one
        whose sha256 is not ``expected_sha256``, or one the disk has no room for
        (:class:`InsufficientStorage`) leaves the previous file (if any) in place and no
        other file behind. ``expected_size`` (the request's Content-Length) lets an upload
        the file system cannot hold fail before a byte is written. With ``stored_sha256`` (the
        file is stored already) the upload must be those bytes (else :class:`Conflict`),
        and the stored file is left as it is."""
        target = self.path(job_id, attempt, name)
        digest = hashlib.sha256()
        size = 0
        fd = -1
        tmp_name: str | None = None
        # After a storage error the rest of the body is still read (and dropped): a client
        # gets its 507 only if the server reads what it sends (an HTTP/1.1 client writes
        # the whole body before it reads the answer).
        failure: OSError | None = None
        try:
            try:
                await run_in_threadpool(target.parent.mkdir, parents=True, exist_ok=True)
                await run_in_threadpool(_remove_stale_parts, target.parent, name)
                if expected_size is not None:
                    room = os.statvfs(target.parent)
                    if room.f_bavail * room.f_frsize < expected_size:
                        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
                fd, tmp_name = tempfile.mkstemp(
                    dir=target.parent, prefix=f".{name}.", suffix=".part"
                )
            except OSError as error:
                failure = error
            async for chunk in chunks:
                size += len(chunk)
                if size > max_bytes:
                    raise Invalid(f"artifact {name} exceeds {max_bytes} bytes")
                if failure is None:
                    digest.update(chunk)
                    try:
                        _write_all(fd, chunk)
                    except OSError as error:
                        failure = error
            if failure is not None:
                raise _storage_error(name, failure)
            sha256 = digest.hexdigest()
            if expected_sha256 is not None and expected_sha256.lower() != sha256:
                raise Invalid(
                    f"artifact {name}: checksum mismatch (sent {expected_sha256}, got {sha256})"
                )
            assert tmp_name is not None
            if stored_sha256 is not None:
                if sha256 != stored_sha256:
                    raise Conflict(
                        f"artifact {name} is stored already (sha256 {stored_sha256}, sent "
                        f"{sha256}); a stored artifact is never replaced"
                    )
                os.close(fd)
                fd = -1
                Path(tmp_name).unlink()
                return size, sha256
            check = CONTENT_CHECKS.get(name)
            if check is not None:
                try:
                    await run_in_threadpool(check, Path(tmp_name), name)
                except ValueError as error:
                    raise Invalid(f"artifact {name} refused: {error}") from None
            handed, fd = fd, -1
            await run_in_threadpool(self._commit, handed, tmp_name, target, sha256)
        except BaseException:
            if fd >= 0:
                os.close(fd)
            if tmp_name is not None:
                Path(tmp_name).unlink(missing_ok=True)
            raise
        return size, sha256

    @staticmethod
    def _commit(fd: int, tmp_name: str, target: Path, sha256: str) -> None:
        """fsync the complete temporary file, check what the disk holds, rename it to the
        artifact's name, fsync the folder (closes ``fd``)."""
        name = target.name
        try:
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
            stored = _sha256_of(tmp_name)
            if stored != sha256:
                raise InsufficientStorage(
                    f"artifact {name} not stored: the server's disk gave back other bytes "
                    f"(sha256 {stored}, received {sha256}); send it again later"
                )
            os.replace(tmp_name, target)
            _fsync_directory(target.parent)
        except OSError as error:
            raise _storage_error(name, error) from None


#: where a job's videos stand while its robot may still upload them (a late delivery after
#: the server gave up waiting still counts)
_VIDEOS_AWAITED = frozenset({VideoState.PENDING, VideoState.RENDERING, VideoState.UNAVAILABLE})


def stored_artifact(session: Session, job: Job, attempt: int, name: str) -> Artifact | None:
    return session.scalar(
        select(Artifact).where(
            Artifact.job_id == job.id, Artifact.attempt == attempt, Artifact.name == name
        )
    )


def check_upload(job: Job, name: str, stored: Artifact | None, declared_sha256: str | None) -> None:
    """Conflict unless a robot may upload ``name`` to the job's current attempt now: a
    stored artifact only again with its own bytes, a new one while the attempt runs, and
    after it only a video the job still waits for."""
    if stored is not None:
        if declared_sha256 is not None and declared_sha256.lower() != stored.sha256:
            raise Conflict(
                f"artifact {name} of job {job.id} is stored already (sha256 {stored.sha256}); "
                "a stored artifact is never replaced"
            )
        return
    if job.state in ACTIVE_STATES:
        return
    if is_video_name(name) and VideoState(job.video_state) in _VIDEOS_AWAITED:
        return
    raise Conflict(
        f"job {job.id} is {job.state.value}: after its end a robot uploads only the videos "
        f"the job waits for, not {name}"
    )


def record_artifact(
    session: Session, job: Job, attempt: int, name: str, size: int, sha256: str
) -> Artifact:
    """The artifact's row, made when it is new (a stored one has these very bytes)."""
    artifact = stored_artifact(session, job, attempt, name)
    if artifact is None:
        artifact = Artifact(job_id=job.id, attempt=attempt, name=name, size=size, sha256=sha256)
        session.add(artifact)
    return artifact


def list_artifacts(session: Session, job: Job, attempt: int | None = None) -> list[Artifact]:
    """The artifacts of ``attempt`` (default: the job's latest attempt that has any)."""
    rows = session.scalars(
        select(Artifact).where(Artifact.job_id == job.id).order_by(Artifact.attempt, Artifact.name)
    ).all()
    if attempt is None and rows:
        attempt = max(a.attempt for a in rows)
    return [a for a in rows if a.attempt == attempt]


def get_artifact(session: Session, job: Job, name: str, attempt: int | None) -> Artifact:
    check_artifact_name(name)
    for artifact in list_artifacts(session, job, attempt):
        if artifact.name == name:
            return artifact
    raise NotFound(f"job {job.id} has no artifact {name!r}")
