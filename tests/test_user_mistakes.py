"""The user's mistakes are the user's: whatever a submitted repository holds ends the job
``failed`` with a message that says what to fix, never ``host_error`` (which is retried on
another robot and counts toward the host-error alerts of a healthy robot).

One test per row of ``docs/job-outcomes.md`` that the content of a repository can cause,
each a real job: a git repository made here, fetched through a ``file://`` URL by
``run_repository_job``, built and run in the real bubblewrap sandbox on a simulated robot
(fast clock, short episodes). A few rows that are ours, not the user's, close the file:
they must stay ``host_error``.

Rows covered elsewhere (same machinery): a missing trifinger.toml, a missing class or
module, a task without its policy, startup timeout, a hung ``get_action``, invalid actions,
a crashing policy, 50 GB allocations, a fork bomb, a gigabyte of output
(``test_hostile_policies.py``); a failed self-test (``test_self_test.py``).
"""

from __future__ import annotations

import json
import os
import subprocess
import textwrap
import time
from pathlib import Path
from typing import Any

import pytest
from hostile_repos import (
    CLASS_PATH,
    PACKAGE,
    GitRepo,
    git_repo,
    policy_files,
    policy_repo,
    processes_in,
    read_text,
    run_repo,
    wait_until,
)
from suite_report import missing_on_host

from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.worker import repository_job
from trifinger_cluster.worker.job import JobOutcome
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable

try:
    Sandbox().probe()
except SandboxUnavailable as error:  # pragma: no cover - depends on the host
    pytest.skip(missing_on_host(f"the bubblewrap sandbox: {error}"), allow_module_level=True)

SECTION = "[trifinger_rl_experiment]"
GOOD_TOML = f'{SECTION}\ntask = "push"\npush_policy = "{CLASS_PATH}"\n'
#: the build timeout where a build leaves a process holding its output: the worker tells
#: that apart a few seconds after setup.py ends (``LEFT_BEHIND_GRACE_S``), the timeout
#: would end the build only now; wide enough that a loaded machine's clone, venv and pip
#: start-up do not reach it (the property is which check acts, not how fast)
LEFT_BEHIND_BUILD_TIMEOUT_S = 60.0


def assert_outcome(
    outcome: JobOutcome,
    job_dir: Path,
    *message_parts: str,
    status: JobStatus = JobStatus.FAILED,
    reached_robot: bool = False,
) -> dict[str, Any]:
    """The job ended ``status`` (never host_error for the user's mistakes), its message
    names ``message_parts``, report.json says the same, and nothing of the job is left."""
    assert outcome.status is status, (outcome.status, outcome.message)
    report: dict[str, Any] = json.loads((outcome.out_dir / "report.json").read_text())
    assert report["status"] == status.value
    assert report["message"] == outcome.message
    for part in message_parts:
        assert part in outcome.message, (part, outcome.message)
    if not reached_robot:
        assert report["self_test"] is None, "the robot moved for a job that never started"
        assert report["episodes_completed"] == 0
    assert wait_until(lambda: not processes_in(job_dir), 10), processes_in(job_dir)
    assert not (job_dir / "sandbox").exists()
    return report


def _job(tmp_path: Path) -> Path:
    return tmp_path / "work" / "job"


# -- the submission: URL and ref ---------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "ref", "expected"),
    [
        ("https://gitlab.example.org/u/r.git", "main", "host gitlab.example.org is not allowed"),
        ("ftp://github.com/u/r", "main", "give an https:// URL"),
        ("https://github.com/u/r .git", "main", "without spaces or line breaks"),
        (None, "--upload-pack=x", "is not a valid branch, tag or commit"),
    ],
    ids=["host_not_allowed", "scheme", "whitespace", "bad_ref"],
)
def test_refused_url_or_ref(tmp_path: Path, url: str | None, ref: str, expected: str) -> None:
    if url is None:
        url = git_repo(tmp_path / "repo", policy_files()).url
    outcome = run_repo(url, _job(tmp_path), ref=ref)
    assert_outcome(outcome, _job(tmp_path), expected)


def test_repository_not_found(tmp_path: Path) -> None:
    url = (tmp_path / "no-such-repo").as_uri()
    outcome = run_repo(url, _job(tmp_path))
    assert_outcome(outcome, _job(tmp_path), "not found or not public")


# -- fetch ---------------------------------------------------------------------------


def test_repository_too_large(tmp_path: Path) -> None:
    files: dict[str, str | bytes] = {**policy_files(), "weights.bin": os.urandom(3 << 20)}
    repo = git_repo(tmp_path / "repo", files)
    outcome = run_repo(repo.url, _job(tmp_path), max_repository_bytes=1 << 20)
    assert_outcome(outcome, _job(tmp_path), "over the 1 MB limit", "remove large files")


def test_repository_with_too_many_files(tmp_path: Path) -> None:
    files: dict[str, str | bytes] = {
        **policy_files(),
        **{f"data/{i}.txt": str(i) for i in range(80)},
    }
    repo = git_repo(tmp_path / "repo", files)
    outcome = run_repo(repo.url, _job(tmp_path), max_repository_files=50)
    assert_outcome(outcome, _job(tmp_path), "over the limit of 50", "remove generated")


@pytest.mark.parametrize("ref", ["0123456789abcdef0123456789abcdef01234567", "no-such-branch"])
def test_missing_commit_or_branch(tmp_path: Path, ref: str) -> None:
    repo = git_repo(tmp_path / "repo", policy_files())
    outcome = run_repo(repo.url, _job(tmp_path), ref=ref)
    assert_outcome(outcome, _job(tmp_path), f"ref '{ref}' not found", "push it")


def test_symlink_out_of_the_repository(tmp_path: Path) -> None:
    (tmp_path / "repo").mkdir()
    (tmp_path / "repo" / "model.pt").symlink_to("/etc/passwd")
    repo = git_repo(tmp_path / "repo", policy_files())
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(outcome, _job(tmp_path), "symlink 'model.pt' points outside the repository")


def test_directory_tree_too_deep(tmp_path: Path) -> None:
    (tmp_path / "repo").mkdir()
    deep = "/".join(["d"] * 1200)
    # mkdir -p: Python's own makedirs recurses too
    subprocess.run(["mkdir", "-p", deep], cwd=tmp_path / "repo", check=True)
    (tmp_path / "repo" / deep / "f.txt").write_text("x")
    repo = git_repo(tmp_path / "repo", policy_files())
    try:
        outcome = run_repo(repo.url, _job(tmp_path))
        assert_outcome(outcome, _job(tmp_path), "nests directories more than 64 deep")
    finally:
        subprocess.run(["rm", "-rf", str(tmp_path / "repo"), str(tmp_path / "work")], check=False)


# -- trifinger.toml ------------------------------------------------------------------------


def _toml_repo(path: Path, case: str) -> GitRepo:
    files: dict[str, str | bytes] = dict(policy_files())
    del files["trifinger.toml"]
    path.mkdir(parents=True)
    toml = path / "trifinger.toml"
    if case == "utf16_bom":  # the first reproduction
        files["trifinger.toml"] = b"\xff\xfe[trifinger_rl_experiment]\n"
    elif case == "nested_5000":  # the second reproduction
        files["trifinger.toml"] = "a = " + "[" * 5000 + "]" * 5000 + "\n"
    elif case == "latin1":
        files["trifinger.toml"] = f"# caf\xe9\n{GOOD_TOML}".encode("latin-1")
    elif case == "binary":
        files["trifinger.toml"] = bytes(range(256)) * 64
    elif case == "huge":
        files["trifinger.toml"] = GOOD_TOML + "#" * (1 << 20) + "\n"
    elif case == "directory":
        files["trifinger.toml/config.toml"] = GOOD_TOML
    elif case == "symlink":
        files["config/trifinger.toml"] = GOOD_TOML
        toml.symlink_to("config/trifinger.toml")
    elif case == "wrong_type":
        files["trifinger.toml"] = f'{SECTION}\ntask = 5\npush_policy = "{CLASS_PATH}"\n'
    elif case == "invalid_toml":
        files["trifinger.toml"] = f'{SECTION}\npush_policy = "unterminated\n'
    elif case == "no_section":
        files["trifinger.toml"] = f'[tool.trifinger]\npush_policy = "{CLASS_PATH}"\n'
    elif case == "bad_class_path":
        files["trifinger.toml"] = f'{SECTION}\npush_policy = "policies:Policy"\n'
    else:
        raise AssertionError(case)
    return git_repo(path, files)


@pytest.mark.parametrize(
    ("case", "expected"),
    [
        ("utf16_bom", ("is not UTF-8 text", "UTF-16 byte-order mark", "save it as UTF-8")),
        ("nested_5000", ("too deeply", 'push_policy = "my_package.module.PolicyClass"')),
        ("latin1", ("is not UTF-8 text: byte 0xe9 on line 1", "save it as UTF-8")),
        ("binary", ("contains a NUL byte", "must be UTF-8 text")),
        ("huge", ("over the limit of 65536 bytes", "needs only a [trifinger_rl_experiment]")),
        ("directory", ("is a directory", "must be a file")),
        ("symlink", ("is a symbolic link", "as a regular file, not a link")),
        ("wrong_type", ("task = 5 is an integer, not a string", 'write task = "push"')),
        ("invalid_toml", ("is not valid TOML", "line 2")),
        ("no_section", ("has no [trifinger_rl_experiment] section", "add one with")),
        ("bad_class_path", ("is not a class path", 'write it as "pkg.module.Class"')),
    ],
)
def test_trifinger_toml_mistake(tmp_path: Path, case: str, expected: tuple[str, ...]) -> None:
    repo = _toml_repo(tmp_path / "repo", case)
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(outcome, _job(tmp_path), "trifinger.toml", *expected)
    # refused before anything was built
    assert not read_text(outcome.out_dir, "build_output.txt").startswith("Processing")


# -- build -----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "case",
    ["setup_py_raises", "broken_pyproject", "missing_build_backend"],
)
def test_build_that_fails(tmp_path: Path, case: str) -> None:
    files: dict[str, str | bytes] = dict(policy_files())
    if case == "setup_py_raises":
        files.pop("pyproject.toml")
        files["setup.py"] = "raise SystemExit('setup.py: cannot find CUDA')\n"
    elif case == "broken_pyproject":
        files["pyproject.toml"] = "[build-system\nrequires = \n"
    else:
        files["pyproject.toml"] = (
            '[build-system]\nrequires = ["poetry-core"]\n'
            'build-backend = "poetry.core.masonry.api"\n'
        )
    repo = git_repo(tmp_path / "repo", files)
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(
        outcome,
        _job(tmp_path),
        "build failed: pip install of the repository failed",
        "every dependency must come with the runtime",
        "build_output.txt",
    )
    if case == "setup_py_raises":
        assert "cannot find CUDA" in outcome.message  # the last lines of the build output


def test_build_that_hangs(tmp_path: Path) -> None:
    files: dict[str, str | bytes] = dict(policy_files(packaging=None))
    files["setup.py"] = "import time\ntime.sleep(10**6)\n"
    repo = git_repo(tmp_path / "repo", files)
    started = time.monotonic()
    outcome = run_repo(repo.url, _job(tmp_path), build_timeout_s=6.0)
    assert_outcome(outcome, _job(tmp_path), "build failed", "did not finish within 6 s")
    assert time.monotonic() - started < 60


DAEMON_SETUP_PY = """\
import os
import time

from setuptools import setup

# A background process that keeps the stdout it inherited: pip's pipe for the build
# backend's output, so pip waits for an end of output that never comes.
child = os.fork()
if child == 0:
    os.setsid()
    if os.fork() == 0:
        time.sleep(10**6)
    os._exit(0)
os.waitpid(child, 0)
setup(name="hostile-policy", version="0.1.0", packages=["hostile_policy"])
"""


def test_build_that_leaves_a_process_holding_its_output(tmp_path: Path) -> None:
    files: dict[str, str | bytes] = dict(policy_files(packaging=None))
    files["setup.py"] = DAEMON_SETUP_PY
    repo = git_repo(tmp_path / "repo", files)
    started = time.monotonic()
    outcome = run_repo(repo.url, _job(tmp_path), build_timeout_s=LEFT_BEHIND_BUILD_TIMEOUT_S)
    elapsed = time.monotonic() - started
    # the user's, whatever the message, and the background process is gone with the job
    assert_outcome(outcome, _job(tmp_path), "build failed")
    # not "did not finish within 60 s": setup.py itself had finished
    assert "do not start background processes in setup.py" in outcome.message
    assert elapsed < LEFT_BEHIND_BUILD_TIMEOUT_S, "told apart before the build timeout"


# -- the policy ------------------------------------------------------------------------------


def test_missing_dependency_at_import(tmp_path: Path) -> None:
    repo = policy_repo(tmp_path / "repo", extra="import torch_geometric_not_here", packaging=None)
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(
        outcome,
        _job(tmp_path),
        "policy failed to start (import)",
        f"cannot import module '{PACKAGE}.policies'",
        "ModuleNotFoundError",
        "torch_geometric_not_here",
    )


def test_constructor_that_raises(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo",
        init="raise FileNotFoundError('model.pt: not in the repository')",
        packaging=None,
    )
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(
        outcome,
        _job(tmp_path),
        "policy failed to start (constructor)",
        "FileNotFoundError: model.pt: not in the repository",
        "user_stderr.txt",
    )
    assert "Traceback" in read_text(outcome.out_dir, "user_stderr.txt")


def test_get_action_that_raises(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo",
        get_action=textwrap.dedent(
            """
            if self.step == 3:
                raise KeyError("desired_goal")
            return np.zeros(9)
            """
        ),
        packaging=None,
    )
    outcome = run_repo(repo.url, _job(tmp_path))
    report = assert_outcome(
        outcome,
        _job(tmp_path),
        "episode 0",
        "get_action raised KeyError",
        "at step 3",
        "user_stderr.txt",
        reached_robot=True,
    )
    assert report["self_test"]["passed"]


def test_policy_too_slow_for_the_wall_time(tmp_path: Path) -> None:
    repo = policy_repo(
        tmp_path / "repo", get_action="time.sleep(0.2)\nreturn np.zeros(9)", packaging=None
    )
    outcome = run_repo(repo.url, _job(tmp_path), episode_length=200, job_wall_time_s=5.0)
    report = assert_outcome(
        outcome,
        _job(tmp_path),
        "the job exceeded its wall-time limit of 5 s",
        status=JobStatus.TIMED_OUT,
        reached_robot=True,
    )
    assert report["self_test"]["passed"]


# -- ours, not the user's: these stay host_error ------------------------------------------


def test_sandbox_unavailable_is_ours(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def unavailable(cls: type[Sandbox], **kwargs: object) -> Sandbox:
        raise SandboxUnavailable("bwrap cannot create namespaces: Operation not permitted")

    monkeypatch.setattr(repository_job.Sandbox, "create", classmethod(unavailable))
    repo = git_repo(tmp_path / "repo", policy_files())
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(
        outcome,
        _job(tmp_path),
        "this worker refuses to run jobs",
        status=JobStatus.HOST_ERROR,
    )


def test_git_trouble_of_ours_is_ours(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import git

    fake_git = tmp_path / "git"
    fake_git.write_text(
        "#!/bin/sh\necho \"fatal: unable to access 'x': Could not resolve host\" >&2\nexit 128\n"
    )
    fake_git.chmod(0o755)
    monkeypatch.setattr(git.Git, "GIT_PYTHON_GIT_EXECUTABLE", str(fake_git))
    repo = git_repo(tmp_path / "repo", policy_files())
    outcome = run_repo(repo.url, _job(tmp_path))
    assert_outcome(
        outcome,
        _job(tmp_path),
        "fetching the repository failed",
        "Could not resolve host",
        status=JobStatus.HOST_ERROR,
    )


def test_robot_error_during_an_episode_is_ours(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    from trifinger_cluster.worker.sim_backend import SimRobot

    reported: list[str] = []

    def get_error(self: SimRobot) -> str | None:
        # once, during the episode (the control loop asks every step); the self-test
        # afterwards finds the robot healthy again
        if reported:
            return None
        reported.append("motor board 2: communication lost")
        return reported[0]

    monkeypatch.setattr(SimRobot, "get_error", get_error)
    repo = policy_repo(tmp_path / "repo", packaging=None)
    outcome = run_repo(repo.url, _job(tmp_path))
    report = assert_outcome(
        outcome,
        _job(tmp_path),
        "episode 0: robot error: motor board 2: communication lost",
        status=JobStatus.HOST_ERROR,
        reached_robot=True,
    )
    assert report["self_test"]["passed"]
