"""The dashboard in a real browser (``browser_harness``: Debian's chromium driven by
Playwright, against the real API server): the fleet view, drain with live updates, the
job page, and what needs an operator.
"""

from __future__ import annotations

import io
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import server_fixtures as sf
from browser_harness import (  # noqa: F401 (the fixtures browser, live)
    API,
    TIMEOUT_MS,
    Live,
    browser,
    check_not_blank,
    keep_screenshot,
    live,
)
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from playwright.sync_api import Browser, expect

from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.models import Role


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


def _robots(live: Live, token: str) -> dict[str, dict[str, Any]]:  # noqa: F811
    response = live.get(f"{API}/robots", token)
    assert response.status_code == 200, response.text
    return {r["name"]: r for r in response.json()["data"]}


def test_fleet_view_drain_live_updates_and_job_page(
    live: Live,  # noqa: F811
    browser: Browser,  # noqa: F811
    tmp_path: Path,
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
    keep_screenshot(shot)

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
    keep_screenshot(job_shot)

    # the drained robot finished its job and stays drained
    assert _robots(live, operator)[busy]["state"] == "draining"
    assert not console_errors, console_errors


def test_actions_need_an_operator_and_say_so(live: Live, browser: Browser) -> None:  # noqa: F811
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


def test_job_page_without_a_token_asks_for_one(live: Live, browser: Browser) -> None:  # noqa: F811
    page = browser.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(f"{live.base}/dashboard/jobs/1")
    expect(page.locator("#login-form")).to_be_visible()
    page.fill("#token-input", live.user("alice"))
    page.click("#login-button")
    expect(page.locator("#message")).to_contain_text("404")
