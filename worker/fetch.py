"""Fetch a job's repository at a branch, tag or commit, and record the commit it resolved to.

How one fetch goes::

    check_repository_url + check_ref     (no git process runs for a refused URL or ref)
    git ls-remote URL                    -> "not found" / "ref not found" before any download
    git init --template= DEST            (no template: no hooks, nothing copied in)
    git fetch --depth 1 origin REF       (branch, tag, HEAD, or a full SHA the server serves)
      | full SHA the server refuses      -> full fetch, then checkout SHA
      | short SHA                        -> full fetch, then rev-parse SHA^{commit}
    git checkout --detach                (HEAD is detached at the resolved commit)
    [submodules, only when asked]        (each submodule URL through the same URL policy)
    symlink check, size and file count   -> FetchedRepository(commit=<40 hex>)

Safety decisions:

- git runs with a clean environment (only PATH, locale, proxy and CA variables are kept):
  ``HOME`` is an empty temp dir and ``GIT_CONFIG_NOSYSTEM=1``/``GIT_CONFIG_GLOBAL=/dev/null``,
  so no user or system config, credential helper or ``url.*.insteadOf`` rewrite applies;
  ``GIT_TERMINAL_PROMPT=0`` so a private repository fails instead of waiting for a password;
  ``GIT_ALLOW_PROTOCOL`` is ``https`` (+``file`` with ``allow_local``, +``ssh`` with
  ``allow_ssh``), which also binds every submodule clone and redirect git makes.
  GitPython's ``Git.execute`` always starts from a copy of ``os.environ`` (git/cmd.py), so it
  cannot give git a clean environment; git is therefore started with ``subprocess`` here,
  and GitPython reads the result (the checked-out commit).
- ``-c core.hooksPath=/dev/null`` and ``git init --template=``: no hook ever runs (a hook is
  code execution on the robot PC). ``gc.auto=0``/``maintenance.auto=false``: no background
  git process outlives the fetch or our kill.
- Symlinks stay symlinks (``core.symlinks`` is left on: a policy may link
  ``model.pt -> checkpoints/v3.pt``), but after checkout any symlink that resolves outside
  the repository or into ``.git`` makes the fetch fail (reason "unsafe_symlink"). Later
  readers (build sandbox, artifact upload) would otherwise follow it to files of the robot
  PC. Refusing is better than deleting: the user learns which link to fix, and the code
  that runs is the code they pushed. (git itself never writes through a symlink.)
- Submodules (``submodules=True`` only): level by level, ``git submodule init`` resolves
  each URL (relative ones against the parent's URL), every resolved URL goes through
  :func:`check_repository_url` with the same policy (so ``file``/local/ssh/other hosts are
  refused unless the policy allows them), the normalised URL is written back so git connects
  to exactly what was checked, then ``git submodule update --checkout`` (shallow when the
  server allows). Nesting is limited to :data:`MAX_SUBMODULE_DEPTH` levels.
- Limits: one deadline (``timeout_s``) covers the whole fetch; while git runs, ``dest`` is
  measured every :data:`_POLL_S` seconds and git's whole process group is killed when the
  deadline passes or the size/file limits are exceeded; both are checked again at the end.
  ``size_bytes`` is everything on disk under ``dest`` (``.git`` included: that is what the
  fetch costs); ``n_files`` counts the files and links of the working tree(s), ``.git``
  excluded.
- On any failure ``dest`` is left removed (or empty, if it existed empty before): no half
  clone is ever handed on.

Why one file of about 550 lines: every git process the fetch starts is built here with
the same clean environment and options; split, a reviewer could miss one that is not.
"""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import git

from trifinger_cluster.policy_interface.repository_url import (
    RepositoryPolicy,
    RepositoryUrlError,
    check_ref,
    check_repository_url,
    is_full_sha,
    is_short_sha,
)
from trifinger_cluster.policy_interface.untrusted_text import safe_text

from .tree import MAX_TREE_DEPTH, TreeTooDeep, remove_tree, walk

#: git's own folders (objects/ab/..., refs/heads/a/b) sit a few levels below the deepest
#: work-tree folder; only the work tree is bounded by MAX_TREE_DEPTH.
_MAX_WALK_DEPTH = MAX_TREE_DEPTH + 8

__all__ = [
    "MAX_SUBMODULE_DEPTH",
    "FetchError",
    "FetchLimits",
    "FetchedRepository",
    "fetch_repository",
    "resolve_commit",
]

#: Submodules inside submodules inside ...: more levels than this are refused.
MAX_SUBMODULE_DEPTH = 4

# How often a running git is checked against the deadline and the size limits. Small enough
# that a 512 MB limit is overshot by at most a few hundred MB/s * 0.1 s.
_POLL_S = 0.1

# Configuration given to every git command with -c (git passes it on to the git processes
# it starts itself, e.g. for submodules). Why each:
_GIT_CONFIG: tuple[str, ...] = (
    "protocol.ext.allow=never",  # ext:: runs a command; GIT_ALLOW_PROTOCOL also forbids it
    "core.hooksPath=/dev/null",  # no hook runs, whatever a template or config says
    "init.templateDir=",  # submodule clones get no template (hooks, info/) either
    "core.fsmonitor=false",  # fsmonitor would start a command
    "credential.helper=",  # never look up or store credentials
    "gc.auto=0",  # no detached "gc --auto" outliving the fetch ...
    "maintenance.auto=false",  # ... nor "maintenance run --auto"
    "fetch.recurseSubmodules=false",  # submodules only when asked, and then by us
    "submodule.recurse=false",
    "advice.detachedHead=false",  # keep stderr for real errors
    "init.defaultBranch=main",  # silences the hint; the branch is never used
)

# Environment variables kept from the worker's environment: what is needed to find git and
# to reach the host through a site proxy with the site's CA bundle. Nothing git-specific.
_KEPT_ENV = (
    "PATH",
    "http_proxy",
    "https_proxy",
    "HTTPS_PROXY",
    "no_proxy",
    "NO_PROXY",
    "SSL_CERT_FILE",
    "SSL_CERT_DIR",
    "GIT_SSL_CAINFO",
)

# Phrases git and its remote helpers print when a repository does not exist or is private.
#: git's words for a tree entry this host cannot write (a name longer than the file
#: system allows, a path git refuses here): the repository's content, the user's to fix
_TREE_NOT_WRITABLE = re.compile(
    r"file name too long|filename too long|unable to create file|invalid path"
    r"|cannot create directory|unable to write file",
    re.IGNORECASE,
)
#: How much of a message about a fetch a job keeps (git's last line fits).
MAX_FETCH_MESSAGE_CHARS = 2_000
_NOT_FOUND = re.compile(
    r"repository .* not found|not found|does not appear to be a git repository"
    r"|could not read username|authentication failed|does not exist|no such file",
    re.IGNORECASE,
)


@dataclass(frozen=True)
class FetchLimits:
    """Limits for one fetch. Defaults suit a policy repository (code + small weights)."""

    timeout_s: float = 300.0
    max_bytes: int = 512 * 1024**2
    max_files: int = 20_000


class FetchError(RuntimeError):
    """A fetch that failed for a reason the user can act on.

    ``reason``: "not_found", "ref_not_found", "too_large", "too_many_files", "timeout",
    "unsafe_symlink", "too_deep", "bad_tree" (an entry git cannot check out here),
    "git_failed" (anything else git reported), or a
    :class:`RepositoryUrlError` reason ("bad_url", "bad_ref", "scheme_not_allowed",
    "host_not_allowed", "local_not_allowed", "ssh_not_allowed").
    """

    def __init__(self, reason: str, message: str) -> None:
        # git's output and the repository's file names are the repository's text
        super().__init__(safe_text(message, MAX_FETCH_MESSAGE_CHARS))
        self.reason = reason


@dataclass
class FetchedRepository:
    """A checked-out repository: HEAD is detached at ``commit`` (40 hex)."""

    path: Path
    url: str  # the normalised URL that was fetched
    ref: str  # the ref the job asked for
    commit: str
    size_bytes: int
    n_files: int


class _GitFailed(Exception):
    """A git command exited non-zero (internal; mapped to FetchError by the caller)."""

    def __init__(self, args: list[str], returncode: int, stderr: str) -> None:
        super().__init__(f"git {' '.join(args)} exited {returncode}: {stderr.strip()}")
        self.returncode = returncode
        self.stderr = stderr

    @property
    def last_line(self) -> str:
        lines = [line for line in self.stderr.strip().splitlines() if line.strip()]
        return lines[-1].strip() if lines else f"git exited with status {self.returncode}"


def _format_bytes(n: int) -> str:
    if n >= 1024**3:
        return f"{n / 1024**3:.1f} GB"
    if n >= 1024**2:
        return f"{n / 1024**2:.0f} MB"
    if n >= 1024:
        return f"{n / 1024:.0f} KB"
    return f"{n} bytes"


def _usage(root: Path) -> tuple[int, int]:
    """(bytes on disk under root, files and links outside .git). Tolerates files that git
    renames or deletes while we walk (temporary packs)."""
    size = 0
    n_files = 0
    for dirpath, dirnames, filenames in walk(root, max_depth=_MAX_WALK_DEPTH):
        in_git = ".git" in Path(os.path.relpath(dirpath, root)).parts
        for name in filenames:
            try:
                size += os.lstat(os.path.join(dirpath, name)).st_size
            except FileNotFoundError:
                continue
            # A submodule's ".git" is a file pointing into the parent's .git: not counted.
            if not in_git and name != ".git":
                n_files += 1
        if not in_git:
            # os.walk lists symlinks to directories among dirnames; they are entries too.
            n_files += sum(1 for d in dirnames if os.path.islink(os.path.join(dirpath, d)))
    return size, n_files


class _Runner:
    """Runs git commands for one fetch: clean environment, one deadline, limits watched."""

    def __init__(
        self, url: str, dest: Path, home: Path, policy: RepositoryPolicy, limits: FetchLimits
    ) -> None:
        self.url = url
        self.dest = dest
        self.limits = limits
        self.deadline = time.monotonic() + limits.timeout_s
        self.executable = str(git.Git.GIT_PYTHON_GIT_EXECUTABLE or "git")
        protocols = ["https"]
        if policy.allow_local:
            protocols.append("file")
        if policy.allow_ssh:
            protocols.append("ssh")
        env = {k: os.environ[k] for k in _KEPT_ENV if k in os.environ}
        env.setdefault("PATH", os.defpath)
        env.update(
            HOME=str(home),
            XDG_CONFIG_HOME=str(home / ".config"),
            GIT_CONFIG_NOSYSTEM="1",
            GIT_CONFIG_GLOBAL=os.devnull,
            GIT_TERMINAL_PROMPT="0",
            GIT_ALLOW_PROTOCOL=":".join(protocols),
            LC_ALL="C",
            LANGUAGE="C",
        )
        if policy.allow_ssh:
            # Operator setups only: no password prompts; keys come from the ssh agent since
            # HOME (and so ~/.ssh) is empty.
            env["GIT_SSH_COMMAND"] = "ssh -o BatchMode=yes"
            if "SSH_AUTH_SOCK" in os.environ:
                env["SSH_AUTH_SOCK"] = os.environ["SSH_AUTH_SOCK"]
        self.env = env
        file_allow = "always" if policy.allow_local else "never"
        self.config = (*_GIT_CONFIG, f"protocol.file.allow={file_allow}")

    def timeout_error(self) -> FetchError:
        return FetchError(
            "timeout",
            f"fetching {self.url} took longer than {self.limits.timeout_s:g} s; "
            "make the repository smaller (no datasets or checkpoints in it) or try again later",
        )

    def check_limits(self, final: bool = False) -> tuple[int, int]:
        size, n_files = _usage(self.dest)
        so_far = "" if final else " (and still growing)"
        if size > self.limits.max_bytes:
            raise FetchError(
                "too_large",
                f"repository is {_format_bytes(size)}{so_far}, over the "
                f"{_format_bytes(self.limits.max_bytes)} limit; remove large files "
                "(datasets, checkpoints, logs) from it and from its history",
            )
        if n_files > self.limits.max_files:
            raise FetchError(
                "too_many_files",
                f"repository has {n_files} files{so_far}, over the limit of "
                f"{self.limits.max_files}; remove generated or vendored files from it",
            )
        return size, n_files

    def run(self, *args: str, cwd: Path | None = None) -> str:
        """Run ``git -c ... ARGS``; return stdout. Raises _GitFailed on a non-zero exit,
        FetchError on timeout or exceeded limits (git killed by then)."""
        if time.monotonic() >= self.deadline:
            raise self.timeout_error()
        cmd = [self.executable]
        for item in self.config:
            cmd += ["-c", item]
        cmd += args
        # Own session: on a kill, the whole group (remote helpers, upload-pack, index-pack)
        # goes, not just the top git process.
        proc = subprocess.Popen(
            cmd,
            cwd=cwd or self.dest,
            env=self.env,
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            start_new_session=True,
        )
        try:
            while True:
                remaining = self.deadline - time.monotonic()
                try:
                    out, err = proc.communicate(timeout=max(0.0, min(_POLL_S, remaining)))
                    break
                except subprocess.TimeoutExpired:
                    # communicate() may be called again after a timeout; nothing is lost.
                    if time.monotonic() >= self.deadline:
                        raise self.timeout_error() from None
                    self.check_limits()
        except BaseException:
            _kill_group(proc)
            raise
        stdout = out.decode("utf-8", errors="replace")
        stderr = err.decode("utf-8", errors="replace")
        if proc.returncode != 0:
            raise _GitFailed(list(args), proc.returncode, stderr)
        return stdout


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    with contextlib.suppress(ProcessLookupError):  # the group has already exited
        os.killpg(proc.pid, signal.SIGKILL)
    try:
        proc.communicate(timeout=5)
    except subprocess.TimeoutExpired:
        # Something outside the group still holds our pipes; do not wait for it.
        proc.kill()
        for stream in (proc.stdout, proc.stderr):
            if stream is not None:
                stream.close()
        proc.wait()


def _prepare_dest(dest: Path) -> bool:
    """Create dest; return whether it existed (then it must be an empty directory)."""
    if dest.exists() or dest.is_symlink():
        if not dest.is_dir() or dest.is_symlink() or any(dest.iterdir()):
            raise FileExistsError(f"{dest} exists and is not an empty directory")
        return True
    dest.mkdir(parents=True)
    return False


def _clear_dest(dest: Path, existed: bool) -> None:
    if existed:
        for child in dest.iterdir():
            if child.is_dir() and not child.is_symlink():
                remove_tree(child)
            else:
                child.unlink()
    else:
        remove_tree(dest)


def _ls_remote(runner: _Runner, url: str) -> dict[str, str]:
    try:
        out = runner.run("ls-remote", "--", url)
    except _GitFailed as err:
        if _NOT_FOUND.search(err.stderr):
            raise FetchError("not_found", f"repository {url} not found or not public") from err
        raise FetchError("git_failed", f"cannot reach {url}: {err.last_line}") from err
    refs: dict[str, str] = {}
    for line in out.splitlines():
        sha, _, name = line.partition("\t")
        if name:
            refs[name] = sha
    return refs


def _ref_not_found(ref: str, url: str) -> FetchError:
    return FetchError(
        "ref_not_found",
        f"ref '{ref}' not found in {url}; push it or pass an existing branch, tag or commit",
    )


def _remote_ref_name(ref: str, refs: dict[str, str]) -> str | None:
    """The advertised ref that ``ref`` names. A branch wins over a tag of the same name (as
    in ``git clone --branch``), and both win over reading hex digits as a commit id."""
    if ref == "HEAD" or ref.startswith("refs/"):
        return ref if ref in refs else None
    for candidate in (f"refs/heads/{ref}", f"refs/tags/{ref}"):
        if candidate in refs:
            return candidate
    return None


def _full_fetch(runner: _Runner) -> None:
    shallow = ["--unshallow"] if (runner.dest / ".git" / "shallow").exists() else []
    runner.run("fetch", "--quiet", "--tags", *shallow, "origin")


def _detach_at(runner: _Runner, commit: str) -> None:
    """Check out ``commit``; a tree entry this host cannot write is the user's to fix."""
    try:
        runner.run("checkout", "--quiet", "--detach", commit)
    except _GitFailed as err:
        if _TREE_NOT_WRITABLE.search(err.stderr):
            raise FetchError(
                "bad_tree",
                f"the repository {runner.url} cannot be checked out: {err.last_line}; "
                "rename or remove that file (names of at most 255 bytes) and push again",
            ) from err
        raise


def _check_out(runner: _Runner, ref: str, refs: dict[str, str]) -> None:
    """Fetch what ``ref`` names into the fresh repository at dest and check it out."""
    url = runner.url
    name = _remote_ref_name(ref, refs)
    if name is not None:
        runner.run("fetch", "--quiet", "--depth", "1", "--no-tags", "origin", name)
        _detach_at(runner, "FETCH_HEAD")
        return
    if is_full_sha(ref):
        try:
            runner.run("fetch", "--quiet", "--depth", "1", "--no-tags", "origin", ref)
        except _GitFailed:
            # Servers speaking protocol v0 without uploadpack.allowAnySHA1InWant refuse a
            # commit that is not a ref tip ("unadvertised object"): fetch everything.
            _full_fetch(runner)
        try:
            runner.run("rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}")
        except _GitFailed as err:
            raise _ref_not_found(ref, url) from err
        _detach_at(runner, f"{ref}^{{commit}}")
        return
    if is_short_sha(ref):
        _full_fetch(runner)
        try:
            full = runner.run("rev-parse", "--verify", "--quiet", f"{ref}^{{commit}}").strip()
        except _GitFailed as err:
            raise _ref_not_found(ref, url) from err
        _detach_at(runner, full)
        return
    if not refs:
        raise FetchError("ref_not_found", f"repository {url} is empty; push a commit to it")
    raise _ref_not_found(ref, url)


def _config_entries(runner: _Runner, repo_dir: Path, pattern: str, *where: str) -> list[str]:
    """Values of config keys matching ``pattern`` as (key, value) lines, NUL-safe."""
    try:
        out = runner.run("config", *where, "-z", "--get-regexp", pattern, cwd=repo_dir)
    except _GitFailed as err:
        if err.returncode == 1:  # no matching key
            return []
        raise
    return [entry for entry in out.split("\0") if entry]


def _update_submodules(
    runner: _Runner, repo_dir: Path, policy: RepositoryPolicy, level: int = 1
) -> None:
    """Check out the submodules of repo_dir (recursively), each URL under ``policy``."""
    if not (repo_dir / ".gitmodules").is_file():
        return
    if level > MAX_SUBMODULE_DEPTH:
        raise FetchError(
            "bad_url", f"submodules are nested more than {MAX_SUBMODULE_DEPTH} levels deep"
        )
    # Writes submodule.<name>.url to .git/config, relative URLs resolved against the parent.
    runner.run("submodule", "--quiet", "init", cwd=repo_dir)
    for entry in _config_entries(runner, repo_dir, r"^submodule\..*\.url$", "--local"):
        key, _, sub_url = entry.partition("\n")
        name = key[len("submodule.") : -len(".url")]
        try:
            checked = check_repository_url(sub_url, policy)
        except RepositoryUrlError as err:
            raise FetchError(err.reason, f"submodule '{name}': {err}") from err
        runner.run("config", "--local", key, checked, cwd=repo_dir)
    try:
        runner.run("submodule", "--quiet", "update", "--checkout", "--depth", "1", cwd=repo_dir)
    except _GitFailed:
        # A pinned commit that is not a branch tip on a server that refuses fetching it
        # directly: fetch the submodule's full history.
        try:
            runner.run("submodule", "--quiet", "update", "--checkout", cwd=repo_dir)
        except _GitFailed as err:
            if _NOT_FOUND.search(err.stderr):
                raise FetchError(
                    "not_found", f"a submodule of {runner.url} was not found: {err.last_line}"
                ) from err
            raise FetchError(
                "git_failed", f"cannot check out the submodules: {err.last_line}"
            ) from err
    for entry in _config_entries(runner, repo_dir, r"^submodule\..*\.path$", "-f", ".gitmodules"):
        _, _, sub_path = entry.partition("\n")
        sub_dir = repo_dir / sub_path
        if (sub_dir / ".git").exists():
            _update_submodules(runner, sub_dir, policy, level + 1)


def _check_symlinks(root: Path) -> None:
    """Refuse symlinks that resolve outside the repository or into a .git directory."""
    real_root = os.path.realpath(root)
    real_git = os.path.join(real_root, ".git")
    for dirpath, dirnames, filenames in walk(root, skip=frozenset({".git"})):
        for name in (*filenames, *dirnames):
            path = os.path.join(dirpath, name)
            if not os.path.islink(path):
                continue
            target = os.path.realpath(path)
            inside = os.path.commonpath([real_root, target]) == real_root
            into_git = os.path.commonpath([real_git, target]) == real_git
            if not inside or into_git:
                rel = os.path.relpath(path, root)
                raise FetchError(
                    "unsafe_symlink",
                    f"symlink '{rel}' points outside the repository (to '{os.readlink(path)}'); "
                    "replace it with a file, or with a relative link to a file in the repository",
                )


def fetch_repository(
    url: str,
    ref: str,
    dest: Path,
    policy: RepositoryPolicy,
    limits: FetchLimits = FetchLimits(),  # frozen: a shared default is safe
    submodules: bool = False,
) -> FetchedRepository:
    """Check out ``url`` at ``ref`` (branch, tag, "HEAD" = default branch, or a full or
    short commit id) into ``dest``, which must not exist or be an empty directory.

    Raises :class:`FetchError` (``dest`` removed or emptied) for anything the user can fix;
    ``FileExistsError`` if ``dest`` is not empty (a worker bug, not a user error).
    """
    try:
        checked_url = check_repository_url(url, policy)
        checked_ref = check_ref(ref)
    except RepositoryUrlError as err:
        raise FetchError(err.reason, str(err)) from err
    existed = _prepare_dest(dest)
    try:
        with tempfile.TemporaryDirectory(prefix="trifinger-git-home-") as home:
            runner = _Runner(checked_url, dest, Path(home), policy, limits)
            refs = _ls_remote(runner, checked_url)
            runner.run("init", "--quiet", "--template=", str(dest), cwd=dest)
            runner.run("remote", "add", "origin", checked_url)
            _check_out(runner, checked_ref, refs)
            if submodules:
                _update_submodules(runner, dest, policy)
            _check_symlinks(dest)
            size, n_files = runner.check_limits(final=True)
        # HEAD is detached, so this is the commit checked out (read from .git/HEAD; GitPython
        # needs no git process for it).
        with git.Repo(dest) as repo:
            commit = repo.head.commit.hexsha
    except _GitFailed as err:
        _clear_dest(dest, existed)
        raise FetchError("git_failed", f"fetching {checked_url} failed: {err.last_line}") from err
    except TreeTooDeep as err:
        _clear_dest(dest, existed)
        raise FetchError(
            "too_deep",
            f"the repository nests directories more than {MAX_TREE_DEPTH} deep (at "
            f"'{err.path[:120]}'); flatten its folder structure",
        ) from err
    except BaseException:
        _clear_dest(dest, existed)
        raise
    return FetchedRepository(
        path=dest,
        url=checked_url,
        ref=checked_ref,
        commit=commit,
        size_bytes=size,
        n_files=n_files,
    )


def resolve_commit(
    url: str,
    ref: str,
    policy: RepositoryPolicy,
    limits: FetchLimits = FetchLimits(),
) -> str | None:
    """The commit (40 hex) ``ref`` names in ``url`` now, from ``git ls-remote`` alone
    (which also checks that the repository is still there and public): nothing is
    downloaded. None when that needs the objects (a short commit id) or the
    ref is not advertised; :func:`fetch_repository` then says what is wrong. The build
    cache uses it to skip the clone of a commit it already holds."""
    try:
        checked_url = check_repository_url(url, policy)
        checked_ref = check_ref(ref)
    except RepositoryUrlError as err:
        raise FetchError(err.reason, str(err)) from err
    with tempfile.TemporaryDirectory(prefix="trifinger-git-home-") as home:
        # dest is only the cwd of ls-remote here; nothing is written to it
        refs = _ls_remote(_Runner(checked_url, Path(home), Path(home), policy, limits), checked_url)
    # asked even for a full commit id: a repository gone private or deleted answers
    # nothing from a cache either
    if is_full_sha(checked_ref):
        return str(checked_ref).lower()
    name = _remote_ref_name(checked_ref, refs)
    if name is None:
        return None
    # an annotated tag names a tag object; its commit is advertised as NAME^{}
    return refs.get(f"{name}^{{}}", refs[name])
