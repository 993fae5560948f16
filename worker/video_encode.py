"""H.264 MP4 files from RGB frames, with PyAV (``av``, from pip: it bundles its own
FFmpeg and libx264, so no system ffmpeg is needed).

Frames are streamed: :meth:`Mp4Writer.write` hands each frame to the encoder and only
the encoder's few frames of look-ahead are held, however long the video. The file is
written next to its final name and renamed when complete, so a reader (the job's
artifacts, a browser) never sees half a video; ``movflags=faststart`` puts the index in
front, so a browser starts playing before the whole file has arrived.
"""

from __future__ import annotations

import contextlib
import os
from fractions import Fraction
from pathlib import Path
from types import TracebackType

import av
import numpy as np
from av.video.stream import VideoStream

CODEC = "libx264"
#: the only pixel format every browser plays; it halves the colour resolution, hence
#: even frame sizes
PIXEL_FORMAT = "yuv420p"
#: x264 constant quality (23 is its default; higher is smaller and blurrier): the arena's
#: flat colours and the overlay's text stay legible at 28
DEFAULT_CRF = 28
#: encoding is cheap beside the software rendering of the frames
DEFAULT_PRESET = "veryfast"
#: one encoder thread: the renderer shares the host with a robot's control loop, and
#: x264's default (one thread per core plus look-ahead) would take every core it sees
DEFAULT_THREADS = 1


class Mp4Writer:
    """Writes an H.264 MP4 frame by frame; use as a context manager.

    Frames are ``(height, width, 3)`` uint8 RGB arrays of the size given here; width and
    height must be even (yuv420p). Leaving the ``with`` block by an exception deletes
    the partial file."""

    def __init__(
        self,
        path: Path,
        width: int,
        height: int,
        fps: float,
        crf: int = DEFAULT_CRF,
        preset: str = DEFAULT_PRESET,
        threads: int = DEFAULT_THREADS,
    ) -> None:
        if width <= 0 or height <= 0 or width % 2 or height % 2:
            raise ValueError(f"frame size {width}x{height} must be positive and even (yuv420p)")
        if fps <= 0:
            raise ValueError(f"fps must be positive, not {fps}")
        self.path = Path(path)
        self.width = width
        self.height = height
        self.n_frames = 0
        self._partial = self.path.with_name(self.path.name + ".partial")
        self._container = av.open(
            str(self._partial), mode="w", format="mp4", options={"movflags": "faststart"}
        )
        try:
            stream = self._container.add_stream(CODEC, rate=Fraction(fps).limit_denominator(1000))
            assert isinstance(stream, VideoStream)
            self._stream = stream
            self._stream.width = width
            self._stream.height = height
            self._stream.pix_fmt = PIXEL_FORMAT
            self._stream.thread_count = threads
            self._stream.options = {"crf": str(crf), "preset": preset}
        except BaseException:
            self._abandon()
            raise

    def write(self, frame: np.ndarray) -> None:
        """Encode one RGB frame."""
        if frame.shape != (self.height, self.width, 3) or frame.dtype != np.uint8:
            raise ValueError(
                f"frame of shape {frame.shape} and dtype {frame.dtype}; expected "
                f"{(self.height, self.width, 3)} uint8"
            )
        video_frame = av.VideoFrame.from_ndarray(frame, format="rgb24")
        for packet in self._stream.encode(video_frame):
            self._container.mux(packet)
        self.n_frames += 1

    def close(self) -> Path:
        """Flush the encoder, finish the file and give it its name."""
        for packet in self._stream.encode(None):
            self._container.mux(packet)
        self._container.close()
        os.replace(self._partial, self.path)
        return self.path

    def _abandon(self) -> None:
        with contextlib.suppress(Exception):
            self._container.close()
        with contextlib.suppress(OSError):
            self._partial.unlink()

    def __enter__(self) -> Mp4Writer:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc is None:
            self.close()
        else:
            self._abandon()
