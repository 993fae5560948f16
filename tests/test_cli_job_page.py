"""``trifinger-submit`` and the job page: ``submit`` and ``watch`` print the page's URL,
``open`` opens it (in a real browser command, ``$BROWSER``), ``submit --video/--no-video``
reaches the server, ``results`` shows the policy's latency against its budget (old
results too), and ``download`` fetches the episode videos, says when they are still
being rendered, and waits for them with ``--wait-videos``.

The real app (server_fixtures' ``cluster``) is served by uvicorn in a thread of the test,
and the CLI talks to it over HTTP; the robot is played through the internal API on the
same database (``Worker``: claim, states, uploads, video reports). On SQLite only: the
CLI sees the API, whose database is tested twice by the server's own tests.
"""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import server_fixtures as sf
from _collection_logs import write_job_log
from served_app import serve_in_thread
from server_fixtures import Cluster, UserHandle, Worker
from typer.testing import CliRunner, Result

from trifinger_cluster.client import api as client_api
from trifinger_cluster.client.cli import app
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.job_options import VIDEO_DEFAULT_MAX_EPISODES
from trifinger_cluster.server.app import create_app
from trifinger_cluster.worker.results import latency_histogram, merged_latency_histogram

make_cluster = sf.make_cluster

BUDGET_MS = 10.0
VIDEOS = {"episode-000.mp4": b"\x00\x00\x00\x18ftypmp42 first", "episode-001.mp4": b"second"}


@pytest.fixture
def database_url(tmp_path: Path) -> str:
    return f"sqlite:///{tmp_path / 'server.db'}"


@pytest.fixture
def cluster(make_cluster: sf.ClusterFactory) -> Cluster:
    """Room for a few queued jobs of one user (the robot runs one at a time)."""
    return make_cluster(max_queued_jobs_per_user=10)


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.delenv("TRIFINGER_URL", raising=False)
    monkeypatch.delenv("TRIFINGER_TOKEN", raising=False)
    monkeypatch.setenv("COLUMNS", "200")


@pytest.fixture
def served(cluster: Cluster) -> Iterator[str]:
    """The cluster's app under uvicorn (the CLI's HTTP), on the cluster's database."""
    with serve_in_thread(create_app(cluster.settings, cluster.db), name="uvicorn-cli") as url:
        yield url


@pytest.fixture
def alice(cluster: Cluster) -> UserHandle:
    return cluster.user("alice")


@pytest.fixture
def robot(cluster: Cluster) -> Worker:
    return cluster.robot("sim-1")


def run(args: list[str], served: str, alice: UserHandle) -> Result:
    env = {"TRIFINGER_URL": served, "TRIFINGER_TOKEN": alice.token}
    return CliRunner().invoke(app, args, env=env, catch_exceptions=False)


def page_of(served: str, job_id: int) -> str:
    return f"{served}/dashboard/jobs/{job_id}"


def finished_job(
    cluster: Cluster, alice: UserHandle, robot: Worker, files: dict[str, bytes], **submit: Any
) -> int:
    """A job the robot ran to success, with ``files`` uploaded (before its end, as a
    worker does); its videos pending."""
    job_id = cluster.submit_ok(alice, **{"n_episodes": 2, **submit})
    assert [a.job_id for a in cluster.dispatch()] == [job_id]
    assert robot.claim(job_id).status_code == 200
    assert robot.report(job_id, "running").status_code == 204
    for name, content in files.items():
        assert robot.upload(job_id, name, content).status_code == 200
    robot.finish(job_id, results={"n_episodes": 2})
    return job_id


def report_video(robot: Worker, job_id: int, state: str, message: str = "") -> None:
    response = robot.client.post(
        f"{sf.API}/internal/jobs/{job_id}/video",
        json={"attempt": 1, "state": state, "message": message},
        headers=robot.headers,
    )
    assert response.status_code == 204, response.text


def render_videos(robot: Worker, job_id: int) -> None:
    """What a robot does after the job: rendering, every video uploaded, then ready."""
    report_video(robot, job_id, "rendering", "episode 1 of 2")
    for name, content in VIDEOS.items():
        assert robot.upload(job_id, name, content).status_code == 200
    report_video(robot, job_id, "ready", "2 episode videos")


def results_json(with_latency: bool) -> bytes:
    """A results.json of two episodes; without the latency figures, as an older worker
    wrote them."""
    rng = np.random.default_rng(7)
    episodes: list[dict[str, Any]] = []
    for index, slow in enumerate(([12.0, 25.0, 31.0], [15.0])):
        latency = np.concatenate([rng.uniform(1.0, 9.0, 100), slow, [np.nan]])
        episode: dict[str, Any] = {
            "episode_index": index,
            "success": 1,
            "transient_success": 1,
            "return": -1.5,
            "late_steps": len(slow) + 1,
            "end": "completed",
        }
        if with_latency:
            episode["policy_latency_p50_ms"] = float(np.nanpercentile(latency, 50))
            episode["policy_latency_p99_ms"] = float(np.nanpercentile(latency, 99))
            episode["policy_latency_histogram"] = latency_histogram(latency, BUDGET_MS)
        episodes.append(episode)
    aggregate: dict[str, Any] = {"n_episodes": 2, "n_completed": 2, "late_steps": 6}
    if with_latency:
        aggregate["policy_latency_histogram"] = merged_latency_histogram(episodes)
    return json.dumps({"task": "push", "episodes": episodes, "aggregate": aggregate}).encode()


# -- the page's URL ---------------------------------------------------------------------------


def test_submit_prints_the_page_and_sends_the_video_choice(
    cluster: Cluster, served: str, alice: UserHandle
) -> None:
    repo = ["submit", "--repo", sf.REPOSITORY, "--ref", "main", "--task", "push"]
    small, big = ["--episodes", "2"], ["--episodes", str(VIDEO_DEFAULT_MAX_EPISODES + 1)]
    asked: dict[int, str] = {}
    for options, expected in (
        (small, "pending"),  # the server's choice: videos for a small job
        (big, "off"),  # and none for a big one
        ([*small, "--no-video"], "off"),
        ([*big, "--video"], "pending"),
    ):
        result = run([*repo, *options], served, alice)
        assert result.exit_code == 0, result.output
        job_id = int(result.stdout.split("Submitted job ")[1].split()[0])
        assert f"job page: {page_of(served, job_id)}\n" in result.stdout
        asked[job_id] = expected
    assert {j: cluster.get_job(alice, j)["video_state"] for j in asked} == asked

    # the URL of the server's root, also when the client is given its API's URL
    as_json = run([*repo, *small, "--json", "--url", f"{served}/api/v1/"], served, alice)
    document = json.loads(as_json.stdout)
    assert document["page_url"] == page_of(served, document["id"])
    assert client_api.job_page_url(f"{served}/api/v1", 7) == page_of(served, 7)
    # the page is there: the server serves it at that URL
    assert cluster.client.get(page_of("", document["id"])).status_code == 200

    evaluation = run([*repo, "--robots", "2", "--no-video"], served, alice)
    assert evaluation.exit_code == ExitCode.USAGE and "for jobs" in evaluation.output


def test_watch_and_status_show_the_page_and_then_the_videos(
    cluster: Cluster, served: str, alice: UserHandle, robot: Worker
) -> None:
    job_id = finished_job(cluster, alice, robot, {})
    watched = run(["watch", str(job_id)], served, alice)
    assert watched.exit_code == 0, watched.output
    assert watched.stdout.startswith(f"job page: {page_of(served, job_id)}\n")
    assert "videos: pending (the robot renders them after the job)" in watched.stdout
    streamed = run(["watch", str(job_id), "--json"], served, alice)
    assert f"job page: {page_of(served, job_id)}" in streamed.stderr
    assert json.loads(streamed.stdout.splitlines()[-1])["data"]["video_state"] == "pending"

    report_video(robot, job_id, "rendering", "episode 1 of 2")
    status = run(["status", str(job_id)], served, alice)
    assert "videos      rendering (episode 1 of 2)" in status.stdout
    assert f"page        {page_of(served, job_id)}" in status.stdout
    timeline = next(line for line in status.stdout.splitlines() if line.startswith("timeline"))
    states = [part.split()[0] for part in timeline.removeprefix("timeline").split(" -> ")]
    assert states == ["queued", "preparing", "running", "self_test", "succeeded"]
    assert " s -> " in timeline and "(now)" not in timeline
    # a job that has not ended says nothing of its videos yet
    queued = cluster.submit_ok(alice, n_episodes=1)
    assert "videos" not in run(["status", str(queued)], served, alice).stdout


# -- open ----------------------------------------------------------------------------------


def browser_script(folder: Path, exit_code: int) -> tuple[Path, Path]:
    """A browser command that records the URL it was given, and exits ``exit_code``."""
    record = folder / f"opened-{exit_code}.txt"
    script = folder / f"browser-{exit_code}"
    script.write_text(f'#!/bin/sh\nprintf "%s\\n" "$1" >> "{record}"\nexit {exit_code}\n')
    script.chmod(0o755)
    return script, record


def open_in_a_process(
    served: str, alice: UserHandle, browser: Path, tmp_path: Path, job_id: int
) -> subprocess.CompletedProcess[str]:
    """``trifinger-submit open JOB`` in a process of its own (``webbrowser`` reads
    ``$BROWSER`` once per process), without a display, and with a PATH on which no other
    browser is found."""
    env = {
        key: value
        for key, value in os.environ.items()
        if key not in ("DISPLAY", "WAYLAND_DISPLAY", "TRIFINGER_URL", "TRIFINGER_TOKEN")
    }
    empty = tmp_path / "empty-bin"
    empty.mkdir(exist_ok=True)
    env |= {
        "BROWSER": str(browser),
        "PATH": str(empty),
        "TRIFINGER_URL": served,
        "TRIFINGER_TOKEN": alice.token,
    }
    return subprocess.run(
        [sys.executable, "-m", "trifinger_cluster.client.cli", "open", str(job_id)],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )


def test_open_starts_the_browser_or_prints_the_url(
    cluster: Cluster,
    served: str,
    alice: UserHandle,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    job_id = cluster.submit_ok(alice)
    page = page_of(served, job_id)

    browser, record = browser_script(tmp_path, 0)
    opened = open_in_a_process(served, alice, browser, tmp_path, job_id)
    assert opened.returncode == 0, opened.stderr
    assert record.read_text() == f"{page}\n"
    assert f"opened the page of job {job_id}: {page}" in opened.stdout

    broken, tried = browser_script(tmp_path, 1)
    failed = open_in_a_process(served, alice, broken, tmp_path, job_id)
    assert failed.returncode == 0, failed.stderr
    assert tried.read_text() == f"{page}\n"  # it was asked, and said no
    assert failed.stdout == f"{page}\n"
    assert "could not open a browser (no browser could be started)" in failed.stderr

    # no display, no $BROWSER: nothing is started, the URL is printed
    for name in ("DISPLAY", "WAYLAND_DISPLAY", "BROWSER"):
        monkeypatch.delenv(name, raising=False)
    headless = run(["open", str(job_id)], served, alice)
    assert headless.exit_code == 0 and headless.stdout == f"{page}\n"
    assert "could not open a browser (no display" in headless.stderr
    printed = run(["open", str(job_id), "--print"], served, alice)
    assert printed.exit_code == 0 and printed.stdout == f"{page}\n" and not printed.stderr
    document = json.loads(run(["open", str(job_id), "--print", "--json"], served, alice).stdout)
    assert document == {"job": job_id, "url": page, "opened": False, "reason": "--print"}
    assert record.read_text() == f"{page}\n"  # no browser was started again

    missing = run(["open", "999"], served, alice)
    assert missing.exit_code == ExitCode.REFUSED


# -- results: the latency ------------------------------------------------------------------


def test_results_show_the_latency_against_the_budget(
    cluster: Cluster, served: str, alice: UserHandle, robot: Worker
) -> None:
    document = json.loads(results_json(with_latency=True))
    job_id = finished_job(cluster, alice, robot, {"results.json": results_json(True)})
    shown = run(["results", str(job_id)], served, alice)
    assert shown.exit_code == 0, shown.output
    out = shown.stdout
    assert "policy latency per episode" in out
    first = document["episodes"][0]
    p50 = f"{first['policy_latency_p50_ms']:.2f}"
    p99 = f"{first['policy_latency_p99_ms']:.2f}"
    # episode 1: p50, p99, 3 answers over the budget, 4 late steps, 1 unanswered
    assert f"│       1 │   {p50} │  {p99} │           3 │          4 │          1 │" in out
    assert "│       2 │" in out
    assert "┄┄ budget 10 ms ┄┄" in out
    # the budget line sits between the bins below and above it
    rows = out.splitlines()
    marker = next(i for i, row in enumerate(rows) if "budget 10 ms" in row)
    assert "9–10 ms" in rows[marker - 1] and "10–11 ms" in rows[marker + 1]
    merged = document["aggregate"]["policy_latency_histogram"]
    assert merged["over_budget"] == 4 and merged["above_ms"] == 2
    assert "> 20 ms" in out
    assert "4 steps over the 10 ms budget, 6 late, 2 unanswered" in out


def test_results_written_before_the_latency_figures_still_show(
    cluster: Cluster, served: str, alice: UserHandle, robot: Worker
) -> None:
    job_id = finished_job(cluster, alice, robot, {"results.json": results_json(False)})
    shown = run(["results", str(job_id)], served, alice)
    assert shown.exit_code == 0, shown.output
    assert "│       1 │      - │      - │           - │          4 │          - │" in shown.stdout
    assert "6 late steps (these results have no latency histogram)" in shown.stdout
    assert "┄┄ budget" not in shown.stdout and "policy latency, all episodes" not in shown.stdout


# -- download: the videos ------------------------------------------------------------------


def test_download_fetches_the_videos_or_says_they_are_still_rendering(
    cluster: Cluster, served: str, alice: UserHandle, robot: Worker, tmp_path: Path
) -> None:
    log = write_job_log(tmp_path / "log.hdf5", 1, [EpisodeEnd.COMPLETED] * 2, 10)
    files = {"results.json": results_json(True), EPISODE_LOG_FILE: log}
    job_id = finished_job(cluster, alice, robot, files)
    out = tmp_path / "out"
    early = run(["download", str(job_id), "--to", str(out)], served, alice)
    assert early.exit_code == 0, early.output
    assert f"the videos of job {job_id} are still being rendered" in early.stdout
    assert f"run `trifinger-submit download {job_id}` again later" in early.stdout
    assert "--wait-videos" in early.stdout
    assert sorted(p.name for p in out.iterdir()) == ["episodes.hdf5", "results.json"]
    one = run(["download", str(job_id), "--only", "episode-000.mp4"], served, alice)
    assert one.exit_code == ExitCode.USAGE and "no file episode-000.mp4" in one.stderr
    assert "still being rendered: --wait-videos waits for them" in one.stderr

    render_videos(robot, job_id)
    later = run(["download", str(job_id), "--to", str(out), "--json"], served, alice)
    assert later.exit_code == 0, later.output
    document = json.loads(later.stdout)
    assert document["video_state"] == "ready"
    fetched = {f["name"]: f for f in document["files"]}
    for name, content in VIDEOS.items():
        assert (out / name).read_bytes() == content
        assert fetched[name]["sha256"] == hashlib.sha256(content).hexdigest()
        assert fetched[name]["size"] == len(content) and fetched[name]["verified"]
    assert fetched["episodes.hdf5"]["skipped"]  # there and verified already

    # a video whose bytes on the server are not what the robot uploaded fails its check
    stored = cluster.settings.artifact_dir / str(job_id) / "1" / "episode-001.mp4"
    stored.write_bytes(b"tampered")
    (out / "episode-001.mp4").unlink()
    corrupt = run(["download", str(job_id), "--to", str(out)], served, alice)
    assert corrupt.exit_code == ExitCode.FAILED and "does not match" in corrupt.stderr
    assert not (out / "episode-001.mp4").exists()


def test_download_waits_for_the_videos(
    cluster: Cluster,
    served: str,
    alice: UserHandle,
    robot: Worker,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(client_api, "VIDEO_POLL_S", 0.1)
    job_id = finished_job(cluster, alice, robot, {"results.json": results_json(True)})
    out = tmp_path / "out"

    # nobody renders them: the wait runs out, the rest is downloaded, exit 4
    gave_up = run(
        ["download", str(job_id), "--to", str(out), "--wait-videos", "--timeout", "0.5"],
        served,
        alice,
    )
    assert gave_up.exit_code == ExitCode.STOPPED, gave_up.output
    assert "still pending after 0.5 s" in gave_up.stderr
    assert (out / "results.json").exists() and not (out / "episode-000.mp4").exists()

    # the robot renders them while download waits (once it waits: a loaded machine may
    # be slow to get there, and the videos must still be pending when it looks)
    waiting = threading.Event()
    wait_videos = client_api.TrifingerClient.wait_videos

    def waits(self: client_api.TrifingerClient, *args: Any, **kwargs: Any) -> Any:
        waiting.set()
        return wait_videos(self, *args, **kwargs)

    monkeypatch.setattr(client_api.TrifingerClient, "wait_videos", waits)

    def robot_renders() -> None:
        assert waiting.wait(30), "download never waited for the videos"
        render_videos(robot, job_id)

    renderer = threading.Thread(target=robot_renders)
    renderer.start()
    try:
        waited = run(
            ["download", str(job_id), "--to", str(out), "--wait-videos", "--timeout", "60"],
            served,
            alice,
        )
    finally:
        renderer.join(30)
    assert waited.exit_code == 0, waited.output
    assert f"waiting for the videos of job {job_id}: pending" in waited.stdout
    assert "still being rendered" not in waited.stdout
    for name, content in VIDEOS.items():
        assert (out / name).read_bytes() == content

    usage = run(["download", str(job_id), "--timeout", "5"], served, alice)
    assert usage.exit_code == ExitCode.USAGE and "--wait-videos" in usage.output


def test_download_says_why_there_are_no_videos(
    cluster: Cluster, served: str, alice: UserHandle, robot: Worker, tmp_path: Path
) -> None:
    job_id = finished_job(cluster, alice, robot, {"results.json": b"{}"})
    report_video(robot, job_id, "unavailable", "this robot renders no videos")
    done = run(["download", str(job_id), "--to", str(tmp_path / "out")], served, alice)
    assert done.exit_code == 0, done.output
    assert f"job {job_id} has no videos: unavailable (this robot renders no videos)" in (
        done.stdout
    )
    waited = run(
        ["download", str(job_id), "--to", str(tmp_path / "out"), "--wait-videos"], served, alice
    )
    assert waited.exit_code == 0 and "waiting" not in waited.stdout
