"""The job page in a real browser (Debian's chromium driven by Playwright, against the
real API on uvicorn; ``browser_harness``), on real data.

One real short Push job of the bundled scripted policy runs in-process once for the
module (fast clock, two episodes, the post-job self-test), and its episode videos are
rendered from its log. The test then plays that job's robot through the internal API,
as its worker would: claim, states, progress with each episode's summary (checked live
while the page is open), every output file, the final state with the aggregate, then the
videos ("rendering", the MP4s, "ready"; they appear without a reload). What the page
shows is compared with results.json, report.json and the API's answers, a video is
played, and the screenshots are checked for content.
"""

from __future__ import annotations

import json
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from _collection_logs import write_job_log
from browser_harness import (  # noqa: F401 (the fixtures browser, live)
    API,
    TIMEOUT_MS,
    Live,
    browser,
    check_not_blank,
    keep_screenshot,
    live,
)
from playwright.sync_api import Browser, ConsoleMessage, Page, expect
from policies import run_scripted_push
from server_fixtures import REPOSITORY

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.dispatcher import Dispatcher

N_EPISODES = 2
STEPS = 150
FPS = 10
VIDEO_SIZE = (810, 318)
RENDER_TIMEOUT_S = 120
#: the page's fields (job_episodes.js data-field) and their digits on screen
NUMBER_FIELDS = {
    "mean_momentary_success": 3,
    "return": 3,
    "policy_latency_p50_ms": 2,
    "policy_latency_p99_ms": 2,
}
COUNT_FIELDS = ("n_steps", "late_steps")
FLAG_FIELDS = ("success", "transient_success")


@dataclass(frozen=True)
class RealJob:
    """A real job's output folder (what its worker uploads), and its videos: rendered by
    a renderer process (as on a robot, apart from the job) while the browser works."""

    out: Path
    video_dir: Path
    renderer: subprocess.Popen[bytes]

    def json(self, name: str) -> dict[str, Any]:
        document: dict[str, Any] = json.loads((self.out / name).read_text())
        return document

    @property
    def files(self) -> list[Path]:
        return sorted(p for p in self.out.iterdir() if p.is_file())

    def videos(self) -> list[Path]:
        _, errors = self.renderer.communicate(timeout=RENDER_TIMEOUT_S)
        assert self.renderer.returncode == 0, errors.decode(errors="replace")
        return sorted(self.video_dir.glob("episode-*.mp4"))


@pytest.fixture(scope="module")
def real_job(tmp_path_factory: pytest.TempPathFactory) -> Iterator[RealJob]:
    out = tmp_path_factory.mktemp("job") / "out"
    log = run_scripted_push(out, N_EPISODES, STEPS, post_job_checks=True)
    video_dir = tmp_path_factory.mktemp("videos")
    command = [sys.executable, "-m", "trifinger_cluster.worker.episode_video"]
    renderer = subprocess.Popen(
        [*command, str(log), str(video_dir), "--fps", str(FPS)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    try:
        yield RealJob(out, video_dir, renderer)
    finally:
        if renderer.poll() is None:
            renderer.kill()
        renderer.communicate()


class Robot:
    """The job's robot, through the internal API with its own token."""

    def __init__(self, server: Live, token: str, job_id: int) -> None:
        self.live, self.token, self.job_id = server, token, job_id

    def post(self, what: str, body: dict[str, Any] | None = None) -> None:
        self.live.internal(self.token, f"/jobs/{self.job_id}/{what}", json=body)

    def state(self, state: JobStatus, **body: Any) -> None:
        self.post("state", {"state": state.value, **body})

    def progress(self, episode: int, step: int, summary: dict[str, Any] | None = None) -> None:
        self.post(
            "progress",
            {"episode": episode, "step": step, "episode_length": STEPS, "summary": summary},
        )

    def upload(self, path: Path) -> None:
        response = self.live.http.put(
            f"{API}/internal/jobs/{self.job_id}/artifacts/{path.name}",
            params={"attempt": 1},
            content=path.read_bytes(),
            headers={"Authorization": f"Bearer {self.token}"},
        )
        assert response.status_code == 200, response.text

    def video(self, state: str, message: str = "") -> None:
        self.post("video", {"attempt": 1, "state": state, "message": message})


def _shot(page: Page, path: Path, **kwargs: Any) -> None:
    page.screenshot(path=str(path), full_page=True, **kwargs)
    check_not_blank(path)
    keep_screenshot(path)


def _check_episode_table(page: Page, episodes: list[dict[str, Any]]) -> None:
    rows = page.locator("#episodes tbody tr")
    expect(rows).to_have_count(len(episodes))
    for row_index, episode in enumerate(episodes):
        row = rows.nth(row_index)
        assert row.get_attribute("data-episode") == str(episode["episode_index"])

        def cell(field: str, row: Any = row) -> Any:
            return row.locator(f'td[data-field="{field}"]')

        for field, digits in NUMBER_FIELDS.items():
            value = episode[field]
            assert float(cell(field).get_attribute("data-value")) == value, field
            assert cell(field).inner_text() == f"{value:.{digits}f}", field
        for field in COUNT_FIELDS:
            assert cell(field).get_attribute("data-value") == str(episode[field]), field
            assert cell(field).inner_text() == str(episode[field]), field
        for field in FLAG_FIELDS:
            assert cell(field).get_attribute("data-value") == str(episode[field]), field
        assert cell("end").inner_text() == episode["end"]


def _check_histogram(page: Page, results: dict[str, Any]) -> None:
    histogram = results["aggregate"]["policy_latency_histogram"]
    chart = page.locator("svg#latency-histogram")
    expect(chart).to_be_visible()
    assert float(chart.get_attribute("data-budget-ms")) == histogram["budget_ms"] == 10.0
    line = chart.locator("line.budget-line")
    expect(line).to_have_count(1)
    assert float(line.get_attribute("data-budget-ms")) == histogram["budget_ms"]
    bars = chart.locator("rect.bar")
    expect(bars).to_have_count(len(histogram["counts"]) + 1)  # and the beyond-range one
    counts = [int(c) for c in bars.evaluate_all("bs => bs.map(b => b.dataset.count)")]
    steps = sum(e["n_steps"] for e in results["episodes"])
    assert counts[:-1] == histogram["counts"]
    assert counts[-1] == histogram["above_ms"]
    assert sum(counts) + histogram["unanswered"] == steps == N_EPISODES * STEPS
    assert int(chart.get_attribute("data-steps")) == steps
    # the bins from the budget on are late, those below are not
    late = bars.evaluate_all("bs => bs.map(b => b.classList.contains('late'))")
    edges = histogram["edges_ms"]
    assert late == [edges[i] >= histogram["budget_ms"] for i in range(len(counts) - 1)] + [True]
    for key in ("over_budget", "above_ms", "unanswered"):
        shown = page.locator(f'#latency-counts [data-key="{key}"]')
        assert shown.get_attribute("data-value") == str(histogram[key]), key
    late_steps = page.locator('#latency-counts [data-key="late_steps"]')
    assert late_steps.get_attribute("data-value") == str(results["aggregate"]["late_steps"])


def _check_curves(page: Page, results: dict[str, Any]) -> None:
    episodes = results["episodes"]
    reward = page.locator("svg#reward-chart")
    expect(reward).to_be_visible()
    assert reward.get_attribute("data-series") == str(N_EPISODES)
    for episode in episodes:
        series = reward.locator(f'g.series[data-key="episode-{episode["episode_index"]}"]')
        assert series.get_attribute("data-points") == str(len(episode["reward_bins"]))
        expect(series.locator("polyline")).to_have_count(1)
    success = page.locator("svg#success-chart-svg")
    assert success.get_attribute("data-series") == str(N_EPISODES + 1)  # and the mean
    mean = success.locator('g.series[data-key="mean"]')
    curve = results["aggregate"]["momentary_success_curve"]
    assert mean.get_attribute("data-points") == str(len(curve)) == str(-(-STEPS // 10))


def _check_timeline(page: Page, server: Live, token: str, job_id: int) -> None:
    timeline = server.get(f"{API}/jobs/{job_id}/timeline", token).json()
    states = [e for e in timeline["entries"] if e["kind"] == "state"]
    assert [e["state"] for e in states] == [
        "queued",
        "preparing",
        "running",
        "self_test",
        "succeeded",
    ]
    items = page.locator("#timeline li.tl-state")
    expect(items).to_have_count(len(states))
    for i, entry in enumerate(states):
        item = items.nth(i)
        assert item.get_attribute("data-state") == entry["state"]
        duration = item.locator(".tl-duration").inner_text()
        if entry["state"] == "succeeded":
            assert duration == "final"
        else:
            assert duration.endswith(" s") and "so far" not in duration, duration
    expect(page.locator("#timeline li.tl-current")).to_have_count(0)
    videos = page.locator("#timeline li.tl-video")
    expect(videos).to_have_count(2)
    assert [videos.nth(i).get_attribute("data-state") for i in range(2)] == ["rendering", "ready"]


def _check_downloads(page: Page, server: Live, token: str, job_id: int, names: set[str]) -> None:
    listed = server.get(f"{API}/jobs/{job_id}/artifacts", token).json()["data"]
    assert {a["name"] for a in listed} == names
    rows = page.locator("#downloads tbody tr")
    expect(rows).to_have_count(len(listed))
    for artifact in listed:
        row = page.locator(f'#downloads tr[data-artifact="{artifact["name"]}"]')
        assert row.locator("code.sha256").inner_text() == artifact["sha256"]
        assert row.locator("td[data-bytes]").get_attribute("data-bytes") == str(artifact["size"])


def _play_video(page: Page, tmp_path: Path) -> None:
    page.evaluate("document.getElementById('video-0').play()")
    page.wait_for_function(
        "() => { const v = document.getElementById('video-0');"
        " return v.currentTime > 0.3 && v.readyState >= 2; }"
    )
    size = page.evaluate(
        "(() => { const v = document.getElementById('video-0');"
        " return [v.videoWidth, v.videoHeight]; })()"
    )
    assert tuple(size) == VIDEO_SIZE
    page.evaluate("document.getElementById('video-0').pause()")
    shot = tmp_path / "job-page-video.png"
    page.locator("#video-0").screenshot(path=str(shot))
    check_not_blank(shot)
    keep_screenshot(shot)


def test_the_job_page_of_a_real_job_live_then_with_its_videos(
    live: Live,  # noqa: F811
    browser: Browser,  # noqa: F811
    real_job: RealJob,
    tmp_path: Path,
) -> None:
    results = real_job.json("results.json")
    report = real_job.json("report.json")
    episodes = results["episodes"]
    alice = live.user("alice")
    robot_token = live.robot("sim-1")
    live.internal(robot_token, "/robots/heartbeat")
    submitted = live.post(
        f"{API}/jobs",
        alice,
        json={
            "repository": REPOSITORY,
            "ref": "main",
            "task": "push",
            "n_episodes": N_EPISODES,
            "episode_length": STEPS,
            "clock": "fast",
        },
    )
    assert submitted.status_code == 202, submitted.text
    job_id = submitted.json()["id"]
    job = live.get(f"{API}/jobs/{job_id}", alice).json()
    assert job["video_state"] == "pending"  # two episodes: videos by default
    Dispatcher(live.db, live.settings, live.sent.append).run_once()
    robot = Robot(live, robot_token, job_id)
    robot.post("claim")
    robot.state(JobStatus.RUNNING)
    robot.progress(1, 40)

    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.set_default_timeout(TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))

    def on_console(entry: ConsoleMessage) -> None:
        if entry.type == "error":
            errors.append(entry.text)

    page.on("console", on_console)
    page.goto(f"{live.base}/dashboard/jobs/{job_id}")
    page.fill("#token-input", alice)
    page.click("#login-button")
    expect(page.locator("#job-title")).to_have_attribute("data-state", "running")
    expect(page.locator("#live")).to_have_text("live")
    current = page.locator("#timeline li.tl-current")
    expect(current).to_have_attribute("data-state", "running")
    growing = current.locator(".tl-duration")
    expect(growing).to_contain_text("so far")
    expect(growing).not_to_have_text(growing.inner_text())  # it grows every second
    expect(page.locator("#video-status")).to_contain_text("after the job's end")
    expect(page.locator("#episodes tbody td.empty")).to_have_count(1)
    page.evaluate("window.__no_reload = true")

    # live: the episodes appear as they end, the states as they change
    robot.progress(1, STEPS, episodes[0])
    expect(page.locator('#episodes tbody tr[data-episode="0"]')).to_be_visible()
    expect(page.locator("#aggregate")).to_contain_text("so far")
    expect(page.locator("svg#reward-chart")).to_have_attribute("data-series", "1")
    robot.progress(2, STEPS, episodes[1])
    expect(page.locator("#episodes tbody tr")).to_have_count(N_EPISODES)
    expect(page.locator(".progress-text")).to_contain_text(f"episode 2/2, step {STEPS}")
    robot.state(JobStatus.SELF_TEST)
    expect(current).to_have_attribute("data-state", "self_test")
    expect(page.locator("#self-test")).to_contain_text("the self-test is running")
    _shot(page, tmp_path / "job-page-running.png")

    # the job's end: its files, then the final state with the aggregate
    for path in real_job.files:
        robot.upload(path)
    robot.state(JobStatus.SUCCEEDED, results=results["aggregate"])
    expect(page.locator("#job-title")).to_have_attribute("data-state", "succeeded")
    expect(page.locator("#video-status")).to_have_attribute("data-video-state", "pending")
    expect(page.locator("#video-status")).to_contain_text("Rendering")
    robot.video("rendering")
    expect(page.locator("#video-status")).to_have_attribute("data-video-state", "rendering")
    expect(page.locator("#videos .video-placeholder")).to_have_count(N_EPISODES)
    expect(page.locator("#videos .video-placeholder").first).to_contain_text("rendering")
    assert page.locator("video").count() == 0
    _shot(page, tmp_path / "job-page-rendering.png")

    # the videos: uploaded, then "ready"; the page polls and shows them
    videos = real_job.videos()
    assert [p.name for p in videos] == [f"episode-{i:03d}.mp4" for i in range(N_EPISODES)]
    for path in videos:
        robot.upload(path)
    robot.video("ready")
    expect(page.locator("video.episode-video")).to_have_count(N_EPISODES, timeout=TIMEOUT_MS)
    expect(page.locator("#video-status")).to_have_attribute("data-video-state", "ready")
    assert page.evaluate("window.__no_reload") is True
    for i, path in enumerate(videos):
        video = page.locator(f"#video-{i}")
        assert video.get_attribute("data-name") == path.name
        assert video.get_attribute("src").startswith("blob:")
    _play_video(page, tmp_path)

    # what the page shows is the job's
    _check_episode_table(page, episodes)
    expect(page.locator("#aggregate")).to_contain_text(
        f"{sum(e['success'] for e in episodes)} of {N_EPISODES} episodes succeeded"
    )
    _check_curves(page, results)
    _check_histogram(page, results)
    self_test = report["self_test"]
    assert self_test is not None and self_test["passed"]
    summary = page.locator("#self-test-summary")
    assert summary.get_attribute("data-passed") == "true"
    expect(summary).to_contain_text(self_test["summary"])
    checks = page.locator("#self-test-checks tbody tr")
    expect(checks).to_have_count(len(self_test["checks"]))
    assert checks.evaluate_all("rs => rs.map(r => r.dataset.check)") == [
        c["name"] for c in self_test["checks"]
    ]
    _check_timeline(page, live, alice, job_id)
    names = {p.name for p in real_job.files} | {p.name for p in videos}
    _check_downloads(page, live, alice, job_id, names)
    with page.expect_download() as download:
        page.locator('a.download[data-name="episode-001.mp4"]').click()
    assert Path(download.value.path()).read_bytes() == videos[1].read_bytes()
    _shot(page, tmp_path / "job-page-final.png")
    assert not errors, errors


def test_the_job_page_says_why_a_job_has_no_videos_and_asks_for_them(
    live: Live,  # noqa: F811
    browser: Browser,  # noqa: F811
    tmp_path: Path,
) -> None:
    alice = live.user("alice")
    robot_token = live.robot("sim-1")
    live.internal(robot_token, "/robots/heartbeat")

    def submit(**options: Any) -> int:
        body = {"repository": REPOSITORY, "ref": "main", "task": "push", "n_episodes": 2}
        response = live.post(f"{API}/jobs", alice, json={**body, **options})
        assert response.status_code == 202, response.text
        job_id: int = response.json()["id"]
        return job_id

    without = submit(video=False)
    unrendered = submit()
    live.sent.clear()
    Dispatcher(live.db, live.settings, live.sent.append).run_once()
    (assignment,) = live.sent
    assert assignment.job_id == without  # the older first
    robot = Robot(live, robot_token, without)
    robot.post("claim")
    for state in (JobStatus.RUNNING, JobStatus.SELF_TEST, JobStatus.SUCCEEDED):
        robot.state(state)

    page = browser.new_page(viewport={"width": 1200, "height": 900})
    page.set_default_timeout(TIMEOUT_MS)
    errors: list[str] = []
    page.on("pageerror", lambda error: errors.append(str(error)))
    page.goto(f"{live.base}/dashboard/jobs/{without}")
    page.fill("#token-input", alice)
    page.click("#login-button")
    status = page.locator("#video-status")
    expect(status).to_have_attribute("data-video-state", "off")
    expect(status).to_contain_text("did not ask for them")
    expect(page.locator("#self-test")).to_contain_text("no self-test ran")
    expect(page.locator("#downloads tbody")).to_contain_text("no artifacts yet")
    assert page.locator("#videos > *").count() == 0
    expect(page.locator("#render-videos")).to_be_hidden()  # no episode log to render from

    Dispatcher(live.db, live.settings, live.sent.append).run_once()
    robot = Robot(live, robot_token, unrendered)
    robot.post("claim")
    robot.state(JobStatus.RUNNING)
    log = tmp_path / EPISODE_LOG_FILE
    write_job_log(log, 1, [EpisodeEnd.COMPLETED] * 2, 10)
    robot.upload(log)
    for state in (JobStatus.SELF_TEST, JobStatus.SUCCEEDED):
        robot.state(state)
    page.goto(f"{live.base}/dashboard/jobs/{unrendered}")
    expect(status).to_have_attribute("data-video-state", "pending")
    expect(page.locator("#videos .video-placeholder")).to_have_count(2)
    robot.video("unavailable", "the renderer ran out of memory")
    expect(status).to_have_attribute("data-video-state", "unavailable")  # polled
    expect(status).to_contain_text("No videos: the renderer ran out of memory")
    expect(page.locator("#videos .video-placeholder")).to_have_count(0)
    expect(page.locator('#timeline li.tl-video[data-state="unavailable"]')).to_have_count(1)
    expect(page.locator("#timeline li.tl-current")).to_have_count(0)

    # asked for again from the page: the robot that ran the job is told to render them
    button = page.locator("#render-videos")
    page.reload()
    expect(button).to_be_visible()
    button.click()
    expect(status).to_have_attribute("data-video-state", "pending")
    expect(page.locator("#message")).to_contain_text("Asked the robot that ran the job")
    expect(button).to_be_hidden()
    expect(page.locator("#videos .video-placeholder")).to_have_count(2)
    commands = live.internal(robot_token, "/robots/heartbeat").json()["commands"]
    assert [(c["kind"], c["job_id"]) for c in commands] == [("render_videos", unrendered)]
    assert not errors, errors
