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

Deadlines. The peer may stop reading, stop writing or write garbage at any moment, so
no call may wait on it for longer than its caller allows:

* A channel's write fd is non-blocking. A frame that fits the pipe goes out in one
  ``writev``; the rest of a frame that does not waits for room with ``poll(POLLOUT)``.
* ``send``, ``send_arrays`` and ``recv`` take a ``deadline`` (``time.monotonic()``);
  past it they raise :class:`ChannelTimeout`, also in the middle of a frame. A frame
  cut off by a timeout stays half written (or half read): after a send timeout the
  stream is out of step and the caller must give up on the peer.
* They also take ``should_stop``, looked at every :data:`STOP_CHECK_INTERVAL_S` while
  they wait; once it is true they raise :class:`ChannelStopped`.
* Without ``deadline`` and ``should_stop`` they wait as long as the peer takes: only
  the policy process, which its worker can always kill, waits like that.
"""

from __future__ import annotations

import contextlib
import enum
import json
import math
import os
import select
import struct
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

HEADER = struct.Struct("<2sBBII")
MAGIC = b"TF"
PROTOCOL_VERSION = 1
#: Images are only sent when the camera produced a new frame (10 Hz, not 50 Hz).
FLAG_IMAGES = 0x01
#: an OBSERVATION before the first episode whose action is thrown away; its step is
#: the warm-up call's index
FLAG_WARM_UP = 0x02
#: Upper bound of any payload; a flat observation plus three images is ~0.66 MB.
MAX_PAYLOAD_BYTES = 4 * 1024 * 1024
#: One read takes up to this much; enough for any frame but an image observation.
_READ_SIZE = 4096
#: Control frames (JSON) from the policy side are small; bound what we accept.
MAX_CONTROL_PAYLOAD_BYTES = 64 * 1024
#: A wait with a ``should_stop`` looks at it at least this often, so a cancel acts
#: within a fraction of a second even while the peer never answers.
STOP_CHECK_INTERVAL_S = 0.1
#: select() takes fds below FD_SETSIZE only
_SELECT_FD_LIMIT = 1024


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
    """The peer did not take or give a frame by the deadline."""


class ChannelStopped(Exception):
    """The waiter's ``should_stop`` turned true while it waited on the peer."""


@dataclass
class Frame:
    kind: FrameKind
    flags: int
    step: int
    payload: bytes

    def json(self) -> Any:
        return json.loads(self.payload.decode("utf-8"))


StopPredicate = Callable[[], bool] | None


def _wait(
    poller: select.poll, deadline: float | None, should_stop: StopPredicate, timeout_message: str
) -> None:
    """Return once ``poller`` reports its fd; raise ChannelTimeout past ``deadline``,
    ChannelStopped once ``should_stop()`` is true."""
    while True:
        if deadline is None:
            timeout_s = None if should_stop is None else STOP_CHECK_INTERVAL_S
        else:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                # a last look: what is there by the deadline still counts
                if poller.poll(0):
                    return
                raise ChannelTimeout(timeout_message)
            timeout_s = remaining if should_stop is None else min(remaining, STOP_CHECK_INTERVAL_S)
        # Round up: poll counts whole milliseconds, and rounding down would spin.
        if poller.poll(None if timeout_s is None else math.ceil(timeout_s * 1000)):
            return
        if should_stop is not None and should_stop():
            raise ChannelStopped("stopped while waiting on the other side")


class Channel:
    """One end of the two-pipe connection. Not thread-safe; one reader, one writer.

    Sets its write fd non-blocking (see the module docstring on deadlines)."""

    def __init__(self, read_fd: int, write_fd: int, max_payload: int = MAX_PAYLOAD_BYTES) -> None:
        self.read_fd = read_fd
        self.write_fd = write_fd
        self.max_payload = max_payload
        self._poller = select.poll()
        self._poller.register(read_fd, select.POLLIN | select.POLLHUP | select.POLLERR)
        # A blocking write to a peer that stopped reading would wait forever, past any
        # deadline; non-blocking, a full pipe is a poll for room that can time out.
        os.set_blocking(write_fd, False)
        self._write_poller = select.poll()
        self._write_poller.register(write_fd, select.POLLOUT | select.POLLERR)
        #: bytes read but not yet returned as frames
        self._pending = bytearray()
        self._closed = False

    # -- sending -------------------------------------------------------------------
    def send(
        self,
        kind: FrameKind,
        step: int = 0,
        payload: bytes | memoryview = b"",
        flags: int = 0,
        *,
        deadline: float | None = None,
        should_stop: StopPredicate = None,
    ) -> None:
        header = HEADER.pack(MAGIC, kind, flags, step, len(payload))
        pieces = [header, payload] if len(payload) else [header]
        self._write(pieces, HEADER.size + len(payload), deadline, should_stop)

    def send_json(
        self,
        kind: FrameKind,
        document: Any,
        step: int = 0,
        *,
        deadline: float | None = None,
        should_stop: StopPredicate = None,
    ) -> None:
        payload = json.dumps(document).encode("utf-8")
        self.send(kind, step, payload, deadline=deadline, should_stop=should_stop)

    def send_arrays(
        self,
        kind: FrameKind,
        step: int,
        *arrays: np.ndarray,
        flags: int = 0,
        deadline: float | None = None,
        should_stop: StopPredicate = None,
    ) -> None:
        buffers = [memoryview(np.ascontiguousarray(a).data).cast("B") for a in arrays]
        length = sum(len(b) for b in buffers)
        header = HEADER.pack(MAGIC, kind, flags, step, length)
        self._write([header, *buffers], HEADER.size + length, deadline, should_stop)

    def _write(
        self,
        pieces: Sequence[bytes | memoryview],
        total: int,
        deadline: float | None,
        should_stop: StopPredicate,
    ) -> None:
        # The hot path is this one writev: a frame of at most PIPE_BUF bytes into a pipe
        # with room goes whole (and atomically).
        try:
            written = os.writev(self.write_fd, pieces)
        except BlockingIOError:
            written = 0
        except BrokenPipeError:
            raise ChannelClosed("the other side closed the channel") from None
        if written < total:
            # The pipe is full (the peer is slow or stopped reading) or the frame is
            # larger than the room in it (images): wait for room, bounded.
            rest = memoryview(b"".join(pieces))[written:]
            self._write_rest(rest, deadline, should_stop)

    def _write_rest(
        self, view: memoryview, deadline: float | None, should_stop: StopPredicate
    ) -> None:
        while view:
            _wait(
                self._write_poller,
                deadline,
                should_stop,
                f"the other side took no more of the frame ({len(view)} bytes left)",
            )
            try:
                n = os.write(self.write_fd, view)
            except BlockingIOError:
                continue
            except BrokenPipeError:
                raise ChannelClosed("the other side closed the channel") from None
            view = view[n:]

    # -- receiving -----------------------------------------------------------------
    def poll(self, timeout_s: float | None) -> bool:
        """True when a frame (or end of stream) is ready to read within ``timeout_s``.

        Waits to the microsecond: the realtime clock waits for an action until the next
        tick, less than poll()'s whole millisecond, and the write wakes it at once."""
        if timeout_s is None:
            return bool(self._poller.poll(None))
        timeout_s = max(0.0, timeout_s)
        if self.read_fd < _SELECT_FD_LIMIT:
            readable, _, _ = select.select([self.read_fd], [], [], timeout_s)
            return bool(readable)
        # select() cannot take this fd: whole milliseconds, rounded down (never late)
        return bool(self._poller.poll(int(timeout_s * 1000)))

    def recv(
        self,
        timeout_s: float | None = None,
        *,
        deadline: float | None = None,
        should_stop: StopPredicate = None,
    ) -> Frame:
        """Read one frame by ``deadline`` (or within ``timeout_s``, whichever is first);
        raise ChannelTimeout, ChannelStopped, ChannelClosed or ProtocolError.

        A timeout or stop keeps what was read of the frame: a later call goes on with it."""
        if timeout_s is not None:
            until = time.monotonic() + timeout_s
            deadline = until if deadline is None else min(deadline, until)
        self._fill(HEADER.size, deadline, should_stop)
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
        self._fill(end, deadline, should_stop)
        payload = bytes(self._pending[HEADER.size : end])
        del self._pending[:end]
        return Frame(frame_kind, flags, step, payload)

    def _fill(self, size: int, deadline: float | None, should_stop: StopPredicate) -> None:
        """Buffer at least ``size`` bytes. A small frame arrives whole (one writev of
        at most PIPE_BUF bytes is atomic), so one read usually brings header and payload."""
        while len(self._pending) < size:
            if deadline is not None or should_stop is not None:
                _wait(self._poller, deadline, should_stop, "no answer from the other side in time")
            chunk = os.read(self.read_fd, max(size - len(self._pending), _READ_SIZE))
            if not chunk:
                raise ChannelClosed("the other side closed the channel")
            self._pending += chunk

    def close(self) -> None:
        """Close both fds, once. Later calls do nothing: by then the numbers may belong
        to other files of this process, which a second close would take away."""
        if self._closed:
            return
        self._closed = True
        self._poller.unregister(self.read_fd)
        self._write_poller.unregister(self.write_fd)
        for fd in dict.fromkeys((self.read_fd, self.write_fd)):
            with contextlib.suppress(OSError):
                os.close(fd)
        # Any later use fails loudly (EBADF) instead of touching a reused number.
        self.read_fd = self.write_fd = -1
