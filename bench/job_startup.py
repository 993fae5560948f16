"""Job start-up time: clone, build, first action, for a small repository and one that
ships a 1 MB TorchScript model. Everything as the worker does it: a file:// clone at a
pinned ref, a job venv on the runtime, pip install inside bubblewrap, the policy process
inside bubblewrap, one observation answered.

    python bench/job_startup.py [--reps 3]
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common

from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy
from trifinger_cluster.policy_interface.spaces import flat_size
from trifinger_cluster.policy_interface.tasks import PUSH
from trifinger_cluster.worker.build import build_repository
from trifinger_cluster.worker.fetch import fetch_repository
from trifinger_cluster.worker.policy_process import PolicyProcess
from trifinger_cluster.worker.repository_job import sandbox_env
from trifinger_cluster.worker.runtime import PolicyRuntime, create_job_venv
from trifinger_cluster.worker.sandbox import Sandbox, SandboxSpec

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
        try:
            times["policy_ready"] = time.perf_counter() - t
            t = time.perf_counter()
            policy.reset(0)
            policy.send_observation(0, np.zeros(flat_size(PUSH)), None)
            policy.receive_action(0)
            times["first_action"] = time.perf_counter() - t
        finally:
            policy.shutdown()
        times["total"] = time.perf_counter() - t0
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reps", type=int, default=3)
    args = parser.parse_args()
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
    _common.print_footer()
    return 0


if __name__ == "__main__":
    sys.exit(main())
