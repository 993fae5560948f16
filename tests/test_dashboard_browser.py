"""The dashboard in a real browser: Debian's ``chromium`` (headless) driven by Playwright,
against the real API server (uvicorn on a free port, a migrated SQLite database).

Robot activity is faked the way workers report it: the internal API with each robot's
own token (heartbeats, self-tests, a claimed job with progress, artifacts).

The browser must be the system's: ``scripts/install-system-deps.sh`` installs Debian's
``chromium``; ``pip install -e .[test]`` installs Playwright. ``playwright install``
(which downloads browsers) is never needed. Screenshots go to the test's ``tmp_path``,
and also to ``$TRIFINGER_SCREENSHOT_DIR`` if that is set (to look at them).
"""

from __future__ import annotations

import io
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
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.image import imread
from served_app import serve_in_thread

from trifinger_cluster.server import auth
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.dispatch import Assignment
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.migrate import upgrade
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
    from playwright.sync_api import Browser, expect, sync_playwright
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
    upgrade(url)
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


def _reward_png() -> bytes:
    fig = Figure(figsize=(6, 3), dpi=80)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    t = np.linspace(0, 10, 200)
    ax.plot(t, -np.exp(-t / 3), label="episode 1 (success)")
    ax.plot(t, -np.exp(-t / 6) - 0.2, label="episode 2")
    ax.set_xlabel("time in episode [s]")
    ax.set_ylabel("reward")
    ax.legend()
    out = io.BytesIO()
    fig.savefig(out, format="png")
    return out.getvalue()


def _results() -> dict[str, Any]:
    episodes = [
        {
            "episode_index": i,
            "success": int(i == 0),
            "transient_success": 1,
            "mean_momentary_success": 0.6 - 0.3 * i,
            "return": -40.0 - 10 * i,
            "n_steps": 300,
            "late_steps": 0,
            "end": "completed",
            "message": "",
        }
        for i in range(2)
    ]
    aggregate = {
        "n_episodes": 2,
        "n_completed": 2,
        "late_steps": 0,
        "success": {"mean": 0.5, "std": 0.5},
        "return": {"mean": -45.0, "std": 5.0},
    }
    return {"task": "push", "robot_id": 1, "episodes": episodes, "aggregate": aggregate}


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


def _keep(shot: Path) -> None:
    target = os.environ.get("TRIFINGER_SCREENSHOT_DIR")
    if target:
        Path(target).mkdir(parents=True, exist_ok=True)
        shutil.copy(shot, Path(target) / shot.name)


def _robots(live: Live, token: str) -> dict[str, dict[str, Any]]:
    response = live.get(f"{API}/robots", token)
    assert response.status_code == 200, response.text
    return {r["name"]: r for r in response.json()["data"]}


def test_fleet_view_drain_live_updates_and_job_page(
    live: Live, browser: Browser, tmp_path: Path
) -> None:
    operator = live.user("olga", Role.OPERATOR)
    alice = live.user("alice")
    robots = {name: live.robot(name) for name in ("sim-1", "sim-2", "sim-3")}
    for token in robots.values():
        live.internal(token, "/robots/heartbeat")
    # some history: sim-2's joint error creeping up over the days
    for error in (0.02, 0.025, 0.03, 0.045, 0.06, 0.08):
        live.self_test(robots["sim-2"], error)
    for error in (0.01, 0.012, 0.011):
        live.self_test(robots["sim-1"], error)
    # alice's job, dispatched, claimed and running with progress
    submitted = live.post(
        f"{API}/jobs",
        alice,
        json={"repository": sf.REPOSITORY, "ref": "main", "task": "push", "n_episodes": 2},
    )
    assert submitted.status_code == 202, submitted.text
    job_id = submitted.json()["id"]
    Dispatcher(live.db, live.settings, live.sent.append).run_once()
    (assignment,) = live.sent
    busy, busy_token = assignment.robot_name, robots[assignment.robot_name]
    live.internal(busy_token, f"/jobs/{job_id}/claim")
    live.internal(busy_token, f"/jobs/{job_id}/state", json={"state": "running"})
    live.internal(
        busy_token,
        f"/jobs/{job_id}/progress",
        json={"episode": 2, "step": 120, "episode_length": 300},
    )

    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.set_default_timeout(TIMEOUT_MS)
    console_errors: list[str] = []
    page.on("pageerror", lambda error: console_errors.append(str(error)))
    page.goto(f"{live.base}/dashboard")

    # a wrong token: a clear message, still logged out
    page.fill("#token-input", "tfc_not-a-token")
    page.click("#login-button")
    expect(page.locator("#login-message")).to_contain_text("401")
    assert page.evaluate("sessionStorage.length") == 0

    # a researcher: no actions, a note saying why
    page.fill("#token-input", alice)
    page.click("#login-button")
    expect(page.locator("#who")).to_contain_text("alice")
    expect(page.locator("#scope-note")).to_contain_text("operator token")
    expect(page.locator('tr[data-robot="sim-1"]')).to_be_visible()
    expect(page.locator("button.action-drain").first).to_be_hidden()
    page.click("#logout-button")

    # the operator
    page.fill("#token-input", operator)
    page.click("#login-button")
    expect(page.locator("#who")).to_contain_text("olga (operator)")
    assert page.evaluate("sessionStorage.length") == 1
    expect(page.locator("#live")).to_have_text("live")
    row = page.locator(f'tr[data-robot="{busy}"]')
    expect(row).to_have_attribute("data-state", "busy")
    expect(row.locator(".col-job")).to_contain_text(f"#{job_id}")
    expect(row.locator(".col-job")).to_contain_text("episode 2/2")
    expect(page.locator('tr[data-robot="sim-2"] svg.sparkline')).to_have_attribute(
        "data-points", "6"
    )
    expect(page.locator("#running tbody")).to_contain_text("alice")
    expect(page.locator("#queue tbody")).to_contain_text("alice")

    # act on a robot: drain the busy one; it finishes its job and takes no new one
    page.fill("#action-reason", "gripper inspection")
    row.locator('button[data-action="drain"]').click()
    expect(page.locator("#action-message")).to_contain_text(f"drain {busy}: done")
    expect(row).to_have_attribute("data-state", "draining")
    expect(row.locator(".col-state")).to_contain_text("gripper inspection")
    assert _robots(live, operator)[busy]["state"] == "draining"

    # live: a new self-test reported by the worker appears without a reload
    page.evaluate("window.__no_reload = true")
    sim3 = page.locator('tr[data-robot="sim-3"]')
    expect(sim3.locator(".col-selftest")).to_contain_text("none yet")
    live.self_test(robots["sim-3"], 0.5)  # fails: deactivated, and an alert
    expect(sim3.locator("svg.sparkline")).to_have_attribute("data-points", "1")
    expect(sim3).to_have_attribute("data-state", "deactivated")
    expect(sim3.locator(".col-selftest")).to_contain_text("failed")
    alert = page.locator("li.alert", has_text="sim-3")
    expect(alert).to_be_visible()
    assert page.evaluate("window.__no_reload") is True

    shot = tmp_path / "dashboard-fleet.png"
    page.screenshot(path=str(shot), full_page=True)
    check_not_blank(shot)
    _keep(shot)

    # acknowledge the alert
    alert.locator("button.ack").click()
    expect(page.locator("#action-message")).to_contain_text("acknowledged")
    expect(page.locator("li.alert", has_text="sim-3")).to_have_count(0)

    # the job page: state, progress, the reward plot (a blob URL), episodes, downloads
    live.internal(
        busy_token,
        f"/jobs/{job_id}/progress",
        json={"episode": 2, "step": 300, "episode_length": 300},
    )
    for name, content in (
        ("reward.png", _reward_png()),
        ("results.json", httpx.Response(200, json=_results()).content),
    ):
        response = live.http.put(
            f"{API}/internal/jobs/{job_id}/artifacts/{name}",
            params={"attempt": 1},
            content=content,
            headers={"Authorization": f"Bearer {busy_token}"},
        )
        assert response.status_code == 200, response.text
    page.goto(f"{live.base}/dashboard/jobs/{job_id}")  # the token is kept for the tab
    expect(page.locator("#job-title")).to_have_attribute("data-state", "running")
    image = page.locator("#reward-plot")
    expect(image).to_be_visible()
    assert image.get_attribute("src").startswith("blob:")
    page.wait_for_function("document.getElementById('reward-plot').naturalWidth > 0")
    expect(page.locator("#episodes tbody tr")).to_have_count(2)
    expect(page.locator("#aggregate")).to_contain_text("1 of 2 episodes succeeded")
    expect(page.locator("a.download")).to_have_count(2)
    # the job ends: the page follows it live
    live.internal(busy_token, f"/jobs/{job_id}/state", json={"state": "self_test"})
    live.internal(busy_token, f"/jobs/{job_id}/state", json={"state": "succeeded"})
    expect(page.locator("#job-title")).to_have_attribute("data-state", "succeeded")
    with page.expect_download() as download:
        page.locator('a.download[data-name="results.json"]').click()
    assert download.value.suggested_filename == "results.json"
    job_shot = tmp_path / "dashboard-job.png"
    page.screenshot(path=str(job_shot), full_page=True)
    check_not_blank(job_shot)
    _keep(job_shot)

    # the drained robot finished its job and stays drained
    assert _robots(live, operator)[busy]["state"] == "draining"
    assert not console_errors, console_errors


def test_actions_need_an_operator_and_say_so(live: Live, browser: Browser) -> None:
    """A 403 from an operator endpoint is shown as such (the researcher's page hides the
    buttons, so call an action the way a stale page would)."""
    alice = live.user("alice")
    robot = live.robot("sim-1")
    live.internal(robot, "/robots/heartbeat")
    page = browser.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(f"{live.base}/dashboard")
    page.fill("#token-input", alice)
    page.click("#login-button")
    expect(page.locator('tr[data-robot="sim-1"]')).to_be_visible()
    page.evaluate("document.body.classList.add('is-operator')")  # as if the role changed
    page.locator('tr[data-robot="sim-1"] button[data-action="drain"]').click()
    message = page.locator("#action-message")
    expect(message).to_contain_text("403 Forbidden")
    expect(message).to_contain_text("operator token")
    assert _robots(live, live.user("olga", Role.OPERATOR))["sim-1"]["state"] == "idle"


def test_job_page_without_a_token_asks_for_one(live: Live, browser: Browser) -> None:
    page = browser.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(f"{live.base}/dashboard/jobs/1")
    expect(page.locator("#login-form")).to_be_visible()
    page.fill("#token-input", live.user("alice"))
    page.click("#login-button")
    expect(page.locator("#message")).to_contain_text("404")
