"""The server code of an older commit, for a benchmark's baseline measured in the same run
(not a benchmark): a git worktree of that commit and an import shim (a folder with a
``trifinger_cluster`` package whose subpackages are symlinks into the worktree). A server
subprocess started with :func:`pythonpath` first on its ``PYTHONPATH`` runs the old code
with this checkout's virtualenv. Made once per commit under ``/tmp`` and reused.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
#: the landed code before issue 14's wake-ups and broadcast (per-stream polling, two
#: sessions per GET): the default baseline of the API benchmarks
BEFORE_WAKEUPS = "d012834"
_PACKAGES = ("client", "policy_interface", "server", "worker")


def pythonpath(commit: str, root: Path = Path("/tmp/trifinger-bench-old")) -> str:
    """The shim folder for ``commit`` (made if missing); checks that it imports the old
    server code."""
    full = subprocess.run(
        ["git", "-C", str(REPO), "rev-parse", "--short", commit],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    worktree = root / f"worktree-{full}"
    shim = root / f"shim-{full}"
    if not worktree.exists():
        root.mkdir(parents=True, exist_ok=True)
        subprocess.run(
            ["git", "-C", str(REPO), "worktree", "add", "--detach", str(worktree), full],
            check=True,
            capture_output=True,
        )
    package = shim / "trifinger_cluster"
    if not package.exists():
        package.mkdir(parents=True)
        (package / "__init__.py").touch()
        for name in _PACKAGES:
            (package / name).symlink_to(worktree / name)
    probe = subprocess.run(
        [sys.executable, "-c", "import trifinger_cluster.server.app as a; print(a.__file__)"],
        env={"PYTHONPATH": str(shim), "PATH": "/usr/bin:/bin"},
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    if not probe.startswith(str(package)):
        raise RuntimeError(f"the shim {shim} imports {probe}, not the old code")
    return str(shim)
