"""The artifact store: files of each job attempt in a folder, checksummed on arrival."""

from __future__ import annotations

import hashlib
import os
import re
import tempfile
from collections.abc import AsyncIterator
from pathlib import Path

from sqlalchemy import select
from sqlalchemy.orm import Session

from .errors import Invalid, NotFound
from .models import Artifact, Job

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
    ) -> tuple[int, str]:
        """Stream an upload to disk; returns (size, sha256). Atomic: a broken upload, or
        one whose sha256 is not ``expected_sha256``, leaves the previous file (if any) in
        place."""
        target = self.path(job_id, attempt, name)
        target.parent.mkdir(parents=True, exist_ok=True)
        digest = hashlib.sha256()
        size = 0
        handle, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{name}.")
        try:
            with os.fdopen(handle, "wb") as tmp:
                async for chunk in chunks:
                    size += len(chunk)
                    if size > max_bytes:
                        raise Invalid(f"artifact {name} exceeds {max_bytes} bytes")
                    digest.update(chunk)
                    tmp.write(chunk)
            sha256 = digest.hexdigest()
            if expected_sha256 is not None and expected_sha256.lower() != sha256:
                raise Invalid(
                    f"artifact {name}: checksum mismatch (sent {expected_sha256}, got {sha256})"
                )
            os.replace(tmp_name, target)
        except BaseException:
            Path(tmp_name).unlink(missing_ok=True)
            raise
        return size, sha256


def record_artifact(
    session: Session, job: Job, attempt: int, name: str, size: int, sha256: str
) -> Artifact:
    artifact = session.scalar(
        select(Artifact).where(
            Artifact.job_id == job.id, Artifact.attempt == attempt, Artifact.name == name
        )
    )
    if artifact is None:
        artifact = Artifact(job_id=job.id, attempt=attempt, name=name, size=size, sha256=sha256)
        session.add(artifact)
    else:
        artifact.size = size
        artifact.sha256 = sha256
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
