"""The host's realtime gate: a realtime job holds it around its episodes, and the
renderer process renders no frame while it is held; the renderer runs in the idle
scheduling class, off the fast clock's CPU.

Real processes: the renderer (``python -m trifinger_cluster.worker.video_render``) on a
real job's log, a real realtime job on the simulator. Each test has its own gate file.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from policies import run_scripted_push

from trifinger_cluster.policy_interface.protocol.names import ClockMode
from trifinger_cluster.worker.cpu_affinity import background_cpus
from trifinger_cluster.worker.realtime_gate import RenderGate, realtime_episodes, realtime_running

# realtime jobs and the renderer beside them: alone on the machine, with all its CPUs
pytestmark = pytest.mark.serial

STEPS = 60
WAITING = "event=render_waits_for_realtime"


def run_job(out: Path, clock: ClockMode, gate: Path | None = None) -> Path:
    return run_scripted_push(out, 1, STEPS, clock=clock.value, robot_id=2, realtime_gate_file=gate)


@pytest.fixture(scope="module")
def real_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return run_job(tmp_path_factory.mktemp("job") / "out", ClockMode.FAST)


def test_the_gate_is_shared_by_episodes_and_exclusive_for_a_frame(tmp_path: Path) -> None:
    gate_file = tmp_path / "realtime.lock"
    assert not realtime_running(gate_file)
    with realtime_episodes(gate_file), realtime_episodes(gate_file):  # two robots of a host
        assert realtime_running(gate_file)
    assert not realtime_running(gate_file)

    with RenderGate(gate_file) as gate:
        gate.before_frame()  # holds it: an episode starting now waits for the frame
        entered = threading.Event()

        def episode() -> None:
            with realtime_episodes(gate_file):
                entered.set()
                time.sleep(0.5)

        thread = threading.Thread(target=episode)
        thread.start()
        assert not entered.wait(0.3)
        started = time.monotonic()
        gate.before_frame()  # the next frame: the waiting episode goes first
        assert entered.is_set()
        assert time.monotonic() - started >= 0.2  # it waited for the episode's end
        thread.join()
    assert not realtime_running(gate_file)


def test_a_realtime_job_holds_the_gate_during_its_episodes(tmp_path: Path) -> None:
    gate_file = tmp_path / "realtime.lock"
    seen: list[bool] = []
    done = threading.Event()

    def watch() -> None:
        while not done.is_set():
            seen.append(realtime_running(gate_file))
            time.sleep(0.05)

    watcher = threading.Thread(target=watch)
    watcher.start()
    try:
        run_job(tmp_path / "out", ClockMode.REALTIME, gate_file)
    finally:
        done.set()
        watcher.join()
    assert any(seen), "the gate was never held during the realtime episode"
    assert not realtime_running(gate_file)
    # the fast clock takes no part
    run_job(tmp_path / "fast", ClockMode.FAST, gate_file)


def renderer(
    log: Path, out: Path, gate_file: Path, priority: str, stderr: Path
) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [
            sys.executable,
            "-m",
            "trifinger_cluster.worker.video_render",
            str(log),
            str(out),
            "--gate",
            str(gate_file),
            "--priority",
            priority,
        ],
        stdout=subprocess.PIPE,
        stderr=stderr.open("w"),
        text=True,
    )


def test_the_renderer_puts_itself_in_the_idle_class_off_the_fast_clocks_cpu(
    real_log: Path, tmp_path: Path
) -> None:
    gate_file = tmp_path / "realtime.lock"
    # held: the renderer blocks before its first frame and takes no CPU from the tests
    with realtime_episodes(gate_file):
        process = renderer(real_log, tmp_path / "videos", gate_file, "idle", tmp_path / "err")
        try:
            deadline = time.monotonic() + 60
            while os.sched_getscheduler(process.pid) != os.SCHED_IDLE:
                assert process.poll() is None, process.communicate()
                assert time.monotonic() < deadline, "the renderer never became idle"
                time.sleep(0.1)
            assert os.sched_getaffinity(process.pid) == background_cpus()
        finally:
            process.kill()
            process.communicate()


def test_the_renderer_renders_no_frame_while_an_episode_holds_the_gate(
    real_log: Path, tmp_path: Path
) -> None:
    gate_file = tmp_path / "realtime.lock"
    out = tmp_path / "videos"
    with realtime_episodes(gate_file):
        # normal priority: an idle renderer may wait for minutes on a busy machine
        process = renderer(real_log, out, gate_file, "normal", tmp_path / "err")
        try:
            deadline = time.monotonic() + 120
            while WAITING not in (tmp_path / "err").read_text():
                assert process.poll() is None, (tmp_path / "err").read_text()
                assert time.monotonic() < deadline, "the renderer never reached its first frame"
                time.sleep(0.2)
            assert os.sched_getaffinity(process.pid) == background_cpus()
            time.sleep(2.0)
            # held before its first frame: nothing rendered, nothing written
            assert not [p for p in out.glob("*") if p.stat().st_size > 0 and p.suffix == ".mp4"]
            assert process.poll() is None
        except BaseException:
            process.kill()
            raise
    stdout, _ = process.communicate(timeout=120)
    stderr = (tmp_path / "err").read_text()
    assert process.returncode == 0, stderr
    assert stdout.split() == ["episode-000.mp4"]
    assert (out / "episode-000.mp4").stat().st_size > 1000
    waited = float(stderr.rsplit("waited_s=", 1)[1].split()[0])
    assert waited >= 2.0
