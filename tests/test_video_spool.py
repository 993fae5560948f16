"""The robot's video spool on disk (``worker/video_spool.py``) without a server: what
``take`` keeps of a job's log, what an order asked for twice does, and the spool's
bounds (its bytes, and the disk it leaves the next job, on a real 12 MB tmpfs). The
rendering and the reports are covered live (``test_video_live``)."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from small_disk import tmpfs

from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.worker.settings import WorkerSettings
from trifinger_cluster.worker.video_spool import SpoolFull, VideoSpool

MB = 1_000_000


def spool(tmp_path: Path, **settings_values: Any) -> VideoSpool:
    work = settings_values.pop("work_dir", tmp_path / "work")
    settings = WorkerSettings(work_dir=work, queue="robot.r1", **settings_values)
    # never called here: take, release and pending work on the disk only
    client = RobotClient("http://127.0.0.1:9", "tfr_unused")
    return VideoSpool(client, settings, robot=lambda: "r1")


def a_log(folder: Path, content: bytes) -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "episodes.hdf5"
    path.write_bytes(content)
    return path


def test_take_keeps_the_log_after_the_jobs_folder_is_gone_and_holds_it_until_released(
    tmp_path: Path,
) -> None:
    videos = spool(tmp_path)
    log = a_log(tmp_path / "job-7", b"the log of job 7")
    order = videos.take(7, 1, log)
    assert order is not None
    log.unlink()  # the job's own folder goes once its end is sent
    assert order.log_path.read_bytes() == b"the log of job 7"
    assert videos.pending() == []  # held: the job's end is not sent yet
    with videos._lock:  # release() would also start the renderer thread
        videos._held.discard(order.folder)
    assert [(o.job_id, o.attempt) for o in videos.pending()] == [(7, 1)]
    assert videos.take(8, 1, tmp_path / "no-such-log") is None


def test_an_order_asked_for_again_while_spooled_is_kept_not_replaced(tmp_path: Path) -> None:
    videos = spool(tmp_path)
    first = videos.take(7, 1, a_log(tmp_path / "job-7", b"the log of job 7"))
    assert first is not None
    # half done: the renderer wrote a video of it (a second take must not delete it)
    first.videos_dir.mkdir()
    (first.videos_dir / "episode-000.mp4").write_bytes(b"mp4")
    again = videos.take(7, 1, a_log(tmp_path / "download", b"the same log, downloaded"))
    assert again is not None and again.folder == first.folder
    assert again.log_path.read_bytes() == b"the log of job 7"
    assert (first.videos_dir / "episode-000.mp4").read_bytes() == b"mp4"
    # another attempt is another order
    retry = videos.take(7, 2, a_log(tmp_path / "job-7-2", b"attempt 2"))
    assert retry is not None and retry.folder != first.folder


def test_the_spool_stays_below_its_bytes_and_says_so(tmp_path: Path) -> None:
    videos = spool(tmp_path, video_spool_max_bytes=3_500)
    for job_id in (1, 2, 3):
        assert videos.take(job_id, 1, a_log(tmp_path / f"job-{job_id}", b"x" * 1000))
    with pytest.raises(SpoolFull, match=r"video spool is full \(0 MB of 0 MB spooled\)"):
        videos.take(4, 1, a_log(tmp_path / "job-4", b"x" * 1000))
    assert not (videos.root / "job-4-attempt-1").exists()
    videos.check_room()  # nothing more to take: the spool is not over
    with pytest.raises(SpoolFull):  # a log of the same size would be
        videos.check_room(1000)


@pytest.fixture
def small_disk(tmp_path: Path) -> Iterator[Path]:
    with tmpfs(tmp_path / "disk", 12 * MB) as mount_point:
        yield mount_point


def free_bytes(path: Path) -> int:
    room = os.statvfs(path)
    return room.f_bavail * room.f_frsize


def test_the_spool_leaves_the_next_job_its_disk(tmp_path: Path, small_disk: Path) -> None:
    """The issue's reproduction: 14 logs of 0.8 MB asked for on a 12 MB work disk. The
    spool takes them until the disk would keep less than its reserve, then refuses, and
    the next job still finds the reserve free."""
    videos = spool(tmp_path, work_dir=small_disk, video_disk_reserve_bytes=6 * MB)
    taken, refused = 0, []
    for job_id in range(14):
        download = a_log(small_disk / f"render-{job_id}", os.urandom(800_000))
        try:
            taken += videos.take(job_id, 1, download) is not None
        except SpoolFull as full:
            refused.append(str(full))
        download.unlink()  # the command's download folder goes either way
    assert 4 <= taken <= 7 and len(refused) == 14 - taken, (taken, refused)
    assert "keeps its last 6 MB of disk for the next job" in refused[0]
    assert free_bytes(small_disk) >= 6 * MB
