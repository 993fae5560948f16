"""The build cache: key, hit, miss, LRU eviction, corrupt entries, and that a job gets a
copy it may change without touching the entry or seeing the cache (real fetch, venv and
sandboxed build of a small repository, no episodes)."""

from __future__ import annotations

import dataclasses
import os
import subprocess
from pathlib import Path

import pytest
from hostile_repos import policy_repo, settings_for
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.protocol.names import ClockMode
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.build import PIP_FLAGS
from trifinger_cluster.worker.build_cache import MANIFEST, BuildCache, build_key
from trifinger_cluster.worker.job_limits import JobLimits, JobLimitsUnavailable
from trifinger_cluster.worker.job_types import JobOrder
from trifinger_cluster.worker.repository_job import RepositoryJobRequest, RepositoryPreparer
from trifinger_cluster.worker.runtime import PolicyRuntime, _identity, interpreter_version
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable

COMMIT = "a" * 40
URL = "https://github.com/someone/policy"


def _built_workspace(sandbox_dir: Path, payload: bytes = b"x" * 1000) -> Path:
    """What a build leaves: a checkout and a venv with a script naming its folder."""
    (sandbox_dir / "repo").mkdir(parents=True)
    (sandbox_dir / "repo" / "model.bin").write_bytes(payload)
    bin_dir = sandbox_dir / "venv" / "bin"
    bin_dir.mkdir(parents=True)
    (bin_dir / "policy-tool").write_text(f"#!{sandbox_dir}/venv/bin/python\nprint(1)\n")
    (bin_dir / "python").symlink_to("/usr/bin/python3")
    output = sandbox_dir.parent / "build_output.txt"
    output.write_text("built\n")
    return output


def _store(cache: BuildCache, key: str, folder: Path, payload: bytes = b"x" * 1000) -> None:
    output = _built_workspace(folder / "sandbox", payload)
    assert cache.store(key, folder / "sandbox", output, True, (), 1.5, {"repository_bytes": 7})


def test_the_key_changes_with_everything_the_build_depends_on() -> None:
    base = build_key(URL, COMMIT, "runtime-1", PIP_FLAGS, False)
    assert base == build_key(URL, COMMIT.upper(), "runtime-1", PIP_FLAGS, False)
    assert len({
        base,
        build_key(URL, "b" * 40, "runtime-1", PIP_FLAGS, False),
        build_key(URL, COMMIT, "runtime-2", PIP_FLAGS, False),
        build_key(URL, COMMIT, "runtime-1", (*PIP_FLAGS, "--editable"), False),
        build_key(URL, COMMIT, "runtime-1", PIP_FLAGS, True),
        # the same commit id named in another repository never reaches this build
        build_key("https://github.com/other/fork", COMMIT, "runtime-1", PIP_FLAGS, False),
    }) == 6  # fmt: skip


def test_the_runtime_identity_is_stable_and_names_the_python_version(tmp_path: Path) -> None:
    runtime = PolicyRuntime.current()
    assert runtime.identity() == runtime.identity()
    assert len(runtime.identity()) == 64
    # the same interpreter path, upgraded in place: another version, another key
    python = tmp_path / "bin" / "python3"
    python.parent.mkdir()
    keys = []
    for version in ("3.11.7 (main)", "3.12.1 (main)"):
        python.write_text(f"#!/bin/sh\necho '{version}'\n")
        python.chmod(0o755)
        _identity.cache_clear()
        upgraded = dataclasses.replace(runtime, python=python)
        assert interpreter_version(python) == version
        keys.append(build_key(URL, COMMIT, upgraded.identity(), PIP_FLAGS, False))
    _identity.cache_clear()
    assert keys[0] != keys[1]


def test_miss_then_hit_restores_a_copy_pointing_at_the_new_folder(tmp_path: Path) -> None:
    cache = BuildCache(tmp_path / "cache", max_bytes=10**6)
    key = build_key(URL, COMMIT, "rt", PIP_FLAGS, False)
    target = tmp_path / "job-2" / "sandbox"
    target.mkdir(parents=True)
    assert cache.restore(key, target) is None  # miss
    _store(cache, key, tmp_path / "job-1")
    restored = cache.restore(key, target)
    assert restored is not None
    assert restored.installed and restored.built_in_s == 1.5
    assert restored.info == {"repository_bytes": 7}
    assert (target / "repo" / "model.bin").read_bytes() == b"x" * 1000
    script = (target / "venv" / "bin" / "policy-tool").read_text()
    assert script.startswith(f"#!{target}/venv/bin/python\n")
    assert (target / "venv" / "bin" / "python").readlink() == Path("/usr/bin/python3")
    # the job's copy is its own: changing it leaves the entry as it was
    (target / "repo" / "model.bin").write_bytes(b"changed")
    again = tmp_path / "job-3" / "sandbox"
    again.mkdir(parents=True)
    assert cache.restore(key, again) is not None
    assert (again / "repo" / "model.bin").read_bytes() == b"x" * 1000
    assert os.stat(cache.root).st_mode & 0o077 == 0  # only the worker may enter


def test_least_recently_used_entries_are_evicted_beyond_the_size(tmp_path: Path) -> None:
    cache = BuildCache(tmp_path / "cache", max_bytes=2500)
    keys = [build_key(URL, c * 40, "rt", PIP_FLAGS, False) for c in "abc"]
    _store(cache, keys[0], tmp_path / "j0")
    _store(cache, keys[1], tmp_path / "j1")
    # a hit makes the first the most recently used one
    old = os.stat(cache.root / keys[1] / MANIFEST).st_mtime - 10
    os.utime(cache.root / keys[1] / MANIFEST, (old, old))
    target = tmp_path / "use" / "sandbox"
    target.mkdir(parents=True)
    assert cache.restore(keys[0], target) is not None
    _store(cache, keys[2], tmp_path / "j2")  # three entries of ~1 KB each: one goes
    assert cache.contains(keys[0]) and cache.contains(keys[2])
    assert not cache.contains(keys[1])
    assert not (cache.root / keys[1]).exists()


def test_a_corrupt_entry_is_never_used_and_is_dropped(tmp_path: Path) -> None:
    cache = BuildCache(tmp_path / "cache", max_bytes=10**6)
    key = build_key(URL, COMMIT, "rt", PIP_FLAGS, False)
    _store(cache, key, tmp_path / "job-1")
    (cache.root / key / "repo" / "model.bin").write_bytes(b"trunc")  # bytes differ
    target = tmp_path / "job-2" / "sandbox"
    target.mkdir(parents=True)
    assert cache.restore(key, target) is None
    assert not (target / "repo").exists() and not (target / "venv").exists()
    assert not cache.contains(key)


def test_a_partial_entry_without_manifest_is_a_miss(tmp_path: Path) -> None:
    cache = BuildCache(tmp_path / "cache", max_bytes=10**6)
    key = build_key(URL, COMMIT, "rt", PIP_FLAGS, False)
    # what an interrupted store leaves, even under the final name
    (cache.root / key / "repo").mkdir(parents=True)
    target = tmp_path / "job" / "sandbox"
    target.mkdir(parents=True)
    assert cache.restore(key, target) is None
    assert not cache.contains(key)
    assert cache.entries() == []


def _preparer(
    url: str, job_dir: Path, settings_dir: Path
) -> tuple[RepositoryPreparer, JobLimits | None]:
    settings = settings_for(settings_dir)
    runtime = PolicyRuntime.current()
    try:
        limits: JobLimits | None = JobLimits.acquire(
            settings.job_limit_config(), job_dir / "sandbox"
        )
    except JobLimitsUnavailable as error:
        pytest.skip(missing_on_host(f"per-job limits: {error.reason}"))
    identity = {} if limits is None else {"uid": limits.uid, "gid": limits.gid}
    try:
        sandbox = Sandbox.create(runtime_paths=list(runtime.read_only_paths), **identity)
    except SandboxUnavailable as error:
        pytest.skip(missing_on_host(f"the bubblewrap sandbox: {error}"))
    order = JobOrder(task=PUSH, robot_id=1, n_episodes=1, clock=ClockMode.FAST)
    request = RepositoryJobRequest(url, "main", order)
    return RepositoryPreparer(request, job_dir, settings, sandbox, runtime, limits), limits


def test_a_second_job_of_the_commit_starts_from_the_cache_and_cannot_reach_it(
    tmp_path: Path,
) -> None:
    repo = policy_repo(tmp_path / "src")
    work = tmp_path / "work"
    infos = []
    for name in ("job-1", "job-2"):
        preparer, limits = _preparer(repo.path.as_uri(), work / name, work)
        try:
            prepared = preparer()
            infos.append(dict(prepared.spec.info))
            if name == "job-2":
                cache = preparer.cache
                assert cache is not None and preparer.cache_key is not None
                entry = cache.root / preparer.cache_key
                own = work / name / "sandbox" / "repo" / "trifinger.toml"
                wrap = prepared.launch.wrap_command
                assert wrap is not None
                # the job, sandboxed, tries to change the entry and its own copy
                probe = (
                    "import pathlib, sys\n"
                    f"entry = pathlib.Path({str(entry / 'repo' / 'trifinger.toml')!r})\n"
                    "print('sees_cache', entry.exists())\n"
                    f"own = pathlib.Path({str(own)!r})\n"
                    "own.write_text('mine')\n"
                    "print('wrote_own')\n"
                )
                argv, preexec = wrap([str(prepared.launch.python), "-c", probe])
                done = subprocess.run(
                    argv, preexec_fn=preexec, capture_output=True, text=True, timeout=60
                )
                assert "sees_cache False" in done.stdout, done.stdout + done.stderr
                assert "wrote_own" in done.stdout, done.stdout + done.stderr
                assert "push_policy" in (entry / "repo" / "trifinger.toml").read_text()
                build_output = (work / name / "output" / "build_output.txt").read_text()
                assert build_output.startswith("build cache hit")
        finally:
            if limits is not None:
                limits.close()
    assert [i["build_cache"] for i in infos] == ["miss", "hit"]
    assert infos[0]["commit"] == infos[1]["commit"]
    assert infos[1]["repository_bytes"] == infos[0]["repository_bytes"]
