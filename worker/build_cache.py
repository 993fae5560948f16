"""Built policies kept between jobs: a second job of the same commit skips clone and build.

An entry is what a job's preparation left in its workspace after a successful build:
the checkout (``repo/``), the job venv (``venv/``) and the build's output. It is keyed
by everything the build's result depends on (:func:`build_key`): the repository and commit, the
runtime's identity (interpreter, version, installed distributions), the build's flags
and whether submodules were fetched.

Isolation: the cache lives in the worker's own folder (root-owned, 0700) and is never
bound into a sandbox. A job gets a *copy* of the entry in its own tmpfs workspace, so
it may change its files as freely as after a build of its own, and no job ever sees or
alters the entry or another job's copy. (A read-only bind would save the copy, a few
ms for a policy repository, but a policy that writes next to its code would then fail
only on a cache hit.) Copying also charges the files to the job's workspace caps.

Sharing between users: an entry of a commit serves every job of that commit, whoever
submitted it. What a build produces is a function of the commit's code and the runtime
alone: the checkout and the venv are made by the worker, nothing of the submitting
job runs before or beside the build (its processes are killed when the build ends, and
the entry is kept before the policy starts), and the build is sandboxed and offline.
So a job gets what a build of its own would have given it.

Integrity: an entry is written under a temporary name and renamed into place when
complete; its manifest (``entry.json``, written last) records the files and bytes, and
a restore whose copy does not match it drops the entry and reports a miss. A folder
without a manifest is never used.

Size: entries beyond ``max_bytes`` in total are evicted, least recently used first (a
hit touches the entry's manifest).

The venv holds absolute paths of the job folder it was built in (entry-point scripts'
``#!`` lines, ``activate``); a restore rewrites them to the new job's folder.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import json
import logging
import os
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

#: the cache's folder inside the worker's work dir, unless configured elsewhere
DEFAULT_DIR_NAME = ".build-cache"
#: bump when the layout of an entry changes: old entries are then simply never hit
CACHE_FORMAT = 1
MANIFEST = "entry.json"
_PARTS = ("repo", "venv")
#: a temporary folder this old is left by an interrupted store, not one under way
_STALE_S = 3600.0


def build_key(
    url: str,
    commit: str,
    runtime_identity: str,
    build_flags: tuple[str, ...],
    submodules: bool,
) -> str:
    """The cache key of a build: a hex digest of everything its result depends on, and
    the repository's URL: a job names a commit of *its* repository, so a commit id
    alone never reaches a build fetched from another one."""
    text = json.dumps(
        [CACHE_FORMAT, url, commit.lower(), runtime_identity, list(build_flags), submodules]
    )
    return hashlib.sha256(text.encode()).hexdigest()


@dataclass(frozen=True)
class CachedBuild:
    """A restored entry: what the preparation needs besides the files."""

    installed: bool
    #: entries for the policy's PYTHONPATH, relative to the job's sandbox folder
    python_path: tuple[str, ...]
    #: the build's duration when it was built
    built_in_s: float
    #: facts of the checkout kept with it (its size and file count), for the job's info
    info: dict[str, int]


def _tree_usage(root: Path) -> tuple[int, int]:
    """(files and links, bytes of regular files) under root; links not followed."""
    n_files = 0
    n_bytes = 0
    for dirpath, dirnames, filenames in os.walk(root):
        for name in filenames + [d for d in dirnames if os.path.islink(os.path.join(dirpath, d))]:
            n_files += 1
            st = os.lstat(os.path.join(dirpath, name))
            if not os.path.islink(os.path.join(dirpath, name)):
                n_bytes += st.st_size
    return n_files, n_bytes


def _workspace_full(error: BaseException) -> bool:
    codes = {errno.ENOSPC, errno.EDQUOT}
    if isinstance(error, OSError):
        return error.errno in codes
    if isinstance(error, shutil.Error):
        # copytree gathers its errors: (source, target, message) each
        return any("No space left" in str(item) or "quota" in str(item) for item in error.args[0])
    return False


def _parts_usage(folder: Path) -> tuple[int, int]:
    usages = [_tree_usage(folder / part) for part in _PARTS]
    return sum(u[0] for u in usages), sum(u[1] for u in usages)


def _rewrite_prefix(venv: Path, old: str, new: str) -> None:
    """Point the venv's scripts (``#!`` lines, ``activate``) at its new folder."""
    if old == new:
        return
    bin_dir = venv / "bin"
    for path in bin_dir.iterdir() if bin_dir.is_dir() else ():
        if path.is_symlink() or not path.is_file() or path.stat().st_size > 1024**2:
            continue
        data = path.read_bytes()
        if old.encode() in data:
            path.write_bytes(data.replace(old.encode(), new.encode()))


class BuildCache:
    def __init__(self, root: Path, max_bytes: int) -> None:
        self.root = root
        self.max_bytes = max_bytes

    def _entry(self, key: str) -> Path:
        return self.root / key

    def _manifest(self, key: str) -> dict[str, object] | None:
        try:
            data = json.loads((self._entry(key) / MANIFEST).read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return None
        if not isinstance(data, dict) or data.get("key") != key:
            return None
        return data

    def contains(self, key: str) -> bool:
        return self._manifest(key) is not None

    def store(
        self,
        key: str,
        sandbox_dir: Path,
        build_output: Path,
        installed: bool,
        python_path: tuple[Path, ...],
        built_in_s: float,
        info: dict[str, int] | None = None,
    ) -> bool:
        """Keep the build in ``sandbox_dir`` (its ``repo`` and ``venv``) under ``key``.
        False when it could not be kept (disk full, a race with another worker that kept
        the same build first is True); the job goes on either way."""
        if self.contains(key):
            return True
        self.root.mkdir(parents=True, exist_ok=True, mode=0o700)
        tmp = Path(tempfile.mkdtemp(prefix=f".tmp-{key[:16]}-", dir=self.root))
        try:
            for part in _PARTS:
                shutil.copytree(sandbox_dir / part, tmp / part, symlinks=True)
            if build_output.is_file():
                shutil.copy2(build_output, tmp / "build_output.txt")
            n_files, n_bytes = _parts_usage(tmp)
            manifest = {
                "key": key,
                "installed": installed,
                "python_path": [str(p.relative_to(sandbox_dir)) for p in python_path],
                "built_in_s": built_in_s,
                "info": info or {},
                "prefix": str(sandbox_dir),
                "files": n_files,
                "bytes": n_bytes,
            }
            (tmp / MANIFEST).write_text(json.dumps(manifest), encoding="utf-8")
            try:
                tmp.rename(self._entry(key))
            except OSError:
                # another worker kept it meanwhile (the target exists and is not empty)
                shutil.rmtree(tmp, ignore_errors=True)
                return self.contains(key)
        except (OSError, shutil.Error, ValueError) as error:
            shutil.rmtree(tmp, ignore_errors=True)
            log.warning("event=build_cache_store_failed key=%s error=%s", key[:16], error)
            return False
        log.info("event=build_cached key=%s bytes=%d", key[:16], n_bytes)
        self.evict()
        return True

    def restore(self, key: str, sandbox_dir: Path) -> CachedBuild | None:
        """Copy the entry into ``sandbox_dir`` (``repo`` and ``venv`` must not exist);
        None on a miss, the copies then removed. A copy that does not match the entry's
        manifest drops the entry: a corrupt entry is never used twice."""
        manifest = self._manifest(key)
        if manifest is None:
            return None
        entry = self._entry(key)
        try:
            for part in _PARTS:
                shutil.copytree(entry / part, sandbox_dir / part, symlinks=True)
            copied = _parts_usage(sandbox_dir)
            if copied != (manifest.get("files"), manifest.get("bytes")):
                raise ValueError(f"the copy ({copied}) does not match the entry's manifest")
            _rewrite_prefix(sandbox_dir / "venv", str(manifest["prefix"]), str(sandbox_dir))
            os.utime(entry / MANIFEST)  # most recently used
        except (OSError, shutil.Error, ValueError) as error:
            for part in _PARTS:
                shutil.rmtree(sandbox_dir / part, ignore_errors=True)
            if _workspace_full(error):
                return None  # the job's workspace is too small: the entry is fine
            log.warning("event=build_cache_entry_dropped key=%s error=%s", key[:16], error)
            self.drop(key)
            return None
        python_path = manifest.get("python_path", [])
        info = manifest.get("info")
        return CachedBuild(
            installed=bool(manifest.get("installed")),
            python_path=tuple(str(p) for p in python_path) if isinstance(python_path, list) else (),
            built_in_s=float(str(manifest.get("built_in_s", 0.0))),
            info={str(k): int(v) for k, v in info.items()} if isinstance(info, dict) else {},
        )

    def build_output(self, key: str) -> Path:
        return self._entry(key) / "build_output.txt"

    def drop(self, key: str) -> None:
        entry = self._entry(key)
        # renamed first: a folder half deleted is never taken for an entry
        doomed = self.root / f".drop-{key[:16]}-{os.getpid()}-{id(self)}"
        with contextlib.suppress(OSError):
            entry.rename(doomed)
            shutil.rmtree(doomed, ignore_errors=True)

    def entries(self) -> list[tuple[float, int, str]]:
        """(last use, bytes, key) of every complete entry, least recently used first."""
        found = []
        for path in self.root.iterdir() if self.root.is_dir() else ():
            if path.name.startswith("."):
                continue
            manifest = self._manifest(path.name)
            if manifest is None:
                continue
            with contextlib.suppress(OSError):
                used = (path / MANIFEST).stat().st_mtime
                found.append((used, int(str(manifest["bytes"])), path.name))
        return sorted(found)

    def evict(self) -> list[str]:
        """Drop least recently used entries until the rest fit ``max_bytes``; also
        leftovers of interrupted stores. Returns the evicted keys."""
        for path in self.root.iterdir() if self.root.is_dir() else ():
            if path.name.startswith(".tmp-") or path.name.startswith(".drop-"):
                with contextlib.suppress(OSError):
                    # an interrupted store or drop; one under way is younger than this
                    if path.stat().st_mtime < time.time() - _STALE_S:
                        shutil.rmtree(path, ignore_errors=True)
        entries = self.entries()
        total = sum(size for _, size, _ in entries)
        evicted = []
        for _, size, key in entries:
            if total <= self.max_bytes:
                break
            self.drop(key)
            total -= size
            evicted.append(key)
            log.info("event=build_cache_evicted key=%s bytes=%d", key[:16], size)
        return evicted
