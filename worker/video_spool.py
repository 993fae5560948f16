"""A robot's episode videos, rendered after each job that asked for them.

::

    job ends (robot_worker.py)
      -> take(): the episode log hard-linked into  WORK_DIR/videos/QUEUE/job-N-attempt-M/
      -> the job's end is sent (the job is final before any video exists)
      -> release(): the renderer thread may start on it
    renderer thread, one job at a time, oldest first
      -> "rendering"                                  POST /internal/jobs/N/video
      -> the renderer process (video_render.py)       SCHED_IDLE, off the fast clock's
                                                      CPU, paused by realtime episodes
      -> every episode-NNN.mp4 uploaded as an artifact of attempt M
      -> "ready" (or "unavailable" and why)
      -> the folder goes

The folder is the spool: a worker restarted (or a server that was away) picks the jobs
up where they were; videos already rendered are only uploaded again. Reports and uploads
go under the worker's retry policy (``delivery.py``); a job the server no longer counts
as this robot's attempt (retried, deleted) is dropped.
"""

from __future__ import annotations

import functools
import json
import logging
import os
import shutil
import subprocess
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from trifinger_cluster.client.http import ApiError
from trifinger_cluster.client.robot_client import RobotClient
from trifinger_cluster.policy_interface.protocol.names import VideoState

from .delivery import deliver, is_lost_job, is_transient
from .job_types import EPISODES_FILE
from .settings import WorkerSettings

log = logging.getLogger(__name__)

SPOOL_DIR_NAME = "videos"
_ORDER_FILE = "order.json"
#: written once every video of the job is rendered: a restart only uploads them
_RENDERED_FILE = "rendered.json"
_VIDEOS_DIR = "out"
#: the last lines of a failed renderer's output go into the job's video message
_ERROR_TAIL_CHARS = 600
#: how long the renderer thread sleeps when nothing is spooled (a release wakes it)
_IDLE_WAIT_S = 30.0
#: a job whose end the server has not yet got (a worker restarted before sending it) is
#: asked about again after this long
_NOT_ENDED_RETRY_S = 30.0


class SpoolFull(Exception):
    """The spool has no room for another job's log; the message says whose limit."""


def _bytes_under(folder: Path) -> int:
    total = 0
    for path in folder.rglob("*"):
        try:
            if path.is_file():
                total += path.stat().st_size
        except OSError:  # removed meanwhile by the renderer
            continue
    return total


@dataclass(frozen=True)
class VideoOrder:
    job_id: int
    attempt: int
    folder: Path

    @property
    def context(self) -> str:
        return f"job={self.job_id} attempt={self.attempt}"

    @property
    def log_path(self) -> Path:
        return self.folder / str(EPISODES_FILE)

    @property
    def videos_dir(self) -> Path:
        return self.folder / _VIDEOS_DIR


class VideoSpool:
    """The jobs of one robot whose videos are to be rendered, and the thread that
    renders them (:meth:`start`)."""

    def __init__(
        self,
        client: RobotClient,
        settings: WorkerSettings,
        robot: Callable[[], str],
    ) -> None:
        self.client = client
        self.settings = settings
        self.robot = robot
        # per robot: the workers of one PC may share a work folder (``trifinger-cluster up``)
        self.root = settings.work_dir / SPOOL_DIR_NAME / (settings.queue or "robot")
        #: taken in this process, their job's end not yet sent
        self._held: set[Path] = set()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._renderer: subprocess.Popen[str] | None = None

    # -- the job's side ----------------------------------------------------------------
    def check_room(self, log_bytes: int = 0) -> None:
        """:class:`SpoolFull` unless a log of ``log_bytes`` fits: the spool stays below
        ``video_spool_max_bytes`` and the disk keeps ``video_disk_reserve_bytes`` free for
        the robot's next job (videos wait; a job that cannot run is a host error)."""
        spooled = _bytes_under(self.root) if self.root.is_dir() else 0
        limit = self.settings.video_spool_max_bytes
        if spooled + log_bytes > limit:
            raise SpoolFull(
                f"the robot's video spool is full ({spooled / 1e6:.0f} MB of "
                f"{limit / 1e6:.0f} MB spooled); ask again once its videos are done"
            )
        disk = os.statvfs(self.settings.work_dir)
        free = disk.f_bavail * disk.f_frsize
        reserve = self.settings.video_disk_reserve_bytes
        if free - log_bytes < reserve:
            raise SpoolFull(
                f"the robot PC keeps its last {reserve / 1e6:.0f} MB of disk for the next "
                f"job ({free / 1e6:.0f} MB free); ask again later"
            )

    def take(self, job_id: int, attempt: int, log_path: Path) -> VideoOrder | None:
        """Keep ``log_path`` for rendering before the job's folder is removed; None when
        there is no log (no episode ran) or it cannot be kept (a full disk: logged).
        :class:`SpoolFull` when the spool has no room for it (:meth:`check_room`)."""
        if not log_path.is_file():
            return None
        folder = self.root / f"job-{job_id}-attempt-{attempt}"
        order = VideoOrder(job_id, attempt, folder)
        if order.log_path.is_file() and (folder / _ORDER_FILE).is_file():
            # asked for again while the attempt's log is still spooled (the server gave
            # up waiting): that order delivers them; replacing it could pull the log
            # from under a renderer working on it
            log.info("event=video_already_spooled %s", order.context)
            with self._lock:
                self._held.add(folder)
            return order
        # a hard link costs no blocks while the job's folder holds the file, but the job's
        # folder goes once its end is sent: the log is then the spool's to keep
        self.check_room(log_path.stat().st_size)
        try:
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir(parents=True, mode=0o700)
            try:
                os.link(log_path, order.log_path)  # the same disk: no copy
            except OSError:
                shutil.copy2(log_path, order.log_path)
            (folder / _ORDER_FILE).write_text(
                json.dumps({"job_id": job_id, "attempt": attempt}), encoding="utf-8"
            )
        except OSError as error:
            log.error("event=video_not_spooled %s error=%r", order.context, str(error))
            shutil.rmtree(folder, ignore_errors=True)
            return None
        with self._lock:
            self._held.add(folder)
        return order

    def release(self, order: VideoOrder) -> None:
        """The job's end has been sent: its videos may be rendered now."""
        with self._lock:
            self._held.discard(order.folder)
        self._wake.set()
        self.start()

    def drop(self, order: VideoOrder) -> None:
        """The job was lost to the server: no videos for it."""
        with self._lock:
            self._held.discard(order.folder)
        shutil.rmtree(order.folder, ignore_errors=True)

    def report_unavailable(self, job_id: int, attempt: int, why: str) -> None:
        """Videos asked for that this robot will not render: said from a thread (after
        the job's end), so that the robot's next job does not wait for the answer."""
        threading.Thread(
            target=self._report,
            args=(VideoOrder(job_id, attempt, self.root), VideoState.UNAVAILABLE, why),
            name=f"trifinger-video-unavailable-{job_id}",
            daemon=True,
        ).start()

    # -- the renderer thread -----------------------------------------------------------
    def start(self) -> None:
        """Start the renderer thread (idempotent); it also picks up what a previous
        worker process left in the spool."""
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                return
            self._stop.clear()
            self._thread = threading.Thread(
                target=self._run, name="trifinger-video-renderer", daemon=True
            )
            self._thread.start()

    def stop(self, timeout_s: float = 10.0) -> None:
        self._stop.set()
        self._wake.set()
        renderer = self._renderer
        if renderer is not None and renderer.poll() is None:
            renderer.terminate()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def pending(self) -> list[VideoOrder]:
        """The spooled jobs the renderer may take, oldest first."""
        with self._lock:
            held = set(self._held)
        orders = []
        for folder in sorted(self.root.glob("job-*-attempt-*"), key=_mtime):
            if folder in held:
                continue
            try:
                document = json.loads((folder / _ORDER_FILE).read_text(encoding="utf-8"))
                orders.append(VideoOrder(int(document["job_id"]), int(document["attempt"]), folder))
            except (OSError, ValueError, KeyError, TypeError):
                log.warning("event=video_spool_unreadable folder=%s", folder)
                shutil.rmtree(folder, ignore_errors=True)
        return orders

    def _run(self) -> None:
        while not self._stop.is_set():
            orders = self.pending()
            if not orders:
                self._wake.wait(_IDLE_WAIT_S)
                self._wake.clear()
                continue
            for order in orders:
                if self._stop.is_set():
                    return
                try:
                    done = self._render(order)
                except Exception:  # this thread must not die: the next job's videos
                    log.exception("event=video_crashed %s", order.context)
                    self._report(order, VideoState.UNAVAILABLE, "the renderer crashed")
                    done = True
                if done:
                    shutil.rmtree(order.folder, ignore_errors=True)
                elif self._stop.wait(_NOT_ENDED_RETRY_S):
                    return

    def _render(self, order: VideoOrder) -> bool:
        """Render, upload and report one job's videos; False: try again later."""
        rendered = order.folder / _RENDERED_FILE
        if not rendered.is_file():
            answer = self._report(order, VideoState.RENDERING, "rendering the episode videos")
            if answer == "later":
                return False
            if answer == "lost":
                return True
            names, failure = self._run_renderer(order)
            if self._stop.is_set():
                return False
            if failure is not None:
                self._report(order, VideoState.UNAVAILABLE, failure)
                return True
            if not names:
                self._report(order, VideoState.UNAVAILABLE, "no episode has a step to show")
                return True
            rendered.write_text(json.dumps(names), encoding="utf-8")
        names = json.loads(rendered.read_text(encoding="utf-8"))
        for name in names:
            result = deliver(
                f"video_{name}",
                functools.partial(
                    self.client.upload_artifact,
                    order.job_id,
                    order.attempt,
                    order.videos_dir / name,
                ),
                self.settings.report_patience_s,
                order.context,
                self._stop,
            )
            if isinstance(result, ApiError):
                if is_lost_job(result):
                    return True
                log.error("event=video_upload_failed %s name=%s", order.context, name)
                return False
        noun = "video" if len(names) == 1 else "videos"
        answer = self._report(order, VideoState.READY, f"{len(names)} episode {noun}")
        log.info("event=videos_ready %s n=%d", order.context, len(names))
        return answer != "later"

    def _run_renderer(self, order: VideoOrder) -> tuple[list[str], str | None]:
        """The renderer process on the job's log: (the videos' names, None) or ([], why)."""
        shutil.rmtree(order.videos_dir, ignore_errors=True)
        command = [
            sys.executable,
            "-m",
            "trifinger_cluster.worker.video_render",
            str(order.log_path),
            str(order.videos_dir),
            "--gate",
            str(self.settings.realtime_gate_file),
            "--fps",
            str(self.settings.video_fps),
            "--priority",
            self.settings.video_priority,
            "--parent",
            str(os.getpid()),
        ]
        log.info("event=video_render_start %s", order.context)
        process = subprocess.Popen(
            command,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            # a terminal's Ctrl-C stops the worker, which stops it; it dies with the worker
            start_new_session=True,
        )
        self._renderer = process
        try:
            stdout, stderr = process.communicate(timeout=self.settings.video_render_timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.communicate()
            return [], (
                f"rendering took longer than {self.settings.video_render_timeout_s:g} s "
                "and was stopped"
            )
        finally:
            self._renderer = None
        if process.returncode != 0:
            tail = stderr.strip()[-_ERROR_TAIL_CHARS:]
            return [], f"the renderer failed (exit code {process.returncode}): {tail}"
        names = [line.strip() for line in stdout.splitlines() if line.strip()]
        log.info("event=video_render_end %s n=%d %s", order.context, len(names), stderr.strip())
        return names, None

    def _report(self, order: VideoOrder, state: VideoState, message: str) -> str:
        """ "sent", "lost" (the attempt is no longer this robot's) or "later" (the server
        has not got the job's end yet, or cannot be reached)."""
        result = deliver(
            f"video_{state.value}",
            functools.partial(
                self.client.report_video, order.job_id, order.attempt, state, message
            ),
            self.settings.report_patience_s,
            order.context,
            self._stop,
        )
        if not isinstance(result, ApiError):
            return "sent"
        if result.status_code == 409 and "after the job's end" in str(result.detail):
            return "later"
        if is_transient(result):
            return "later"
        # the attempt is no longer this robot's (404, 409), or a refusal: not resent
        log.warning("event=video_dropped %s detail=%r", order.context, result.detail)
        return "lost"


def _mtime(path: Path) -> float:
    try:
        return path.stat().st_mtime
    except OSError:
        return 0.0
