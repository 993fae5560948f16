"""What every ``trifinger-cluster`` command that runs part of the server shares: its
settings from the environment (or a usage error that says what is missing), the
database, and the error console."""

from __future__ import annotations

import os
from pathlib import Path

import typer
from rich.console import Console

from trifinger_cluster.client.exit_codes import ExitCode

from .db import Database
from .settings import ServerSettings

console = Console(stderr=True)


def database(settings: ServerSettings) -> Database:
    return Database(settings.database_url)


#: what every server command (db upgrade, users add, robots add, serve, dispatcher) needs
#: outside development: the embedded defaults (a SQLite file and a broker in the current
#: folder, a placeholder pepper) would silently make a second, empty cluster
REQUIRED_OUTSIDE_DEVELOPMENT = ("database_url", "broker_url", "artifact_dir", "token_pepper")
ENV_FILE_HINT = (
    "every trifinger-cluster command reads the same TRIFINGER_* variables: load the host's "
    "environment file first (set -a; . /etc/trifinger-cluster/server.env; set +a), see "
    "docs/bare-metal.md"
)


def settings_error(message: str) -> typer.Exit:
    console.print(f"error: {message}", markup=False, highlight=False, soft_wrap=True)
    return typer.Exit(ExitCode.USAGE)


def load_settings() -> ServerSettings:
    """The server's settings from the environment, or exit 2 with what is wrong: a
    variable the environment requires and does not have, or a value it refuses."""
    from pydantic import ValidationError

    given = {key.upper() for key in os.environ}
    environment = next(
        (v for k, v in os.environ.items() if k.upper() == "TRIFINGER_ENVIRONMENT"), "development"
    )
    names = [f"TRIFINGER_{field.upper()}" for field in REQUIRED_OUTSIDE_DEVELOPMENT]
    missing = [name for name in names if name not in given]
    if environment != "development" and missing:
        raise settings_error(
            f"TRIFINGER_ENVIRONMENT={environment} and {', '.join(missing)} not set; "
            + ENV_FILE_HINT
        )
    try:
        settings = ServerSettings()
    except ValidationError as error:
        problems = "; ".join(e["msg"].removeprefix("Value error, ") for e in error.errors())
        raise settings_error(f"invalid server settings: {problems}; {ENV_FILE_HINT}") from None
    if "database_url" not in settings.model_fields_set:
        console.print(
            "warning: TRIFINGER_DATABASE_URL is not set: using the development database "
            f"{settings.database_url} in {Path.cwd()}; {ENV_FILE_HINT}",
            markup=False,
            highlight=False,
            soft_wrap=True,
        )
    return settings


def upgrade_database(settings: ServerSettings) -> None:
    from .migrate import upgrade

    upgrade(settings.database_url)
