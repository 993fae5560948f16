"""`trifinger-worker validate` as a researcher meets it: timing judged after the warm-up,
slow steps named with a fix, a crashing policy's own stderr quoted, and the folder kept
on request (the validation runs in a temporary folder it deletes)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from hostile_repos import GitRepo, policy_files

CLI = Path(sys.executable).with_name("trifinger-worker")

#: the public TorchScript example's pattern: its first three calls compile (~0.3 s,
#: 90 ms, 20 ms), then every call is fast
COMPILES_ON_FIRST_CALLS = """
compile_s = (0.3, 0.09, 0.025)
if self.calls < len(compile_s):
    time.sleep(compile_s[self.calls])
self.calls += 1
return np.zeros(9)
"""


def run_validate(path: Path, *args: str) -> subprocess.CompletedProcess[str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("TRIFINGER_WORKER_")}
    env.update({"COLUMNS": "200", "NO_COLOR": "1"})
    return subprocess.run(
        [str(CLI), "validate", *args, str(path)],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
        check=False,
    )


def write_repo(path: Path, get_action: str, **kwargs: str) -> Path:
    GitRepo(path).write(policy_files(get_action=get_action, **kwargs))
    return path


# validate judges the policy's real compute time against the step budget: alone on the machine
@pytest.mark.serial
def test_a_policy_that_compiles_on_its_first_calls_is_ready(tmp_path: Path) -> None:
    repo = write_repo(
        tmp_path / "jit",
        COMPILES_ON_FIRST_CALLS,
        init="self.calls = 0",
        warm_up=COMPILES_ON_FIRST_CALLS,
    )
    result = run_validate(repo, "--json")
    report = json.loads(result.stdout)
    timing = next(c for c in report["checks"] if c["name"] == "timing")
    assert result.returncode == 0 and report["passed"], timing
    assert "0 late steps" in timing["detail"]
    assert "warm-up before the episode (not timed)" in timing["detail"], timing


def test_slow_steps_are_named_with_how_late_and_a_hint(tmp_path: Path) -> None:
    slow = "if self.step in (4, 7):\n    time.sleep(0.05)\nreturn np.zeros(9)"
    repo = write_repo(tmp_path / "slow", slow)
    result = run_validate(repo, "--steps", "12")
    assert result.returncode == 1, result.stdout + result.stderr
    out = result.stdout
    assert "FAIL timing" in out and "not ready" in out, out
    assert "step 4: " in out and "step 7: " in out, out
    assert "ms late" in out and "warm your model up in __init__" in out, out
    assert "torch.set_num_threads(1)" in out


def test_a_crash_quotes_the_policys_stderr_and_keep_keeps_the_folder(tmp_path: Path) -> None:
    crash = (
        "if self.step == 2:\n"
        "    print('loading the value head from /nonexistent', file=sys.stderr)\n"
        "    raise FileNotFoundError('value_head.pt')\n"
        "return np.zeros(9)"
    )
    repo = write_repo(tmp_path / "crash", crash)
    result = run_validate(repo, "--keep", "--json")
    assert result.returncode == 1
    report = json.loads(result.stdout)
    failed = next(c for c in report["checks"] if not c["passed"])
    assert failed["name"] == "policy runs"
    detail = failed["detail"]
    # the message points at user_stderr.txt; its tail is in the message itself
    assert "loading the value head from /nonexistent" in detail, detail
    assert "FileNotFoundError: value_head.pt" in detail, detail
    kept = Path(report["kept_dir"])
    try:
        stderr_files = list(kept.rglob("user_stderr.txt"))
        assert stderr_files, list(kept.rglob("*"))
        assert "value_head.pt" in stderr_files[0].read_text()
    finally:
        subprocess.run(["rm", "-rf", str(kept)], check=False)


def test_without_keep_nothing_is_left_behind(tmp_path: Path) -> None:
    repo = write_repo(tmp_path / "zero", "return np.zeros(9)")
    result = run_validate(repo, "--json", "--steps", "3")
    report = json.loads(result.stdout)
    assert report["passed"], report
    assert report["kept_dir"] is None


def test_a_crash_in_the_warm_up_names_the_warm_up_call(tmp_path: Path) -> None:
    repo = write_repo(
        tmp_path / "warm",
        "return np.zeros(9)",
        warm_up="raise ValueError('the model file is missing')",
    )
    result = run_validate(repo, "--json")
    assert result.returncode == 1
    report = json.loads(result.stdout)
    failed = next(c for c in report["checks"] if not c["passed"])
    detail = failed["detail"]
    assert "the model file is missing" in detail, detail
    assert "warm-up call 1 (before the first episode)" in detail, detail
    assert "episode 0" not in detail.splitlines()[0], detail
