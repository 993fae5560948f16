"""The wire protocol between the control loop and the policy process.

Two pipes, one per direction, carry fixed binary frames: a 12-byte header and a
payload. Per-step frames hold raw float64 arrays (no pickle, no JSON); the rare
control frames (hello, ready, error) hold small JSON documents. The policy process
is untrusted, so every frame it sends is size-checked before it is read.

Header (little endian)::

    magic "TF" | kind u8 | flags u8 | step u32 | payload length u32

Session::

    loop   -> HELLO {task, class_path, episode_length}
    policy -> READY {flatten_obs, image_obs}        or ERROR {stage, message}
    loop   -> RESET                                  policy -> ACK (after policy.reset())
    loop   -> OBSERVATION step k: flat float64 [+ images uint8 when FLAG_IMAGES]
    policy -> ACTION step k: 9 x float64             or ERROR {stage, message}
    ...
    loop   -> SHUTDOWN
"""

from __future__ import annotations

import contextlib
import enum
import json
import os
import select
import struct
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

HEADER = struct.Struct("<2sBBII")
MAGIC = b"TF"
PROTOCOL_VERSION = 1
#: Images are only sent when the camera produced a new frame (10 Hz, not 50 Hz).
FLAG_IMAGES = 0x01
#: Upper bound of any payload; a flat observation plus three images is ~0.66 MB.
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
#: One read takes up to this much; enough for any frame but an image observation.
_READ_SIZE = 4096
#: Control frames (JSON) from the policy side are small; bound what we accept.
MAX_CONTROL_PAYLOAD_BYTES = 64 * 1024


class FrameKind(enum.IntEnum):
    HELLO = 1
    READY = 2
    RESET = 3
    ACK = 4
    OBSERVATION = 5
    ACTION = 6
    ERROR = 7
    SHUTDOWN = 8


class ProtocolError(RuntimeError):
    """The peer sent something that is not a valid frame."""


class ChannelClosed(ProtocolError):
    """The peer closed its end (it exited or crashed)."""


class ChannelTimeout(TimeoutError):
    """No frame arrived within the allowed time."""


@dataclass
class Frame:
    kind: FrameKind
    flags: int
    step: int
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload.decode("utf-8"))


class Channel:
    """One end of the two-pipe connection. Not thread-safe; one reader, one writer."""

    def __init__(self, read_fd: int, write_fd: int, max_payload: int = MAX_PAYLOAD_BYTES) -> None:
        self.read_fd = read_fd
        self.write_fd = write_fd
        self.max_payload = max_payload
        self._poller = select.poll()
        self._poller.register(read_fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        #: bytes read but not yet returned as frames
        self._pending = bytearray()

    # -- sending -------------------------------------------------------------------
    def send(
        self, kind: FrameKind, step: int = 0, payload: bytes | memoryview = b"", flags: int = 0
    ) -> None:
        header = HEADER.pack(MAGIC, kind, flags, step, len(payload))
        if len(payload) == 0:
            self._write_all(header)
        else:
            written = os.writev(self.write_fd, [header, payload])
            total = len(header) + len(payload)
            if written < total:
                # A large frame (images) may not fit the pipe buffer in one call.
                rest = memoryview(header + bytes(payload))[written:]
                self._write_all(rest)

    def send_json(self, kind: FrameKind, document: Any, step: int = 0) -> None:
        self.send(kind, step, json.dumps(document).encode("utf-8"))

    def send_arrays(self, kind: FrameKind, step: int, *arrays: np.ndarray, flags: int = 0) -> None:
        buffers = [memoryview(np.ascontiguousarray(a).data).cast("B") for a in arrays]
        length = sum(len(b) for b in buffers)
        header = HEADER.pack(MAGIC, kind, flags, step, length)
        pieces: list[bytes | memoryview] = [header, *buffers]
        written = os.writev(self.write_fd, pieces)
        if written < len(header) + length:
            joined = memoryview(b"".join(bytes(p) for p in pieces))[written:]
            self._write_all(joined)

    def _write_all(self, data: bytes | memoryview) -> None:
        view = memoryview(data)
        while view:
            try:
                n = os.write(self.write_fd, view)
            except BrokenPipeError:
                raise ChannelClosed("the other side closed the channel") from None
            view = view[n:]

    # -- receiving -----------------------------------------------------------------
    def poll(self, timeout_s: float | None) -> bool:
        """True when a frame (or end of stream) is ready to read within ``timeout_s``."""
        timeout_ms = None if timeout_s is None else max(0, int(timeout_s * 1000))
        return bool(self._poller.poll(timeout_ms))

    def recv(self, timeout_s: float | None = None) -> Frame:
        """Read one frame; raise ChannelTimeout, ChannelClosed or ProtocolError."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        self._fill(HEADER.size, deadline)
        magic, kind, flags, step, length = HEADER.unpack_from(self._pending)
        if magic != MAGIC:
            raise ProtocolError(f"bad frame magic {magic!r}")
        try:
            frame_kind = FrameKind(kind)
        except ValueError:
            raise ProtocolError(f"unknown frame kind {kind}") from None
        limit = self.max_payload
        if frame_kind in (FrameKind.READY, FrameKind.ERROR):
            limit = MAX_CONTROL_PAYLOAD_BYTES
        if length > limit:
            raise ProtocolError(f"{frame_kind.name} frame of {length} bytes exceeds {limit}")
        end = HEADER.size + length
        self._fill(end, deadline)
        payload = bytes(self._pending[HEADER.size : end])
        del self._pending[:end]
        return Frame(frame_kind, flags, step, payload)

    def _fill(self, size: int, deadline: float | None) -> None:
        """Buffer at least ``size`` bytes. A small frame arrives whole (one writev of
        at most PIPE_BUF bytes is atomic), so one read usually brings header and payload."""
        while len(self._pending) < size:
            if deadline is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0 or not self.poll(remaining):
                    raise ChannelTimeout("no answer from the policy process in time")
            chunk = os.read(self.read_fd, max(size - len(self._pending), _READ_SIZE))
            if not chunk:
                raise ChannelClosed("the other side closed the channel")
            self._pending += chunk

    def close(self) -> None:
        for fd in (self.read_fd, self.write_fd):
            with contextlib.suppress(OSError):
                os.close(fd)
