"""Install time and size of each role: a fresh venv per role, ``pip install SRC[EXTRAS]``
from a copy of this checkout (not editable), as a user of that role would.

For each role: the time of ``python -m venv`` and of ``pip install`` (wall, and the CPU
time of both, which a busy machine moves less), the installed size
(``du`` of the venv's site-packages), the number of distributions, pip's peak RSS, and
which of the heavy packages import (a researcher's install must have none of them).
pip uses its configuration and cache as they are on this machine (an index on the local
disk, PyPI for the rest), so the first role run after a cache purge pays the downloads.

    python bench/install_roles.py                       # plain, worker, server, all
    python bench/install_roles.py --roles plain worker,torch
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from _common import REPO, MachineLoad, print_footer

#: name of the role -> the extras it installs
ROLES = {"plain": "", "worker": "worker", "server": "server", "all": "all"}
#: import names whose presence tells the roles apart
PROBES = ("pybullet", "celery", "sqlalchemy", "fastapi", "psycopg", "h5py", "torch")


@dataclass
class Installed:
    role: str
    venv_s: float
    pip_s: float
    site_packages_mib: float
    distributions: int
    pip_peak_rss_mib: float
    importable: list[str]
    #: CPU seconds of venv and pip together (children: the machine-load line needs them)
    cpu_s: float


def copy_checkout(to: Path) -> Path:
    """The checkout's files (tracked and new, not ignored), as a user's clone has them."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=REPO,
        check=True,
        capture_output=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = REPO / name
        if source.is_file():
            target = to / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, target)
    return to


def du_mib(path: Path) -> float:
    """Disk usage as ``du`` counts it (allocated blocks), in MiB."""
    out = subprocess.run(["du", "-sk", str(path)], check=True, capture_output=True, text=True)
    return int(out.stdout.split()[0]) / 1024


def run_measured(argv: list[str]) -> tuple[float, float, float]:
    """(wall seconds, peak RSS MiB, CPU seconds) of one child process, which must
    succeed."""
    start = time.perf_counter()
    child = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(child.pid, 0)
    elapsed = time.perf_counter() - start
    child.returncode = os.waitstatus_to_exitcode(status)
    stderr = child.stderr.read().decode() if child.stderr else ""
    if child.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} exited {child.returncode}:\n{stderr}")
    return elapsed, usage.ru_maxrss / 1024, usage.ru_utime + usage.ru_stime


def install(role: str, extras: str, source: Path, base: Path) -> Installed:
    env_dir = base / f"venv-{role}"
    venv_s, _, venv_cpu = run_measured([sys.executable, "-m", "venv", "--clear", str(env_dir)])
    python = env_dir / "bin" / "python"
    spec = f"{source}[{extras}]" if extras else str(source)
    pip_s, pip_rss, pip_cpu = run_measured([str(python), "-m", "pip", "install", "--quiet", spec])
    site_packages = next((env_dir / "lib").glob("python*/site-packages"))
    distributions = len(list(site_packages.glob("*.dist-info")))
    probe = (
        "import importlib.util, sys; "
        "print(' '.join(m for m in sys.argv[1:] if importlib.util.find_spec(m)))"
    )
    found = subprocess.run(
        [str(python), "-c", probe, *PROBES], check=True, capture_output=True, text=True
    ).stdout.split()
    return Installed(
        role,
        venv_s,
        pip_s,
        du_mib(site_packages),
        distributions,
        pip_rss,
        found,
        venv_cpu + pip_cpu,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--roles",
        nargs="+",
        default=list(ROLES),
        help="roles (plain, worker, server, all) or extras lists such as worker,torch",
    )
    parser.add_argument("--keep", action="store_true", help="keep the venvs (prints where)")
    args = parser.parse_args()

    load = MachineLoad()
    base = Path(tempfile.mkdtemp(prefix="trifinger-bench-install-"))
    try:
        source = copy_checkout(base / "src")
        results = [install(role, ROLES.get(role, role), source, base) for role in args.roles]
    finally:
        if not args.keep:
            shutil.rmtree(base, ignore_errors=True)

    print(
        f"{'role':<14} {'venv s':>7} {'pip s':>7} {'CPU s':>6} {'site-packages':>14} "
        f"{'dists':>6} {'pip RSS':>8}  importable"
    )
    for r in results:
        print(
            f"{r.role:<14} {r.venv_s:7.1f} {r.pip_s:7.1f} {r.cpu_s:6.1f} "
            f"{r.site_packages_mib:10.0f} MiB "
            f"{r.distributions:6d} {r.pip_peak_rss_mib:5.0f} MiB  {' '.join(r.importable) or '-'}"
        )
    plain = next((r for r in results if r.role == "plain"), None)
    if plain is not None:
        heavy = [m for m in plain.importable if m != "torch"]
        verdict = "met" if not heavy else f"NOT met ({', '.join(heavy)})"
        print(f"plain install without simulator, Celery, SQLAlchemy, FastAPI, psycopg: {verdict}")
    if args.keep:
        print(f"venvs kept in {base}")
    print(load.report(tracked_s=sum(r.cpu_s for r in results)))
    print_footer()


if __name__ == "__main__":
    main()
