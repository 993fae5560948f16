"""A submitted repository end to end: ``trifinger-worker run-job`` on a ``file://`` URL
(the done-when scenario: the TorchScript example, a ``trifinger_rl_datasets.PolicyBase``
subclass, fetched, built and run in the sandbox), refs by branch, tag and commit, a
refused host, a plain package folder, and ``trifinger-worker validate``."""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest
from hostile_repos import (
    CLASS_PATH,
    GitRepo,
    git_repo,
    policy_files,
    policy_source,
    read_text,
    run_repo,
)
from policies import cube_travel_m, scripted_push_repo
from suite_report import missing_on_host

from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.worker.build_cache import DEFAULT_DIR_NAME
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable

try:
    Sandbox().probe()
except SandboxUnavailable as error:  # pragma: no cover - depends on the host
    pytest.skip(missing_on_host(f"the bubblewrap sandbox: {error}"), allow_module_level=True)

CLI = Path(sys.executable).with_name("trifinger-worker")
EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "torchscript_mlp"
OUTPUTS = (
    "info.json",
    "build_output.txt",
    "user_stdout.txt",
    "user_stderr.txt",
    "results.json",
    "episodes.hdf5",
    "reward.png",
    "report.json",
)


def run_cli(
    *args: str | Path, work_dir: Path | None = None, timeout: float = 240
) -> subprocess.CompletedProcess[str]:
    env = {
        key: value for key, value in os.environ.items() if not key.startswith("TRIFINGER_WORKER_")
    }
    env.update({"COLUMNS": "200", "NO_COLOR": "1"})
    if work_dir is not None:
        env["TRIFINGER_WORKER_WORK_DIR"] = str(work_dir)
    return subprocess.run(
        [str(CLI), *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
        check=False,
    )


def example_repo(path: Path) -> GitRepo:
    """A copy of examples/torchscript_mlp as its own git repository."""
    shutil.copytree(
        EXAMPLE,
        path,
        ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__", ".git"),
    )
    return git_repo(path, {}, message="the TorchScript example")


# -- the done-when scenario ----------------------------------------------------------------


def test_run_job_cli_runs_the_torchscript_example_from_a_file_url(tmp_path: Path) -> None:
    repo = example_repo(tmp_path / "example")
    work_dir = tmp_path / "work"
    out = tmp_path / "out"
    result = run_cli(
        "run-job",
        "--repo",
        repo.url,
        "--ref",
        "main",
        "--task",
        "push",
        "--episodes",
        "1",
        "--episode-length",
        "20",
        "--clock",
        "fast",
        "--allow-local-repositories",
        "--out",
        out,
        work_dir=work_dir,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    assert "succeeded" in result.stdout
    assert "1 episodes completed" in result.stdout
    for name in OUTPUTS:
        assert (out / name).is_file(), name

    info = json.loads((out / "info.json").read_text())
    assert info["repository"] == repo.url
    assert info["ref"] == "main"
    assert info["commit"] == repo.commit
    assert len(info["commit"]) == 40 and all(c in "0123456789abcdef" for c in info["commit"])
    assert info["policy_class"] == "trifinger_mlp_example.policies.TorchScriptPushPolicy"
    assert info["task"] == "push" and info["clock"] == "fast"

    build_output = (out / "build_output.txt").read_text()
    assert "Successfully installed trifinger-mlp-example" in build_output, build_output

    results = json.loads((out / "results.json").read_text())
    assert len(results["episodes"]) == 1
    assert results["episodes"][0]["end"] == "completed"
    log = read_episodes(out / "episodes.hdf5")
    assert len(log.policy_latency_s) == 20
    assert (out / "reward.png").read_bytes().startswith(b"\x89PNG")

    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "succeeded"
    assert report["self_test"] is not None and report["self_test"]["passed"]
    assert report["episodes_completed"] == 1
    # report.json lists every other output with its sha256
    assert set(report["artifacts"]) == set(OUTPUTS) - {"report.json"}
    for name, entry in report["artifacts"].items():
        data = (out / name).read_bytes()
        assert entry["sha256"] == hashlib.sha256(data).hexdigest(), name
        assert entry["size"] == len(data), name
    # the job folder was made in TRIFINGER_WORKER_WORK_DIR beside the build cache; its
    # sandbox is gone
    (job_dir,) = (path for path in work_dir.iterdir() if path.name != DEFAULT_DIR_NAME)
    assert (work_dir / DEFAULT_DIR_NAME).is_dir()
    assert (job_dir / "output" / "report.json").is_file()
    assert not (job_dir / "sandbox").exists()


# -- refs -------------------------------------------------------------------------------


def _history(path: Path) -> tuple[GitRepo, dict[str, str]]:
    """A: constructor raises "commit A"; B (tag v1.0): healthy; C (main): raises
    "commit C". Which commit ran shows in the job's message."""

    def raising(label: str) -> str:
        return policy_source(init=f"raise RuntimeError('this is commit {label}')")

    files = policy_files()
    files[f"{CLASS_PATH.split('.')[0]}/policies.py"] = raising("A")
    repo = git_repo(path, files, message="A")
    commits = {"A": repo.commit}
    repo.write({"hostile_policy/policies.py": policy_source()})
    commits["B"] = repo.commit_all("B")
    repo.tag("v1.0")
    repo.write({"hostile_policy/policies.py": raising("C")})
    commits["C"] = repo.commit_all("C")
    return repo, commits


@pytest.fixture(scope="module")
def history(tmp_path_factory: pytest.TempPathFactory) -> tuple[GitRepo, dict[str, str]]:
    return _history(tmp_path_factory.mktemp("history") / "repo")


def _info(out_dir: Path) -> dict[str, object]:
    return json.loads((out_dir / "info.json").read_text())


#: the cube carried this far in one episode at least: pushed, not brushed or at rest
PUSHED_M = 0.03
FULL_JOB_EPISODES = 3


@pytest.mark.slow
def test_scripted_push_runs_full_episodes_sandboxed_and_succeeds(tmp_path: Path) -> None:
    """A policy that really pushes the cube, as the public example policies do: the whole
    job (full Push episodes of 15 s, the resets between and after them, the self-test)
    succeeds and the robot stays healthy. Three episodes, not the default eight: the
    first, one between and the last are what differ (each further one cost ~11 s)."""
    repo = scripted_push_repo(tmp_path / "scripted-push")
    out = tmp_path / "out"
    result = run_cli(
        "run-job",
        "--repo",
        f"file://{repo}",
        "--ref",
        "main",
        "--task",
        "push",
        "--robot-id",
        "3",
        "--episodes",
        str(FULL_JOB_EPISODES),
        "--clock",
        "fast",
        "--allow-local-repositories",
        "--out",
        out,
        work_dir=tmp_path / "work",
        timeout=900,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "succeeded", report["message"]
    assert report["episodes_completed"] == FULL_JOB_EPISODES
    assert report["self_test"]["passed"], report["self_test"]["summary"]
    # it pushes the cube, unlike a policy that never touches it (< 1 mm). How far and how
    # often varies with the CPU's BLAS kernel: the first episode carried the cube 14.5 cm
    # with both OpenBLAS kernels, the later ones differed, so success and return are not
    # asserted here.
    travel = cube_travel_m(out / "episodes.hdf5")
    assert max(travel) > PUSHED_M, travel


def test_ref_by_tag_runs_the_tagged_commit(
    history: tuple[GitRepo, dict[str, str]], tmp_path: Path
) -> None:
    repo, commits = history
    outcome = run_repo(repo.url, tmp_path / "work" / "job", ref="v1.0")
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    info = _info(outcome.out_dir)
    assert info["ref"] == "v1.0"
    assert info["commit"] == commits["B"]
    assert outcome.report["self_test"]["passed"]


@pytest.mark.parametrize(
    ("ref_of", "label"),
    [
        (lambda c: c["A"], "A"),
        (lambda c: c["A"][:10], "A"),
        (lambda c: c["A"].upper(), "A"),
        (lambda c: "main", "C"),
    ],
    ids=["full_sha", "short_sha", "uppercase_sha", "branch"],
)
def test_ref_by_commit_sha_or_branch_runs_that_commit(
    history: tuple[GitRepo, dict[str, str]], tmp_path: Path, ref_of: object, label: str
) -> None:
    repo, commits = history
    ref = ref_of(commits)  # type: ignore[operator]
    outcome = run_repo(repo.url, tmp_path / "work" / "job", ref=ref)
    # these commits' constructors raise: cheap, and the message says which one ran
    assert outcome.status is JobStatus.FAILED
    assert f"this is commit {label}" in outcome.message, outcome.message
    assert _info(outcome.out_dir)["commit"] == commits[label]
    assert outcome.report["self_test"] is None


def test_unknown_ref_fails_with_the_reason(
    history: tuple[GitRepo, dict[str, str]], tmp_path: Path
) -> None:
    repo, _ = history
    outcome = run_repo(repo.url, tmp_path / "work" / "job", ref="no-such-branch")
    assert outcome.status is JobStatus.FAILED
    assert "fetching the repository failed" in outcome.message
    assert "no-such-branch" in outcome.message
    assert outcome.report["self_test"] is None


# -- refused host ---------------------------------------------------------------------


def test_host_not_allowed_fails_fast_with_the_reason(tmp_path: Path) -> None:
    out = tmp_path / "out"
    started = time.monotonic()
    result = run_cli(
        "run-job",
        "--repo",
        "https://gitlab.com/x/y",
        "--ref",
        "main",
        "--task",
        "push",
        "--episodes",
        "1",
        "--clock",
        "fast",
        "--out",
        out,
        work_dir=tmp_path / "work",
        timeout=60,
    )
    elapsed = time.monotonic() - started
    assert result.returncode == 1, result.stdout + result.stderr
    assert "host gitlab.com is not allowed" in result.stdout
    assert "github.com" in result.stdout  # what is allowed
    report = json.loads((out / "report.json").read_text())
    assert report["status"] == "failed"
    assert "host gitlab.com is not allowed; allowed hosts: github.com" in report["message"]
    assert report["self_test"] is None
    assert not (out / "episodes.hdf5").exists()
    # refused before anything was fetched or built (the time is the CLI's start-up)
    assert read_text(out, "build_output.txt") == ""
    assert elapsed < 30, elapsed


# -- a repository without packaging metadata --------------------------------------------


def test_plain_package_folder_without_packaging_runs(tmp_path: Path) -> None:
    files = policy_files(packaging=None)
    assert not {"setup.py", "pyproject.toml", "setup.cfg"} & set(files)
    repo = git_repo(tmp_path / "repo", files)
    outcome = run_repo(repo.url, tmp_path / "work" / "job")
    assert outcome.status is JobStatus.SUCCEEDED, outcome.message
    assert "nothing to install" in read_text(outcome.out_dir, "build_output.txt")
    assert outcome.report["episodes_completed"] == 1
    assert outcome.report["self_test"]["passed"]


# -- trifinger-worker validate ----------------------------------------------------------


def test_validate_accepts_the_example(tmp_path: Path) -> None:
    result = run_cli("validate", EXAMPLE, "--json")
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["passed"] is True
    assert report["task"] == "push"
    names = [check["name"] for check in report["checks"]]
    assert names[:3] == ["trifinger.toml", "build", "policy loads"]
    assert all(check["passed"] for check in report["checks"]), report


def test_validate_names_the_problem_of_a_broken_policy(tmp_path: Path) -> None:
    broken = tmp_path / "broken"
    GitRepo(broken).write(
        policy_files(get_action="return np.zeros(7) if self.step == 3 else np.zeros(9)")
    )
    result = run_cli("validate", broken)
    assert result.returncode == 1, result.stdout + result.stderr
    assert "not ready" in result.stdout
    assert "FAIL" in result.stdout
    assert "step 3" in result.stdout and "shape (7,)" in result.stdout, result.stdout


def test_validate_names_a_missing_class(tmp_path: Path) -> None:
    files = policy_files()
    files["trifinger.toml"] = files["trifinger.toml"].replace(CLASS_PATH, f"{CLASS_PATH}Typo")
    broken = tmp_path / "broken"
    GitRepo(broken).write(files)
    result = run_cli("validate", broken, "--json")
    assert result.returncode == 1, result.stdout + result.stderr
    report = json.loads(result.stdout)
    assert report["passed"] is False
    failed = [check for check in report["checks"] if not check["passed"]]
    assert failed and "has no class 'PolicyTypo'" in failed[0]["detail"], report
