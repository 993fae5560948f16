"""A small real filesystem (a tmpfs of a given size) for tests of a full disk."""

from __future__ import annotations

import contextlib
import errno
import os
import subprocess
from collections.abc import Iterator
from pathlib import Path


@contextlib.contextmanager
def tmpfs(mount_point: Path, size_bytes: int) -> Iterator[Path]:
    """Mount a tmpfs of ``size_bytes`` at ``mount_point`` (created); unmounted after."""
    mount_point.mkdir(parents=True, exist_ok=True)
    subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size_bytes}", "tmpfs", str(mount_point)],
        check=True,
    )
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def fill(path: Path, leave: int = 0) -> None:
    """Write ``path`` until the file system refuses (or only ``leave`` bytes are free)."""
    with path.open("ab", buffering=0) as handle:
        chunk = b"\0" * (1 << 20)
        while chunk:
            room = os.statvfs(path.parent)
            free = room.f_bavail * room.f_frsize
            if leave and free - len(chunk) < leave:
                if len(chunk) == 1:
                    return
                chunk = chunk[: len(chunk) // 2]
                continue
            try:
                handle.write(chunk)
            except OSError as error:
                assert error.errno == errno.ENOSPC
                if len(chunk) == 1:
                    return
                chunk = chunk[: len(chunk) // 2]
