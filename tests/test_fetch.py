"""fetch_repository against real git repositories made in tmp_path (file:// URLs)."""

from __future__ import annotations

import os
import subprocess
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import pytest

from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy
from trifinger_cluster.worker import fetch as fetch_module
from trifinger_cluster.worker.fetch import (
    FetchedRepository,
    FetchError,
    FetchLimits,
    fetch_repository,
)

LOCAL = RepositoryPolicy(allow_local=True)
#: how long a refused URL (no git started), a timeout or a size limit may take here to
#: end a fetch (the git of the last two would hang for ever): a wide margin for a loaded
#: machine; the property is that the check acts, not how fast
ENDS_WITHIN_S = 10.0


def _git_env(home: Path) -> dict[str, str]:
    # The test's own git calls must not depend on the developer's ~/.gitconfig either.
    return {
        "PATH": os.environ["PATH"],
        "HOME": str(home),
        "GIT_CONFIG_NOSYSTEM": "1",
        "GIT_AUTHOR_NAME": "Test",
        "GIT_AUTHOR_EMAIL": "test@example.org",
        "GIT_COMMITTER_NAME": "Test",
        "GIT_COMMITTER_EMAIL": "test@example.org",
        "LC_ALL": "C",
    }


@dataclass
class Repo:
    path: Path
    env: dict[str, str]

    @property
    def url(self) -> str:
        return self.path.as_uri()

    def git(self, *args: str) -> str:
        result = subprocess.run(
            ["git", "-c", "protocol.file.allow=always", *args],
            cwd=self.path,
            env=self.env,
            check=True,
            capture_output=True,
            text=True,
        )
        return result.stdout.strip()

    def write(self, name: str, content: str | bytes) -> None:
        path = self.path / name
        path.parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            path.write_bytes(content)
        else:
            path.write_text(content)

    def commit(self, message: str, **files: str) -> str:
        for name, content in files.items():
            self.write(name, content)
        self.git("add", "-A")
        self.git("commit", "-q", "--allow-empty", "-m", message)
        return self.git("rev-parse", "HEAD")


MakeRepo = Callable[[str], Repo]


@pytest.fixture
def make_repo(tmp_path: Path) -> MakeRepo:
    """``make_repo(name)``: a new repository with branch main under tmp_path/src."""
    home = tmp_path / "home"
    home.mkdir()

    def make(name: str) -> Repo:
        path = tmp_path / "src" / name
        path.mkdir(parents=True)
        repo = Repo(path, _git_env(home))
        repo.git("init", "-q", "-b", "main")
        return repo

    return make


@dataclass
class History:
    repo: Repo
    first: str  # main~1
    main: str
    feature: str
    tagged: str  # annotated tag v1 -> first


@pytest.fixture
def history(make_repo: MakeRepo) -> History:
    repo = make_repo("policy")
    first = repo.commit("one", **{"policy.py": "VERSION = 1\n"})
    repo.git("tag", "-a", "v1", "-m", "release 1")
    repo.git("tag", "light", first)
    main = repo.commit("two", **{"policy.py": "VERSION = 2\n"})
    repo.git("checkout", "-q", "-b", "feature")
    feature = repo.commit("three", **{"policy.py": "VERSION = 3\n"})
    repo.git("checkout", "-q", "main")
    return History(repo, first, main, feature, first)


def version(fetched: FetchedRepository) -> str:
    return (fetched.path / "policy.py").read_text().strip()


def is_shallow(fetched: FetchedRepository) -> bool:
    return (fetched.path / ".git" / "shallow").exists()


# --- refs -------------------------------------------------------------------------------


def test_branch_is_fetched_shallow(history: History, tmp_path: Path) -> None:
    dest = tmp_path / "out"
    fetched = fetch_repository(history.repo.url, "feature", dest, LOCAL)
    assert fetched.commit == history.feature
    assert fetched.path == dest
    assert fetched.url == history.repo.url
    assert fetched.ref == "feature"
    assert version(fetched) == "VERSION = 3"
    assert is_shallow(fetched)
    assert fetched.n_files == 1
    assert fetched.size_bytes > 0


@pytest.mark.parametrize("ref", ["v1", "refs/tags/v1", "light"])
def test_tag_resolves_to_its_commit(history: History, tmp_path: Path, ref: str) -> None:
    fetched = fetch_repository(history.repo.url, ref, tmp_path / "out", LOCAL)
    assert fetched.commit == history.first
    assert version(fetched) == "VERSION = 1"
    assert is_shallow(fetched)


@pytest.mark.parametrize("ref", ["HEAD", "main", "refs/heads/main"])
def test_head_means_default_branch(history: History, tmp_path: Path, ref: str) -> None:
    fetched = fetch_repository(history.repo.url, ref, tmp_path / "out", LOCAL)
    assert fetched.commit == history.main
    assert version(fetched) == "VERSION = 2"


def test_full_sha_of_a_non_tip_commit_is_fetched_shallow(history: History, tmp_path: Path) -> None:
    fetched = fetch_repository(history.repo.url, history.first, tmp_path / "out", LOCAL)
    assert fetched.commit == history.first
    assert version(fetched) == "VERSION = 1"
    assert is_shallow(fetched)  # protocol v2 serves any reachable commit


def test_full_sha_falls_back_to_full_clone_when_server_refuses(
    history: History, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    # Protocol v0 upload-pack refuses "unadvertised object" (a commit that is no ref tip).
    history.repo.git("tag", "-d", "v1", "light")  # now history.first is no tip
    monkeypatch.setattr(
        fetch_module, "_GIT_CONFIG", (*fetch_module._GIT_CONFIG, "protocol.version=0")
    )
    fetched = fetch_repository(history.repo.url, history.first, tmp_path / "out", LOCAL)
    assert fetched.commit == history.first
    assert version(fetched) == "VERSION = 1"
    assert not is_shallow(fetched)


def test_uppercase_full_sha(history: History, tmp_path: Path) -> None:
    fetched = fetch_repository(history.repo.url, history.first.upper(), tmp_path / "out", LOCAL)
    assert fetched.commit == history.first


@pytest.mark.parametrize("length", [7, 12, 39])
def test_short_sha_is_resolved_to_full_sha(history: History, tmp_path: Path, length: int) -> None:
    fetched = fetch_repository(history.repo.url, history.feature[:length], tmp_path / "out", LOCAL)
    assert fetched.commit == history.feature
    assert len(fetched.commit) == 40
    assert version(fetched) == "VERSION = 3"


def test_branch_named_like_hex_wins_over_commit_prefix(history: History, tmp_path: Path) -> None:
    history.repo.git("branch", "cafe1234", history.first)
    fetched = fetch_repository(history.repo.url, "cafe1234", tmp_path / "out", LOCAL)
    assert fetched.commit == history.first


@pytest.mark.parametrize(
    "ref", ["v2", "refs/heads/nope", "deadbeef", "0123456789abcdef0123456789abcdef01234567"]
)
def test_ref_not_found(history: History, tmp_path: Path, ref: str) -> None:
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(history.repo.url, ref, dest, LOCAL)
    assert info.value.reason == "ref_not_found"
    assert f"ref '{ref}' not found in {history.repo.url}" in str(info.value)
    assert "push it or pass an existing branch, tag or commit" in str(info.value)
    assert not dest.exists()


def test_empty_repository(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("empty")
    with pytest.raises(FetchError, match="is empty; push a commit") as info:
        fetch_repository(repo.url, "HEAD", tmp_path / "out", LOCAL)
    assert info.value.reason == "ref_not_found"


def test_bad_ref_refused_before_git(history: History, tmp_path: Path) -> None:
    with pytest.raises(FetchError) as info:
        fetch_repository(history.repo.url, "--upload-pack=touch x", tmp_path / "out", LOCAL)
    assert info.value.reason == "bad_ref"
    assert not (tmp_path / "out").exists()


# --- repositories and URL policy ----------------------------------------------------------


def test_repository_not_found(tmp_path: Path) -> None:
    missing = (tmp_path / "nothing-here").as_uri()
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(missing, "main", dest, LOCAL)
    assert info.value.reason == "not_found"
    assert str(info.value) == f"repository {missing} not found or not public"
    assert not dest.exists()


def test_local_path_is_fetched_as_file_url(history: History, tmp_path: Path) -> None:
    fetched = fetch_repository(str(history.repo.path), "main", tmp_path / "out", LOCAL)
    assert fetched.url == history.repo.url
    assert fetched.commit == history.main


@pytest.fixture
def no_git(monkeypatch: pytest.MonkeyPatch) -> None:
    """Any git process started by fetch.py fails the test."""

    def refuse(*args: object, **kwargs: object) -> None:
        raise AssertionError(f"git was started: {args}")

    monkeypatch.setattr(fetch_module.subprocess, "Popen", refuse)


@pytest.mark.usefixtures("no_git")
@pytest.mark.parametrize(
    ("url", "policy", "reason"),
    [
        ("https://gitlab.com/me/policy", RepositoryPolicy(), "host_not_allowed"),
        ("https://github.com.evil.example/me/policy", RepositoryPolicy(), "host_not_allowed"),
        ("ext::sh -c touch% /tmp/pwned", LOCAL, "bad_url"),
        ("ext::sh%20-c%20id", LOCAL, "scheme_not_allowed"),
        ("https://me:ghp_SECRET@github.com/me/policy", RepositoryPolicy(), "bad_url"),
        ("git@github.com:me/policy.git", RepositoryPolicy(), "ssh_not_allowed"),
        ("http://github.com/me/policy", RepositoryPolicy(), "scheme_not_allowed"),
        ("file:///srv/policy", RepositoryPolicy(), "local_not_allowed"),
        ("/srv/policy", RepositoryPolicy(), "local_not_allowed"),
    ],
)
def test_refused_urls_fail_fast_without_git(
    tmp_path: Path, url: str, policy: RepositoryPolicy, reason: str
) -> None:
    dest = tmp_path / "out"
    start = time.monotonic()
    with pytest.raises(FetchError) as info:
        fetch_repository(url, "main", dest, policy)
    assert time.monotonic() - start < ENDS_WITHIN_S
    assert info.value.reason == reason
    assert "SECRET" not in str(info.value)
    assert not dest.exists()


def test_local_repository_refused_without_allow_local(history: History, tmp_path: Path) -> None:
    with pytest.raises(FetchError) as info:
        fetch_repository(history.repo.url, "main", tmp_path / "out", RepositoryPolicy())
    assert info.value.reason == "local_not_allowed"
    assert "push the repository to a public host" in str(info.value)


# --- limits -------------------------------------------------------------------------------


def test_too_many_files(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("policy")
    repo.commit("many", **{f"f{i}.txt": str(i) for i in range(10)})
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(repo.url, "main", dest, LOCAL, FetchLimits(max_files=5))
    assert info.value.reason == "too_many_files"
    assert "10 files, over the limit of 5" in str(info.value)
    assert not dest.exists()


def test_file_limit_not_hit_at_the_limit(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("policy")
    repo.commit("five", **{f"f{i}.txt": str(i) for i in range(5)})
    fetched = fetch_repository(repo.url, "main", tmp_path / "out", LOCAL, FetchLimits(max_files=5))
    assert fetched.n_files == 5


def test_too_large(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("policy")
    repo.write("weights.bin", os.urandom(1024**2))  # random: does not compress
    repo.commit("weights")
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(repo.url, "main", dest, LOCAL, FetchLimits(max_bytes=500 * 1024))
    assert info.value.reason == "too_large"
    assert "over the 500 KB limit" in str(info.value)
    assert "remove large files" in str(info.value)
    assert not dest.exists()


def test_size_counts_history_and_working_tree(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("policy")
    repo.write("weights.bin", os.urandom(1024**2))
    repo.commit("weights")
    fetched = fetch_repository(repo.url, "main", tmp_path / "out", LOCAL)
    # 1 MB checked out + ~1 MB pack in .git
    assert 2 * 1024**2 < fetched.size_bytes < 3 * 1024**2


def _hanging_repository(repo: Repo) -> None:
    """Make upload-pack block forever: it opens packed-refs, which is a FIFO with no writer."""
    repo.commit("one")
    repo.git("pack-refs", "--all")
    packed = repo.path / ".git" / "packed-refs"
    packed.unlink()
    os.mkfifo(packed)


def test_timeout_kills_git(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("hanging")
    _hanging_repository(repo)
    dest = tmp_path / "out"
    start = time.monotonic()
    with pytest.raises(FetchError) as info:
        fetch_repository(repo.url, "main", dest, LOCAL, FetchLimits(timeout_s=0.5))
    elapsed = time.monotonic() - start
    assert info.value.reason == "timeout"
    assert "took longer than 0.5 s" in str(info.value)
    assert 0.5 <= elapsed < ENDS_WITHIN_S
    assert not dest.exists()
    # The whole process group went, upload-pack included (it held the FIFO open).
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True, check=True)
    assert str(repo.path) not in ps.stdout


def test_timeout_covers_the_whole_fetch(history: History, tmp_path: Path) -> None:
    with pytest.raises(FetchError) as info:
        fetch_repository(
            history.repo.url, "main", tmp_path / "out", LOCAL, FetchLimits(timeout_s=1e-6)
        )
    assert info.value.reason == "timeout"
    assert not (tmp_path / "out").exists()


# --- dest ---------------------------------------------------------------------------------


def test_existing_empty_dest_is_used_and_left_empty_on_failure(
    history: History, tmp_path: Path
) -> None:
    dest = tmp_path / "out"
    dest.mkdir()
    with pytest.raises(FetchError):
        fetch_repository(history.repo.url, "nope", dest, LOCAL)
    assert dest.is_dir()
    assert list(dest.iterdir()) == []
    fetched = fetch_repository(history.repo.url, "main", dest, LOCAL)
    assert fetched.commit == history.main


def test_non_empty_dest_is_refused(history: History, tmp_path: Path) -> None:
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError):
        fetch_repository(history.repo.url, "main", dest, LOCAL)
    assert (dest / "keep.txt").read_text() == "mine"


# --- hooks, symlinks, submodules ----------------------------------------------------------


def test_no_hook_runs(history: History, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A template with a post-checkout hook (what a system or user git setup could inject)
    does not reach the fetch: the environment is clean, init uses no template, and
    core.hooksPath=/dev/null."""
    marker = tmp_path / "hook-ran"
    hooks = tmp_path / "template" / "hooks"
    hooks.mkdir(parents=True)
    hook = hooks / "post-checkout"
    hook.write_text(f"#!/bin/sh\ntouch '{marker}'\n")
    hook.chmod(0o755)
    monkeypatch.setenv("GIT_TEMPLATE_DIR", str(tmp_path / "template"))
    # Sanity: this template does run the hook for a plain git clone.
    subprocess.run(
        ["git", "clone", "-q", history.repo.url, str(tmp_path / "plain")],
        check=True,
        env={**os.environ, "HOME": str(tmp_path / "home")},
    )
    assert marker.exists()
    marker.unlink()

    fetched = fetch_repository(history.repo.url, "main", tmp_path / "out", LOCAL)
    assert not marker.exists()
    assert not (fetched.path / ".git" / "hooks").exists()


def test_symlink_inside_repository_is_kept(make_repo: MakeRepo, tmp_path: Path) -> None:
    repo = make_repo("policy")
    repo.write("checkpoints/v3.pt", "weights")
    (repo.path / "model.pt").symlink_to("checkpoints/v3.pt")
    (repo.path / "ckpt").symlink_to("checkpoints")
    repo.commit("links")
    fetched = fetch_repository(repo.url, "main", tmp_path / "out", LOCAL)
    assert (fetched.path / "model.pt").is_symlink()
    assert (fetched.path / "model.pt").read_text() == "weights"
    assert fetched.n_files == 3


@pytest.mark.parametrize(
    "target", ["/etc/passwd", "../../../../../../etc", "../../outside", "../.git/config"]
)
def test_symlink_escaping_repository_is_refused(
    make_repo: MakeRepo, tmp_path: Path, target: str
) -> None:
    repo = make_repo("policy")
    repo.write("policy.py", "x = 1\n")
    (repo.path / "sub").mkdir()
    (repo.path / "sub" / "data").symlink_to(target)
    repo.commit("escape")
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(repo.url, "main", dest, LOCAL)
    assert info.value.reason == "unsafe_symlink"
    assert "symlink 'sub/data' points outside the repository" in str(info.value)
    assert not dest.exists()


@pytest.fixture
def with_submodule(make_repo: MakeRepo) -> tuple[Repo, str]:
    sub = make_repo("sub")
    sub_first = sub.commit("sub one", **{"lib.py": "LIB = 1\n"})
    sub.commit("sub two", **{"lib.py": "LIB = 2\n"})
    parent = make_repo("parent")
    parent.commit("parent", **{"policy.py": "x = 1\n"})
    # A relative URL, as projects usually write them; resolved against the parent's URL.
    parent.git("submodule", "add", "-q", "../sub", "vendor/sub")
    parent.git("-C", "vendor/sub", "checkout", "-q", sub_first)  # pin a non-tip commit
    parent.git("add", "vendor/sub")
    parent.commit("add submodule")
    return parent, sub_first


def test_submodules_not_fetched_unless_asked(
    with_submodule: tuple[Repo, str], tmp_path: Path
) -> None:
    parent, _ = with_submodule
    fetched = fetch_repository(parent.url, "main", tmp_path / "out", LOCAL)
    assert (fetched.path / "vendor" / "sub").is_dir()
    assert list((fetched.path / "vendor" / "sub").iterdir()) == []


def test_submodules_fetched_when_asked(with_submodule: tuple[Repo, str], tmp_path: Path) -> None:
    parent, sub_first = with_submodule
    fetched = fetch_repository(parent.url, "main", tmp_path / "out", LOCAL, submodules=True)
    sub_dir = fetched.path / "vendor" / "sub"
    assert (sub_dir / "lib.py").read_text() == "LIB = 1\n"
    head = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=sub_dir, capture_output=True, text=True, check=True
    )
    assert head.stdout.strip() == sub_first
    assert fetched.n_files == 3  # policy.py, .gitmodules, vendor/sub/lib.py


def _add_gitlink(parent: Repo, url: str) -> None:
    """A submodule entry pointing at ``url`` without contacting it."""
    parent.commit("base", **{"policy.py": "x = 1\n"})
    parent.write(".gitmodules", f'[submodule "evil"]\n\tpath = evil\n\turl = {url}\n')
    parent.git("add", ".gitmodules")
    parent.git("update-index", "--add", "--cacheinfo", f"160000,{'ab' * 20},evil")
    parent.git("commit", "-q", "-m", "gitlink")  # not commit(): "add -A" drops the gitlink


@pytest.mark.parametrize(
    ("url", "reason"),
    [
        ("https://gitlab.com/x/y", "host_not_allowed"),
        ("ext::sh%20-c%20touch%20/tmp/pwned", "scheme_not_allowed"),
        ("git@github.com:x/y", "ssh_not_allowed"),
        ("http://github.com/x/y", "scheme_not_allowed"),
    ],
)
def test_submodule_urls_go_through_the_policy(
    make_repo: MakeRepo, tmp_path: Path, url: str, reason: str
) -> None:
    parent = make_repo("parent")
    _add_gitlink(parent, url)
    dest = tmp_path / "out"
    with pytest.raises(FetchError) as info:
        fetch_repository(parent.url, "main", dest, LOCAL, submodules=True)
    assert info.value.reason == reason
    assert "submodule 'evil'" in str(info.value)
    assert not dest.exists()


def test_size_limit_kills_a_running_git(make_repo: MakeRepo, tmp_path: Path) -> None:
    """The limits are watched while git runs, not only at the end: git hangs here (FIFO), and
    dest is already over the limit, so the first check kills it long before the timeout."""
    repo = make_repo("hanging")
    _hanging_repository(repo)
    dest = tmp_path / "out"
    dest.mkdir()
    (dest / "blob").write_bytes(b"x" * 10_000)
    limits = FetchLimits(timeout_s=30.0, max_bytes=1_000)
    with tempfile.TemporaryDirectory() as home:
        runner = fetch_module._Runner(repo.url, dest, Path(home), LOCAL, limits)
        start = time.monotonic()
        with pytest.raises(FetchError) as info:
            runner.run("ls-remote", "--", repo.url)
    assert time.monotonic() - start < ENDS_WITHIN_S
    assert info.value.reason == "too_large"
    assert "(and still growing)" in str(info.value)
    ps = subprocess.run(["ps", "-eo", "args"], capture_output=True, text=True, check=True)
    assert str(repo.path) not in ps.stdout
