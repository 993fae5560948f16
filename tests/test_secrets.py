"""No secret of the server is a value anyone knows (issue 10, part 4).

Reproduction: ``trifinger-cluster up`` used the token pepper ``development``. With it
anyone who can reach the port signs a dashboard ticket,
``HMAC(HMAC("development", "trifinger-dashboard-ticket-v1"), body)`` for the claims
``{"t":1,"u":1,"s":"fleet"}`` (the admin ``up`` creates, its first token), and streams the
admin's fleet view without any token. Now ``up`` makes random secrets per data folder
(``secrets.env``, 0600, made once, reused), and the settings refuse every known weak value
in every mode.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import json
import os
import signal
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from live_cluster import wait_for
from pydantic import ValidationError
from served_app import free_port

from trifinger_cluster.server.local_secrets import (
    SECRETS_FILE,
    SecretsFileError,
    load_or_create,
)
from trifinger_cluster.server.settings import KNOWN_WEAK_SECRETS, ServerSettings

CLI = str(Path(sys.executable).parent / "trifinger-cluster")
HINT = "secrets.token_urlsafe(32)"
MODES = ("development", "production", "staging")


def _b64(data: bytes) -> str:
    return base64.urlsafe_b64encode(data).rstrip(b"=").decode()


def forged_ticket(pepper: str, claims: dict[str, Any]) -> str:
    """A dashboard ticket signed the way server/api/dashboard.py signs one."""
    key = hmac.new(pepper.encode(), b"trifinger-dashboard-ticket-v1", hashlib.sha256).digest()
    body = _b64(json.dumps(claims, separators=(",", ":")).encode())
    return f"{body}.{_b64(hmac.new(key, body.encode(), 'sha256').digest())}"


def fleet_claims() -> dict[str, Any]:
    return {"t": 1, "u": 1, "s": "fleet", "e": int(time.time()) + 60}


def stream_status(url: str, ticket: str) -> tuple[int, str]:
    """The status of the dashboard stream opened with ``ticket``, and its first bytes."""
    with httpx.stream(
        "GET", f"{url}/api/v1/dashboard/events", params={"ticket": ticket, "limit": 1}, timeout=30
    ) as response:
        return response.status_code, response.read().decode(errors="replace")[:2000]


# -- the settings -------------------------------------------------------------------------


def _refusal(**values: Any) -> str:
    with pytest.raises(ValidationError) as caught:
        ServerSettings(**values)
    return str(caught.value)


@pytest.fixture
def clean_env(monkeypatch: pytest.MonkeyPatch) -> None:
    for key in list(os.environ):
        if key.upper().startswith("TRIFINGER_"):
            monkeypatch.delenv(key)


@pytest.mark.usefixtures("clean_env")
def test_bare_settings_refuse_to_start_without_a_pepper() -> None:
    message = _refusal()
    assert "TRIFINGER_TOKEN_PEPPER is not set" in message
    assert HINT in message and "trifinger-cluster up" in message


@pytest.mark.usefixtures("clean_env")
def test_every_known_weak_value_is_refused_in_every_mode() -> None:
    weak = set(KNOWN_WEAK_SECRETS) | {
        "development",  # the old default of `up` and of ServerSettings
        "Change-Me",  # deploy/env/server.env.example
        "change_me",
        "DEVELOPMENT",
        "test-pepper",  # the tests' old pepper
        "bench-pepper-not-a-secret-0123456789",  # bench/api_throughput.py's old one
        " secret ",
        "a" * 64,
        "0101010101010101010101010101010101010101",  # long, but two characters
        "short-Random-9x",  # random-looking, too short
    }
    for mode in MODES:
        for value in sorted(weak):
            message = _refusal(environment=mode, token_pepper=value)
            assert "TRIFINGER_TOKEN_PEPPER" in message and HINT in message, (mode, value)
    good = "kP3vX9qLr2TfW7yZ_mN4bC8dE1gH5jK6sA0uQ-iO"
    for mode in MODES:
        assert ServerSettings(environment=mode, token_pepper=good).token_pepper == good


@pytest.mark.usefixtures("clean_env")
def test_weak_passwords_in_urls_and_smtp_are_refused_in_every_mode() -> None:
    pepper = "kP3vX9qLr2TfW7yZ_mN4bC8dE1gH5jK6sA0uQ-iO"
    for mode in MODES:
        message = _refusal(
            environment=mode,
            token_pepper=pepper,
            database_url="postgresql+psycopg://trifinger:change-me@127.0.0.1:5432/trifinger",
        )
        assert "TRIFINGER_DATABASE_URL has a placeholder or known weak password" in message
        message = _refusal(
            environment=mode, token_pepper=pepper, broker_url="redis://:changeme@127.0.0.1:6379/0"
        )
        assert "TRIFINGER_BROKER_URL" in message
        message = _refusal(environment=mode, token_pepper=pepper, smtp_password="password")
        assert "TRIFINGER_SMTP_PASSWORD" in message
        for weak in ("changeme", "short-but-random-7Qz", "a" * 50):
            message = _refusal(environment=mode, token_pepper=pepper, metrics_token=weak)
            assert "TRIFINGER_METRICS_TOKEN is too weak" in message, weak
        # all problems at once, each saying what to set
        message = _refusal(
            environment=mode,
            token_pepper="changeme",
            broker_url="redis://:secret@127.0.0.1:6379/0",
        )
        assert "TOKEN_PEPPER" in message and "BROKER_URL" in message
    # a real password, or none (SQLite, a local redis), is fine
    ServerSettings(
        token_pepper=pepper,
        database_url="postgresql+psycopg://trifinger:9f2c1e7a0b3d4c5e@db/trifinger",
        broker_url="redis://127.0.0.1:6379/0",
    )


# -- the data folder's secrets file --------------------------------------------------------


def test_secrets_file_is_made_once_private_and_reused(tmp_path: Path) -> None:
    first, made = load_or_create(tmp_path)
    assert made
    path = tmp_path / SECRETS_FILE
    assert stat.S_IMODE(path.stat().st_mode) == 0o600
    pepper = first["TRIFINGER_TOKEN_PEPPER"]
    assert len(pepper) >= 40
    # and the scraper's token for /metrics, another secret
    assert first["TRIFINGER_METRICS_TOKEN"] not in ("", pepper)
    ServerSettings(token_pepper=pepper, metrics_token=first["TRIFINGER_METRICS_TOKEN"])
    inode, text = path.stat().st_ino, path.read_text()
    again, made = load_or_create(tmp_path)
    assert again == first and not made
    assert (path.stat().st_ino, path.read_text()) == (inode, text)
    assert [p.name for p in tmp_path.iterdir()] == [SECRETS_FILE]  # no temporary left
    # another folder, another pepper
    (tmp_path / "other").mkdir()
    other, _ = load_or_create(tmp_path / "other")
    assert other["TRIFINGER_TOKEN_PEPPER"] != pepper


def test_secrets_file_others_may_read_or_with_a_weak_value_is_refused(tmp_path: Path) -> None:
    load_or_create(tmp_path)
    path = tmp_path / SECRETS_FILE
    path.chmod(0o644)
    with pytest.raises(SecretsFileError, match="chmod 600"):
        load_or_create(tmp_path)
    path.chmod(0o600)
    path.write_text("TRIFINGER_TOKEN_PEPPER=development\n")
    with pytest.raises(SecretsFileError, match="known weak value"):
        load_or_create(tmp_path)


# -- `trifinger-cluster up` --------------------------------------------------------------------


class Up:
    """``trifinger-cluster up`` as a user starts it, in a clean environment."""

    def __init__(self, tmp_path: Path, data_dir: Path, robots: int) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        env = {k: v for k, v in os.environ.items() if not k.startswith(("TRIFINGER_", "CELERY_"))}
        env["PYTHONUNBUFFERED"] = "1"
        # the shell's pepper, a weak one, is not what `up` uses
        env["TRIFINGER_TOKEN_PEPPER"] = "development"
        command = [CLI, "up", "--robots", str(robots), "--port", str(self.port)]
        self.stderr = tmp_path / f"up-{self.port}.stderr"
        self.process = subprocess.Popen(
            [*command, "--data-dir", str(data_dir)],
            env=env,
            cwd=tmp_path,
            stdout=subprocess.PIPE,
            stderr=self.stderr.open("wb"),
            text=True,
            start_new_session=True,
        )
        assert self.process.stdout is not None
        line = self.process.stdout.readline()  # after the API answered /readyz
        assert line, f"'up' printed nothing: {self.stderr.read_text()}"
        self.started: dict[str, Any] = json.loads(line)

    def stop(self) -> None:
        if self.process.poll() is None:
            os.kill(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(60)
            except subprocess.TimeoutExpired:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()


@pytest.fixture
def start_up(tmp_path: Path) -> Iterator[Any]:
    started: list[Up] = []

    def start(data_dir: Path, robots: int = 0) -> Up:
        up = Up(tmp_path, data_dir, robots)
        started.append(up)
        return up

    yield start
    for up in started:
        up.stop()


def _children(pid: int) -> list[int]:
    found = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                text = (entry / "stat").read_text()
            except OSError:
                continue
            if int(text[text.rindex(")") + 2 :].split()[1]) == pid:
                found.append(int(entry.name))
    return found


def test_up_refuses_the_forged_ticket_and_keeps_its_secrets(tmp_path: Path, start_up: Any) -> None:
    data_dir = tmp_path / "data"
    first = start_up(data_dir)
    admin_token = first.started["admin_token"]
    secrets_file = data_dir / SECRETS_FILE
    assert stat.S_IMODE(secrets_file.stat().st_mode) == 0o600
    assert stat.S_IMODE(data_dir.stat().st_mode) == 0o700
    pepper = secrets_file.read_text().split("TRIFINGER_TOKEN_PEPPER=")[1].split()[0]
    ServerSettings(token_pepper=pepper)  # not weak

    # the reproduction: a ticket signed with the old built-in pepper opens nothing
    status, text = stream_status(first.url, forged_ticket("development", fleet_claims()))
    assert status == 401, text
    # the same forgery with the folder's pepper would (so the forgery itself is right)
    status, text = stream_status(first.url, forged_ticket(pepper, fleet_claims()))
    assert status == 200 and "event: snapshot" in text, text
    assert '"scope": "fleet"' in text or '"scope":"fleet"' in text, text[:300]
    first.stop()
    stat_before = secrets_file.stat()

    # the next `up` of the folder reuses the file, so earlier tokens stay valid
    second = start_up(data_dir, robots=1)
    after = secrets_file.stat()
    assert (after.st_ino, after.st_mtime_ns) == (stat_before.st_ino, stat_before.st_mtime_ns)
    assert stat.S_IMODE(after.st_mode) == 0o600
    me = httpx.get(
        f"{second.url}/api/v1/dashboard/me",
        headers={"Authorization": f"Bearer {admin_token}"},
        timeout=30,
    )
    assert me.status_code == 200 and me.json()["role"] == "admin", me.text
    status, _ = stream_status(second.url, forged_ticket("development", fleet_claims()))
    assert status == 401
    assert "TRIFINGER_TOKEN_PEPPER of this shell ignored" in second.stderr.read_text()

    # the API has the pepper; the worker (which runs researchers' code) does not
    def environments() -> dict[str, dict[str, str]] | None:
        found = {}
        for pid in _children(second.process.pid):
            try:
                argv = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
                raw = Path(f"/proc/{pid}/environ").read_bytes()
            except OSError:
                continue
            role = (
                "worker"
                if any(a.endswith(b"trifinger-worker") for a in argv[:2])
                else (argv[2].decode() if len(argv) > 2 else "?")
            )
            found[role] = dict(
                item.decode(errors="replace").partition("=")[::2]
                for item in raw.split(b"\0")
                if item
            )
        return found if {"worker", "serve", "dispatcher"} <= set(found) else None

    found: dict[str, dict[str, str]] = wait_for(environments, 30, "up's children")
    assert found["serve"]["TRIFINGER_TOKEN_PEPPER"] == pepper
    assert found["dispatcher"]["TRIFINGER_TOKEN_PEPPER"] == pepper
    assert "TRIFINGER_TOKEN_PEPPER" not in found["worker"], sorted(found["worker"])


def test_up_refuses_a_secrets_file_others_may_read(tmp_path: Path) -> None:
    data_dir = tmp_path / "data"
    data_dir.mkdir()
    load_or_create(data_dir)
    (data_dir / SECRETS_FILE).chmod(0o640)
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRIFINGER_")}
    done = subprocess.run(
        [CLI, "up", "--robots", "0", "--port", str(free_port()), "--data-dir", str(data_dir)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert done.returncode == 2, done.stderr
    assert "chmod 600" in done.stderr and not (data_dir / "cluster.db").exists()
