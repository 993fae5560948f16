"""Entry points of ``trifinger-worker`` and ``trifinger-cluster``, in the plain install.

A plain ``pip install trifinger-cluster`` is the researcher's (``trifinger-submit`` and the
policy interface); the robot worker and the server need the ``worker`` and ``server``
extras. pip installs every console script of the distribution either way, so these two
start here: without their extra they say which one to install and exit with the usage
code, instead of a traceback from an import of Celery or FastAPI.

Which packages an extra needs is read from the installed distribution's own metadata, so
``pyproject.toml`` stays the one place that lists them. The real command line is imported
by name (``importlib``): this module depends on neither ``worker`` nor ``server``.
"""

from __future__ import annotations

import importlib
import importlib.metadata
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from typing import NoReturn, cast

from .exit_codes import ExitCode

DISTRIBUTION = "trifinger-cluster"
PROJECT_PACKAGE = "trifinger_cluster"


@dataclass(frozen=True)
class Command:
    #: the console script, as the user typed it
    name: str
    #: the extra of ``pyproject.toml`` that brings its dependencies
    extra: str
    #: the module whose ``app`` (a Typer application) is the command line
    module: str


WORKER = Command("trifinger-worker", "worker", "trifinger_cluster.worker.cli")
CLUSTER = Command("trifinger-cluster", "server", "trifinger_cluster.server.cli")


_REQUIREMENT_NAME = re.compile(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)")


def extra_requirements(extra: str) -> list[str]:
    """The distribution names the extra adds, from the installed metadata; empty when the
    project runs without metadata (then the import alone decides)."""
    try:
        requirements = importlib.metadata.requires(DISTRIBUTION) or []
    except importlib.metadata.PackageNotFoundError:
        return []
    marker = re.compile(r"""extra\s*==\s*["']""" + re.escape(extra) + r"""["']""")
    names = []
    for requirement in requirements:
        spec, _, markers = requirement.partition(";")
        match = _REQUIREMENT_NAME.match(spec)
        if match and marker.search(markers):
            names.append(match.group(1))
    return names


def missing_requirements(extra: str) -> list[str]:
    """The extra's distributions that are not installed, in ``pyproject.toml``'s order."""
    missing = []
    for name in extra_requirements(extra):
        try:
            importlib.metadata.distribution(name)
        except importlib.metadata.PackageNotFoundError:
            missing.append(name)
    return missing


def install_hint(command: Command) -> str:
    return (
        f"{command.name} needs the {command.extra} extra: "
        f"pip install '{DISTRIBUTION}[{command.extra}]'"
    )


def _refuse(message: str) -> NoReturn:
    print(message, file=sys.stderr)
    raise SystemExit(ExitCode.USAGE)


def load_app(command: Command) -> Callable[[], object]:
    """The command's Typer app; exits with :func:`install_hint` when its extra is missing."""
    missing = missing_requirements(command.extra)
    if missing:
        _refuse(f"{install_hint(command)} (not installed: {', '.join(missing)})")
    try:
        module = importlib.import_module(command.module)
    except ModuleNotFoundError as error:
        # a missing module of the project itself is a broken install, not a missing extra
        if error.name is None or error.name.split(".")[0] == PROJECT_PACKAGE:
            raise
        _refuse(f"{install_hint(command)} (cannot import {error.name})")
    return cast(Callable[[], object], module.app)


def worker_main() -> None:
    """``trifinger-worker``: the robot PC's command line (``worker/cli.py``)."""
    load_app(WORKER)()


def cluster_main() -> None:
    """``trifinger-cluster``: the operator's and the server's command line
    (``server/cli.py``)."""
    load_app(CLUSTER)()
