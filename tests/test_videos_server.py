"""A job's episode videos on the server, through the real HTTP API: asked for by default
for small jobs, told to the robot in its claim, reported by the robot only after the
job's end, uploaded as the attempt's artifacts, started again by a retry, settled when
no robot will render them or its robot sends no news; and the job's timeline.

The real app on SQLite and PostgreSQL; robots play the internal API
(``server_fixtures``).
"""

from __future__ import annotations

import hashlib
from datetime import timedelta
from pathlib import Path
from typing import Any

import server_fixtures as sf
from _collection_logs import write_job_log
from httpx import Response
from server_fixtures import API, Cluster, Worker

from trifinger_cluster.datasets.episode_log import EPISODE_LOG_FILE
from trifinger_cluster.datasets.records import EpisodeEnd
from trifinger_cluster.policy_interface.protocol.job_options import VIDEO_DEFAULT_MAX_EPISODES
from trifinger_cluster.policy_interface.protocol.names import VideoState
from trifinger_cluster.server import videos

cluster = sf.cluster
make_cluster = sf.make_cluster
database_url = sf.database_url


def report_video(
    worker: Worker, job_id: int, state: VideoState | str, attempt: int = 1, message: str = ""
) -> Response:
    return worker._post(
        f"/jobs/{job_id}/video",
        json={"attempt": attempt, "state": str(state), "message": message},
    )


def claimed(cluster: Cluster, worker: Worker, job_id: int) -> dict[str, Any]:
    assert cluster.dispatch()[0].job_id == job_id
    response = worker.claim(job_id)
    assert response.status_code == 200, response.text
    claim: dict[str, Any] = response.json()
    return claim


def test_small_jobs_get_videos_unless_they_say_no_and_the_claim_says_so(
    make_cluster: sf.ClusterFactory,
) -> None:
    cluster = make_cluster(max_queued_jobs_per_user=10)
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    default = cluster.submit_ok(alice, n_episodes=VIDEO_DEFAULT_MAX_EPISODES)
    big = cluster.submit_ok(alice, n_episodes=VIDEO_DEFAULT_MAX_EPISODES + 1)
    refused = cluster.submit_ok(alice, n_episodes=2, video=False)
    asked = cluster.submit_ok(alice, n_episodes=20, video=True)
    states = {j: cluster.get_job(alice, j)["video_state"] for j in (default, big, refused, asked)}
    assert states == {default: "pending", big: "off", refused: "off", asked: "pending"}

    claim = claimed(cluster, worker, default)
    assert claim["render_videos"] is True
    worker.finish(default)
    claim = claimed(cluster, worker, big)
    assert claim["render_videos"] is False


def test_videos_are_reported_after_the_end_then_uploaded_and_listed(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=2)
    claimed(cluster, worker, job_id)
    assert worker.report(job_id, "running").status_code == 204

    early = report_video(worker, job_id, "rendering")
    assert early.status_code == 409
    assert "after the job's end" in early.json()["detail"]

    worker.finish(job_id)
    job = cluster.get_job(alice, job_id)
    assert job["state"] == "succeeded" and job["video_state"] == "pending"

    assert report_video(worker, job_id, "rendering", message="rendering").status_code == 204
    assert report_video(worker, job_id, "rendering", message="rendering").status_code == 204
    assert cluster.get_job(alice, job_id)["video_state"] == "rendering"
    for name in ("episode-000.mp4", "episode-001.mp4"):
        assert worker.upload(job_id, name, b"\x00\x00\x00\x18ftypmp42" + name.encode()).is_success
    assert report_video(worker, job_id, "ready", message="2 episode videos").status_code == 204
    job = cluster.get_job(alice, job_id)
    assert (job["video_state"], job["video_message"]) == ("ready", "2 episode videos")

    listed = cluster.client.get(f"{API}/jobs/{job_id}/artifacts", headers=alice.headers).json()
    names = [a["name"] for a in listed["data"]]
    assert {"episode-000.mp4", "episode-001.mp4"} <= set(names)
    video = cluster.client.get(
        f"{API}/jobs/{job_id}/artifacts/episode-001.mp4", headers=alice.headers
    )
    assert video.headers["content-type"] == "video/mp4"
    assert video.content.endswith(b"episode-001.mp4")

    # ready is the end: a late report of another state is refused, the same one is not
    assert report_video(worker, job_id, "rendering").status_code == 409
    assert report_video(worker, job_id, "ready", message="2 episode videos").status_code == 204

    assert [e["state"] for e in cluster.events(job_id, "video")] == ["rendering", "ready"]


def test_a_robot_reports_only_its_own_jobs_current_attempt(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    other = cluster.robot("r2")
    job_id = cluster.submit_ok(alice, n_episodes=1, robot="r1")
    claimed(cluster, worker, job_id)
    worker.finish(job_id)
    assert report_video(other, job_id, "rendering").status_code == 404
    stale = report_video(worker, job_id, "rendering", attempt=2)
    assert stale.status_code == 409 and "attempt" in stale.json()["detail"]
    assert report_video(worker, job_id, "pending").status_code == 422


def test_a_job_without_videos_refuses_reports(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=1, video=False)
    claimed(cluster, worker, job_id)
    worker.finish(job_id)
    refused = report_video(worker, job_id, "ready")
    assert refused.status_code == 409 and "no videos" in refused.json()["detail"]


def test_a_retry_renders_the_next_attempts_videos(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    first = cluster.robot("r1")
    second = cluster.robot("r2")
    job_id = cluster.submit_ok(alice, n_episodes=1)
    robot = {first.name: first, second.name: second}
    worker = robot[cluster.dispatch()[0].robot_name]
    assert worker.claim(job_id).status_code == 200
    assert worker.report(job_id, "running").status_code == 204
    assert worker.report(job_id, "host_error", message="camera lost").status_code == 204
    job = cluster.get_job(alice, job_id)
    assert (job["state"], job["attempt"], job["video_state"]) == ("queued", 2, "pending")

    retry = robot[cluster.dispatch()[0].robot_name]
    assert retry is not worker
    assert retry.claim(job_id).status_code == 200
    retry.finish(job_id)
    assert report_video(worker, job_id, "rendering").status_code == 404
    assert report_video(retry, job_id, "rendering", attempt=1).status_code == 409
    assert report_video(retry, job_id, "ready", attempt=2).status_code == 204


def test_videos_no_robot_will_render_are_unavailable_with_why(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cancelled = cluster.submit_ok(alice, n_episodes=1)
    assert cluster.cancel(alice, cancelled).status_code == 200
    job = cluster.get_job(alice, cancelled)
    assert (job["video_state"], job["video_message"]) == ("unavailable", "the job never ran")

    worker = cluster.robot("r1")
    failed = cluster.submit_ok(alice, n_episodes=1)
    claimed(cluster, worker, failed)
    assert worker.report(failed, "running").status_code == 204
    assert worker.report(failed, "failed", message="policy crashed").status_code == 204
    # a job the robot ran: the robot says what became of its videos
    assert cluster.get_job(alice, failed)["video_state"] == "pending"
    assert report_video(worker, failed, "unavailable", message="no steps").status_code == 204
    assert cluster.get_job(alice, failed)["video_state"] == "unavailable"


def test_a_collections_jobs_render_no_videos(cluster: Cluster) -> None:
    alice = cluster.user("alice")
    cluster.robot("r1")
    created = cluster.client.post(
        f"{API}/collections",
        json={
            "name": "push-expert",
            "repository": sf.REPOSITORY,
            "ref": "main",
            "task": "push",
            "target_episodes": 8,
        },
        headers=alice.headers,
    )
    assert created.status_code == 202, created.text
    cluster.dispatch()
    jobs = cluster.client.get(f"{API}/jobs", headers=alice.headers).json()["data"]
    assert jobs and all(j["collection_id"] is not None for j in jobs)
    assert {j["video_state"] for j in jobs} == {"off"}


def test_the_timeline_has_every_state_with_its_duration_then_the_videos(
    cluster: Cluster,
) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=1)
    claimed(cluster, worker, job_id)
    assert worker.report(job_id, "running").status_code == 204

    running = cluster.client.get(f"{API}/jobs/{job_id}/timeline", headers=alice.headers).json()
    assert [e["state"] for e in running["entries"]] == ["queued", "preparing", "running"]
    current = running["entries"][-1]
    assert current["current"] is True and current["duration_s"] >= 0
    assert running["entries"][1]["robot"] == "r1"

    worker.finish(job_id)
    assert report_video(worker, job_id, "rendering").status_code == 204
    assert report_video(worker, job_id, "ready", message="1 episode video").status_code == 204
    timeline = cluster.client.get(f"{API}/jobs/{job_id}/timeline", headers=alice.headers).json()
    states = [(e["kind"], e["state"]) for e in timeline["entries"]]
    assert states == [
        ("state", "queued"),
        ("state", "preparing"),
        ("state", "running"),
        ("state", "self_test"),
        ("state", "succeeded"),
        ("video", "rendering"),
        ("video", "ready"),
    ]
    entries = timeline["entries"]
    assert all(e["duration_s"] >= 0 for e in entries[:4])
    assert entries[4]["duration_s"] is None and not any(e["current"] for e in entries)
    assert entries[5]["duration_s"] >= 0 and entries[6]["message"] == "1 episode video"

    bob = cluster.user("bob")
    hidden = cluster.client.get(f"{API}/jobs/{job_id}/timeline", headers=bob.headers)
    assert hidden.status_code == 404


def test_an_old_jobs_videos_are_asked_of_the_robot_that_ran_it(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    other = cluster.robot("r2")
    without_log = cluster.submit_ok(alice, n_episodes=1, video=False, robot="r1")
    claimed(cluster, worker, without_log)
    worker.finish(without_log)
    no_log = cluster.client.post(f"{API}/jobs/{without_log}/videos", headers=alice.headers)
    assert no_log.status_code == 409 and "no episode log" in no_log.json()["detail"]
    job_id = cluster.submit_ok(alice, n_episodes=1, video=False, robot="r1")

    def ask(user: sf.UserHandle = alice) -> Response:
        return cluster.client.post(f"{API}/jobs/{job_id}/videos", headers=user.headers)

    assert "after its end" in ask().json()["detail"]  # queued
    claimed(cluster, worker, job_id)
    log = write_job_log(tmp_path / "log.hdf5", 1, [EpisodeEnd.COMPLETED], 10)
    assert worker.upload(job_id, EPISODE_LOG_FILE, log).is_success
    worker.finish(job_id)

    bob = cluster.user("bob")
    assert ask(bob).status_code == 404
    asked = ask()
    assert asked.status_code == 202, asked.text
    assert asked.json()["video_state"] == "pending"
    assert "asked for by alice" in asked.json()["video_message"]
    assert ask().status_code == 409  # on its way already

    # a command for the robot that ran it, in its heartbeat answer, and none for another
    commands = worker.heartbeat()["commands"]
    assert [(c["kind"], c["job_id"], c["attempt"]) for c in commands] == [
        ("render_videos", job_id, 1)
    ]
    assert other.heartbeat()["commands"] == []
    # the robot may download its own job's log, and no other robot may
    path = f"{API}/internal/jobs/{job_id}/artifacts/episodes.hdf5"
    fetched = cluster.client.get(path, params={"attempt": 1}, headers=worker.headers)
    assert fetched.status_code == 200 and fetched.content == log
    assert fetched.headers["x-checksum-sha256"] == hashlib.sha256(log).hexdigest()
    refused = cluster.client.get(path, params={"attempt": 1}, headers=other.headers)
    assert refused.status_code == 404
    mine = cluster.client.get(path, params={"attempt": 1}, headers=alice.headers)
    assert mine.status_code == 401

    assert report_video(worker, job_id, "rendering").status_code == 204
    assert worker.upload(job_id, "episode-000.mp4", b"\x00\x00\x00\x18ftypmp42").is_success
    assert report_video(worker, job_id, "ready", message="1 episode video").status_code == 204
    assert cluster.get_job(alice, job_id)["video_state"] == "ready"
    assert "has its videos already" in ask().json()["detail"]


def test_videos_without_news_are_unavailable_after_the_wait_and_a_late_delivery_counts(
    cluster: Cluster, tmp_path: Path
) -> None:
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    silent = cluster.submit_ok(alice, n_episodes=1, robot="r1")
    claimed(cluster, worker, silent)
    log = write_job_log(tmp_path / "log.hdf5", 1, [EpisodeEnd.COMPLETED], 10)
    assert worker.upload(silent, EPISODE_LOG_FILE, log).is_success
    worker.finish(silent)
    rendering = cluster.submit_ok(alice, n_episodes=1, robot="r1")
    claimed(cluster, worker, rendering)
    worker.finish(rendering)
    assert report_video(worker, rendering, "rendering").status_code == 204
    ended = cluster.job_row(rendering).finished_at
    assert ended is not None

    def expire(after_s: float) -> list[int]:
        with cluster.db.write() as session:
            now = ended + timedelta(seconds=after_s)
            return [job.id for job in videos.expire_overdue(session, cluster.settings, now)]

    wait_s = cluster.settings.video_wait_s
    assert wait_s == 24 * 3600
    assert expire(wait_s - 60) == []  # a day leaves an idle-priority renderer room
    assert sorted(expire(wait_s + 60)) == [silent, rendering]
    assert expire(wait_s + 120) == []  # settled once
    job = cluster.get_job(alice, silent)
    assert job["video_state"] == "unavailable"
    assert "robot r1 sent no news of the videos for 24 h" in job["video_message"]
    assert f"trifinger-submit videos {silent}" in job["video_message"]
    assert [e["state"] for e in cluster.events(rendering, "video")] == [
        "rendering",
        "unavailable",
    ]

    # the robot was only slow: its videos still come, and win over the server's guess
    assert worker.upload(rendering, "episode-000.mp4", b"\x00\x00\x00\x18ftypmp42").is_success
    assert report_video(worker, rendering, "ready", message="1 episode video").status_code == 204
    assert cluster.get_job(alice, rendering)["video_state"] == "ready"
    # and the researcher may ask again for the silent one
    again = cluster.client.post(f"{API}/jobs/{silent}/videos", headers=alice.headers)
    assert again.status_code == 202 and again.json()["video_state"] == "pending"


def test_the_dispatcher_settles_overdue_videos(make_cluster: sf.ClusterFactory) -> None:
    cluster = make_cluster(video_wait_s=0)
    alice = cluster.user("alice")
    worker = cluster.robot("r1")
    job_id = cluster.submit_ok(alice, n_episodes=1)
    claimed(cluster, worker, job_id)
    cluster.dispatch()
    assert cluster.get_job(alice, job_id)["video_state"] == "pending"  # running: not overdue
    worker.finish(job_id)
    cluster.dispatch()
    assert cluster.get_job(alice, job_id)["video_state"] == "unavailable"


def test_video_requests_are_bounded_per_user_and_per_robot(
    make_cluster: sf.ClusterFactory, tmp_path: Path
) -> None:
    """Rendering takes a robot PC's idle time, and the next user's videos wait behind:
    a user may have 2 ended jobs' videos to come here, a robot 3 to render."""
    cluster = make_cluster(max_video_requests_per_user=2, max_video_backlog_per_robot=3)
    worker = cluster.robot("r1")
    log = write_job_log(tmp_path / "log.hdf5", 1, [EpisodeEnd.COMPLETED], 10)

    def ended_job(user: sf.UserHandle) -> int:
        job_id = cluster.submit_ok(user, n_episodes=1, video=False, robot="r1")
        claimed(cluster, worker, job_id)
        assert worker.upload(job_id, EPISODE_LOG_FILE, log).is_success
        worker.finish(job_id)
        return job_id

    def ask(user: sf.UserHandle, job_id: int) -> Response:
        return cluster.client.post(f"{API}/jobs/{job_id}/videos", headers=user.headers)

    alice, bob = cluster.user("alice"), cluster.user("bob")
    mine = [ended_job(alice) for _ in range(3)]
    theirs = [ended_job(bob) for _ in range(2)]
    assert [ask(alice, job_id).status_code for job_id in mine[:2]] == [202, 202]
    over = ask(alice, mine[2])
    assert over.status_code == 429, over.text
    assert "2 of your jobs' videos are still to come (at most 2)" in over.json()["detail"]
    assert ask(bob, theirs[0]).status_code == 202
    busy = ask(bob, theirs[1])
    assert busy.status_code == 429, busy.text
    assert "robot r1 has 3 jobs' videos to render already" in busy.json()["detail"]

    # the robot delivers one of alice's: there is room again, for her and on the robot
    assert report_video(worker, mine[0], "ready", message="1 episode video").status_code == 204
    assert ask(alice, mine[2]).status_code == 202
    assert cluster.get_job(alice, mine[2])["video_state"] == "pending"
