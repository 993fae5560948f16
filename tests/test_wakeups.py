"""Wake-ups and the job event broadcast (server/wakeup.py, server/event_hub.py): a submit
is dispatched at once, and so is the next job when a robot becomes free, although the
dispatcher's poll is 30 s; a job's streams hear its events at once although the hub's
own poll is 30 s, and a stream of another job hears nothing."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from live_cluster import RedisServer
from served_app import serve_in_thread
from server_fixtures import API, Cluster, ClusterFactory

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server import wakeup
from trifinger_cluster.server.app import create_app

#: far longer than any test waits: whatever arrives sooner came by a wake-up
LONG_POLL_S = 30.0
#: how long a wake-up may take here: a wide margin for a loaded machine, still far below
#: LONG_POLL_S; the property is that a wake-up acts, not how fast (bench/dispatch_latency.py
#: and bench/sse_streams.py time it)
PROMPT_S = 10.0


def _until(condition: Any, timeout_s: float = PROMPT_S) -> float:
    """Seconds until ``condition()`` holds; fails after ``timeout_s``."""
    start = time.monotonic()
    while not condition():
        assert time.monotonic() - start < timeout_s, "no wake-up"
        time.sleep(0.01)
    return time.monotonic() - start


@pytest.fixture
def running_dispatcher(make_cluster: ClusterFactory) -> Iterator[Cluster]:
    cluster = make_cluster(dispatch_interval_s=LONG_POLL_S)
    stop = threading.Event()
    thread = threading.Thread(target=cluster.dispatcher.run_forever, args=(stop,), daemon=True)
    thread.start()
    time.sleep(0.2)  # its first round (at start) is over: the next one waits 30 s
    yield cluster
    stop.set()
    thread.join(5)


def test_submit_and_a_freed_robot_dispatch_without_waiting_for_the_poll(
    running_dispatcher: Cluster,
) -> None:
    cluster = running_dispatcher
    worker = cluster.robot("r1")  # idle: its heartbeat wakes the dispatcher, nothing to do
    alice = cluster.user("alice")
    first = cluster.submit_ok(alice)
    _until(lambda: [a.job_id for a in cluster.sent] == [first])
    second = cluster.submit_ok(alice)  # queued behind the first: the robot is busy
    time.sleep(0.3)
    assert [a.job_id for a in cluster.sent] == [first]
    worker.run_to(first)  # the robot is free again: the second goes at once
    _until(lambda: [a.job_id for a in cluster.sent] == [first, second])
    assert cluster.job_row(second).robot_id == worker.id


def test_without_wakeups_the_dispatcher_waits_for_its_poll(make_cluster: ClusterFactory) -> None:
    cluster = make_cluster(dispatch_interval_s=LONG_POLL_S, wakeups=False)
    stop = threading.Event()
    thread = threading.Thread(target=cluster.dispatcher.run_forever, args=(stop,), daemon=True)
    thread.start()
    time.sleep(0.2)
    cluster.robot("r1")
    cluster.submit_ok(cluster.user("alice"))
    time.sleep(1.0)
    assert cluster.sent == []  # the check above is not vacuous: polling alone is slow
    stop.set()
    thread.join(5)


@pytest.fixture
def served(cluster: Cluster) -> Iterator[tuple[Cluster, str, Any]]:
    """The cluster, and a second app on its database under a real uvicorn (the test
    client does not stream while the app runs): its URL and its event hub."""
    app = create_app(cluster.settings, cluster.db)
    app.state.event_hub.poll_s = LONG_POLL_S
    with serve_in_thread(app) as url:
        yield cluster, url, app.state.event_hub


class _Stream:
    """A job's event stream read on a thread: its SSE lines as they come."""

    def __init__(self, url: str, job_id: int, headers: dict[str, str]) -> None:
        self.lines: list[str] = []
        self.connected = threading.Event()
        self.thread = threading.Thread(target=self._read, args=(url, job_id, headers), daemon=True)
        self.thread.start()

    def _read(self, url: str, job_id: int, headers: dict[str, str]) -> None:
        with httpx.stream(
            "GET", f"{url}{API}/jobs/{job_id}/events", headers=headers, timeout=30
        ) as response:
            for line in response.iter_lines():
                self.lines.append(line)
                if line.startswith("data:"):
                    self.connected.set()

    def ending(self) -> list[str]:
        return [line for line in self.lines if line][-2:]


def test_a_jobs_streams_hear_its_events_and_no_other_jobs(
    served: tuple[Cluster, str, Any],
) -> None:
    cluster, url, hub = served
    alice, bob = cluster.user("alice"), cluster.user("bob")
    watched = cluster.submit_ok(alice)
    other = cluster.submit_ok(bob)
    streams = [_Stream(url, watched, alice.headers) for _ in range(2)]
    bystander = _Stream(url, other, bob.headers)
    for stream in [*streams, bystander]:
        assert stream.connected.wait(PROMPT_S)  # each sent its "queued" event
    time.sleep(0.2)  # the first poll of the hub (at its start) is over

    assert cluster.cancel(alice, watched).status_code == 200
    for stream in streams:
        stream.thread.join(PROMPT_S)
        assert not stream.thread.is_alive(), f"the stream did not hear the cancel: {stream.lines}"
        assert stream.ending() == ["event: end", 'data: {"state": "cancelled"}']
    states = [line for line in bystander.lines if '"to":' in line]
    assert len(states) == 1 and JobStatus.QUEUED.value in states[0]
    _until(lambda: hub.streams() == 1)

    assert cluster.cancel(bob, other).status_code == 200
    bystander.thread.join(PROMPT_S)
    assert bystander.ending() == ["event: end", 'data: {"state": "cancelled"}']


@pytest.mark.parametrize("kind", ["socket", "postgresql", "redis"])
def test_each_transport_carries_a_wakeup_to_another_listener(
    kind: str, tmp_path: Path, request: pytest.FixtureRequest
) -> None:
    """Two ``Wakeups`` on one transport stand for two processes (each skips only its own
    messages, which it delivered directly)."""
    redis_server = None
    if kind == "socket":
        transport_of = lambda: wakeup.SocketTransport(tmp_path / "db.wakeup")  # noqa: E731
    elif kind == "postgresql":
        url = request.getfixturevalue("postgres_url")
        transport_of = lambda: wakeup.PostgresTransport(url)  # noqa: E731
    else:
        redis_server = RedisServer(tmp_path / "redis")
        redis_server.start()
        transport_of = lambda: wakeup.RedisTransport(redis_server.url)  # noqa: E731
    try:
        listener, publisher = wakeup.Wakeups(transport_of()), wakeup.Wakeups(transport_of())
        heard: list[str] = []
        got = threading.Event()
        unsubscribe = listener.subscribe(
            wakeup.JOB_EVENTS, lambda message: (heard.append(message), got.set())
        )
        try:
            # the listener thread connects in the background: send until it hears one
            deadline = time.monotonic() + PROMPT_S
            while not got.wait(0.1):
                assert time.monotonic() < deadline, "no wake-up arrived"
                publisher.publish(wakeup.JOB_EVENTS, "7,9")
            assert wakeup.parse_job_ids(heard[0]) == [7, 9]
            # a publisher that closed its connection (a server shutting down) opens it again
            publisher.close()
            got.clear()
            publisher.publish(wakeup.JOB_EVENTS, "11")
            assert got.wait(PROMPT_S), "no wake-up after close()"
            assert wakeup.parse_job_ids(heard[-1]) == [11]
        finally:
            unsubscribe()
    finally:
        if redis_server is not None:
            redis_server.stop()
