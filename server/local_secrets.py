"""The secrets of a ``trifinger-cluster up`` data folder: made once, kept, reused.

``up`` runs a whole cluster from one folder. Its server needs secrets (today the token
pepper, which also keys the dashboard's tickets); a fixed default would be known to
everyone who read this repository, and anyone who can reach the port could then sign a
dashboard ticket. So the first ``up`` of a folder writes random ones to
``<data-dir>/secrets.env`` (mode 0600, one ``KEY=value`` a line, so that a shell can source
it) and every later ``up`` of the folder reads them back: the tokens issued for the
folder's database keep working.

The file is refused when others may read it, when it is not this user's, or when a value in
it is weak (someone edited it): the message says what to do.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import stat
from collections.abc import Callable
from pathlib import Path

from .settings import metrics_token_problem, pepper_problem

SECRETS_FILE = "secrets.env"

#: every secret the server has, with how to make one and how to check it
SECRET_SETTINGS: dict[str, tuple[Callable[[], str], Callable[[str], str | None]]] = {
    "TRIFINGER_TOKEN_PEPPER": (lambda: secrets.token_urlsafe(32), pepper_problem),
    "TRIFINGER_METRICS_TOKEN": (lambda: secrets.token_urlsafe(32), metrics_token_problem),
}

_HEADER = (
    "# The secrets of this trifinger-cluster data folder, made by `trifinger-cluster up` and\n"
    "# reused by every later `up` of the folder. Keep it (mode 0600): the tokens issued for\n"
    "# this folder's database are hashed with TRIFINGER_TOKEN_PEPPER, a new one voids them.\n"
    "# Prometheus scrapes /metrics with TRIFINGER_METRICS_TOKEN as its bearer token.\n"
)


class SecretsFileError(Exception):
    """The folder's secrets file cannot be used; the message says why and what to do."""


def secrets_path(data_dir: Path) -> Path:
    return data_dir / SECRETS_FILE


def _read(path: Path) -> dict[str, str]:
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW)
    except FileNotFoundError:
        return {}
    except OSError as error:
        raise SecretsFileError(
            f"cannot read {path}: {error.strerror} (a symbolic link is refused)"
        ) from None
    with os.fdopen(fd, encoding="utf-8") as handle:
        info = os.fstat(handle.fileno())
        if not stat.S_ISREG(info.st_mode):
            raise SecretsFileError(f"{path} is not a regular file")
        if info.st_uid != os.geteuid():
            raise SecretsFileError(
                f"{path} belongs to uid {info.st_uid}, not to this user: run `up` as its owner"
            )
        if info.st_mode & 0o077:
            raise SecretsFileError(
                f"{path} may be read by others (mode {stat.S_IMODE(info.st_mode):04o}); "
                f"make it private: chmod 600 {path}"
            )
        text = handle.read()
    values: dict[str, str] = {}
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, sep, value = line.partition("=")
            if not sep:
                raise SecretsFileError(f"{path}: a line is not KEY=value")
            values[key.strip()] = value.strip()
    return values


def _write(path: Path, values: dict[str, str], replace: bool) -> None:
    """Write ``values`` to a private temporary file, fsync it, and put it in place: as a
    new link (never over a file another ``up`` wrote meanwhile) unless ``replace``."""
    body = _HEADER + "".join(f"{key}={value}\n" for key, value in values.items())
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.unlink(missing_ok=True)
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(body)
            handle.flush()
            os.fsync(handle.fileno())
        if replace:
            os.replace(tmp, path)
        else:
            with contextlib.suppress(FileExistsError):  # another `up` was first: its win
                os.link(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def load_or_create(data_dir: Path) -> tuple[dict[str, str], bool]:
    """The folder's secrets (``TRIFINGER_*`` name -> value), made on first use; and whether
    the file was made now. Raises :class:`SecretsFileError`."""
    path = secrets_path(data_dir)
    existed = path.exists()
    values = _read(path)
    missing = {name: make() for name, (make, _) in SECRET_SETTINGS.items() if name not in values}
    if missing:
        _write(path, {**values, **missing}, replace=existed)
        values = _read(path)
    for name, (_, problem_of) in SECRET_SETTINGS.items():
        problem = problem_of(values.get(name, ""))
        if problem is not None:
            raise SecretsFileError(
                f"{path}: {problem}; or delete the line (`up` makes a new one, which voids "
                "the tokens issued so far)"
            )
    return {name: values[name] for name in SECRET_SETTINGS}, not existed
