"""The worker's one retry policy (``worker/delivery.py``) and its heartbeat's bound, against
real sockets: a server that answers what a test says, or accepts and never answers.

- the robot's client sends each request once; only ``deliver`` tries again, within the
  patience it is given, and never after a refusal;
- a heartbeat against a server that does not answer gives up within the worker's bound,
  and that bound is below the server's heartbeat timeout (the server would otherwise
  take a working robot for a dead one while its API is slow).
"""

from __future__ import annotations

import json
import logging
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from trifinger_cluster.client.http import ApiError, ServerUnreachable
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.server.settings import ServerSettings
from trifinger_cluster.worker.delivery import deliver
from trifinger_cluster.worker.heartbeat import Heartbeat
from trifinger_cluster.worker.settings import WorkerSettings

REGISTERED = {"robot": "sim-1", "state": "idle", "job_id": None, "cancel_requested": False}
#: a heartbeat's timeout in the test of a registration to a silent server: the one wait
#: (~3 s) is then 11 s below the worker's bound (``heartbeat_bound_s``, 14 s), a wide
#: margin for a loaded machine
SHORT_HEARTBEAT_TIMEOUT_S = 3.0
#: how long ``deliver`` may go on here once told to stop: a wide margin for a loaded
#: machine, far below the patience it would otherwise use up (60 s); the property is
#: that the stop acts, not how fast
STOPS_WITHIN_S = 10.0


class SocketServer:
    """A real HTTP/1.1 server on 127.0.0.1, one connection at a time: answers each
    request with ``status`` and ``body``, or, once ``silent`` is set, reads the request
    and never answers. ``requests`` counts the requests it read."""

    def __init__(self) -> None:
        self.status = 200
        self.body: object = REGISTERED
        self.silent = threading.Event()
        self.requests = 0
        self._sock = socket.create_server(("127.0.0.1", 0))
        self._sock.settimeout(0.2)
        self._closed = threading.Event()
        self._held: list[socket.socket] = []
        self._thread = threading.Thread(target=self._serve, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self._sock.getsockname()[1]}"

    def _serve(self) -> None:
        while not self._closed.is_set():
            try:
                connection, _ = self._sock.accept()
            except TimeoutError:
                continue
            connection.settimeout(5)
            try:
                while self._answer(connection):
                    pass
            except OSError:
                connection.close()

    def _answer(self, connection: socket.socket) -> bool:
        """One request on ``connection``; False once it is closed or held silent."""
        data = b""
        while b"\r\n\r\n" not in data:
            chunk = connection.recv(65536)
            if not chunk:
                connection.close()
                return False
            data += chunk
        head, _, rest = data.partition(b"\r\n\r\n")
        length = 0
        for line in head.split(b"\r\n")[1:]:
            name, _, value = line.partition(b":")
            if name.strip().lower() == b"content-length":
                length = int(value)
        while len(rest) < length:
            rest += connection.recv(65536)
        self.requests += 1
        if self.silent.is_set():
            self._held.append(connection)  # open, never answered
            return False
        payload = json.dumps(self.body).encode()
        connection.sendall(
            f"HTTP/1.1 {self.status} X\r\nContent-Type: application/json\r\n"
            f"Content-Length: {len(payload)}\r\n\r\n".encode()
            + payload
        )
        return True

    def close(self) -> None:
        self._closed.set()
        self._thread.join(5)
        for connection in self._held:
            connection.close()
        self._sock.close()


@pytest.fixture
def server() -> Iterator[SocketServer]:
    found = SocketServer()
    yield found
    found.close()


def _settings(tmp_path: Path, **values: object) -> WorkerSettings:
    return WorkerSettings(work_dir=tmp_path / "work", **values)


def test_the_heartbeat_bound_is_below_the_servers_heartbeat_timeout(tmp_path: Path) -> None:
    server_timeout = ServerSettings.model_fields["heartbeat_timeout_s"].default
    assert isinstance(server_timeout, float)
    assert _settings(tmp_path).heartbeat_bound_s < server_timeout


def test_a_heartbeat_to_a_server_that_never_answers_gives_up_within_the_bound(
    server: SocketServer, tmp_path: Path
) -> None:
    settings = _settings(tmp_path)  # the defaults, as a robot runs them
    with RobotClient(server.url, "tfr_x") as client:
        heartbeat = Heartbeat(
            client,
            settings.robot_backend,
            settings.heartbeat_interval_s,
            settings.heartbeat_timeout_s,
        )
        assert heartbeat.beat() is not None  # registered while the server answers
        assert heartbeat.last is not None and heartbeat.last.robot == "sim-1"
        server.silent.set()
        for _ in range(2):  # the registration's own connection, then a fresh one
            started = time.monotonic()
            assert heartbeat.beat() is None
            took = time.monotonic() - started
            assert settings.heartbeat_timeout_s * 0.9 <= took < settings.heartbeat_bound_s, took
    assert server.requests == 3  # one try each: the next beat is the retry


def test_a_registration_to_a_silent_server_gives_up_within_the_bound(
    server: SocketServer, tmp_path: Path
) -> None:
    settings = _settings(tmp_path, heartbeat_timeout_s=SHORT_HEARTBEAT_TIMEOUT_S)
    server.silent.set()
    with RobotClient(server.url, "tfr_x") as client:
        heartbeat = Heartbeat(
            client, "sim", settings.heartbeat_interval_s, SHORT_HEARTBEAT_TIMEOUT_S
        )
        started = time.monotonic()
        assert heartbeat.beat() is None
        assert time.monotonic() - started < settings.heartbeat_bound_s
    assert server.requests == 1


def test_the_robot_client_sends_each_request_once(server: SocketServer) -> None:
    server.status, server.body = 503, {"detail": "down for a moment"}
    with RobotClient(server.url, "tfr_x") as client, pytest.raises(ApiError) as error:
        client.report_state(7, JobStatus.RUNNING, "3 episodes")
    assert error.value.status_code == 503 and error.value.detail == "down for a moment"
    assert server.requests == 1


def test_deliver_retries_a_failing_server_within_its_patience(
    server: SocketServer, caplog: pytest.LogCaptureFixture
) -> None:
    server.status, server.body = 503, {"detail": "down for a moment"}
    with (
        RobotClient(server.url, "tfr_x") as client,
        caplog.at_level(logging.INFO, logger=deliver.__module__),
    ):
        started = time.monotonic()
        result = deliver("state", lambda: client.report_state(7, JobStatus.RUNNING), 2.5, "job=7")
        took = time.monotonic() - started
    assert isinstance(result, ApiError) and result.status_code == 503
    # tries at 0 s and 1 s; the next (after 2 s more) would start past the patience, so it
    # is not waited for: one wait of 1 s (as logged, not as timed on a busy machine)
    assert server.requests == 2
    waits = [r.getMessage() for r in caplog.records if "event=report_retry" in r.getMessage()]
    assert len(waits) == 1 and " wait_s=1 " in waits[0], waits
    assert took >= 0.9, took


def test_deliver_returns_a_refusal_at_once(server: SocketServer) -> None:
    server.status, server.body = 409, {"detail": "job 7 is succeeded"}
    with RobotClient(server.url, "tfr_x") as client:
        result = deliver("claim", lambda: client.claim_job(7), 60.0, "job=7")
    assert isinstance(result, ApiError) and result.status_code == 409
    assert server.requests == 1


def test_deliver_gets_through_once_the_server_is_back(server: SocketServer) -> None:
    server.status, server.body = 503, {"detail": "down for a moment"}
    with RobotClient(server.url, "tfr_x") as client:

        def back() -> None:
            time.sleep(1.5)
            server.status, server.body = 200, REGISTERED

        threading.Thread(target=back, daemon=True).start()
        answer = deliver("heartbeat", client.heartbeat, 30.0, "robot=sim-1")
    assert not isinstance(answer, ApiError) and answer.robot == "sim-1"
    assert server.requests == 3  # at 0 s, 1 s (503) and 3 s


class _WaitLogged(logging.Handler):
    """Set once ``deliver`` logs a wait of ``seconds`` before its next try."""

    def __init__(self, seconds: int) -> None:
        super().__init__(logging.INFO)
        self.text = f" wait_s={seconds} "
        self.seen = threading.Event()

    def emit(self, record: logging.LogRecord) -> None:
        if "event=report_retry" in record.getMessage() and self.text in record.getMessage():
            self.seen.set()


def test_an_answer_to_another_call_ends_the_wait_at_once(server: SocketServer) -> None:
    """After an outage, the first call the server answers (here a heartbeat) wakes the
    calls waiting to try again: the robot does not wait out a backoff of up to 10 s
    before its job, or its next claim, goes on."""
    server.status, server.body = 503, {"detail": "down for a moment"}
    logged = _WaitLogged(4)  # the third wait: 1 s, 2 s, then 4 s
    logger = logging.getLogger(deliver.__module__)
    logger.addHandler(logged)
    previous_level = logger.level
    logger.setLevel(logging.INFO)
    results: list[object] = []
    try:
        with RobotClient(server.url, "tfr_x") as client:
            waiting = threading.Thread(
                target=lambda: results.append(
                    deliver("state", lambda: client.report_state(7, JobStatus.RUNNING), 60, "")
                )
            )
            waiting.start()
            assert logged.seen.wait(30), "deliver never reached its third wait"
            server.status, server.body = 200, REGISTERED
            heartbeat = Heartbeat(client, backend="sim", interval_s=60, timeout_s=5)
            assert heartbeat.beat() is not None  # a registration, answered
            woken_at = time.monotonic()
            waiting.join(30)
    finally:
        logger.removeHandler(logged)
        logger.setLevel(previous_level)
    # the wait had 4 s to go; woken, the call went out at once and was answered
    assert time.monotonic() - woken_at < 3.0
    assert results and not isinstance(results[0], ApiError), results


def test_an_answer_while_the_failed_try_was_out_ends_the_wait_too(server: SocketServer) -> None:
    """The heartbeat is answered while the report is still failing (the API came back
    between the two): the report goes out again at once. Before, the wait counted only
    answers from when it began to sleep, and sat out its backoff (1 s here, up to 10 s)."""
    server.status, server.body = 503, {"detail": "down for a moment"}
    other = SocketServer()  # the API the heartbeat reaches, back already
    other.status, other.body = 200, REGISTERED
    tries: list[float] = []
    try:
        with RobotClient(server.url, "tfr_x") as client, RobotClient(other.url, "tfr_x") as hb:

            def report() -> None:
                tries.append(time.monotonic())
                try:
                    client.report_state(7, JobStatus.RUNNING)
                finally:
                    if len(tries) == 1:
                        server.status, server.body = 204, None
                        beat = Heartbeat(hb, backend="sim", interval_s=60, timeout_s=5).beat()
                        assert beat is not None  # answered, after the report had failed
                        tries.append(time.monotonic())

            result = deliver("state", report, 60, "")
    finally:
        other.close()
    assert not isinstance(result, ApiError), result
    first_failed, second = tries[1], tries[2]
    assert second - first_failed < 0.8, tries  # not the 1 s backoff


def test_deliver_stops_waiting_when_told(server: SocketServer) -> None:
    server.status, server.body = 503, {"detail": "down"}
    stop = threading.Event()
    threading.Timer(0.3, stop.set).start()
    with RobotClient(server.url, "tfr_x") as client:
        started = time.monotonic()
        result = deliver("logs", lambda: client.report_logs(7, ["x"]), 60.0, "job=7", stop)
    assert isinstance(result, ApiError) and result.status_code == 503
    assert time.monotonic() - started < STOPS_WITHIN_S and server.requests == 1


def test_an_unreachable_server_is_transient_and_named(tmp_path: Path) -> None:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        url = f"http://127.0.0.1:{sock.getsockname()[1]}"  # bound, not listening
        with RobotClient(url, "tfr_x") as client:
            result = deliver("state", lambda: client.report_state(7, JobStatus.RUNNING), 1.5, "")
    assert isinstance(result, ServerUnreachable) and url in str(result)


def test_a_request_the_server_would_refuse_is_refused_unsent(server: SocketServer) -> None:
    with RobotClient(server.url, "tfr_x") as client, pytest.raises(ApiError) as error:
        client.report_progress(7, episode=-1, step=0, episode_length=10)
    assert error.value.status_code == 422
    assert server.requests == 0
