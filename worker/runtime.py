"""The policy runtime: the Python environment a policy is built on and runs in.

It holds the software a TriFinger policy expects (numpy, gymnasium,
trifinger-rl-datasets, torch for CPU) and ``trifinger_cluster.policy_interface``; the
project's ``pyproject.toml`` (extras ``torch``) and the worker image define it. By
default it is the worker's own environment. Each job gets a virtual environment layered
on top of it, so the user's package is installed without touching the runtime.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import trifinger_cluster.policy_interface as policy_interface

_LAYER_FILE = "_trifinger_policy_runtime.pth"


@dataclass(frozen=True)
class PolicyRuntime:
    #: the interpreter a job venv is made from
    python: Path
    #: site-packages of the runtime, made visible in every job venv
    site_packages: Path
    #: everything the sandbox must bind read-only for the runtime to work
    read_only_paths: tuple[Path, ...]

    @classmethod
    def current(cls) -> PolicyRuntime:
        """The environment this worker runs in."""
        site_packages = Path(sysconfig.get_paths()["purelib"])
        paths = {Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()}
        # An editable install imports policy_interface from its source folder.
        source = Path(policy_interface.__file__).resolve().parent
        if not any(source.is_relative_to(p) for p in paths):
            paths.add(source)
        return cls(
            python=Path(sys.executable),
            site_packages=site_packages,
            read_only_paths=tuple(sorted(paths)),
        )

    def identity(self) -> str:
        """What a job venv built on this runtime depends on, as a hex digest: the
        interpreter (path and exact version), the runtime's site-packages and every
        distribution installed in it with its version. A build cache keyed by it never
        hands a build to a runtime that would have built it differently."""
        return _identity(self.python, self.site_packages)


@functools.cache
def _identity(python: Path, site_packages: Path) -> str:
    # once per worker process: reading every distribution's metadata takes ~50 ms
    distributions = sorted(
        f"{d.metadata['Name']}=={d.version}"
        for d in importlib.metadata.distributions(path=[str(site_packages)])
    )
    version = interpreter_version(python)
    text = "\n".join([str(python.resolve()), version, str(site_packages), *distributions])
    return hashlib.sha256(text.encode()).hexdigest()


def interpreter_version(python: Path) -> str:
    """``sys.version`` of ``python``, asked of that interpreter unless it is this one: a
    runtime on another interpreter (or the same path after an upgrade) builds differently."""
    if python.resolve() == Path(sys.executable).resolve():
        return sys.version
    return subprocess.run(
        [str(python), "-c", "import sys; print(sys.version)"],
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout.strip()


def job_venv_python(venv_dir: Path) -> Path:
    return venv_dir / "bin" / "python"


def create_job_venv(runtime: PolicyRuntime, venv_dir: Path) -> Path:
    """A fresh venv whose packages come first, then the runtime's. Returns its python."""
    subprocess.run(
        [str(runtime.python), "-m", "venv", "--without-pip", str(venv_dir)],
        check=True,
        capture_output=True,
    )
    python = job_venv_python(venv_dir)
    purelib = subprocess.run(
        [str(python), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        check=True,
        capture_output=True,
        text=True,
    ).stdout.strip()
    # addsitedir (not a bare path line) so the runtime's own .pth files, e.g. an
    # editable install of policy_interface, are honoured too.
    layer = f"import site; site.addsitedir({str(runtime.site_packages)!r})\n"
    (Path(purelib) / _LAYER_FILE).write_text(layer, encoding="utf-8")
    return python
