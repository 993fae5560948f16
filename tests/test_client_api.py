"""The Python client (``TrifingerClient``) against a live cluster (``live_cluster``): the
real server, dispatcher, Redis, and a real worker on a simulated robot.

Used as a notebook would: a loop submitting seeds, waiting by the event stream, and
collecting results; the stream survives a dropped connection; errors are typed.
"""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest
from live_cluster import Cluster, RedisServer, make_policy_repo, start_cluster
from served_app import free_port

from trifinger_cluster.client.api import (
    ApiError,
    JobEvent,
    ServerUnreachable,
    TrifingerClient,
    WaitTimeout,
)
from trifinger_cluster.client.http import RetryPolicy

ROBOT = "sim-test-1"


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    folder = tmp_path_factory.mktemp("api")
    with (
        RedisServer(folder / "redis") as redis,
        start_cluster(folder / "cluster", redis.url, robots=[ROBOT]) as cluster,
    ):
        yield cluster


def client_of(cluster: Cluster, url: str | None = None) -> TrifingerClient:
    return TrifingerClient(url or cluster.base_url, cluster.user_tokens["alice"])


def test_a_notebook_loop_submits_seeds_and_collects_results(live: Cluster, tmp_path: Path) -> None:
    repos = [
        make_policy_repo(tmp_path / f"seed-{seed}", get_action=f"return np.full(9, {seed} * 0.01)")
        for seed in range(2)
    ]
    with client_of(live) as client:
        submitted = [
            client.submit_job(
                repo.url, "main", "push", n_episodes=1, episode_length=10, clock="fast"
            )
            for repo in repos
        ]
        assert [s.state for s in submitted] == ["queued", "queued"]
        seen: dict[int, list[JobEvent]] = {s.id: [] for s in submitted}
        finished = [client.wait(s.id, seen[s.id].append, timeout=240) for s in submitted]
        assert [j.state for j in finished] == ["succeeded", "succeeded"], live.worker_tail()
        for job, repo in zip(finished, repos, strict=True):
            assert job.commit == repo.commit and job.robot == ROBOT
            events = seen[job.id]
            assert events[-1].kind == "end" and events[-1].data["state"] == "succeeded"
            states = [e.data["to"] for e in events if e.kind == "state"]
            assert states == ["queued", "preparing", "running", "self_test", "succeeded"]
            ids = [e.id for e in events if e.id is not None]
            assert ids == sorted(set(ids))  # each event once, in order
            summaries = [e.data["summary"] for e in events if e.data.get("summary")]
            assert len(summaries) == 1 and summaries[0]["n_steps"] == 10
            results = client.results(job.id)
            assert results["aggregate"]["n_episodes"] == 1
            assert results["episodes"][0]["late_steps"] >= 0
        names = {a.name for a in client.list_artifacts(finished[0].id)}
        assert {"episodes.hdf5", "results.json", "report.json"} <= names
        downloaded = client.download(finished[0].id, "results.json", f"{tmp_path}/dl/")
        assert downloaded.path == tmp_path / "dl" / "results.json" and downloaded.size > 0
        again = client.download(finished[0].id, "results.json", tmp_path / "dl")
        assert again.skipped
        page = client.list_jobs(state="succeeded")
        assert {s.id for s in submitted} <= {j.id for j in page.data}
        # page by page (one job a page, by before_id): each job once, newest first
        every = [j.id for j in client.iter_jobs(page_size=1)]
        assert every == sorted(set(every), reverse=True)
        assert len(every) == client.list_jobs(limit=1).count
        assert {s.id for s in submitted} <= set(every)
        assert [r.name for r in client.list_robots()] == [ROBOT]
        assert any("episode 1/1 started" in line for line in client.logs(finished[0].id))


class DroppingProxy:
    """A TCP proxy to the server that cuts the first event stream after its first bytes."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = free_port()
        self.dropped = 0
        self._server = socket.create_server(("127.0.0.1", self.port))
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        while True:
            try:
                downstream, _ = self._server.accept()
            except OSError:
                return
            threading.Thread(target=self._pipe, args=(downstream,), daemon=True).start()

    def _pipe(self, downstream: socket.socket) -> None:
        upstream = socket.create_connection(("127.0.0.1", self.target_port))
        request = downstream.recv(65536)
        upstream.sendall(request)
        cut = b"/events" in request.split(b"\r\n", 1)[0] and self.dropped == 0
        with contextlib.suppress(OSError), downstream, upstream:
            if cut:
                self.dropped += 1
                first = upstream.recv(300)  # the headers and part of the first event
                downstream.sendall(first)
                return  # close both: the client sees the stream drop
            threading.Thread(target=self._copy, args=(downstream, upstream), daemon=True).start()
            self._copy(upstream, downstream)

    @staticmethod
    def _copy(source: socket.socket, sink: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := source.recv(65536):
                sink.sendall(data)
            sink.shutdown(socket.SHUT_WR)

    def close(self) -> None:
        self._server.close()


def test_the_event_stream_resumes_after_a_dropped_connection(live: Cluster, tmp_path: Path) -> None:
    repo = make_policy_repo(tmp_path / "repo")
    with client_of(live) as direct:
        job_id = direct.submit_job(
            repo.url, "main", "push", n_episodes=1, episode_length=10, clock="fast"
        ).id
        direct.wait(job_id, timeout=240)
        # the robot's word on the videos is the job's last event (it comes after the end)
        assert direct.wait_videos(job_id, timeout=60).video_state.is_settled
        expected = [e.id for e in direct.events(job_id)]
    proxy = DroppingProxy(int(live.base_url.rsplit(":", 1)[1]))
    try:
        with TrifingerClient(
            f"http://127.0.0.1:{proxy.port}", live.user_tokens["alice"], reconnect_delay_s=0.05
        ) as client:
            got = [e.id for e in client.events(job_id)]
    finally:
        proxy.close()
    assert proxy.dropped == 1
    assert got == expected  # nothing lost, nothing twice


def test_errors_are_typed(live: Cluster, tmp_path: Path) -> None:
    with TrifingerClient(live.base_url, "tfr_wrong") as client, pytest.raises(ApiError) as bad:
        client.list_jobs()
    assert bad.value.status_code == 401
    with client_of(live) as client:
        with pytest.raises(ApiError) as missing:
            client.get_job(10_000)
        assert missing.value.status_code == 404
        with pytest.raises(ApiError) as host:
            client.submit_job("https://gitlab.com/me/p", "main", "push")
        assert host.value.status_code == 422 and "allowed hosts" in str(host.value.detail)
        # a job that cannot start in time: wait gives up, the job stays
        repo = make_policy_repo(tmp_path / "repo")
        job = client.submit_job(
            repo.url, "main", "push", robot=ROBOT, n_episodes=1, episode_length=1500, clock="fast"
        )
        with pytest.raises(WaitTimeout):
            client.wait(job.id, timeout=0.5)
        client.cancel_job(job.id)
        assert client.wait(job.id, timeout=120).state == "cancelled"
    url = f"http://127.0.0.1:{free_port()}"
    with TrifingerClient(url, "x", retry=RetryPolicy(attempts=1)) as client:
        with pytest.raises(ServerUnreachable) as unreachable:
            client.get_job(1)
        assert url in str(unreachable.value)
        with pytest.raises(ServerUnreachable):
            client.wait(1)
