"""Disk space held back for the job's last words.

A full disk (whoever filled it) must still leave room for ``results.json`` and
``report.json``: without a report the server cannot tell what happened to the job. The
worker allocates a file of that size before the episodes (``posix_fallocate``, so the
blocks really are taken) and frees it just before writing the report.
"""

from __future__ import annotations

import contextlib
import logging
import os
from pathlib import Path

log = logging.getLogger(__name__)

RESERVE_FILE = ".report-reserve"
#: results.json and report.json of a long job are tens of kilobytes; ample room.
RESERVE_BYTES = 4 * 1024 * 1024


class DiskReserve:
    def __init__(self, directory: Path, size_bytes: int = RESERVE_BYTES) -> None:
        self.path = Path(directory) / RESERVE_FILE
        self.size_bytes = size_bytes

    def take(self) -> bool:
        """Allocate the reserve; False (and a warning) when even that does not fit."""
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
            try:
                os.posix_fallocate(fd, 0, self.size_bytes)
            finally:
                os.close(fd)
        except OSError as error:
            log.warning("event=disk_reserve_failed path=%s error=%s", self.path, error)
            self.release()
            return False
        return True

    def release(self) -> None:
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()


#: Less free space than this on the output disk counts as full.
FULL_BELOW_BYTES = 1024 * 1024


def disk_is_full(directory: Path) -> bool:
    try:
        stat = os.statvfs(directory)
    except OSError:
        return False
    # the reserve is still held while the episodes run; it does not count as free
    return stat.f_bavail * stat.f_frsize < FULL_BELOW_BYTES
