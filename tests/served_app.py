"""The real app served over real HTTP in a test: a free port, and uvicorn in a thread.

Tests that need a socket (browsers, the CLI, streams, scrapers, the fuzzer) share this
one way to start and stop the server, so a fix to it (a start timeout, signal handling)
lands everywhere at once.
"""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import uvicorn

LOCALHOST = "127.0.0.1"


def free_port() -> int:
    """A TCP port nothing listens on right now (the OS picks it)."""
    with socket.socket() as probe:
        probe.bind((LOCALHOST, 0))
        port: int = probe.getsockname()[1]
        return port


class _ThreadServer(uvicorn.Server):
    def install_signal_handlers(self) -> None:  # the test process keeps its own
        pass


@contextlib.contextmanager
def serve_in_thread(
    app: Any, *, port: int | None = None, name: str = "uvicorn", start_timeout_s: float = 30
) -> Iterator[str]:
    """Serve the ASGI ``app`` on ``port`` (a free one if ``None``) in a daemon thread;
    yields the base URL once uvicorn has started, and stops the server on exit."""
    port = free_port() if port is None else port
    server = _ThreadServer(uvicorn.Config(app, host=LOCALHOST, port=port, log_level="warning"))
    thread = threading.Thread(target=server.run, name=name, daemon=True)
    thread.start()
    deadline = time.monotonic() + start_timeout_s
    while not server.started:
        # uvicorn returns from run() when it cannot bind: say so instead of waiting
        assert thread.is_alive(), f"uvicorn stopped before it served on port {port}"
        assert time.monotonic() < deadline, f"uvicorn did not start in {start_timeout_s:g} s"
        time.sleep(0.05)
    try:
        yield f"http://{LOCALHOST}:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
