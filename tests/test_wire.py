"""The wire protocol over real pipes: round trips, limits, broken peers, large frames."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from trifinger_cluster.policy_interface.spaces import IMAGE_SHAPE
from trifinger_cluster.policy_interface.wire import (
    FLAG_IMAGES,
    HEADER,
    MAGIC,
    MAX_CONTROL_PAYLOAD_BYTES,
    MAX_PAYLOAD_BYTES,
    Channel,
    ChannelClosed,
    ChannelStopped,
    ChannelTimeout,
    Frame,
    FrameKind,
    ProtocolError,
)

#: how long a timeout, a deadline or a stop may take here to end a wait that would
#: otherwise last for ever (or until a 30 or 60 s timeout): a wide margin for a loaded
#: machine; the property is that it acts, not how fast (bench/wire_roundtrip.py times
#: the wire)
ENDS_WITHIN_S = 10.0


@pytest.fixture
def pipe_pair() -> Iterator[tuple[Channel, Channel]]:
    """Two channels joined by two pipes: (a, b); what a sends, b receives and back."""
    a_to_b_r, a_to_b_w = os.pipe()
    b_to_a_r, b_to_a_w = os.pipe()
    a = Channel(b_to_a_r, a_to_b_w)
    b = Channel(a_to_b_r, b_to_a_w)
    yield a, b
    a.close()
    b.close()


def raw_frame(kind: int, length: int, magic: bytes = MAGIC, step: int = 0) -> bytes:
    return HEADER.pack(magic, kind, 0, step, length)


def test_header_is_twelve_bytes():
    assert HEADER.size == 12


def test_control_frames_round_trip(pipe_pair):
    a, b = pipe_pair
    a.send_json(FrameKind.HELLO, {"task": "push", "class_path": "a.B", "episode_length": 750})
    a.send(FrameKind.RESET, step=3)
    a.send(FrameKind.SHUTDOWN)
    hello = b.recv(1.0)
    assert hello.kind is FrameKind.HELLO
    assert hello.json() == {"task": "push", "class_path": "a.B", "episode_length": 750}
    reset = b.recv(1.0)
    assert (reset.kind, reset.step, reset.payload) == (FrameKind.RESET, 3, b"")
    assert b.recv(1.0).kind is FrameKind.SHUTDOWN
    b.send_json(FrameKind.READY, {"flatten_obs": True, "image_obs": False}, step=0)
    assert a.recv(1.0).json() == {"flatten_obs": True, "image_obs": False}


def test_array_frames_round_trip_bit_exact(pipe_pair):
    a, b = pipe_pair
    flat = np.random.default_rng(0).normal(size=97)
    flat[5] = np.nan
    flat[6] = -0.0
    a.send_arrays(FrameKind.OBSERVATION, 749, flat)
    frame = b.recv(1.0)
    assert frame.kind is FrameKind.OBSERVATION and frame.step == 749 and frame.flags == 0
    received = np.frombuffer(frame.payload, dtype=np.float64)
    assert received.tobytes() == flat.tobytes()
    # Non-contiguous input is sent as its values, not its memory.
    action = np.arange(18, dtype=np.float64)[::2]
    b.send_arrays(FrameKind.ACTION, 749, action)
    back = a.recv(1.0)
    np.testing.assert_array_equal(np.frombuffer(back.payload, dtype=np.float64), action)


def test_step_numbers_use_the_full_u32(pipe_pair):
    a, b = pipe_pair
    a.send(FrameKind.RESET, step=2**32 - 1)
    assert b.recv(1.0).step == 2**32 - 1


def test_oversized_payload_is_rejected_before_it_is_read(pipe_pair):
    a, b = pipe_pair
    # Only the header is written: the receiver must refuse by the declared length.
    os.write(a.write_fd, raw_frame(FrameKind.ACTION, MAX_PAYLOAD_BYTES + 1))
    with pytest.raises(ProtocolError, match="exceeds"):
        b.recv(1.0)


def test_small_limit_of_a_channel_is_enforced():
    # One pipe, both ends on one channel: it receives what it sends.
    r, w = os.pipe()
    loopback = Channel(r, w, max_payload=100)
    try:
        loopback.send(FrameKind.ACTION, payload=b"x" * 100)
        assert loopback.recv(1.0).payload == b"x" * 100
        loopback.send(FrameKind.ACTION, payload=b"x" * 101)
        with pytest.raises(ProtocolError, match="ACTION frame of 101 bytes exceeds 100"):
            loopback.recv(1.0)
    finally:
        loopback.close()


@pytest.mark.parametrize("kind", [FrameKind.READY, FrameKind.ERROR])
def test_control_frames_from_the_policy_are_bounded_tighter(pipe_pair, kind):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(kind, MAX_CONTROL_PAYLOAD_BYTES + 1))
    with pytest.raises(ProtocolError, match=f"{kind.name} frame of"):
        b.recv(1.0)


def test_bad_magic(pipe_pair):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(FrameKind.ACTION, 0, magic=b"XX"))
    with pytest.raises(ProtocolError, match="bad frame magic b'XX'"):
        b.recv(1.0)


def test_unknown_kind(pipe_pair):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(200, 0))
    with pytest.raises(ProtocolError, match="unknown frame kind 200"):
        b.recv(1.0)


def test_eof_is_channel_closed(pipe_pair):
    a, b = pipe_pair
    os.close(a.write_fd)
    with pytest.raises(ChannelClosed):
        b.recv(1.0)


def test_eof_in_the_middle_of_a_frame_is_channel_closed(pipe_pair):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(FrameKind.ACTION, 72) + b"\0" * 10)
    os.close(a.write_fd)
    with pytest.raises(ChannelClosed):
        b.recv(1.0)


def test_eof_in_the_header_is_channel_closed(pipe_pair):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(FrameKind.ACTION, 0)[:5])
    os.close(a.write_fd)
    with pytest.raises(ChannelClosed):
        b.recv(1.0)


def test_sending_to_a_closed_peer_is_channel_closed(pipe_pair):
    a, b = pipe_pair
    os.close(b.read_fd)
    with pytest.raises(ChannelClosed):
        a.send(FrameKind.SHUTDOWN)


def test_timeout_when_nothing_arrives(pipe_pair):
    _, b = pipe_pair
    started = time.monotonic()
    with pytest.raises(ChannelTimeout):
        b.recv(0.1)
    assert 0.09 <= time.monotonic() - started < ENDS_WITHIN_S
    assert not b.poll(0.0)


def test_timeout_covers_a_frame_that_stops_halfway(pipe_pair):
    a, b = pipe_pair
    os.write(a.write_fd, raw_frame(FrameKind.ACTION, 72) + b"\0" * 8)
    with pytest.raises(ChannelTimeout):
        b.recv(0.1)


def test_poll_sees_a_frame(pipe_pair):
    a, b = pipe_pair
    assert not b.poll(0.01)
    a.send(FrameKind.ACK)
    assert b.poll(0.5)
    assert b.recv(0.5).kind is FrameKind.ACK


def test_poll_waits_a_sub_millisecond_timeout_in_full(pipe_pair):
    # the realtime clock waits for an action until the next tick, under a millisecond:
    # rounded down to whole milliseconds that wait would be a busy loop
    _, b = pipe_pair
    started = time.perf_counter()
    assert not b.poll(0.0006)
    assert time.perf_counter() - started >= 0.0006


def test_poll_returns_when_the_frame_arrives_not_at_its_timeout(pipe_pair):
    a, b = pipe_pair
    writer = threading.Timer(0.05, a.send, (FrameKind.ACK,))
    writer.start()
    started = time.monotonic()
    try:
        assert b.poll(30.0)
    finally:
        writer.join()
    assert time.monotonic() - started < ENDS_WITHIN_S
    assert b.recv(0.5).kind is FrameKind.ACK


def test_poll_sees_the_peer_close():
    read_fd, write_fd = os.pipe()
    reply_r, reply_w = os.pipe()
    b = Channel(read_fd, reply_w)
    os.close(write_fd)
    try:
        assert b.poll(5.0)
        with pytest.raises(ChannelClosed):
            b.recv(0.5)
    finally:
        b.close()
        os.close(reply_r)


def test_poll_of_an_fd_beyond_select_range(pipe_pair):
    a, b = pipe_pair
    high_fd = os.dup2(b.read_fd, 1500)
    try:
        high = Channel(high_fd, os.dup(b.write_fd))
        assert not high.poll(0.0006)
        a.send(FrameKind.ACK)
        assert high.poll(0.5)
        assert high.recv(0.5).kind is FrameKind.ACK
    finally:
        os.close(high.write_fd)
        os.close(high_fd)


def _observation_with_images() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(1)
    flat = rng.normal(size=97)
    images = rng.integers(0, 256, size=IMAGE_SHAPE, dtype=np.uint8)
    return flat, images


def test_image_frames_through_a_pipe_with_a_reader_thread(pipe_pair):
    a, b = pipe_pair
    flat, images = _observation_with_images()
    assert 600_000 < flat.nbytes + images.nbytes < MAX_PAYLOAD_BYTES  # ~656 KB
    received: list[Frame] = []
    errors: list[BaseException] = []

    def reader() -> None:
        try:
            for _ in range(3):
                received.append(b.recv(10.0))
        except BaseException as error:  # reported by the main thread
            errors.append(error)

    thread = threading.Thread(target=reader)
    thread.start()
    for step in range(3):
        a.send_arrays(FrameKind.OBSERVATION, step, flat, images, flags=FLAG_IMAGES)
    thread.join(20)
    assert not thread.is_alive() and not errors, errors
    for step, frame in enumerate(received):
        assert frame.step == step and frame.flags & FLAG_IMAGES
        assert len(frame.payload) == flat.nbytes + images.nbytes
        got_flat = np.frombuffer(frame.payload, dtype=np.float64, count=97)
        got_images = np.frombuffer(frame.payload, dtype=np.uint8, offset=flat.nbytes)
        np.testing.assert_array_equal(got_flat, flat)
        np.testing.assert_array_equal(got_images.reshape(IMAGE_SHAPE), images)


ECHO_CHILD = textwrap.dedent(
    """
    import sys
    from trifinger_cluster.policy_interface.wire import Channel, FrameKind
    channel = Channel(int(sys.argv[1]), int(sys.argv[2]))
    while True:
        frame = channel.recv(20.0)
        if frame.kind is FrameKind.SHUTDOWN:
            break
        channel.send(FrameKind.ACTION, frame.step, frame.payload[::-1], flags=frame.flags)
    """
)


def test_image_frames_to_another_process_and_back():
    to_child_r, to_child_w = os.pipe()
    from_child_r, from_child_w = os.pipe()
    child = subprocess.Popen(
        [sys.executable, "-c", ECHO_CHILD, str(to_child_r), str(from_child_w)],
        pass_fds=(to_child_r, from_child_w),
    )
    os.close(to_child_r)
    os.close(from_child_w)
    channel = Channel(from_child_r, to_child_w)
    try:
        flat, images = _observation_with_images()
        expected = (flat.tobytes() + images.tobytes())[::-1]
        for step in range(3):
            channel.send_arrays(FrameKind.OBSERVATION, step, flat, images, flags=FLAG_IMAGES)
            frame = channel.recv(20.0)
            assert frame.kind is FrameKind.ACTION and frame.step == step
            assert frame.flags == FLAG_IMAGES
            assert frame.payload == expected
        channel.send(FrameKind.SHUTDOWN)
        assert child.wait(10) == 0
        # The child is gone: its end of the pipe is closed.
        with pytest.raises(ChannelClosed):
            channel.recv(5.0)
    finally:
        if child.poll() is None:
            child.kill()
            child.wait()
        channel.close()


# -- deadlines: a peer that stops reading or writing never holds the other side ----------


def _fill_the_pipe(channel: Channel) -> int:
    """Send small frames until the pipe takes no more; the number of frames sent."""
    sent = 0
    while True:
        try:
            channel.send(FrameKind.ACK, sent, deadline=time.monotonic())
        except ChannelTimeout:
            return sent
        sent += 1


def test_the_write_fd_is_non_blocking(pipe_pair):
    a, b = pipe_pair
    assert not os.get_blocking(a.write_fd)
    assert not os.get_blocking(b.write_fd)
    # reads stay blocking: they always wait in poll first when they have a deadline
    assert os.get_blocking(a.read_fd)


def test_a_send_to_a_peer_that_stopped_reading_ends_at_its_deadline(pipe_pair):
    a, b = pipe_pair
    sent = _fill_the_pipe(a)
    assert sent > 100  # 12-byte frames in a 64 KiB pipe
    started = time.monotonic()
    with pytest.raises(ChannelTimeout):
        a.send(FrameKind.ACK, deadline=started + 0.2)
    assert 0.2 <= time.monotonic() - started < ENDS_WITHIN_S
    # the frames that went in are whole
    assert b.recv(1.0).kind is FrameKind.ACK


def test_a_frame_larger_than_the_pipe_is_cut_off_by_the_deadline(pipe_pair):
    a, _ = pipe_pair
    flat, images = _observation_with_images()
    started = time.monotonic()
    with pytest.raises(ChannelTimeout, match="bytes left"):
        a.send_arrays(
            FrameKind.OBSERVATION, 0, flat, images, flags=FLAG_IMAGES, deadline=started + 0.2
        )
    assert 0.2 <= time.monotonic() - started < ENDS_WITHIN_S


def test_should_stop_interrupts_a_blocked_send(pipe_pair):
    a, _ = pipe_pair
    _fill_the_pipe(a)
    looks = []

    def should_stop() -> bool:
        looks.append(time.monotonic())
        return len(looks) >= 3

    started = time.monotonic()
    with pytest.raises(ChannelStopped):
        a.send(FrameKind.ACK, deadline=started + 60.0, should_stop=should_stop)
    # looked at every STOP_CHECK_INTERVAL_S, not only at the deadline
    assert len(looks) == 3
    assert looks[-1] - started < ENDS_WITHIN_S


def test_should_stop_interrupts_a_recv_without_deadline(pipe_pair):
    _, b = pipe_pair
    looks = []

    def should_stop() -> bool:
        looks.append(1)
        return len(looks) >= 2

    with pytest.raises(ChannelStopped):
        b.recv(should_stop=should_stop)
    assert len(looks) == 2


def test_should_stop_is_not_asked_while_frames_flow(pipe_pair):
    a, b = pipe_pair

    def should_stop() -> bool:
        raise AssertionError("looked at the stop predicate with a frame waiting")

    a.send(FrameKind.ACK, 1, should_stop=should_stop)
    assert b.recv(should_stop=should_stop).step == 1


def test_recv_goes_on_with_a_frame_after_a_timeout(pipe_pair):
    a, b = pipe_pair
    whole = raw_frame(FrameKind.ACTION, 72, step=5) + b"\1" * 72
    os.write(a.write_fd, whole[:20])
    with pytest.raises(ChannelTimeout):
        b.recv(0.05)
    os.write(a.write_fd, whole[20:])
    frame = b.recv(1.0)
    assert (frame.kind, frame.step, frame.payload) == (FrameKind.ACTION, 5, b"\1" * 72)


def test_a_frame_there_by_the_deadline_is_still_read(pipe_pair):
    a, b = pipe_pair
    a.send(FrameKind.ACK, 9)
    assert b.recv(deadline=time.monotonic() - 1.0).step == 9


def test_send_arrays_to_a_closed_reader_is_channel_closed(pipe_pair):
    a, b = pipe_pair
    os.close(b.read_fd)
    with pytest.raises(ChannelClosed):
        a.send_arrays(FrameKind.OBSERVATION, 0, np.zeros(97), deadline=time.monotonic() + 1.0)


def test_close_closes_each_fd_once(tmp_path):
    r1, w1 = os.pipe()
    channel = Channel(r1, w1)
    channel.close()
    # Another file of this process gets one of the freed numbers (here: exactly it).
    path = tmp_path / "innocent"
    path.write_text("mine")
    opened = os.open(path, os.O_RDONLY)
    if opened != r1:  # the lowest free number may be that one already
        os.dup2(opened, r1)
        os.close(opened)
    try:
        channel.close()
        assert os.pread(r1, 4, 0) == b"mine"
    finally:
        os.close(r1)
    assert (channel.read_fd, channel.write_fd) == (-1, -1)
