"""What ``trifinger-submit submit`` reads from a real git checkout: the uncommitted
changes it warns about (every name whole, renames, odd names), and a committed
trifinger.toml that is not UTF-8 (a clear error, not a crash).

Real git on real repositories in the test's folder; the CLI is pointed at a port nobody
listens on, so everything before the submission itself runs for real and nothing is sent.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
from hostile_repos import PACKAGE as FILES_PACKAGE
from hostile_repos import policy_files
from served_app import free_port
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app
from trifinger_cluster.client.git_checkout import (
    committed_experiment_config,
    dirty_paths,
    inspect_checkout,
)
from trifinger_cluster.policy_interface.experiment_config import ExperimentConfigError

GIT_ENV = {
    "GIT_CONFIG_NOSYSTEM": "1",
    "GIT_CONFIG_GLOBAL": "/dev/null",
    "GIT_AUTHOR_NAME": "Researcher",
    "GIT_AUTHOR_EMAIL": "researcher@example.org",
    "GIT_COMMITTER_NAME": "Researcher",
    "GIT_COMMITTER_EMAIL": "researcher@example.org",
}
#: the package folder of the checkout's policy (its first letter is what got lost)
PACKAGE = "zeropol"


@pytest.fixture(autouse=True)
def _isolated(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.setenv("COLUMNS", "250")
    for key, value in GIT_ENV.items():
        monkeypatch.setenv(key, value)


def git(cwd: Path, *args: str) -> str:
    done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"git {' '.join(args)}: {done.stderr}"
    return done.stdout.strip()


def commit_all(work: Path, message: str) -> None:
    git(work, "add", "-A")
    git(work, "commit", "-q", "--no-gpg-sign", "-m", message)
    git(work, "push", "-q", "origin", "HEAD")


def checkout(tmp_path: Path) -> Path:
    """A pushed checkout of a policy in the package ``zeropol``, its origin a bare repo."""
    origin = tmp_path / "origin.git"
    git(tmp_path, "init", "-q", "--bare", "-b", "main", str(origin))
    work = tmp_path / "policy"
    work.mkdir()
    git(work, "init", "-q", "-b", "main")
    for name, content in policy_files("return np.zeros(9)", packaging=None).items():
        path = work / name.replace(FILES_PACKAGE, PACKAGE)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(content.replace(FILES_PACKAGE, PACKAGE))
    git(work, "remote", "add", "origin", origin.as_uri())
    commit_all(work, "policy")
    return work


def submit(work: Path, *more: str) -> Result:
    """``submit`` of the checkout to a server that is not there (exit 3 at the end)."""
    args = ["submit", str(work), "--url", f"http://127.0.0.1:{free_port()}", "--token", "t"]
    return CliRunner().invoke(app, [*args, *more], catch_exceptions=False)


def test_uncommitted_changes_are_named_whole_with_what_to_do(tmp_path: Path) -> None:
    work = checkout(tmp_path)
    policies = work / PACKAGE / "policies.py"
    policies.write_text(policies.read_text() + "\n# tuning\n")
    result = submit(work)
    assert result.exit_code == 3, result.output  # got as far as sending it
    warning = " ".join(result.stderr.split())  # rich wraps long lines
    assert f"uncommitted changes ({PACKAGE}/policies.py)" in warning
    assert "commit and push them" in warning and "--allow-dirty" in warning
    quiet = submit(work, "--allow-dirty")
    assert quiet.exit_code == 3 and "uncommitted" not in quiet.stderr


def test_renames_and_odd_file_names(tmp_path: Path) -> None:
    work = checkout(tmp_path)
    git(work, "mv", f"{PACKAGE}/policies.py", f"{PACKAGE}/renamed.py")
    (work / "with space.txt").write_text("x\n")
    (work / "naïve.txt").write_text("x\n")
    (work / " leading-space.txt").write_text("x\n")
    dirty = inspect_checkout(work).dirty
    assert sorted(dirty) == sorted(
        [
            f"{PACKAGE}/policies.py -> {PACKAGE}/renamed.py",
            "with space.txt",
            "naïve.txt",
            " leading-space.txt",
        ]
    )
    # a name that is not UTF-8 is shown, not a crash
    assert dirty_paths(b"?? caf\xe9.txt\0") == ["caf\\xe9.txt"]


def test_a_trifinger_toml_that_is_not_utf8_is_a_clear_error(tmp_path: Path) -> None:
    work = checkout(tmp_path)
    (work / "trifinger.toml").write_bytes(
        b'[trifinger_rl_experiment]\n# r\xe9glages\npush_policy = "zeropol.policies.Policy"\n'
    )
    commit_all(work, "latin-1 toml")
    commit = git(work, "rev-parse", "HEAD")
    with pytest.raises(ExperimentConfigError, match=r"byte 0xe9 on line 2 is not valid UTF-8"):
        committed_experiment_config(work, commit)
    result = submit(work)
    assert result.exit_code == 2, result.output
    assert "is not UTF-8 text" in result.stderr and "save it as UTF-8" in result.stderr
