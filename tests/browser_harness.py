"""The harness of the dashboard's browser tests: Debian's ``chromium`` (headless) driven
by Playwright, against the real API server (uvicorn on a free port, a migrated SQLite
database), and the checks their screenshots get.

Robot activity is faked the way workers report it: the internal API with each robot's
own token (heartbeats, self-tests, a claimed job with progress, artifacts).

The browser must be the system's: ``scripts/install-system-deps.sh`` installs Debian's
``chromium``; ``pip install -e .[test]`` installs Playwright. ``playwright install``
(which downloads browsers) is never needed. Screenshots go to the test's ``tmp_path``,
and also to ``$TRIFINGER_SCREENSHOT_DIR`` if that is set (to look at them).

A test module takes the fixtures by importing them: ``from browser_harness import
browser, live``.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import server_fixtures as sf
from matplotlib.image import imread
from migrated_db import migrate
from served_app import serve_in_thread

from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import Assignment
from trifinger_cluster.server.models import Robot, RobotState, Role

CHROMIUM = Path(os.environ.get("TRIFINGER_CHROMIUM", "/usr/bin/chromium"))
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]
INSTALL_HINT = (
    "the browser tests need Debian's chromium (bash scripts/install-system-deps.sh) and "
    "Playwright for Python (pip install -e '.[test]'); never `playwright install`"
)
TIMEOUT_MS = 15_000
API = "/api/v1"

try:
    from playwright.sync_api import Browser, sync_playwright
except ImportError as error:  # an error, not a skip: CI must run these
    raise ImportError(INSTALL_HINT) from error


@dataclass
class Live:
    """The running server, its database, and a way to act as users and robots."""

    base: str
    db: Database
    settings: Any
    http: httpx.Client
    sent: list[Assignment]

    def user(self, name: str, role: Role = Role.RESEARCHER) -> str:
        with self.db.write() as session:
            user = auth.create_user(session, name, role)
            return auth.issue_user_token(session, user, self.settings.token_pepper)

    def robot(self, name: str) -> str:
        with self.db.write() as session:
            robot = Robot(name=name, backend="sim", state=RobotState.OFFLINE)
            session.add(robot)
            session.flush()
            return auth.issue_robot_token(session, robot, self.settings.token_pepper)

    def post(self, path: str, token: str, **kwargs: Any) -> httpx.Response:
        return self.http.post(path, headers={"Authorization": f"Bearer {token}"}, **kwargs)

    def get(self, path: str, token: str, **kwargs: Any) -> httpx.Response:
        return self.http.get(path, headers={"Authorization": f"Bearer {token}"}, **kwargs)

    def internal(self, token: str, path: str, **kwargs: Any) -> httpx.Response:
        response = self.post(f"{API}/internal{path}", token, **kwargs)
        assert response.status_code in (200, 204), response.text
        return response

    def self_test(self, robot_token: str, joint_error: float, threshold: float = 0.2) -> None:
        checks = [
            {
                "name": f"reach_pose_{i}",
                "passed": joint_error + i * 0.002 <= threshold,
                "value": joint_error + i * 0.002,
                "threshold": threshold,
                "bound": "max",
                "detail": "",
            }
            for i in range(3)
        ]
        passed = all(c["passed"] for c in checks)
        self.internal(
            robot_token,
            "/robots/self-test",
            json={"passed": passed, "summary": f"max error {joint_error}", "checks": checks},
        )


@pytest.fixture
def live(tmp_path: Path) -> Iterator[Live]:
    url = f"sqlite:///{tmp_path / 'server.db'}"
    settings = sf.test_settings(url, tmp_path / "artifacts", max_request_bytes=1024 * 1024)
    migrate(url)
    db = Database(url)
    with (
        serve_in_thread(create_app(settings, db)) as base,
        httpx.Client(base_url=base, timeout=10) as http,
    ):
        yield Live(base, db, settings, http, [])
    db.dispose()


@pytest.fixture
def browser() -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.fail(f"{CHROMIUM} not found: {INSTALL_HINT}")
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(
            executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS
        )
        try:
            yield browser
        finally:
            browser.close()


def check_not_blank(path: Path) -> None:
    """A real picture: many pixels differ (variance), and not all of one colour."""
    pixels = imread(path)  # floats in 0..1, (height, width, channels)
    assert pixels.ndim == 3 and pixels.shape[0] > 200 and pixels.shape[1] > 200
    rgb = pixels[..., :3].reshape(-1, 3)
    assert float(rgb.var()) > 0.002, f"{path} looks blank (variance {rgb.var():.5f})"
    # one integer per colour: np.unique over rows (axis=0) takes seconds on a full page
    channels = (rgb * 255).astype(np.uint32)
    colours = np.unique(channels[:, 0] << 16 | channels[:, 1] << 8 | channels[:, 2])
    assert len(colours) > 20, f"{path} has only {len(colours)} colours"


def keep_screenshot(shot: Path) -> None:
    """A copy in ``$TRIFINGER_SCREENSHOT_DIR`` when set (to look at the pictures)."""
    target = os.environ.get("TRIFINGER_SCREENSHOT_DIR")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(target) / shot.name)
