"""The robot's video spool on disk (``worker/video_spool.py``) without a server: what
``take`` keeps of a job's log, and what an order asked for twice does. The rendering
and the reports are covered live (``test_video_live``)."""

from __future__ import annotations

from pathlib import Path

from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.worker.settings import WorkerSettings
from trifinger_cluster.worker.video_spool import VideoSpool


def spool(tmp_path: Path) -> VideoSpool:
    settings = WorkerSettings(work_dir=tmp_path / "work", queue="robot.r1")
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
