"""Capture a child's stdout/stderr into a file, capped in size.

A policy that prints a gigabyte must not fill the robot PC's disk, and must not block
either: past the cap the output is still read (and dropped), and the file says where
and how much was cut.
"""

from __future__ import annotations

import contextlib
import os
import threading
from pathlib import Path
from types import TracebackType

#: Default cap of each of user_stdout.txt, user_stderr.txt and build_output.txt.
DEFAULT_CAP_BYTES = 10 * 1024 * 1024
_CHUNK = 1 << 16


class CappedCapture:
    """Owns a pipe; the write end goes to the child, a thread drains the read end."""

    def __init__(self, path: Path, cap_bytes: int = DEFAULT_CAP_BYTES) -> None:
        self.path = Path(path)
        self.cap_bytes = cap_bytes
        self.written = 0
        self.dropped = 0
        #: set when the file could not be written (disk full); output is dropped from then
        self.write_error: OSError | None = None
        self._read_fd, self.write_fd = os.pipe()
        self._file = self.path.open("ab")
        self._thread = threading.Thread(
            target=self._drain, name=f"capture-{self.path.name}", daemon=True
        )
        self._thread.start()

    def _drain(self) -> None:
        while True:
            try:
                chunk = os.read(self._read_fd, _CHUNK)
            except OSError:
                break
            if not chunk:
                break
            room = 0 if self.write_error else max(0, self.cap_bytes - self.written)
            kept = chunk[:room]
            try:
                if kept:
                    self._file.write(kept)
                    self.written += len(kept)
                if len(kept) < len(chunk):
                    # once, where the first byte is dropped (also when the cap falls
                    # exactly on a chunk boundary)
                    if not self.dropped and not self.write_error:
                        note = f"\n[trifinger-cluster: output cut here at {self.cap_bytes} bytes]\n"
                        self._file.write(note.encode())
                    self.dropped += len(chunk) - len(kept)
                self._file.flush()
            except OSError as error:
                # A full disk must not stop the draining: the child would block on a
                # full pipe. Keep reading, drop the rest, say so at close if we can.
                self.write_error = error
                self.dropped += len(chunk)
        os.close(self._read_fd)

    def close_write_end(self) -> None:
        """Call once the child has the write end (after spawning it)."""
        if self.write_fd >= 0:
            os.close(self.write_fd)
            self.write_fd = -1

    def close(self, timeout_s: float = 10.0) -> None:
        self.close_write_end()
        self._thread.join(timeout_s)
        with contextlib.suppress(OSError):
            if self.dropped:
                reason = f" ({self.write_error})" if self.write_error else ""
                note = (
                    f"[trifinger-cluster: {self.dropped} more bytes of output were "
                    f"discarded{reason}]\n"
                )
                self._file.write(note.encode())
            self._file.close()

    def __enter__(self) -> CappedCapture:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()
