"""The dashboard's data-collections page in a real browser (Debian's chromium driven by
Playwright, against uvicorn on a free port), ``browser_harness``.

A researcher's Push collection runs to its target on three fake robots through the
internal API, as their workers report: counted jobs that upload a real ``episodes.hdf5``
(written by ``EpisodeLogWriter``), a job ended by host errors and a job whose robot then
failed its self-test. Its dataset is built from the page and downloaded; a second
collection, still running, is cancelled from the page. What the page shows is compared
with the API's answers.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, cast

import numpy as np
from browser_harness import (  # noqa: F401 (the fixtures browser, live)
    API,
    TIMEOUT_MS,
    Live,
    browser,
    check_not_blank,
    keep_screenshot,
    live,
)
from fastapi.testclient import TestClient
from playwright.sync_api import Browser, Dialog, Page, expect
from server_fixtures import REPOSITORY, Worker
from sqlalchemy import select

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE, EpisodeLogWriter
from trifinger_cluster.datasets.records import EpisodeEnd, EpisodeRecord, Goal
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.server.dispatcher import Dispatcher
from trifinger_cluster.server.models import Robot

ROBOTS = ("sim-1", "sim-2", "sim-3")
OBS_SIZE = 97  # Push's flat observation
COMMIT = "c0ffee" + "0" * 34
EPISODES_PER_JOB = 2
#: what each robot's first jobs do (the push collection's); then they count
PLANS = {"sim-2": ["host_error"], "sim-3": ["self_test_failed"]}
BUILD_TIMEOUT_MS = 60_000


# -- as the page formats (collections.js) -----------------------------------------------


def _count(n: int) -> str:
    return f"{n:,}"


def _hours(value: float) -> str:
    # JavaScript's toPrecision(2) and Python's .2g agree from 1e-4 on
    return f"{value:.2g}" if 0 < value < 0.01 else f"{value:.2f}"


def _duration(seconds: float | None) -> str:
    if seconds is None:
        return "—"
    total = math.floor(seconds + 0.5)  # Math.round
    if total < 60:
        return f"{total} s"
    if total < 3600:
        return f"{total // 60} min {total % 60} s"
    if total < 48 * 3600:
        return f"{total // 3600} h {total % 3600 // 60} min"
    return f"{total // 86400} d {total % 86400 // 3600} h"


# -- the robots' side -------------------------------------------------------------------


def _worker(server: Live, name: str) -> Worker:
    token = server.robot(name)
    with server.db.read() as session:
        robot_id = session.scalar(select(Robot.id).where(Robot.name == name))
    assert robot_id is not None
    # the internal API over HTTP: httpx's Client is what TestClient is made of
    worker = Worker(cast(TestClient, server.http), robot_id, name, token)
    worker.heartbeat()
    return worker


def _episode(index: int, rng: np.random.Generator) -> EpisodeRecord:
    n = PUSH.episode_length
    t_obs = np.arange(n, dtype=np.int64) * 20
    return EpisodeRecord(
        episode_index=index,
        robot_id=1,
        goal=Goal(position=rng.uniform(-0.1, 0.1, 3), orientation=np.array([0, 0, 0, 1.0])),
        observations=rng.uniform(-0.05, 0.05, size=(n, OBS_SIZE)).astype(np.float32),
        actions=rng.uniform(-0.397, 0.397, size=(n, 9)),
        rewards=rng.uniform(0, 1, size=n),
        achieved=rng.uniform(size=n) > 0.7,
        t_obs=t_obs,
        t_action=t_obs + 10,
        policy_latency_s=np.full(n, 0.002),
        late_ticks=np.zeros(n, np.int32),
        end=EpisodeEnd.COMPLETED,
        message="",
        duration_s=1.0,
    )


def _episode_log(folder: Path, job_id: int, n_episodes: int) -> bytes:
    """A job's ``episodes.hdf5`` as the worker writes it: synthetic, completed episodes."""
    path = folder / f"episodes-{job_id}.hdf5"
    rng = np.random.default_rng(job_id)
    with EpisodeLogWriter(path, PUSH, robot_id=1, obs_size=OBS_SIZE) as writer:
        for index in range(n_episodes):
            writer.write_episode(_episode(index, rng))
    return path.read_bytes()


def _results(n_completed: int) -> dict[str, Any]:
    return {"n_episodes": n_completed, "n_completed": n_completed}


def _ok(response: Any) -> None:
    assert response.status_code in (200, 204), response.text


def _run(worker: Worker, job_id: int, attempt: int, plan: str, folder: Path) -> None:
    """One attempt of a collection job, as the robot's worker reports it."""
    _ok(worker.claim(job_id))
    _ok(worker.report(job_id, JobStatus.RUNNING, commit=COMMIT))
    if plan == "host_error":
        # one episode recorded before the host failed: left out, collected again
        _ok(
            worker.report(
                job_id, JobStatus.HOST_ERROR, message="the robot's driver died", results=_results(1)
            )
        )
        return
    log = _episode_log(folder, job_id, EPISODES_PER_JOB)
    _ok(worker.upload(job_id, EPISODE_LOG_FILE, log, attempt=attempt))
    _ok(worker.report(job_id, JobStatus.SELF_TEST))
    _ok(worker.self_test(plan != "self_test_failed", summary="post-job self-test", job_id=job_id))
    _ok(worker.report(job_id, JobStatus.SUCCEEDED, results=_results(EPISODES_PER_JOB)))


def _collection(server: Live, token: str, name: str) -> dict[str, Any]:
    response = server.get(f"{API}/collections/{name}", token)
    assert response.status_code == 200, response.text
    answer: dict[str, Any] = response.json()
    return answer


def _create(server: Live, token: str, **body: Any) -> None:
    request = {"repository": REPOSITORY, "ref": "main", "clock": "fast", **body}
    created = server.post(f"{API}/collections", token, json=request)
    assert created.status_code == 202, created.text


def _record_push_collection(
    server: Live, token: str, workers: dict[str, Worker], folder: Path
) -> None:
    _create(
        server,
        token,
        name="push-expert",
        task="push",
        target_episodes=6,
        robots=list(ROBOTS),
        episodes_per_job=EPISODES_PER_JOB,
        action_noise={"std_nm": 0.2, "period_steps": 8},
    )
    dispatcher = Dispatcher(server.db, server.settings, server.sent.append)
    plans = {robot: list(plan) for robot, plan in PLANS.items()}
    for _ in range(10):
        for assignment in dispatcher.run_once():
            job = server.get(f"{API}/jobs/{assignment.job_id}", token).json()
            planned = plans.get(assignment.robot_name)
            plan = planned.pop(0) if planned else "counted"
            _run(workers[assignment.robot_name], assignment.job_id, job["attempt"], plan, folder)
        if _collection(server, token, "push-expert")["state"] == "finished":
            break
    assert all(not plan for plan in plans.values()), plans
    dispatcher.run_once()  # nothing more to do
    collection = _collection(server, token, "push-expert")
    assert collection["state"] == "finished", collection
    uses = [(j["robot"], j["use"]) for j in collection["jobs"]]
    # the host error and the failed self-test are recorded again, by the robots in service
    assert ("sim-2", "host_error") in uses and ("sim-3", "self_test_failed") in uses
    assert sorted(use for _, use in uses) == [
        "counted",
        "counted",
        "counted",
        "host_error",
        "self_test_failed",
    ]
    progress = collection["progress"]
    assert (progress["episodes"], progress["episodes_host_error"]) == (6, 1)
    assert progress["episodes_self_test_failed"] == EPISODES_PER_JOB


def _start_lift_collection(server: Live, token: str, worker: Worker, folder: Path) -> None:
    """A collection that keeps running: one job counted, the next one running."""
    _create(
        server,
        token,
        name="lift-drill",
        task="lift",
        target_episodes=4,
        robots=[worker.name],
        episodes_per_job=EPISODES_PER_JOB,
    )
    dispatcher = Dispatcher(server.db, server.settings, server.sent.append)
    (first,) = dispatcher.run_once()
    _ok(worker.claim(first.job_id))
    _ok(worker.report(first.job_id, JobStatus.RUNNING, commit=COMMIT))
    _ok(worker.report(first.job_id, JobStatus.SELF_TEST))
    _ok(worker.self_test(True, summary="post-job self-test", job_id=first.job_id))
    _ok(worker.report(first.job_id, JobStatus.SUCCEEDED, results=_results(EPISODES_PER_JOB)))
    (second,) = dispatcher.run_once()
    _ok(worker.claim(second.job_id))
    _ok(worker.report(second.job_id, JobStatus.RUNNING, commit=COMMIT))
    _ok(worker.progress(second.job_id, 1, 300, 1500))
    collection = _collection(server, token, "lift-drill")
    assert collection["state"] == "running" and collection["progress"]["eta_s"] is not None


def _fail_collection(server: Live, token: str, worker: Worker) -> None:
    """A policy that fails at once, job after job: the collection stops as failed."""
    _create(
        server, token, name="broken-policy", task="push", target_episodes=8, robots=[worker.name]
    )
    dispatcher = Dispatcher(server.db, server.settings, server.sent.append)
    for _ in range(3):  # data_collection.MAX_EMPTY_FAILURES_IN_A_ROW
        (assignment,) = dispatcher.run_once()
        _ok(worker.claim(assignment.job_id))
        _ok(worker.report(assignment.job_id, JobStatus.RUNNING, commit=COMMIT))
        failed = {"message": "ImportError: no module named policy", "results": _results(0)}
        _ok(worker.report(assignment.job_id, JobStatus.FAILED, **failed))
    assert dispatcher.run_once() == []
    collection = _collection(server, token, "broken-policy")
    assert collection["state"] == "failed" and collection["reason"], collection


# -- the page ---------------------------------------------------------------------------


def _check_number(page: Page, selector: str, value: float | int | None, text: str) -> None:
    cell = page.locator(selector)
    expect(cell).to_have_text(text)
    shown = cell.get_attribute("data-value")
    if value is None:
        assert shown == ""
    else:
        assert float(shown or "nan") == value, (selector, shown, value)


def _check_list(page: Page, listed: list[dict[str, Any]]) -> None:
    rows = page.locator("#collections tbody tr")
    expect(rows).to_have_count(len(listed))
    for c in listed:
        tr = f'#collections tbody tr[data-name="{c["name"]}"]'
        p = c["progress"]
        expect(page.locator(f'{tr} td[data-column="owner"]')).to_have_text(c["owner"])
        expect(page.locator(f'{tr} td[data-column="task"]')).to_have_text(c["task"])
        expect(page.locator(f'{tr} td[data-column="state"]')).to_have_text(c["state"])
        bar = page.locator(f'{tr} td[data-column="progress"] progress')
        expect(bar).to_have_attribute("max", str(p["target_episodes"]))
        expect(bar).to_have_attribute("value", str(min(p["episodes"], p["target_episodes"])))
        expect(page.locator(f'{tr} td[data-column="progress"]')).to_contain_text(
            f"{_count(p['episodes'])}/{_count(p['target_episodes'])} episodes"
        )
        _check_number(
            page, f'{tr} td[data-column="transitions"]', p["transitions"], _count(p["transitions"])
        )
        _check_number(page, f'{tr} td[data-column="hours"]', p["hours"], _hours(p["hours"]))
        _check_number(
            page,
            f'{tr} td[data-column="pending"]',
            p["episodes_pending"],
            _count(p["episodes_pending"]),
        )
        if p["eta_s"] is None:
            _check_number(page, f'{tr} td[data-column="eta"]', None, "—")


def _check_detail(page: Page, c: dict[str, Any]) -> None:
    expect(page.locator("#detail-title")).to_have_attribute("data-state", c["state"])
    settings = {
        "owner": c["owner"],
        "task": c["task"],
        "policy": f"{c['repository']}@{c['ref']}",
        "robots": ", ".join(c["robots"]),
        "episodes_per_job": str(c["episodes_per_job"]),
        "episode_length": "the task's"
        if c["episode_length"] is None
        else f"{c['episode_length']} steps",
        "clock": c["clock"],
        "record_images": "recorded" if c["record_images"] else "not recorded",
    }
    for key, text in settings.items():
        expect(page.locator(f'#settings dd[data-field="{key}"]')).to_have_text(text)
    noise = c["action_noise"]
    noise_text = "none" if noise is None else f"{noise['std_nm']:g}:{noise['period_steps']}"
    expect(page.locator('#settings dd[data-field="action_noise"]')).to_contain_text(noise_text)
    p = c["progress"]
    for key in (
        "episodes",
        "target_episodes",
        "transitions",
        "episodes_pending",
        "episodes_host_error",
        "episodes_self_test_failed",
        "jobs_counted",
        "jobs_pending",
    ):
        _check_number(page, f'#progress-facts dd[data-field="{key}"]', p[key], _count(p[key]))
    _check_number(page, '#progress-facts dd[data-field="hours"]', p["hours"], _hours(p["hours"]))
    if p["eta_s"] is None:
        _check_number(page, '#progress-facts dd[data-field="eta_s"]', None, "—")
    else:  # it moves with the clock: the page's value is a moment ago's
        shown = float(
            page.locator('#progress-facts dd[data-field="eta_s"]').get_attribute("data-value")
            or "nan"
        )
        assert abs(shown - p["eta_s"]) < 30, (shown, p["eta_s"])
        expect(page.locator('#progress-facts dd[data-field="eta_s"]')).to_have_text(
            _duration(shown)
        )
    rows = page.locator("#jobs tbody tr")
    expect(rows).to_have_count(len(c["jobs"]))
    for job in c["jobs"]:
        tr = f'#jobs tbody tr[data-job-id="{job["job_id"]}"]'
        expect(page.locator(tr)).to_have_attribute("data-use", job["use"])
        expect(page.locator(f'{tr} td[data-column="job"] a')).to_have_attribute(
            "href", f"/dashboard/jobs/{job['job_id']}"
        )
        expect(page.locator(f'{tr} td[data-column="robot"]')).to_have_text(job["robot"])
        expect(page.locator(f'{tr} td[data-column="state"]')).to_have_text(job["state"])
        _check_number(
            page,
            f'{tr} td[data-column="completed"]',
            job["n_completed"],
            _count(job["n_completed"]),
        )
        passed = job["self_test_passed"]
        expect(page.locator(f'{tr} td[data-column="self-test"]')).to_have_text(
            "not yet" if passed is None else "passed" if passed else "failed"
        )
    if c["state"] == "running":
        expect(page.locator("#cancel")).to_be_visible()
    else:
        expect(page.locator("#cancel")).to_be_hidden()


def _check_dataset(page: Page, server: Live, token: str, dataset: dict[str, Any]) -> None:
    name = dataset["collection"]
    _check_number(
        page,
        '#dataset-facts dd[data-field="episodes"]',
        dataset["episodes"],
        _count(dataset["episodes"]),
    )
    _check_number(
        page,
        '#dataset-facts dd[data-field="transitions"]',
        dataset["transitions"],
        _count(dataset["transitions"]),
    )
    expect(page.locator("#files tbody tr")).to_have_count(len(dataset["files"]))
    for f in dataset["files"]:
        tr = f'#files tbody tr[data-file="{f["name"]}"]'
        expect(page.locator(f'{tr} td[data-column="sha256"]')).to_have_text(f["sha256"])
        assert page.locator(f'{tr} td[data-column="size"]').get_attribute("data-value") == str(
            f["size"]
        )
    # the card: every number of stats.json's row and per-robot table
    response = server.get(f"{API}/collections/{name}/dataset/files/card/stats.json", token)
    assert response.status_code == 200, response.text
    stats = response.json()
    assert stats["n_episodes"] == dataset["episodes"]
    for key in (
        "duration_h",
        "n_episodes",
        "n_transitions",
        "success_rate",
        "mean_return",
        "transient_success_rate",
        "n_episodes_self_test_failed",
        "n_images",
    ):
        cell = page.locator(f'#card-stats tr[data-stat="{key}"] td.num')
        assert float(cell.get_attribute("data-value") or "nan") == stats[key], key
    for robot, values in stats["success_rate_per_robot"].items():
        tr = f'#card-per-robot tr[data-robot="{robot}"]'
        assert page.locator(f'{tr} td[data-column="episodes"]').get_attribute("data-value") == str(
            values["n_episodes"]
        )
        success = page.locator(f'{tr} td[data-column="success"]')
        assert float(success.get_attribute("data-value") or "nan") == values["success_rate"]
    expect(page.locator("#card-per-robot tbody tr")).to_have_count(
        len(stats["success_rate_per_robot"])
    )
    expect(page.locator("#card-checks")).to_contain_text("every episode has the task's 750 steps")
    # the figures: fetched with the token, shown through blob URLs, decoded
    figures = [
        f["name"]
        for f in dataset["files"]
        if f["name"].startswith("card/") and f["name"].endswith(".png")
    ]
    assert len(figures) >= 2, figures
    for figure in figures:
        image = page.locator(f'img.card-figure[data-file="{figure}"]')
        expect(image).to_be_visible()
        assert (image.get_attribute("src") or "").startswith("blob:")
        image.evaluate("(img) => img.decode()")
        assert image.evaluate("(img) => img.naturalWidth") > 0, figure


def test_the_page_is_served_under_the_dashboard_policy(live: Live) -> None:  # noqa: F811
    """Its CSP allows no inline script or style: the page builds its DOM from text."""
    page = live.http.get("/dashboard/collections")
    assert page.status_code == 200
    assert page.headers["content-type"].startswith("text/html")
    policy = page.headers["content-security-policy"]
    assert "script-src 'self'" in policy and "style-src 'self'" in policy
    assert "unsafe-inline" not in policy
    assert "/dashboard/static/collections.js" in page.text
    assert "<script>" not in page.text and "style=" not in page.text and "onclick" not in page.text
    for module in ("collections.js", "collection_dataset.js", "collections_format.js"):
        script = live.http.get(f"/dashboard/static/{module}")
        assert script.status_code == 200, module
        assert script.headers["content-type"].startswith("text/javascript")
        for unsafe in ("innerHTML", "insertAdjacentHTML", "eval(", "document.write", ".style."):
            assert unsafe not in script.text, (module, unsafe)
    # every page links to it
    for path in ("/dashboard", "/dashboard/leaderboard", "/dashboard/jobs/1"):
        assert 'href="/dashboard/collections"' in live.http.get(path).text, path


def test_collections_page_for_a_researcher(live: Live, browser: Browser, tmp_path: Path) -> None:  # noqa: F811
    alice, bob = live.user("alice"), live.user("bob")
    workers = {name: _worker(live, name) for name in ROBOTS}
    _record_push_collection(live, alice, workers, tmp_path)
    _start_lift_collection(live, alice, workers["sim-1"], tmp_path)
    _fail_collection(live, alice, workers["sim-2"])
    # bob's own collection: alice never sees it
    _create(live, bob, name="bob-push", task="push", target_episodes=2, robots=["sim-2"])

    page = browser.new_page(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    page.set_default_timeout(TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.on("console", lambda msg: errors.append(msg.text) if msg.type == "error" else None)
    page.goto(f"{live.base}/dashboard/collections")
    page.fill("#token-input", alice)
    page.click("#login-button")
    expect(page.locator("#who")).to_contain_text("alice (researcher)")

    listed = live.get(f"{API}/collections", alice).json()
    assert [c["name"] for c in listed] == ["broken-policy", "lift-drill", "push-expert"]
    expect(page.locator("#collections-count")).to_have_text("(3)")
    _check_list(page, listed)
    expect(page.locator("#live")).to_have_text("refreshing")  # lift-drill runs

    # one collection: chosen from the list, and named in the URL
    page.click('#collections tr[data-name="push-expert"] a.collection-link')
    assert "name=push-expert" in page.url
    push = _collection(live, alice, "push-expert")
    _check_detail(page, push)
    expect(page.locator("#reason")).to_be_hidden()

    # its dataset: none yet; built from the page (the flagged job's episodes dropped)
    expect(page.locator("#dataset-state")).to_have_attribute("data-state", "none")
    expect(page.locator("#include-failed")).not_to_be_checked()
    page.click("#build")
    expect(page.locator("#dataset-state")).to_have_attribute(
        "data-state", "ready", timeout=BUILD_TIMEOUT_MS
    )
    dataset = live.get(f"{API}/collections/push-expert/dataset", alice).json()
    assert dataset["state"] == "ready", dataset
    assert not dataset["include_failed_self_test"]
    assert dataset["episodes"] == push["progress"]["episodes"] == 6
    assert dataset["transitions"] == push["progress"]["transitions"]
    _check_dataset(page, live, alice, dataset)

    # the download: the API's archive, byte for byte
    with page.expect_download() as download:
        page.click("#download")
    archive = live.get(f"{API}/collections/push-expert/dataset/archive", alice)
    assert archive.status_code == 200
    assert download.value.suggested_filename == "push-expert.tar"
    assert Path(download.value.path()).read_bytes() == archive.content
    assert int(archive.headers["x-dataset-bytes"]) == sum(f["size"] for f in dataset["files"])

    # built again with the flagged job's episodes: the card follows the new build
    page.check("#include-failed")
    page.click("#build")
    expect(page.locator('#dataset-facts dd[data-field="include_failed_self_test"]')).to_have_text(
        "included (flagged)"
    )
    flagged = page.locator('#card-stats tr[data-stat="n_episodes_self_test_failed"] td.num')
    expect(flagged).to_have_attribute("data-value", str(EPISODES_PER_JOB), timeout=BUILD_TIMEOUT_MS)
    expect(page.locator("#dataset-state")).to_have_attribute("data-state", "ready")
    rebuilt = live.get(f"{API}/collections/push-expert/dataset", alice).json()
    assert rebuilt["include_failed_self_test"] and rebuilt["episodes"] == 6 + EPISODES_PER_JOB
    _check_dataset(page, live, alice, rebuilt)

    shot = tmp_path / "dashboard-collections.png"
    page.screenshot(path=str(shot), full_page=True)
    check_not_blank(shot)
    keep_screenshot(shot)

    # the failed one says why it stopped
    page.click('#collections tr[data-name="broken-policy"] a.collection-link')
    broken = _collection(live, alice, "broken-policy")
    _check_detail(page, broken)
    expect(page.locator("#reason")).to_have_text(f"Stopped: {broken['reason']}")
    assert [j["use"] for j in broken["jobs"]] == ["empty"] * 3

    # the running collection, opened by its URL: a confirm guards Cancel
    page.goto(f"{live.base}/dashboard/collections?name=lift-drill")
    expect(page.locator("#who")).to_contain_text("alice")
    lift = _collection(live, alice, "lift-drill")
    _check_detail(page, lift)
    _check_list(page, live.get(f"{API}/collections", alice).json())
    running = page.locator('#collections tr[data-name="lift-drill"] td[data-column="eta"]')
    shown = float(running.get_attribute("data-value") or "nan")
    expect(running).to_have_text(_duration(shown))
    assert abs(shown - lift["progress"]["eta_s"]) < 30
    expect(page.locator("#dataset-state")).to_have_attribute("data-state", "none")

    def dismiss(dialog: Dialog) -> None:
        assert "Cancel the collection lift-drill" in dialog.message
        dialog.dismiss()

    page.once("dialog", dismiss)
    page.click("#cancel")
    page.wait_for_timeout(300)
    assert _collection(live, alice, "lift-drill")["state"] == "running"
    page.once("dialog", lambda dialog: dialog.accept())
    page.click("#cancel")
    expect(page.locator("#detail-title")).to_have_attribute("data-state", "cancelled")
    expect(page.locator("#cancel")).to_be_hidden()
    cancelled = _collection(live, alice, "lift-drill")
    assert cancelled["state"] == "cancelled" and cancelled["cancelled_at"] is not None
    _check_detail(page, cancelled)
    expect(page.locator('#collections tr[data-name="lift-drill"]')).to_have_attribute(
        "data-state", "cancelled"
    )
    expect(page.locator("#live")).to_have_text("idle")  # nothing moves any more
    assert not errors, errors
