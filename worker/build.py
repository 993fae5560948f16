"""Build a submitted policy repository in its job venv, inside the sandbox.

``pip install --no-deps --no-build-isolation --no-index``: nothing is downloaded (the
robot has no network) and the build backend comes from the runtime. ``setup.py`` is
user code, so the build runs sandboxed like the policy itself. A repository without
packaging metadata is not installed; its root goes on the policy's path instead.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from trifinger_cluster.policy_interface.untrusted_text import safe_text

from .cpu_affinity import background_cpus
from .output_capture import DEFAULT_CAP_BYTES, CappedCapture
from .process_tree import left_behind
from .sandbox import Sandbox, SandboxSpec

PACKAGING_FILES = ("pyproject.toml", "setup.py", "setup.cfg")
DEFAULT_BUILD_TIMEOUT_S = 600.0
#: pip's own subprocesses come and go within this; a leftover that stays longer is one
LEFT_BEHIND_GRACE_S = 3.0
_POLL_S = 0.25
#: pip's options: part of the build cache's key, as they shape what a build installs
PIP_FLAGS = (
    "--no-deps",
    "--no-build-isolation",
    "--no-index",
    "--no-cache-dir",
    "--disable-pip-version-check",
    "--no-input",
)


class BuildError(RuntimeError):
    """The user's package did not build; the message says why and where to look."""


@dataclass(frozen=True)
class BuildResult:
    installed: bool
    #: extra entries for the policy's PYTHONPATH (a repository without packaging)
    python_path: tuple[Path, ...]
    duration_s: float


def is_installable(repository: Path) -> bool:
    return any((repository / name).is_file() for name in PACKAGING_FILES)


def _tail(path: Path, lines: int = 15) -> str:
    """The build's last lines, for a message: the repository's setup code wrote them."""
    with path.open("r", encoding="utf-8", errors="replace") as handle:
        last: str = "".join(deque(handle, maxlen=lines))
    shown: str = safe_text(last.rstrip())
    return shown


def _wait_for_build(process: subprocess.Popen[bytes], deadline: float, watch: bool) -> int | None:
    """The build's exit code; None after killing it at the deadline. Raises BuildError
    when it only waits for a process it left behind (see :mod:`.process_tree`)."""
    stuck_since: float | None = None
    while True:
        try:
            return process.wait(timeout=_POLL_S)
        except subprocess.TimeoutExpired:
            pass
        now = time.monotonic()
        if watch and left_behind(process.pid):
            stuck_since = now if stuck_since is None else stuck_since
        else:
            stuck_since = None
        stuck = stuck_since is not None and now - stuck_since >= LEFT_BEHIND_GRACE_S
        if stuck or now >= deadline:
            os.killpg(process.pid, signal.SIGKILL)
            process.wait()
            if stuck:
                raise BuildError(
                    "the build left a process running that holds its output, so pip waits "
                    "for it; do not start background processes in setup.py "
                    "(see build_output.txt)"
                )
            return None


def in_background(then: Callable[[], None] | None = None) -> Callable[[], None]:
    """A preexec_fn for a build that must never delay a running job: ``SCHED_IDLE``
    (it runs only on a CPU with nothing else to do; inherited by everything it starts,
    pip's compilers included), nice 19 where SCHED_IDLE is refused, and the CPUs of
    :func:`background_cpus`; then ``then`` (the sandbox's own preexec)."""
    cpus = background_cpus()

    def preexec() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except OSError:
            os.nice(19)
        os.sched_setaffinity(0, cpus)
        if then is not None:
            then()

    return preexec


def build_repository(
    repository: Path,
    venv_python: Path,
    sandbox: Sandbox,
    spec: SandboxSpec,
    build_output: Path,
    timeout_s: float = DEFAULT_BUILD_TIMEOUT_S,
    cap_bytes: int = DEFAULT_CAP_BYTES,
    background: bool = False,
) -> BuildResult:
    """``background``: a speculative build while a job runs (prefetch): idle priority
    and off the control loop's CPU, see :func:`in_background`."""
    started = time.monotonic()
    if not is_installable(repository):
        build_output.write_text(
            "no pyproject.toml, setup.py or setup.cfg: nothing to install; the repository "
            "root is put on the policy's import path\n",
            encoding="utf-8",
        )
        return BuildResult(False, (repository,), time.monotonic() - started)
    command = [
        str(venv_python),
        "-m",
        "pip",
        "install",
        *PIP_FLAGS,
        str(repository),
    ]
    argv, preexec = sandbox.wrap(spec, command)
    if background:
        preexec = in_background(preexec)
    with CappedCapture(build_output, cap_bytes) as capture:
        process = subprocess.Popen(
            argv,
            preexec_fn=preexec,
            stdin=subprocess.DEVNULL,
            stdout=capture.write_fd,
            stderr=capture.write_fd,
            start_new_session=True,
        )
        capture.close_write_end()
        returncode = _wait_for_build(process, started + timeout_s, watch=not sandbox.unsandboxed)
        if returncode is None:
            raise BuildError(
                f"the build did not finish within {timeout_s:g} s (see build_output.txt)"
            )
    if returncode != 0:
        raise BuildError(
            f"pip install of the repository failed (exit {returncode}); the build runs "
            "offline with --no-deps: every dependency must come with the runtime. "
            f"Last lines of build_output.txt:\n{_tail(build_output)}"
        )
    return BuildResult(True, (), time.monotonic() - started)
