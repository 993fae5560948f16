"""What `trifinger-submit submit` learns from a local git checkout: the remote URL the
cluster fetches, the commit to run, whether the tree is dirty, and whether that commit is
on the remote at all.

Is the commit on the remote? We ask the remote itself with ``git ls-remote`` rather than
``git branch -r --contains`` (which trusts remote-tracking refs that are stale unless the
user just fetched, and a ``git fetch`` to refresh them would rewrite the user's refs as a
side effect). The commit is on the remote when it is an advertised tip or an ancestor of
one; ancestry is checked locally with ``git merge-base --is-ancestor``. Tips the checkout
does not have (someone pushed on top) are fetched by id (objects and FETCH_HEAD only, no
ref of the user's changes) and checked too.

git runs as a subprocess with the user's own configuration, so credentials and ssh keys
work for ``ls-remote`` as they do for ``git push``.
"""

from __future__ import annotations

import contextlib
import re
import subprocess
from dataclasses import dataclass, field
from pathlib import Path

from trifinger_cluster.policy_interface.experiment_config import (
    CONFIG_FILE_NAME,
    ExperimentConfig,
    ExperimentConfigError,
    parse_experiment_config_bytes,
)

#: ``git@host:owner/repo(.git)`` and ``ssh://git@host/owner/repo``: forges serve the same
#: repository over https, which is what the cluster fetches.
_SCP_LIKE = re.compile(r"^(?:[A-Za-z0-9._-]+@)?(?P<host>[A-Za-z0-9.-]+):(?P<path>[^/].*)$")
_SSH_URL = re.compile(r"^ssh://(?:[^@/]+@)?(?P<host>[A-Za-z0-9.-]+)(?::22)?/(?P<path>.+)$")
_SCHEME = re.compile(r"^[A-Za-z][A-Za-z0-9+.-]*://")


class CheckoutError(Exception):
    """The folder is not a usable checkout; the message says what to do."""


@dataclass(frozen=True)
class Checkout:
    root: Path
    remote: str
    #: the remote's URL as git has it, and as the cluster should fetch it
    remote_url: str
    submit_url: str
    commit: str
    #: the branch checked out, None when detached
    branch: str | None
    dirty: list[str] = field(default_factory=list)

    @property
    def short(self) -> str:
        return self.commit[:8]


def _shown(data: bytes) -> str:
    """Bytes from git (file names, messages) as text to show: git passes file names as
    they are on disk, which need not be UTF-8."""
    return data.decode("utf-8", errors="backslashreplace")


def git_bytes(cwd: Path, *args: str, timeout: float = 60.0) -> bytes:
    """git's standard output exactly as it wrote it (no decoding, nothing stripped)."""
    try:
        done = subprocess.run(
            ["git", *args], cwd=cwd, capture_output=True, timeout=timeout, check=False
        )
    except FileNotFoundError:
        raise CheckoutError("git is not installed; install git, or pass --repo and --ref") from None
    except subprocess.TimeoutExpired:
        raise CheckoutError(f"git {' '.join(args)} took more than {timeout:g} s") from None
    if done.returncode != 0:
        raise CheckoutError(f"git {' '.join(args)} failed: {_shown(done.stderr).strip()}")
    return done.stdout


def git(cwd: Path, *args: str, timeout: float = 60.0) -> str:
    """git's output as text, stripped: for one-line answers (a commit, a URL, a branch)."""
    return _shown(git_bytes(cwd, *args, timeout=timeout)).strip()


def dirty_paths(porcelain_z: bytes) -> list[str]:
    """The changed paths of ``git status --porcelain -z``: entries ``XY PATH`` ended by
    NUL, where a rename or copy (``R``/``C`` in XY) is followed by the original path as an
    entry of its own. Names are not quoted in this format, so any file name reads back
    as it is (the stripped, newline-split text format cut off the first character of
    the first name, whose status column is a space)."""
    entries = porcelain_z.split(b"\0")
    paths: list[str] = []
    index = 0
    while index < len(entries):
        entry = entries[index]
        index += 1
        if len(entry) < 4:
            continue  # the empty field after the last NUL
        status, path = entry[:2], _shown(entry[3:])
        if b"R" in status or b"C" in status:
            original = _shown(entries[index]) if index < len(entries) else "?"
            index += 1
            path = f"{original} -> {path}"
        paths.append(path)
    return paths


def submit_url(remote_url: str, root: Path) -> str:
    """The URL to hand the cluster for the remote ``remote_url`` of the checkout ``root``:
    ssh addresses become https (the cluster fetches public repositories over https), a
    local path becomes an absolute ``file://`` URL."""
    match = _SSH_URL.match(remote_url)
    if match is None and not _SCHEME.match(remote_url):
        match = _SCP_LIKE.match(remote_url)
    if match is not None:
        return f"https://{match.group('host').lower()}/{match.group('path').lstrip('/')}"
    if _SCHEME.match(remote_url):
        return remote_url
    path = Path(remote_url).expanduser()
    if not path.is_absolute():
        path = (root / path).resolve()
    return path.as_uri()


def inspect_checkout(path: Path, remote: str = "origin") -> Checkout:
    path = path.resolve()
    if not path.is_dir():
        raise CheckoutError(f"{path} is not a directory; pass the policy's git checkout")
    try:
        root = Path(git(path, "rev-parse", "--show-toplevel"))
    except CheckoutError:
        raise CheckoutError(
            f"{path} is not a git checkout; submit from the policy's repository, "
            "or pass --repo URL --ref REF"
        ) from None
    try:
        remote_url = git(root, "remote", "get-url", remote)
    except CheckoutError:
        raise CheckoutError(
            f"the checkout {root} has no remote {remote!r}; add one with "
            f"`git remote add {remote} https://github.com/OWNER/REPO` and push, "
            "or pass --repo URL"
        ) from None
    try:
        commit = git(root, "rev-parse", "--verify", "HEAD^{commit}")
    except CheckoutError:
        raise CheckoutError(f"the checkout {root} has no commit yet; commit and push") from None
    branch = git(root, "rev-parse", "--abbrev-ref", "HEAD")
    status = git_bytes(root, "status", "--porcelain=v1", "-z", "--untracked-files=normal")
    dirty = dirty_paths(status)
    return Checkout(
        root=root,
        remote=remote,
        remote_url=remote_url,
        submit_url=submit_url(remote_url, root),
        commit=commit,
        branch=None if branch == "HEAD" else branch,
        dirty=dirty,
    )


def resolve_commit(root: Path, ref: str) -> str | None:
    """The commit ``ref`` names in the checkout, None if it names none here."""
    try:
        return git(root, "rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}")
    except CheckoutError:
        return None


def _remote_tips(checkout: Checkout) -> list[str]:
    listing = git(checkout.root, "ls-remote", "--heads", "--tags", checkout.remote, timeout=60)
    tips = []
    for line in listing.splitlines():
        sha, _, name = line.partition("\t")
        if name.endswith("^{}"):
            continue
        tips.append(sha)
    return list(dict.fromkeys(tips))


def _have(root: Path, sha: str) -> bool:
    done = subprocess.run(
        ["git", "cat-file", "-e", f"{sha}^{{commit}}"], cwd=root, capture_output=True, check=False
    )
    return done.returncode == 0


def _is_ancestor(root: Path, commit: str, tip: str) -> bool:
    done = subprocess.run(
        ["git", "merge-base", "--is-ancestor", commit, tip],
        cwd=root,
        capture_output=True,
        check=False,
    )
    return done.returncode == 0


def commit_on_remote(checkout: Checkout, commit: str | None = None) -> bool:
    """Whether ``commit`` (default: the checkout's) is reachable from a branch or tag of
    the remote, as the remote says now (see the module's doc)."""
    commit = commit or checkout.commit
    tips = _remote_tips(checkout)
    if commit in tips:
        return True
    missing = [t for t in tips if not _have(checkout.root, t)]
    if missing:
        # if that fails, only the tips we have can tell
        with contextlib.suppress(CheckoutError):
            git(checkout.root, "fetch", "--quiet", "--no-tags", checkout.remote, *missing)
    return any(_is_ancestor(checkout.root, commit, t) for t in tips if _have(checkout.root, t))


def push_command(checkout: Checkout) -> str:
    """The exact ``git push`` that puts the checkout's commit on its remote."""
    if checkout.branch is not None:
        try:
            upstream = git(
                checkout.root, "rev-parse", "--abbrev-ref", "--symbolic-full-name", "@{upstream}"
            )
        except CheckoutError:
            upstream = ""
        prefix = f"{checkout.remote}/"
        if upstream.startswith(prefix) and upstream[len(prefix) :] != checkout.branch:
            return f"git push {checkout.remote} HEAD:{upstream[len(prefix) :]}"
        if upstream.startswith(prefix):
            return f"git push {checkout.remote} {checkout.branch}"
        return f"git push -u {checkout.remote} {checkout.branch}"
    return f"git push {checkout.remote} {checkout.commit}:refs/heads/trifinger-{checkout.short}"


def committed_experiment_config(root: Path, commit: str) -> ExperimentConfig:
    """``trifinger.toml`` as committed at ``commit`` (what the cluster will read, not the
    working tree's copy); raises ``ExperimentConfigError`` with the fix."""
    try:
        # bytes, not the locale's text: the file must be UTF-8, and the parser says so
        # (naming the byte) when it is not, as the worker does
        data = git_bytes(root, "show", f"{commit}:{CONFIG_FILE_NAME}")
    except CheckoutError:
        raise ExperimentConfigError(
            f"commit {commit[:8]} has no {CONFIG_FILE_NAME} at the repository root; create it "
            '(with a [trifinger_rl_experiment] section: push_policy = "pkg.module.Class"), '
            "commit and push"
        ) from None
    return parse_experiment_config_bytes(data, source=f"{CONFIG_FILE_NAME} at {commit[:8]}")
