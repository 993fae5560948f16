"""A real, throwaway PostgreSQL server for tests.

Each :class:`PostgresServer` is its own cluster: ``initdb`` into a fresh temp dir, then the
``postgres`` binary started directly as a child process (no ``pg_ctl`` daemon, so the test
process knows and owns its pid), listening on ``127.0.0.1:<free port>`` with its unix
socket in the temp dir, trust auth, and fsync off. :meth:`PostgresServer.stop` shuts it
down (fast shutdown), waits for it and deletes the temp dir. Should the test process die
without stopping it, the kernel sends the server SIGINT (``setpriv --pdeathsig``) and it
shuts itself down.

PostgreSQL refuses to run as root. As root (CI containers), ``initdb`` and ``postgres`` run
as the ``postgres`` system user, which Debian's ``postgresql`` package creates.

Missing binaries are an error, not a skip: ``scripts/install-system-deps.sh`` installs them.

Use from a conftest (or a test module)::

    from pg import postgres_server  # noqa: F401  (the session-scoped fixture)
    from pg import postgres_url  # noqa: F401  (a fresh database per test, dropped after)

or by hand::

    with PostgresServer() as server:
        url = fresh_database_url(server)  # postgresql+psycopg://postgres@127.0.0.1:PORT/test_...
"""

from __future__ import annotations

import atexit
import contextlib
import glob
import os
import pwd
import re
import shutil
import signal
import subprocess
import tempfile
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from types import TracebackType
from typing import Any

import psycopg
import pytest
from served_app import free_port

#: Where Debian and Ubuntu put the server binaries, one directory per major version.
DEFAULT_SEARCH = ("/usr/lib/postgresql/*/bin",)
#: Overrides the search: a directory holding initdb and postgres.
BIN_DIR_ENV = "TRIFINGER_POSTGRES_BIN"
INSTALL_HINT = (
    "run `bash scripts/install-system-deps.sh` (it installs Debian's `postgresql` package), "
    f"or set {BIN_DIR_ENV} to the directory holding `initdb` and `postgres`"
)
START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 30.0
_DB_NAME = re.compile(r"^[a-z_][a-z0-9_]{0,62}$")


class PostgresNotInstalled(RuntimeError):
    pass


class PostgresStartError(RuntimeError):
    pass


def _version_key(bin_dir: str) -> tuple[int, ...]:
    numbers = re.findall(r"\d+", Path(bin_dir).parent.name)
    return tuple(int(n) for n in numbers)


def find_postgres_bin(search: tuple[str, ...] = DEFAULT_SEARCH) -> Path:
    """The directory of ``initdb`` and ``postgres``: ``$TRIFINGER_POSTGRES_BIN``, else the
    newest ``/usr/lib/postgresql/<version>/bin``, else ``initdb`` on ``PATH``."""

    def complete(directory: Path) -> bool:
        return all(os.access(directory / name, os.X_OK) for name in ("initdb", "postgres"))

    override = os.environ.get(BIN_DIR_ENV)
    if override:
        if not complete(Path(override)):
            raise PostgresNotInstalled(
                f"{BIN_DIR_ENV}={override} holds no executable initdb and postgres; " + INSTALL_HINT
            )
        return Path(override)
    candidates = sorted(
        (d for pattern in search for d in glob.glob(pattern)), key=_version_key, reverse=True
    )
    for candidate in candidates:
        if complete(Path(candidate)):
            return Path(candidate)
    on_path = shutil.which("initdb")
    if on_path and complete(Path(on_path).parent):
        return Path(on_path).parent
    raise PostgresNotInstalled(
        f"PostgreSQL server binaries not found (looked in {', '.join(search)} and PATH); "
        + INSTALL_HINT
    )


_running: set[PostgresServer] = set()


@atexit.register
def _stop_leftovers() -> None:
    for server in list(_running):
        server.stop()


class PostgresServer:
    """A PostgreSQL cluster of its own; started by the constructor unless ``start=False``."""

    def __init__(self, bin_dir: Path | None = None, *, start: bool = True) -> None:
        self.bin_dir = bin_dir if bin_dir is not None else find_postgres_bin()
        for name in ("initdb", "postgres"):
            if not os.access(self.bin_dir / name, os.X_OK):
                raise PostgresNotInstalled(f"{self.bin_dir / name} is missing; " + INSTALL_HINT)
        self.port = 0
        self.base_dir: Path | None = None
        self.process: subprocess.Popen[bytes] | None = None
        if start:
            self.start()

    # -- lifecycle -------------------------------------------------------------------

    @property
    def data_dir(self) -> Path:
        assert self.base_dir is not None, "server not started"
        return self.base_dir / "data"

    @property
    def log_path(self) -> Path:
        assert self.base_dir is not None, "server not started"
        return self.base_dir / "postgres.log"

    @property
    def pid(self) -> int | None:
        return self.process.pid if self.process is not None else None

    def _as_server_user(self) -> list[str]:
        """The command prefix that runs a server binary: as ``postgres`` when we are root,
        and with SIGINT (fast shutdown) sent to it should this process die."""
        prefix = ["setpriv", "--pdeathsig", "INT"]
        if os.geteuid() == 0:
            prefix += ["--reuid=postgres", "--regid=postgres", "--init-groups"]
        return [*prefix, "--"]

    def start(self) -> None:
        if self.process is not None:
            raise RuntimeError("server already started")
        if shutil.which("setpriv") is None:
            raise PostgresNotInstalled("setpriv (util-linux) not found; " + INSTALL_HINT)
        owner: pwd.struct_passwd | None = None
        if os.geteuid() == 0:
            try:
                owner = pwd.getpwnam("postgres")
            except KeyError:
                raise PostgresNotInstalled(
                    "running as root, and PostgreSQL refuses to; there is no `postgres` "
                    "system user to run it as; " + INSTALL_HINT
                ) from None
        self.base_dir = Path(tempfile.mkdtemp(prefix="trifinger-pg-"))
        try:
            if owner is not None:
                os.chown(self.base_dir, owner.pw_uid, owner.pw_gid)
            self._initdb()
            self._launch()
        except BaseException:
            self.stop()
            raise

    def _initdb(self) -> None:
        result = subprocess.run(
            [
                *self._as_server_user(),
                str(self.bin_dir / "initdb"),
                f"--pgdata={self.data_dir}",
                "--username=postgres",
                "--auth=trust",
                "--encoding=UTF8",
                "--no-locale",
                "--no-sync",
            ],
            cwd=self.base_dir,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            env=_clean_env(),
            check=False,
        )
        if result.returncode != 0:
            raise PostgresStartError(
                f"initdb failed ({result.returncode}):\n{result.stdout.decode(errors='replace')}"
            )

    def _launch(self) -> None:
        assert self.base_dir is not None
        # A free port can be taken between our probe and the server's bind: try a few.
        for _attempt in range(3):
            self.port = free_port()
            with open(self.log_path, "ab") as log:
                self.process = subprocess.Popen(
                    [
                        *self._as_server_user(),
                        str(self.bin_dir / "postgres"),
                        "-D",
                        str(self.data_dir),
                        "-p",
                        str(self.port),
                        "-k",
                        str(self.base_dir),
                        "-c",
                        "listen_addresses=127.0.0.1",
                        "-c",
                        "fsync=off",
                        "-c",
                        "synchronous_commit=off",
                        "-c",
                        "full_page_writes=off",
                        "-c",
                        "max_connections=200",
                    ],
                    cwd=self.base_dir,
                    stdin=subprocess.DEVNULL,
                    stdout=log,
                    stderr=subprocess.STDOUT,
                    env=_clean_env(),
                )
            _running.add(self)
            if self._wait_ready():
                return
            self._terminate()
            if "could not bind" not in self.log():
                break
        raise PostgresStartError(f"PostgreSQL did not start; its log:\n{self.log()}")

    def _wait_ready(self) -> bool:
        assert self.process is not None
        deadline = time.monotonic() + START_TIMEOUT_S
        while time.monotonic() < deadline:
            if self.process.poll() is not None:
                return False
            try:
                with psycopg.connect(self._conninfo("postgres"), connect_timeout=2):
                    return True
            except psycopg.OperationalError:
                time.sleep(0.05)
        return False

    def _terminate(self) -> None:
        process, self.process = self.process, None
        _running.discard(self)
        if process is None or process.poll() is not None:
            return
        # SIGINT: "fast shutdown" (disconnect clients, checkpoint, exit); the postmaster
        # waits for its children, so nothing is left once it has exited.
        for sig, timeout in ((signal.SIGINT, STOP_TIMEOUT_S), (signal.SIGQUIT, 10.0)):
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(sig)
            try:
                process.wait(timeout)
                return
            except subprocess.TimeoutExpired:
                continue
        process.kill()
        process.wait()

    def stop(self) -> None:
        """Shut the server down and delete its files. Safe to call twice."""
        self._terminate()
        if self.base_dir is not None:
            shutil.rmtree(self.base_dir, ignore_errors=True)
            self.base_dir = None

    def log(self) -> str:
        try:
            return self.log_path.read_text(errors="replace")
        except (OSError, AssertionError):
            return ""

    def __enter__(self) -> PostgresServer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- databases ---------------------------------------------------------------------

    def _conninfo(self, dbname: str) -> str:
        return f"host=127.0.0.1 port={self.port} user=postgres dbname={dbname}"

    def url(self, dbname: str = "postgres") -> str:
        """A SQLAlchemy URL (psycopg 3 driver) of database ``dbname`` on this server."""
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{dbname}"

    def execute(self, sql: str, dbname: str = "postgres") -> list[tuple[Any, ...]]:
        """Run one statement outside a transaction (CREATE DATABASE needs that)."""
        with psycopg.connect(self._conninfo(dbname), autocommit=True) as connection:
            cursor = connection.execute(sql.encode())
            return cursor.fetchall() if cursor.description is not None else []

    def create_database(self, name: str) -> str:
        """Create an empty database; returns its URL."""
        if not _DB_NAME.match(name):
            raise ValueError(f"database name {name!r} must match {_DB_NAME.pattern}")
        self.execute(f'CREATE DATABASE "{name}"')
        return self.url(name)

    def drop_database(self, name: str) -> None:
        """Drop a database, disconnecting whoever is still connected to it."""
        if not _DB_NAME.match(name):
            raise ValueError(f"database name {name!r} must match {_DB_NAME.pattern}")
        self.execute(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


def _clean_env() -> dict[str, str]:
    """The environment without PG* variables that would redirect the server or initdb."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PG")}
    env["LC_ALL"] = "C"
    return env


def fresh_database_url(server: PostgresServer) -> str:
    """Create a new, empty database on ``server`` (a unique name) and return its URL."""
    return server.create_database(f"test_{uuid.uuid4().hex[:16]}")


def database_name(url: str) -> str:
    return url.rsplit("/", 1)[1]


# -- pytest fixtures -------------------------------------------------------------------------


@pytest.fixture(scope="session")
def postgres_server() -> Iterator[PostgresServer]:
    """One PostgreSQL server for the test session (fails, does not skip, if not installed)."""
    with PostgresServer() as server:
        yield server


@pytest.fixture
def postgres_url(postgres_server: PostgresServer) -> Iterator[str]:
    """A fresh, empty database for one test; dropped after it."""
    url = fresh_database_url(postgres_server)
    yield url
    postgres_server.drop_database(database_name(url))


@pytest.fixture(params=["sqlite", "postgresql"])
def cluster_database_url(request: pytest.FixtureRequest) -> str | None:
    """For ``start_cluster(database_url=...)``, once per database: None (the cluster's
    own SQLite file) or a fresh PostgreSQL database."""
    if request.param == "sqlite":
        return None
    server: PostgresServer = request.getfixturevalue("postgres_server")
    return fresh_database_url(server)
