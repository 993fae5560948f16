"""The dashboard's icon, drawn here: a blue cube between three fingertips on the header's
dark square. ``favicon_ico()`` is ``/favicon.ico`` (a 32x32 PNG in an ICO container, the
one every browser asks for unprompted); ``dashboard/favicon.svg`` is the same drawing
as a vector. No image file is downloaded or checked in as binary.
"""

from __future__ import annotations

import functools
import math
import struct
import zlib

SIZE = 32
_SUPERSAMPLE = 4
_BACKGROUND = (0x1D, 0x24, 0x30)  # the header's colour
_CUBE = (0x2F, 0x6F, 0xDF)  # --accent
_TIPS = ((0x1F, 0x8A, 0x4C), (0xC7, 0x77, 0x00), (0xC6, 0x2F, 0x2F))  # --ok, --warn, --bad
# Geometry in a 32x32 box (the SVG uses the same numbers).
_CORNER_RADIUS = 6.0
_CUBE_HALF = 5.0
_TIP_RADIUS = 4.0
_TIP_DISTANCE = 10.5
_TIP_ANGLES_DEG = (-90.0, 30.0, 150.0)  # one above the cube, two below it


def _tip_centres() -> list[tuple[float, float]]:
    c = SIZE / 2
    return [
        (
            c + _TIP_DISTANCE * math.cos(math.radians(a)),
            c + _TIP_DISTANCE * math.sin(math.radians(a)),
        )
        for a in _TIP_ANGLES_DEG
    ]


def _colour_at(x: float, y: float) -> tuple[int, int, int, int]:
    """The colour of the drawing at a point (RGBA, alpha 0 outside the rounded square)."""
    r = _CORNER_RADIUS
    # distance outside the rounded square's corner circles
    dx = max(r - x, 0.0, x - (SIZE - r))
    dy = max(r - y, 0.0, y - (SIZE - r))
    if dx * dx + dy * dy > r * r:
        return (0, 0, 0, 0)
    for (tx, ty), colour in zip(_tip_centres(), _TIPS, strict=True):
        if (x - tx) ** 2 + (y - ty) ** 2 <= _TIP_RADIUS**2:
            return (*colour, 255)
    c = SIZE / 2
    if abs(x - c) <= _CUBE_HALF and abs(y - c) <= _CUBE_HALF:
        return (*_CUBE, 255)
    return (*_BACKGROUND, 255)


def _pixels() -> bytes:
    """SIZE x SIZE RGBA rows, top to bottom, anti-aliased by supersampling."""
    n = _SUPERSAMPLE
    rows = bytearray()
    for py in range(SIZE):
        for px in range(SIZE):
            samples = [
                _colour_at(px + (i + 0.5) / n, py + (j + 0.5) / n)
                for i in range(n)
                for j in range(n)
            ]
            alpha = sum(s[3] for s in samples)
            if alpha == 0:
                rows += b"\0\0\0\0"
                continue
            # colour weighted by alpha (no dark fringe at the rounded corners)
            rgb = [round(sum(s[k] * s[3] for s in samples) / alpha) for k in range(3)]
            rows += bytes((*rgb, round(alpha / len(samples))))
    return bytes(rows)


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def favicon_png() -> bytes:
    pixels = _pixels()
    stride = SIZE * 4
    raw = b"".join(b"\0" + pixels[y * stride : (y + 1) * stride] for y in range(SIZE))
    header = struct.pack(">IIBBBBB", SIZE, SIZE, 8, 6, 0, 0, 0)  # 8-bit RGBA
    return (
        b"\x89PNG\r\n\x1a\n"
        + _png_chunk(b"IHDR", header)
        + _png_chunk(b"IDAT", zlib.compress(raw, 9))
        + _png_chunk(b"IEND", b"")
    )


@functools.cache
def favicon_ico() -> bytes:
    """An ICO file holding one 32x32 PNG image (valid since Windows Vista, read by every
    browser)."""
    png = favicon_png()
    directory = struct.pack("<HHH", 0, 1, 1)  # reserved, type 1 = icon, one image
    entry = struct.pack("<BBBBHHII", SIZE, SIZE, 0, 0, 1, 32, len(png), 6 + 16)
    return directory + entry + png
