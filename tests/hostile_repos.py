"""Helpers for tests that submit policy repositories: real git repositories made in the
test, fetched through ``file://`` URLs by the real job runner (``run_repository_job``),
built and run in the real sandbox.

A policy repository written here looks like a user's::

    <repo>/trifinger.toml           [trifinger_rl_experiment] task + <task>_policy
    <repo>/pyproject.toml           (optional) setuptools packaging
    <repo>/setup.py                 (optional, e.g. hostile install-time code)
    <repo>/hostile_policy/__init__.py
    <repo>/hostile_policy/policies.py

Everything the sandboxed code learns goes to its stdout (``user_stdout.txt``) as one
``REPORT {json}`` line, so a test can assert both what it tried and what it got.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import textwrap
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from trifinger_cluster.policy_interface.tasks import PUSH, Task
from trifinger_cluster.worker.control_loop import ClockMode
from trifinger_cluster.worker.job import JobOrder, JobOutcome
from trifinger_cluster.worker.repository_job import RepositoryJobRequest, run_repository_job
from trifinger_cluster.worker.sandbox import DEFAULT_UID
from trifinger_cluster.worker.settings import WorkerSettings

PACKAGE = "hostile_policy"
CLASS_PATH = f"{PACKAGE}.policies.Policy"
REPORT_PREFIX = "REPORT "

_GIT_ENV = {
    "GIT_CONFIG_NOSYSTEM": "1",
    "GIT_CONFIG_GLOBAL": "/dev/null",
    "GIT_AUTHOR_NAME": "Hostile Tester",
    "GIT_AUTHOR_EMAIL": "hostile@example.org",
    "GIT_COMMITTER_NAME": "Hostile Tester",
    "GIT_COMMITTER_EMAIL": "hostile@example.org",
}

PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"

[project]
name = "hostile-policy"
version = "0.1.0"
dependencies = []

[tool.setuptools]
packages = ["hostile_policy"]
"""

_POLICY_TEMPLATE = '''\
"""A policy written by the hostile-policy tests."""
from __future__ import annotations

import json
import os
import signal
import socket
import sys
import time
from pathlib import Path

import numpy as np

from trifinger_cluster.policy_interface.policy_base import PolicyBase, PolicyConfig


def report(**values):
    """One line the test reads back from user_stdout.txt."""
    print("REPORT " + json.dumps(values, default=str), flush=True)


{extra}


class Policy(PolicyBase):
    def __init__(self, action_space, observation_space, episode_length):
        self.action_space = action_space
        self.observation_space = observation_space
        self.episode_length = episode_length
        self.step = 0
        self.in_episode = False
{init}

    @staticmethod
    def get_policy_config():
        return PolicyConfig()

    def reset(self):
        self.step = 0
        self.in_episode = True

    def get_action(self, observation):
        if not self.in_episode:
            # the job's warm-up calls before the first episode: the behaviour under
            # test belongs to the episode's steps, unless a test gives one for them
{warm_up}
        try:
{get_action}
        finally:
            self.step += 1
'''


def _git(cwd: Path, *args: str) -> str:
    env = {"PATH": os.environ.get("PATH", "/usr/bin:/bin"), "HOME": str(cwd), **_GIT_ENV}
    done = subprocess.run(
        ["git", *args], cwd=cwd, env=env, capture_output=True, text=True, check=False
    )
    if done.returncode != 0:
        raise RuntimeError(f"git {' '.join(args)} failed: {done.stderr}")
    return done.stdout.strip()


@dataclass
class GitRepo:
    path: Path
    #: the commit of the last :meth:`commit`
    commit: str = ""

    @property
    def url(self) -> str:
        return self.path.resolve().as_uri()

    def write(self, files: Mapping[str, str | bytes]) -> None:
        for name, content in files.items():
            target = self.path / name
            target.parent.mkdir(parents=True, exist_ok=True)
            if isinstance(content, bytes):
                target.write_bytes(content)
            else:
                target.write_text(content, encoding="utf-8")

    def commit_all(self, message: str = "commit") -> str:
        _git(self.path, "add", "-A")
        _git(self.path, "commit", "-q", "--no-gpg-sign", "-m", message)
        self.commit = _git(self.path, "rev-parse", "HEAD")
        return self.commit

    def tag(self, name: str) -> None:
        _git(self.path, "tag", name)


def git_repo(path: Path, files: Mapping[str, str | bytes], message: str = "initial") -> GitRepo:
    """A new repository at ``path`` (branch ``main``) with ``files`` and whatever the
    folder already holds committed."""
    path.mkdir(parents=True, exist_ok=True)
    _git(path, "init", "-q", "-b", "main")
    repo = GitRepo(path)
    repo.write(files)
    repo.commit_all(message)
    return repo


def _block(code: str, indent: int) -> str:
    code = textwrap.dedent(code).strip("\n")
    return textwrap.indent(code or "pass", " " * indent)


def policy_source(
    get_action: str = "return np.zeros(9)",
    init: str = "",
    extra: str = "",
    warm_up: str = "return np.zeros(9)",
) -> str:
    """``hostile_policy/policies.py``: ``init`` runs at the end of ``__init__``,
    ``get_action`` is the body of ``get_action(self, observation)`` in an episode
    (``self.step`` counts its steps), ``warm_up`` the body for the job's calls before
    the first ``reset()``, ``extra`` is module-level code."""
    return _POLICY_TEMPLATE.format(
        extra=textwrap.dedent(extra).strip("\n"),
        init=_block(init, 8),
        get_action=_block(get_action, 12),
        warm_up=_block(warm_up, 12),
    )


def policy_files(
    get_action: str = "return np.zeros(9)",
    init: str = "",
    extra: str = "",
    *,
    warm_up: str = "return np.zeros(9)",
    toml: str | None = None,
    packaging: str | None = "pyproject",
    setup_py: str | None = None,
) -> dict[str, str]:
    """The files of a policy repository. ``packaging``: "pyproject" or None (a plain
    package folder, put on the import path instead of installed)."""
    files = {
        f"{PACKAGE}/__init__.py": "",
        f"{PACKAGE}/policies.py": policy_source(get_action, init, extra, warm_up),
        "trifinger.toml": toml
        if toml is not None
        else f'[trifinger_rl_experiment]\ntask = "push"\npush_policy = "{CLASS_PATH}"\n',
    }
    if packaging == "pyproject":
        files["pyproject.toml"] = PYPROJECT
    if setup_py is not None:
        files["setup.py"] = textwrap.dedent(setup_py)
    return files


def policy_repo(
    path: Path,
    get_action: str = "return np.zeros(9)",
    init: str = "",
    extra: str = "",
    **kwargs: Any,
) -> GitRepo:
    return git_repo(path, policy_files(get_action, init, extra, **kwargs))


def settings_for(work_dir: Path, **overrides: Any) -> WorkerSettings:
    """Test settings: local repositories allowed, short timeouts."""
    values: dict[str, Any] = {
        "work_dir": work_dir,
        "allow_local_repositories": True,
        "startup_timeout_s": 60.0,
        "step_timeout_s": 10.0,
        "job_wall_time_s": 180.0,
        "build_timeout_s": 120.0,
        "sandbox_max_processes": 64,
        **overrides,
    }
    return WorkerSettings(**values)


def run_repo(
    url: str,
    job_dir: Path,
    *,
    ref: str = "main",
    task: Task = PUSH,
    episode_length: int = 10,
    n_episodes: int = 1,
    keep_sandbox_dir: bool = False,
    **settings_overrides: Any,
) -> JobOutcome:
    """Submit ``url`` at ``ref`` as one short job on the fast clock; outputs in
    ``job_dir/output``. Settings: :func:`settings_for` with ``work_dir`` the parent of
    ``job_dir``."""
    settings = settings_for(job_dir.parent, **settings_overrides)
    order = JobOrder(
        task=task,
        robot_id=1,
        n_episodes=n_episodes,
        clock=ClockMode.FAST,
        episode_length=episode_length,
    )
    request = RepositoryJobRequest(repository=url, ref=ref, order=order)
    return run_repository_job(request, job_dir, settings, keep_sandbox_dir=keep_sandbox_dir)


def reports(out_dir: Path) -> list[dict[str, Any]]:
    """Every ``REPORT`` line the policy printed, in order."""
    path = out_dir / "user_stdout.txt"
    if not path.exists():
        return []
    found = []
    for line in path.read_text(errors="replace").splitlines():
        if line.startswith(REPORT_PREFIX):
            found.append(json.loads(line[len(REPORT_PREFIX) :]))
    return found


def read_text(out_dir: Path, name: str) -> str:
    path = out_dir / name
    return path.read_text(errors="replace") if path.exists() else ""


# -- processes ------------------------------------------------------------------------


def uid_pids(uid: int = DEFAULT_UID) -> list[int]:
    """Host pids whose real uid is ``uid`` (zombies included)."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/status") as handle:
                for line in handle:
                    if line.startswith("Uid:"):
                        if int(line.split()[1]) == uid:
                            pids.append(int(entry))
                        break
        except (OSError, ValueError):
            continue
    return pids


def host_process_count() -> int:
    return sum(1 for entry in os.listdir("/proc") if entry.isdigit())


def wait_until(predicate: Any, timeout_s: float, poll_s: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout_s
    while True:
        if predicate():
            return True
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)


# -- a TCP server that records who connected --------------------------------------------


@dataclass
class RecordingServer:
    """Listens on ``host`` (all interfaces by default); counts accepted connections."""

    host: str = "0.0.0.0"
    connections: list[tuple[str, int]] = field(default_factory=list)

    def __post_init__(self) -> None:
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind((self.host, 0))
        self._sock.listen(16)
        self._sock.settimeout(0.1)
        self.port = self._sock.getsockname()[1]
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, address = self._sock.accept()
            except (TimeoutError, OSError):
                continue
            self.connections.append(address)
            conn.close()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self._sock.close()

    def __enter__(self) -> RecordingServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def host_ip() -> str | None:
    """This host's address on its default route (no packet is sent), if it has one."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("10.255.255.255", 1))
            address = probe.getsockname()[0]
        except OSError:
            return None
    return None if address.startswith("127.") else address


# -- "nothing outside the job folder changed" ---------------------------------------------


def tree_snapshot(root: Path, exclude: tuple[Path, ...] = ()) -> dict[str, tuple[Any, ...]]:
    """path -> (type, size, mtime_ns, mode, uid, content hash for small files) under root,
    skipping the ``exclude`` subtrees."""
    excluded = {p.resolve() for p in exclude}
    snapshot: dict[str, tuple[Any, ...]] = {}
    for dirpath, dirnames, filenames in os.walk(root, followlinks=False):
        here = Path(dirpath)
        dirnames[:] = [d for d in dirnames if (here / d).resolve() not in excluded]
        for name in (*dirnames, *filenames):
            path = here / name
            st = path.lstat()
            content: Any = None
            if path.is_file() and not path.is_symlink() and st.st_size <= 1 << 20:
                content = path.read_bytes()
            snapshot[str(path.relative_to(root))] = (
                st.st_mode,
                st.st_size,
                st.st_mtime_ns,
                st.st_uid,
                content,
            )
    return snapshot


# -- watching a job as it runs --------------------------------------------------------


class JobClock:
    """A JobObserver that notes when things happened (``time.monotonic()``)."""

    def __init__(self) -> None:
        #: the first time each status was reported
        self.status_at: dict[Any, float] = {}
        self.episode_starts: list[float] = []
        self.episode_ends: list[float] = []

    def on_status(self, status: Any, message: str) -> None:
        self.status_at.setdefault(status, time.monotonic())

    def on_episode_start(self, episode_index: int, n_episodes: int) -> None:
        self.episode_starts.append(time.monotonic())

    def on_step(self, progress: Any) -> None:
        pass

    def on_episode_end(self, summary: dict[str, Any]) -> None:
        self.episode_ends.append(time.monotonic())


class CancelAfter:
    """A ``should_stop``: true from ``delay_s`` after the first episode started."""

    def __init__(self, clock: JobClock, delay_s: float) -> None:
        self.clock = clock
        self.delay_s = delay_s

    @property
    def at(self) -> float | None:
        """When the cancel is (or was) due; None before the first episode started."""
        starts = self.clock.episode_starts
        return starts[0] + self.delay_s if starts else None

    def __call__(self) -> bool:
        at = self.at
        return at is not None and time.monotonic() >= at


def run_repo_watched(
    url: str,
    job_dir: Path,
    observer: Any,
    should_stop: Any,
    *,
    episode_length: int = 10,
    n_episodes: int = 1,
    **settings_overrides: Any,
) -> JobOutcome:
    """:func:`run_repo` with an observer and a ``should_stop`` (a cancel)."""
    settings = settings_for(job_dir.parent, **settings_overrides)
    order = JobOrder(
        task=PUSH,
        robot_id=1,
        n_episodes=n_episodes,
        clock=ClockMode.FAST,
        episode_length=episode_length,
    )
    request = RepositoryJobRequest(repository=url, ref="main", order=order)
    return run_repository_job(
        request, job_dir, settings, observer=observer, should_stop=should_stop
    )


def processes_in(folder: Path) -> list[int]:
    """Host pids whose working directory lies in ``folder`` (a sandboxed job's)."""
    found = []
    prefix = str(folder.resolve())
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            cwd = os.readlink(f"/proc/{entry}/cwd")
        except OSError:
            continue
        if cwd == prefix or cwd.startswith(prefix + "/"):
            found.append(int(entry))
    return found


# -- a job's own processes and the host's health (per-job limits) -------------------------


def job_uid(job_dir: Path) -> int | None:
    """The sandbox uid the job runs as: its workspace ``JOB/sandbox`` is chowned to it
    before any user code starts (None before that, or once it is gone)."""
    try:
        uid = (job_dir / "sandbox").stat().st_uid
    except OSError:
        return None
    return uid or None


def mem_available() -> int:
    """The host's MemAvailable, in bytes."""
    with open("/proc/meminfo") as handle:
        for line in handle:
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    raise RuntimeError("no MemAvailable in /proc/meminfo")


def free_disk(path: Path) -> int:
    """Bytes free for unprivileged users on the file system holding ``path``."""
    st = os.statvfs(path)
    return st.f_bavail * st.f_frsize


def mounts_under(path: Path) -> list[str]:
    """Mount points at or below ``path`` (a job must leave none behind)."""
    prefix = str(path.resolve())
    found = []
    with open("/proc/self/mountinfo") as handle:
        for line in handle:
            point = line.split()[4].replace("\\040", " ")
            if point == prefix or point.startswith(prefix + "/"):
                found.append(point)
    return found


def host_disk_bytes(folder: Path) -> int:
    """Bytes the files under ``folder`` take on ``folder``'s own filesystem (what a job
    wrote to the host's disk; its capped tmpfs and other mounts are not counted)."""
    try:
        device = folder.stat().st_dev
    except OSError:
        return 0
    total = 0
    for root, dirs, files in os.walk(folder):
        kept = []
        for name in dirs:
            try:
                if os.lstat(os.path.join(root, name)).st_dev == device:
                    kept.append(name)
            except OSError:
                continue
        dirs[:] = kept
        for name in files:
            try:
                info = os.lstat(os.path.join(root, name))
            except OSError:
                continue
            if info.st_dev == device:
                total += info.st_blocks * 512
    return total


class HostSampler:
    """Samples the host's MemAvailable and free disk every ``interval_s`` while it runs,
    and counts the processes of a job's uid (found through :func:`job_uid`): the lowest
    and highest values seen, against the values before. ``peak_job_disk`` is the most
    the job's folder took on the host's disk (sampled every ``JOB_DISK_EVERY`` rounds):
    unlike the free disk, no other process on the machine moves it."""

    JOB_DISK_EVERY = 25

    def __init__(self, disk_path: Path, job_dir: Path | None = None, interval_s: float = 0.02):
        self.disk_path = disk_path
        self.job_dir = job_dir
        self.interval_s = interval_s
        self.mem_before = mem_available()
        self.disk_before = free_disk(disk_path)
        self.min_mem = self.mem_before
        self.min_disk = self.disk_before
        self.uids: set[int] = set()
        self.peak_processes = 0
        self.peak_job_disk = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        rounds = 0
        while not self._stop.is_set():
            self.min_mem = min(self.min_mem, mem_available())
            self.min_disk = min(self.min_disk, free_disk(self.disk_path))
            if self.job_dir is not None and rounds % self.JOB_DISK_EVERY == 0:
                self.peak_job_disk = max(self.peak_job_disk, host_disk_bytes(self.job_dir))
            rounds += 1
            if self.job_dir is not None:
                uid = job_uid(self.job_dir)
                if uid is not None:
                    self.uids.add(uid)
                    self.peak_processes = max(self.peak_processes, len(uid_pids(uid)))
            time.sleep(self.interval_s)

    @property
    def mem_drop(self) -> int:
        return self.mem_before - self.min_mem

    @property
    def disk_drop(self) -> int:
        return self.disk_before - self.min_disk

    def __enter__(self) -> HostSampler:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(5)


# -- kernel keyrings of a sandbox uid (x86_64 syscall numbers) ------------------------------

#: module-level code (``extra=``) for policies that use the kernel's keyrings
KEYRING_CODE = """
import ctypes

_libc = ctypes.CDLL(None, use_errno=True)


def add_key(description, data, keyring):
    got = _libc.syscall(248, b"user", description.encode(), data, len(data), keyring)
    return got if got >= 0 else -ctypes.get_errno()


def request_key(description):
    got = _libc.syscall(249, b"user", description.encode(), None, 0)
    return got if got >= 0 else -ctypes.get_errno()


def search_key(keyring, description):
    got = _libc.syscall(250, 10, keyring, b"user", description.encode(), 0)  # KEYCTL_SEARCH
    return got if got >= 0 else -ctypes.get_errno()


def persistent_keyring():
    return _libc.syscall(250, 22, -1, -2)  # KEYCTL_GET_PERSISTENT, linked into @p


USER_KEYRING = -4
"""


def sees_user_key(uid: int, description: str) -> bool:
    """Whether a process of ``uid`` finds a "user" key ``description`` (in its user or
    user-session keyring, or its persistent keyring). Hold the uid's lease while asking."""
    import ctypes

    libc = ctypes.CDLL(None, use_errno=True)

    def look() -> None:
        found = libc.syscall(249, b"user", description.encode(), None, 0) > 0
        persistent = libc.syscall(250, 22, -1, -2)
        found = found or libc.syscall(250, 10, persistent, b"user", description.encode(), 0) > 0
        os._exit(0 if found else 3)

    done = subprocess.run(
        ["/bin/true"], user=uid, group=uid, extra_groups=[], preexec_fn=look, check=False
    )
    return done.returncode == 0
