"""``/favicon.ico``: every browser asks for it unprompted; a 404 there is an error in the
console of every dashboard page. Served from an icon drawn in ``server/favicon.py``.

The browser test reuses the real-browser harness ``browser_harness`` (Debian's
chromium driven by Playwright, against uvicorn on a free port).
"""

from __future__ import annotations

import struct
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import pytest
import server_fixtures as sf
from browser_harness import (  # noqa: F401 (the fixtures browser, live)
    TIMEOUT_MS,
    Live,
    browser,
    live,
)
from migrated_db import migrate
from playwright.sync_api import Browser
from served_app import serve_in_thread
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.favicon import SIZE


def _png_pixels(png: bytes) -> tuple[int, int, bytes]:
    """Width, height and the raw scanlines of an 8-bit RGBA PNG (no decoder needed)."""
    assert png.startswith(b"\x89PNG\r\n\x1a\n")
    offset, idat, width, height = 8, b"", 0, 0
    while offset < len(png):
        (length,) = struct.unpack(">I", png[offset : offset + 4])
        kind = png[offset + 4 : offset + 8]
        data = png[offset + 8 : offset + 8 + length]
        (crc,) = struct.unpack(">I", png[offset + 8 + length : offset + 12 + length])
        assert crc == zlib.crc32(kind + data), kind
        if kind == b"IHDR":
            width, height, depth, colour = struct.unpack(">IIBB", data[:10])
            assert (depth, colour) == (8, 6)
        elif kind == b"IDAT":
            idat += data
        offset += 12 + length
    return width, height, zlib.decompress(idat)


def test_favicon_ico_is_an_icon(live: Live) -> None:  # noqa: F811
    response = live.http.get("/favicon.ico")
    assert response.status_code == 200
    assert response.headers["content-type"] == "image/x-icon"
    assert "max-age" in response.headers["cache-control"]
    ico = response.content
    reserved, kind, count = struct.unpack("<HHH", ico[:6])
    assert (reserved, kind, count) == (0, 1, 1)
    width, height, _c, _r, _planes, bits, size, offset = struct.unpack("<BBBBHHII", ico[6:22])
    assert (width, height, bits) == (SIZE, SIZE, 32)
    png = ico[offset : offset + size]
    assert offset + size == len(ico)
    png_width, png_height, rows = _png_pixels(png)
    assert (png_width, png_height) == (SIZE, SIZE)
    assert len(rows) == SIZE * (1 + 4 * SIZE)
    # not blank: opaque in the middle, transparent in the rounded corners
    centre = SIZE // 2
    stride = 1 + 4 * SIZE
    assert rows[centre * stride + 1 + 4 * centre + 3] == 255
    assert rows[1 + 3] == 0


def test_the_svg_icon_is_served_too(live: Live) -> None:  # noqa: F811
    response = live.http.get("/dashboard/static/favicon.svg")
    assert response.status_code == 200
    assert response.headers["content-type"].startswith("image/svg+xml")
    assert response.text.lstrip().startswith("<svg")


class RequestLog:
    """ASGI middleware: the path and status of every HTTP response the server sent.

    The browser fetches ``/favicon.ico`` itself, outside the page: neither the page's
    network events nor its console show it to Playwright, so the server tells."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        self.responses: list[tuple[str, int]] = []

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return

        async def logged(message: Message) -> None:
            if message["type"] == "http.response.start":
                self.responses.append((scope["path"], message["status"]))
            await send(message)

        await self.app(scope, receive, logged)


@pytest.fixture
def logged_server(tmp_path: Path) -> Iterator[tuple[str, RequestLog]]:
    """The API server as ``browser_harness.live`` starts it, with a RequestLog."""
    url = f"sqlite:///{tmp_path / 'server.db'}"
    settings = sf.test_settings(url, tmp_path / "artifacts")
    migrate(url)
    db = Database(url)
    log = RequestLog(create_app(settings, db))
    with serve_in_thread(log) as url:
        yield url, log
    db.dispose()


def test_dashboard_pages_load_without_a_404(
    logged_server: tuple[str, RequestLog],
    browser: Browser,  # noqa: F811
) -> None:
    base, log = logged_server
    page = browser.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    console_errors: list[str] = []
    page.on("console", lambda m: console_errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda error: console_errors.append(str(error)))
    for path in ("/dashboard", "/dashboard/jobs/1"):
        page.goto(f"{base}{path}", wait_until="load")
        page.wait_for_load_state("networkidle")
    # the pages link the SVG; a browser that ignores the link asks for /favicon.ico
    icons = ("/dashboard/static/favicon.svg", "/favicon.ico")
    deadline = time.monotonic() + TIMEOUT_MS / 1000
    while not any(p in icons for p, _ in log.responses):
        assert time.monotonic() < deadline, f"no request for an icon: {log.responses}"
        time.sleep(0.1)
    page.close()
    assert all(s == 200 for p, s in log.responses if p in icons), log.responses
    failed = [(p, s) for p, s in log.responses if s >= 400]
    assert not failed, failed
    assert not console_errors, console_errors
