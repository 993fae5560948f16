"""Job start-up time: clone, build, first action, for a small repository and one that
ships a 1 MB TorchScript model. Everything as the worker does it: a file:// clone at a
pinned ref, a job venv on the runtime, pip install inside bubblewrap, the policy process
inside bubblewrap, one observation answered.

Three parts, in one run:

1. the start-up's parts (clone, venv, build, policy ready, first action), as before;
2. cold vs build-cache hit, through the worker's own preparation
   (``RepositoryPreparer``: per-job uid, cgroup and tmpfs workspace): the first job of
   a commit builds it, the second restores it from the cache; then the policy starts;
3. the realtime clock's on-time % (``bench/realtime_episode.py``, product clock, run as
   a subprocess) alone and while prefetch builds of the TorchScript repository run
   back to back (``python -m trifinger_cluster.worker.prefetch``: SCHED_IDLE, off the
   loop's CPU), each with a fresh cache so that each really builds.

    python bench/job_startup.py [--reps 3] [--realtime-steps 750] [--no-realtime]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

from trifinger_cluster.policy_interface.protocol.names import ClockMode
from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy
from trifinger_cluster.policy_interface.spaces import flat_size
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.build import build_repository, in_background
from trifinger_cluster.worker.fetch import fetch_repository
from trifinger_cluster.worker.job_limits import JobLimits
from trifinger_cluster.worker.job_types import JobOrder
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.repository_job import (
    RepositoryJobRequest,
    RepositoryPreparer,
    sandbox_env,
)
from trifinger_cluster.worker.runtime import PolicyRuntime, create_job_venv
from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec
from trifinger_cluster.worker.settings import WorkerSettings

SMALL_PYPROJECT = """\
[build-system]
requires = ["setuptools>=61"]
build-backend = "setuptools.build_meta"
[project]
name = "bench-small-policy"
version = "0.1.0"
[tool.setuptools]
packages = ["bench_small"]
"""
SMALL_POLICY = """\
import numpy as np
from trifinger_rl_datasets import PolicyBase
class Zero(PolicyBase):
    def get_action(self, observation):
        return np.zeros(9)
"""


def _git(repo: Path, *args: str) -> None:
    subprocess.run(
        ["git", "-c", "user.email=b@e", "-c", "user.name=bench", *args],
        cwd=repo,
        check=True,
        capture_output=True,
    )


def _commit(repo: Path) -> None:
    _git(repo, "init", "-q", "-b", "main")
    _git(repo, "add", "-A")
    _git(repo, "commit", "-q", "-m", "policy")


def make_small(root: Path) -> tuple[Path, str]:
    repo = root / "small"
    (repo / "bench_small").mkdir(parents=True)
    (repo / "bench_small" / "__init__.py").write_text("")
    (repo / "bench_small" / "policy.py").write_text(SMALL_POLICY)
    (repo / "pyproject.toml").write_text(SMALL_PYPROJECT)
    (repo / "trifinger.toml").write_text(
        '[trifinger_rl_experiment]\ntask = "push"\npush_policy = "bench_small.policy.Zero"\n'
    )
    _commit(repo)
    return repo, "bench_small.policy.Zero"


def make_torchscript(root: Path) -> tuple[Path, str, int]:
    """The shipped example with its Push model replaced by a ~1 MB one."""
    import torch

    repo = root / "torchscript"
    shutil.copytree(
        _common.REPO / "examples" / "torchscript_mlp",
        repo,
        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"),
    )
    torch.manual_seed(0)
    hidden = 470  # 97*470 + 470*470 + 470*9 floats ~ 1.06 MB

    class Net(torch.nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.body = torch.nn.Sequential(
                torch.nn.Linear(97, hidden),
                torch.nn.ReLU(),
                torch.nn.Linear(hidden, hidden),
                torch.nn.ReLU(),
                torch.nn.Linear(hidden, 9),
            )

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            return 0.39 * torch.tanh(0.01 * self.body(x))

    model_path = repo / "trifinger_mlp_example" / "models" / "push_mlp.pt"
    torch.jit.save(torch.jit.script(Net()), str(model_path))
    _commit(repo)
    return repo, "trifinger_mlp_example.policies.TorchScriptPushPolicy", model_path.stat().st_size


def start_once(
    url: str, class_path: str, sandbox: Sandbox, runtime: PolicyRuntime
) -> dict[str, float]:
    times: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="bench-job-") as tmp:
        sandbox_dir = Path(tmp) / "sandbox"
        sandbox_dir.mkdir()
        t0 = time.perf_counter()
        fetched = fetch_repository(
            url, "main", sandbox_dir / "repo", RepositoryPolicy(allow_local=True)
        )
        times["clone"] = time.perf_counter() - t0
        t = time.perf_counter()
        python = create_job_venv(runtime, sandbox_dir / "venv")
        times["venv"] = time.perf_counter() - t
        spec = SandboxSpec(
            job_dir=sandbox_dir,
            read_only=runtime.read_only_paths,
            env=sandbox_env(),
            cwd=fetched.path,
        )
        t = time.perf_counter()
        build_repository(fetched.path, python, sandbox, spec, Path(tmp) / "build_output.txt")
        times["build"] = time.perf_counter() - t
        run_spec = SandboxSpec(
            job_dir=sandbox_dir, read_only=runtime.read_only_paths, env=sandbox_env()
        )
        t = time.perf_counter()
        policy = PolicyProcess.start(
            PUSH,
            class_path,
            PUSH.episode_length,
            python=str(python),
            wrap_command=lambda command: sandbox.wrap(run_spec, command),
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time_first_action(policy, t, times)
        times["total"] = time.perf_counter() - t0
    return times


def time_first_action(policy: PolicyProcess, started: float, times: dict) -> None:
    """Record ``policy_ready`` (since ``started``) and ``first_action``; shut it down."""
    try:
        times["policy_ready"] = time.perf_counter() - started
        t = time.perf_counter()
        policy.reset(0)
        policy.send_observation(0, np.zeros(flat_size(PUSH)), None)
        policy.receive_action(0)
        times["first_action"] = time.perf_counter() - t
    finally:
        policy.shutdown()


def worker_settings(root: Path, cache_dir: Path) -> WorkerSettings:
    return WorkerSettings(
        work_dir=root / "work",
        allow_local_repositories=True,
        build_cache_dir=cache_dir,
        sandbox_max_processes=64,
    )


def start_prepared(url: str, job_dir: Path, settings: WorkerSettings) -> dict[str, float | str]:
    """One job's start-up as the worker prepares it (cache hit or not), then its policy."""
    runtime = PolicyRuntime.current()
    times: dict[str, float | str] = {}
    t0 = time.perf_counter()
    limits = JobLimits.acquire(settings.job_limit_config(), job_dir / "sandbox")
    try:
        sandbox = Sandbox.create(
            runtime_paths=list(runtime.read_only_paths), uid=limits.uid, gid=limits.gid
        )
        order = JobOrder(task=PUSH, robot_id=1, n_episodes=1, clock=ClockMode.FAST)
        preparer = RepositoryPreparer(
            RepositoryJobRequest(url, "main", order), job_dir, settings, sandbox, runtime, limits
        )
        (job_dir / "output").mkdir(parents=True, exist_ok=True)
        t = time.perf_counter()
        prepared = preparer()
        times["prepare"] = time.perf_counter() - t
        times["cache"] = str(prepared.spec.info["build_cache"])
        launch = prepared.launch
        assert launch.wrap_command is not None and launch.python is not None
        t = time.perf_counter()
        policy = PolicyProcess.start(
            PUSH,
            prepared.spec.policy_class,
            PUSH.episode_length,
            python=launch.python,
            wrap_command=launch.wrap_command,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        time_first_action(policy, t, times)
        times["total"] = time.perf_counter() - t0
    finally:
        limits.close()
        shutil.rmtree(job_dir, ignore_errors=True)
    return times


def cold_and_hit(name: str, url: str, root: Path, reps: int) -> None:
    rows: dict[str, list[dict[str, float | str]]] = {"cold": [], "hit": []}
    for rep in range(reps):
        cache = root / f"cache-{name}-{rep}"
        settings = worker_settings(root, cache)
        rows["cold"].append(start_prepared(url, root / "work" / f"job-{rep}-a", settings))
        rows["hit"].append(start_prepared(url, root / "work" / f"job-{rep}-b", settings))
        shutil.rmtree(cache, ignore_errors=True)
    print(f"{name}: cold (build) vs build-cache hit, worker preparation, median of {reps}")
    for kind, runs in rows.items():
        caches = sorted({str(r["cache"]) for r in runs})
        parts = "  ".join(
            f"{key} {statistics.median(float(r[key]) for r in runs):6.3f} s"
            for key in ("prepare", "policy_ready", "first_action", "total")
        )
        print(f"  {kind:4s} (build_cache={','.join(caches)}): {parts}")


def _prefetch_builds(url: str, root: Path, stop: threading.Event, done: list[float]) -> None:
    """Prefetch builds of ``url`` back to back until ``stop``; their durations in done."""
    settings = worker_settings(root, root / "cache-prefetch")
    while not stop.is_set():
        shutil.rmtree(root / "cache-prefetch", ignore_errors=True)
        order = {
            "settings": json.loads(settings.model_dump_json(exclude={"robot_token"})),
            "repository": url,
            "ref": "main",
            "task": "push",
            "job_dir": str(root / "work" / "prefetch"),
        }
        t = time.perf_counter()
        process = subprocess.Popen(
            [sys.executable, "-m", "trifinger_cluster.worker.prefetch"],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.DEVNULL,
            preexec_fn=in_background(),
        )
        out, _ = process.communicate(json.dumps(order).encode())
        if out.decode().strip().splitlines()[-1:] == ["cached"]:
            done.append(time.perf_counter() - t)


def _realtime(steps: int) -> list[str]:
    command = [
        sys.executable,
        str(_common.REPO / "bench" / "realtime_episode.py"),
        "--steps",
        str(steps),
    ]
    done = subprocess.run(command, capture_output=True, text=True, check=False)
    # each clock's header ("NAME (product|baseline...): goals ..."), on-time, latency
    wanted = ("goals ", "steps on time", "loop-added", "machine load")
    lines = [line for line in done.stdout.splitlines() if any(w in line for w in wanted)]
    if done.returncode != 0:
        lines.append(f"realtime_episode.py exited {done.returncode}: {done.stderr[-400:]}")
    return lines


def realtime_with_prefetch(url: str, root: Path, steps: int) -> None:
    alone = _realtime(steps)
    stop = threading.Event()
    builds: list[float] = []
    thread = threading.Thread(target=_prefetch_builds, args=(url, root, stop, builds))
    thread.start()
    time.sleep(1.0)  # the first build under way
    try:
        beside = _realtime(steps)
    finally:
        stop.set()
        thread.join()
    print(f"realtime clock, Push, {steps} steps, policy busy 5 ms (bench/realtime_episode.py)")
    print("  alone:")
    for line in alone:
        print(f"  {line}")
    print(
        f"  with prefetch builds of the TorchScript repository back to back ({len(builds)} "
        f"finished, {statistics.median(builds) if builds else float('nan'):.1f} s each):"
    )
    for line in beside:
        print(f"  {line}")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    parser.add_argument("--realtime-steps", type=int, default=750)
    parser.add_argument("--no-realtime", action="store_true")
    args = parser.parse_args()
    if os.geteuid() != 0:
        print("needs root: per-job limits (uids, cgroups, tmpfs workspaces) and SCHED_FIFO")
        return 1
    runtime = PolicyRuntime.current()
    sandbox = Sandbox.create(runtime_paths=list(runtime.read_only_paths))
    with tempfile.TemporaryDirectory(prefix="bench-repos-") as tmp:
        root = Path(tmp)
        small, small_class = make_small(root)
        big, big_class, model_bytes = make_torchscript(root)
        cases = [
            ("small repository (zero policy)", small, small_class),
            (f"TorchScript MLP, {model_bytes / 1e6:.2f} MB model", big, big_class),
        ]
        for name, repo, class_path in cases:
            runs = [
                start_once(f"file://{repo}", class_path, sandbox, runtime) for _ in range(args.reps)
            ]
            print(f"{name}: median of {args.reps}")
            for key in ("clone", "venv", "build", "policy_ready", "first_action", "total"):
                print(f"  {key:13s} {statistics.median(r[key] for r in runs):7.3f} s")
        for name, repo, _class_path in cases:
            cold_and_hit(name, f"file://{repo}", root, args.reps)
        if not args.no_realtime:
            realtime_with_prefetch(f"file://{big}", root, args.realtime_steps)
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
