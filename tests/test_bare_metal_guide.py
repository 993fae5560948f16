"""docs/bare-metal.md followed on this machine, with the files it points at (deploy/).

What is run as the guide says: PostgreSQL's role and database made with
``deploy/postgres/create-database.sql`` (on a throwaway cluster, ``pg.py``, whose TCP
logins need the password, as Debian's do); redis with a ``requirepass``; the environment
files written from ``deploy/env/*.env.example`` (only the placeholders replaced); the
admin commands (``db upgrade``, ``users add``, ``robots add``) in a shell that sourced
``server.env`` with ``set -a``; the robot token in a 0600 file; then the API, the
dispatcher and the robot worker started from their units' ``ExecStartPre=``/``ExecStart=``
lines (parsed from ``deploy/systemd/*.service``: if the units drift from the code, this
fails) with only the unit's ``EnvironmentFile=`` and systemd's default ``PATH`` in the
environment, in an empty stand-in for ``WorkingDirectory=``. A short job of a
zero-torque policy (fast clock) is submitted over HTTP and must succeed.

No systemd runs here (a container, PID 1 is not systemd), so what systemd itself does is
not exercised: ``User=``, ``StateDirectory=`` (created here by the test), ``Delegate=``,
``KillMode=``, ordering and restarts. The unit files are checked by ``systemd-analyze
verify``, which needs no running systemd (skipped, with the syntax still checked by the
parser below, where it is not installed). Test-only additions to the environment files:
``file://`` repositories allowed (there is no git host), the ports of this test's
servers, and the install prefix ``/opt/trifinger-cluster/venv/bin`` read as this venv.
"""

from __future__ import annotations

import contextlib
import os
import re
import secrets
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from hostile_repos import policy_repo
from pg import PostgresServer
from served_app import free_port
from suite_report import missing_on_host

from trifinger_cluster.server.cli import listen_message
from trifinger_cluster.worker.settings import WorkerSettings

pytestmark = pytest.mark.timeout(600)

REPO = Path(__file__).resolve().parent.parent
DEPLOY = REPO / "deploy"
GUIDE = REPO / "docs" / "bare-metal.md"
UNITS = DEPLOY / "systemd"
SERVER_ENV = DEPLOY / "env" / "server.env.example"
WORKER_ENV = DEPLOY / "env" / "worker.env.example"
CREATE_DATABASE = DEPLOY / "postgres" / "create-database.sql"
#: where the guide installs the venv; here it is this test's venv
INSTALL_BIN = "/opt/trifinger-cluster/venv/bin/"
VENV_BIN = str(Path(sys.executable).parent) + "/"
#: systemd's PATH for system services; nothing else of this shell reaches a unit
SYSTEMD_PATH = "/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin"
ROBOT = "robot-1"
FINAL = {"succeeded", "failed", "cancelled", "timed_out", "host_error"}


# -- reading the files as systemd and sh do -------------------------------------------------


def parse_unit(path: Path) -> dict[str, list[tuple[str, str]]]:
    """A unit file's sections as (key, value) lists; fails on anything but sections,
    ``Key=value`` lines and comments (no line continuations are used)."""
    sections: dict[str, list[tuple[str, str]]] = {}
    current: list[tuple[str, str]] | None = None
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        assert not line.endswith("\\"), f"{path.name}:{number}: no continuations, please"
        if line.startswith("[") and line.endswith("]"):
            current = sections.setdefault(line[1:-1], [])
            continue
        assert current is not None and re.match(r"^[A-Za-z]+=", line), f"{path.name}:{number}"
        key, value = line.split("=", 1)
        current.append((key, value))
    return sections


def unit_values(path: Path, key: str, section: str = "Service") -> list[str]:
    return [v for k, v in parse_unit(path).get(section, []) if k == key]


def unit_command(path: Path, key: str) -> list[str]:
    """An Exec line as argv, the install prefix read as this venv."""
    (line,) = unit_values(path, key)
    assert line.startswith(INSTALL_BIN), f"{path.name} {key} runs {line}"
    argv = line.replace(INSTALL_BIN, VENV_BIN, 1).split()
    assert all(not re.search(r"[$%\"'\\]", a) for a in argv), f"{path.name} {key}: {line}"
    return argv


def read_env_file(path: Path) -> dict[str, str]:
    """``EnvironmentFile=`` for the files of the guide: ``KEY=value`` lines, comments on
    lines of their own (the examples keep to what systemd and sh read alike)."""
    values: dict[str, str] = {}
    for number, raw in enumerate(path.read_text().splitlines(), 1):
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        match = re.fullmatch(r"([A-Z][A-Z0-9_]*)=([^\s\"'$\\`]*)", line)
        assert match, f"{path}:{number}: {raw!r} is not KEY=value as systemd and sh read alike"
        values[match.group(1)] = match.group(2)
    return values


def sourced_env(path: Path) -> dict[str, str]:
    """What ``set -a; . FILE; set +a`` exports (the guide's admin shell)."""
    done = subprocess.run(
        ["bash", "-c", 'set -a; . "$1"; set +a; env -0', "bash", str(path)],
        env={"PATH": SYSTEMD_PATH},
        capture_output=True,
        check=True,
    )
    pairs = (item.split("=", 1) for item in done.stdout.decode().split("\0") if "=" in item)
    return {k: v for k, v in pairs if k.startswith("TRIFINGER_")}


def filled(example: Path, values: dict[str, str], extra: dict[str, str]) -> str:
    """The example with its placeholders replaced by ``values`` (every one of them must be
    a variable of the example) and the test-only ``extra`` lines appended."""
    lines, seen = [], set()
    for line in example.read_text().splitlines():
        key = line.split("=", 1)[0]
        if not line.startswith("#") and key in values:
            line = f"{key}={values[key]}"
            seen.add(key)
        lines.append(line)
    assert seen == set(values), f"{example.name} lacks {set(values) - seen}"
    text = "\n".join([*lines, *(f"{k}={v}" for k, v in extra.items())]) + "\n"
    active = re.sub(r"(?m)^#.*$", "", text)
    assert "change-me" not in active and ".example" not in active, active
    return text


# -- the files themselves --------------------------------------------------------------------


def test_units_parse_and_read_the_guides_environment_files() -> None:
    expected = {
        "trifinger-api.service": "/etc/trifinger-cluster/server.env",
        "trifinger-dispatcher.service": "/etc/trifinger-cluster/server.env",
        "trifinger-worker.service": "/etc/trifinger-cluster/worker.env",
    }
    assert sorted(p.name for p in UNITS.glob("*.service")) == sorted(expected)
    for name, env_file in expected.items():
        unit = UNITS / name
        sections = parse_unit(unit)
        assert set(sections) == {"Unit", "Service", "Install"}, name
        assert unit_values(unit, "EnvironmentFile") == [env_file], name
        assert unit_values(unit, "WantedBy", "Install") == ["multi-user.target"], name
        unit_command(unit, "ExecStart")
    api = UNITS / "trifinger-api.service"
    assert unit_command(api, "ExecStart")[1:4] == ["serve", "--host", "0.0.0.0"]
    assert unit_command(api, "ExecStartPre")[1:] == ["db", "upgrade"]
    worker = UNITS / "trifinger-worker.service"
    assert unit_values(worker, "User") == ["root"]
    assert unit_values(worker, "Delegate") == ["yes"]
    assert unit_values(worker, "KillMode") == ["mixed"]


def test_units_pass_systemd_analyze_verify(tmp_path: Path) -> None:
    analyze = shutil.which("systemd-analyze")
    if analyze is None:
        pytest.skip(missing_on_host("systemd-analyze (Debian package systemd)"))
    copies = []
    for unit in sorted(UNITS.glob("*.service")):
        copy = tmp_path / unit.name
        copy.write_text(unit.read_text().replace(INSTALL_BIN, VENV_BIN))
        copies.append(str(copy))
    done = subprocess.run(
        [analyze, "verify", "--man=no", *copies], capture_output=True, text=True, check=False
    )
    # it warns (unknown key, bad value) with exit status 0: any output is a failure
    assert done.returncode == 0 and not (done.stdout + done.stderr).strip(), done.stderr


def test_environment_examples_read_alike_by_systemd_and_sh() -> None:
    compose = (REPO / "docker" / "compose.yml").read_text()
    server_in_compose = set(re.findall(r"^  (TRIFINGER_[A-Z_]+):", compose, re.MULTILINE))
    for example in (SERVER_ENV, WORKER_ENV):
        assert read_env_file(example) == sourced_env(example), example.name
    server = read_env_file(SERVER_ENV)
    # every server variable the compose file sets (x-server-env) is in the example
    assert server_in_compose <= set(server)
    assert set(server) == {
        "TRIFINGER_ENVIRONMENT",
        "TRIFINGER_DATABASE_URL",
        "TRIFINGER_BROKER_URL",
        "TRIFINGER_ARTIFACT_DIR",
        "TRIFINGER_TOKEN_PEPPER",
    }
    worker = read_env_file(WORKER_ENV)
    assert not any("DATABASE" in key or "PEPPER" in key for key in worker)
    assert "TRIFINGER_WORKER_ROBOT_TOKEN" not in worker  # the file, not the token itself


def test_guide_points_at_the_files_and_is_linked() -> None:
    guide = GUIDE.read_text()
    for path in sorted(DEPLOY.rglob("*")):
        if path.is_file():
            assert str(path.relative_to(REPO)) in guide, f"the guide never names {path.name}"
    assert "set -a; . /etc/trifinger-cluster/server.env; set +a" in guide
    assert "docs/bare-metal.md" in (REPO / "README.md").read_text()
    assert "bare-metal.md" in (REPO / "docker" / "README.md").read_text()


# -- the product fixes the guide relies on ---------------------------------------------------


def _cluster_cli(env: dict[str, str], *args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [VENV_BIN + "trifinger-cluster", *args],
        env={"PATH": SYSTEMD_PATH, **env},
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )


def test_server_commands_name_the_missing_variables(tmp_path: Path) -> None:
    for command in (["db", "upgrade"], ["users", "add", "x"], ["robots", "add", "r"]):
        done = _cluster_cli({"TRIFINGER_ENVIRONMENT": "production"}, *command, cwd=tmp_path)
        assert done.returncode == 2, done.stderr
        for name in ("DATABASE_URL", "BROKER_URL", "ARTIFACT_DIR", "TOKEN_PEPPER"):
            assert f"TRIFINGER_{name}" in done.stderr, done.stderr
        assert "server.env" in done.stderr
    # the unedited example: the placeholder pepper is refused before anything is touched
    done = _cluster_cli(read_env_file(SERVER_ENV), "db", "upgrade", cwd=tmp_path)
    assert done.returncode == 2 and "TRIFINGER_TOKEN_PEPPER is a placeholder" in done.stderr
    assert list(tmp_path.iterdir()) == []


def test_serve_says_who_can_reach_it() -> None:
    assert "this machine only" in listen_message("127.0.0.1", 8000)
    assert "--host 0.0.0.0" in listen_message("127.0.0.1", 8000)
    assert listen_message("0.0.0.0", 8000).startswith("the API listens on http://0.0.0.0:8000")
    assert "http://[::1]:8000" in listen_message("::1", 8000)


def test_worker_creates_its_work_dir_or_says_why_not(tmp_path: Path) -> None:
    work_dir = tmp_path / "var" / "lib" / "trifinger-worker" / "jobs"
    assert WorkerSettings(work_dir=work_dir).work_dir == work_dir
    assert work_dir.is_dir() and (work_dir.stat().st_mode & 0o777) == 0o700
    (tmp_path / "file").write_text("")
    with pytest.raises(ValueError, match=r"TRIFINGER_WORKER_WORK_DIR=.*cannot create"):
        WorkerSettings(work_dir=tmp_path / "file" / "jobs")
    done = subprocess.run(
        [VENV_BIN + "trifinger-worker", "serve"],
        env={
            "PATH": SYSTEMD_PATH,
            "TRIFINGER_WORKER_QUEUE": "robot.x",
            "TRIFINGER_WORKER_SERVER_URL": "http://127.0.0.1:9",
            "TRIFINGER_WORKER_ROBOT_TOKEN": "tfr_x",
            "TRIFINGER_WORKER_WORK_DIR": str(tmp_path / "file" / "jobs"),
        },
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert done.returncode == 2 and "cannot create the job folder" in done.stderr, done.stderr


# -- the whole guide ---------------------------------------------------------------------------


class Processes:
    """The processes this test starts, each in a session of its own; stopped in reverse
    order (SIGTERM, then SIGKILL of its process group) however the test ends."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.started: list[tuple[str, subprocess.Popen[bytes]]] = []

    def start(self, name: str, argv: list[str], env: dict[str, str], cwd: Path) -> None:
        with (self.logs / f"{name}.log").open("ab") as log:
            process = subprocess.Popen(
                argv,
                env=env,
                cwd=cwd,
                stdin=subprocess.DEVNULL,
                stdout=log,
                stderr=subprocess.STDOUT,
                start_new_session=True,
            )
        self.started.append((name, process))

    def log(self, name: str) -> str:
        path = self.logs / f"{name}.log"
        return path.read_text(errors="replace") if path.exists() else ""

    def check_running(self) -> None:
        for name, process in self.started:
            assert process.poll() is None, f"{name} exited:\n{self.log(name)[-4000:]}"

    def stop_all(self) -> None:
        for _name, process in reversed(self.started):
            if process.returncode is not None:
                continue  # reaped already: its process group id may be someone else's now
            with contextlib.suppress(ProcessLookupError):
                process.send_signal(signal.SIGTERM)
            if not _exited_unreaped(process, 60):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(process.pid, signal.SIGKILL)
                _exited_unreaped(process, 10)
            # not reaped yet, so the group id is still this one's: whatever it left goes too
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(process.pid, signal.SIGKILL)
            process.wait(10)


def _exited_unreaped(process: subprocess.Popen[bytes], timeout: float) -> bool:
    """Wait for ``process`` to exit without reaping it (it stays a zombie)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if os.waitid(os.P_PID, process.pid, os.WEXITED | os.WNOHANG | os.WNOWAIT) is not None:
            return True
        time.sleep(0.1)
    return False


def wait_for(predicate: Any, timeout: float, what: str, processes: Processes) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        processes.check_running()
        value = predicate()
        if value:
            return value
        time.sleep(0.3)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


@pytest.fixture
def postgres() -> Iterator[PostgresServer]:
    """A throwaway cluster whose TCP logins need a password, except the superuser's
    (standing in for ``sudo -u postgres`` over the socket)."""
    with PostgresServer() as server:
        (server.data_dir / "pg_hba.conf").write_text(
            "local all all trust\n"
            "host all postgres 127.0.0.1/32 trust\n"
            "host all all 127.0.0.1/32 scram-sha-256\n"
        )
        server.execute("SELECT pg_reload_conf()")
        yield server


def _answers(port: int, password: str) -> bool:
    client = redis.Redis(host="127.0.0.1", port=port, password=password, socket_timeout=1)
    try:
        return bool(client.ping())
    except redis.RedisError:
        return False
    finally:
        client.close()


def test_the_guide_on_one_machine(tmp_path: Path, postgres: PostgresServer) -> None:
    logs = tmp_path / "logs"
    logs.mkdir()
    processes = Processes(logs)
    db_password = secrets.token_hex(12)
    redis_password = secrets.token_hex(12)
    try:
        # PostgreSQL: the role and the database (as the postgres superuser)
        psql = postgres.bin_dir / "psql"
        if not psql.exists():
            psql = Path(shutil.which("psql") or "psql")
        subprocess.run(
            [
                str(psql),
                *("-h", "127.0.0.1", "-p", str(postgres.port), "-U", "postgres", "-d", "postgres"),
                *("-v", "ON_ERROR_STOP=1", "-v", f"password={db_password}"),
                *("-f", str(CREATE_DATABASE)),
            ],
            env={"PATH": SYSTEMD_PATH},
            capture_output=True,
            check=True,
        )

        # redis: a password (requirepass) and append-only persistence
        redis_port = free_port()
        redis_binary = shutil.which("redis-server")
        assert redis_binary, "redis-server is not installed (scripts/install-system-deps.sh)"
        (tmp_path / "redis").mkdir()
        redis_config = ["--port", str(redis_port), "--bind", "127.0.0.1"]
        redis_config += ["--requirepass", redis_password, "--appendonly", "yes"]
        redis_config += ["--save", "", "--dir", str(tmp_path / "redis")]
        processes.start("redis", [redis_binary, *redis_config], {}, tmp_path / "redis")
        wait_for(lambda: _answers(redis_port, redis_password), 20, "redis", processes)

        # the API host's environment file
        api_port = free_port()
        etc = tmp_path / "etc" / "trifinger-cluster"
        etc.mkdir(parents=True)
        server_env = etc / "server.env"
        server_env.write_text(
            filled(
                SERVER_ENV,
                {
                    "TRIFINGER_DATABASE_URL": f"postgresql+psycopg://trifinger:{db_password}"
                    f"@127.0.0.1:{postgres.port}/trifinger",
                    "TRIFINGER_BROKER_URL": f"redis://:{redis_password}@127.0.0.1:{redis_port}/0",
                    "TRIFINGER_ARTIFACT_DIR": str(tmp_path / "api-state" / "artifacts"),
                    "TRIFINGER_TOKEN_PEPPER": secrets.token_hex(32),
                },
                {"TRIFINGER_ALLOW_LOCAL_REPOSITORIES": "true"},
            )
        )
        server_env.chmod(0o640)
        assert sourced_env(server_env) == read_env_file(server_env)

        # the one-off admin commands, in a shell that sourced the same file
        def admin(*args: str) -> str:
            done = subprocess.run(
                [
                    "bash",
                    "-c",
                    'set -euo pipefail; set -a; . "$0"; set +a; exec "$@"',
                    str(server_env),
                    VENV_BIN + "trifinger-cluster",
                    *args,
                ],
                env={"PATH": SYSTEMD_PATH},
                cwd=tmp_path,
                capture_output=True,
                text=True,
                timeout=120,
                check=False,
            )
            assert done.returncode == 0, f"{args}: {done.stderr}"
            assert "warning" not in done.stderr, done.stderr
            return done.stdout.strip()

        admin("db", "upgrade")
        alice_token = admin("users", "add", "alice", "--role", "admin")
        robot_token = admin("robots", "add", ROBOT)

        # the robot PC: the token in a 0600 file, its environment file
        worker_etc = tmp_path / "robot-pc" / "etc" / "trifinger-cluster"
        worker_etc.mkdir(parents=True)
        token_file = worker_etc / "robot-token"
        token_file.touch(mode=0o600)
        token_file.chmod(0o600)
        token_file.write_text(robot_token + "\n")
        worker_state = tmp_path / "robot-pc" / "var" / "lib" / "trifinger-worker"
        worker_state.mkdir(parents=True, mode=0o700)  # StateDirectory=, by systemd
        worker_env = worker_etc / "worker.env"
        worker_env.write_text(
            filled(
                WORKER_ENV,
                {
                    "TRIFINGER_WORKER_SERVER_URL": f"http://127.0.0.1:{api_port}",
                    "TRIFINGER_BROKER_URL": f"redis://:{redis_password}@127.0.0.1:{redis_port}/0",
                    "TRIFINGER_WORKER_QUEUE": f"robot.{ROBOT}",
                    "TRIFINGER_WORKER_ROBOT_TOKEN_FILE": str(token_file),
                    # missing: the worker creates it
                    "TRIFINGER_WORKER_WORK_DIR": str(worker_state / "jobs"),
                },
                {"TRIFINGER_WORKER_ALLOW_LOCAL_REPOSITORIES": "true"},
            )
        )
        worker_env.chmod(0o600)

        # the units, as systemd would run them
        api_state = tmp_path / "api-state"  # StateDirectory= and WorkingDirectory=
        api_state.mkdir(exist_ok=True)
        unit_env = {"PATH": SYSTEMD_PATH, **read_env_file(server_env)}
        api_unit = UNITS / "trifinger-api.service"
        pre = subprocess.run(
            unit_command(api_unit, "ExecStartPre"),
            env=unit_env,
            cwd=api_state,
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        assert pre.returncode == 0, pre.stderr
        serve = unit_command(api_unit, "ExecStart")
        serve[serve.index("--port") + 1] = str(api_port)
        processes.start("api", serve, unit_env, api_state)
        api = f"http://127.0.0.1:{api_port}"

        def ready() -> bool:
            try:
                return httpx.get(f"{api}/readyz", timeout=2).status_code == 200
            except httpx.HTTPError:
                return False

        wait_for(ready, 60, "the API", processes)
        assert f"the API listens on http://0.0.0.0:{api_port}" in processes.log("api")
        processes.start(
            "dispatcher",
            unit_command(UNITS / "trifinger-dispatcher.service", "ExecStart"),
            unit_env,
            api_state,
        )
        processes.start(
            "worker",
            unit_command(UNITS / "trifinger-worker.service", "ExecStart"),
            {"PATH": SYSTEMD_PATH, **read_env_file(worker_env)},
            worker_state,
        )
        client = httpx.Client(
            base_url=api, headers={"Authorization": f"Bearer {alice_token}"}, timeout=30
        )

        def robot_idle() -> bool:
            robots = client.get("/api/v1/robots").json()["data"]
            return any(r["name"] == ROBOT and r["state"] == "idle" for r in robots)

        wait_for(robot_idle, 120, f"{ROBOT} to be idle", processes)
        assert (worker_state / "jobs").is_dir()

        # a researcher's job: the zero-torque policy, one short episode, fast clock
        repo = policy_repo(tmp_path / "policy", get_action="return np.zeros(9)", packaging=None)
        response = client.post(
            "/api/v1/jobs",
            json={
                "repository": repo.url,
                "ref": "main",
                "task": "push",
                "n_episodes": 1,
                "episode_length": 10,
                "clock": "fast",
            },
        )
        assert response.status_code == 202, response.text
        job_id = response.json()["id"]

        def final() -> dict[str, Any] | None:
            job: dict[str, Any] = client.get(f"/api/v1/jobs/{job_id}").json()
            return job if job["state"] in FINAL else None

        job = wait_for(final, 300, f"job {job_id} to end", processes)
        assert job["state"] == "succeeded", f"{job}\n{processes.log('worker')[-4000:]}"
        artifacts = client.get(f"/api/v1/jobs/{job_id}/artifacts").json()["data"]
        assert "report.json" in {a["name"] for a in artifacts}
        assert any((tmp_path / "api-state" / "artifacts").rglob("*"))
        client.close()
    finally:
        processes.stop_all()
    # nothing of the cluster relied on its working directory (no SQLite file, no broker)
    assert sorted(p.name for p in (tmp_path / "api-state").iterdir()) == ["artifacts"]
    assert sorted(p.name for p in worker_state.iterdir()) == ["jobs"]
