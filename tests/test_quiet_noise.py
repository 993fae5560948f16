"""The robot's import-time noise stays out of the command line and the user's files.

pybullet's C extension prints ``pybullet build time: ...`` when first imported; gym 0.26
(pulled in by trifinger_simulation and trifinger_rl_datasets) prints a long notice that
it is unmaintained. ``policy_interface.quiet_imports`` drops exactly those two; every
other output, warning and import error must still come through. Everything here runs in
real subprocesses: the messages are written to the process's file descriptors.
"""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
from policies import write_policy

CLI = Path(sys.executable).with_name("trifinger-worker")
BANNER = "pybullet build time"
GYM_NOTICE = "Gym has been unmaintained"
NOISE = (BANNER, GYM_NOTICE)


def run(args: list[str], timeout: float = 120, **env: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        args,
        capture_output=True,
        text=True,
        timeout=timeout,
        env={**os.environ, "COLUMNS": "200", "NO_COLOR": "1", **env},
        check=False,
    )


def python(code: str, **env: str) -> subprocess.CompletedProcess[str]:
    return run([sys.executable, "-c", textwrap.dedent(code)], **env)


def assert_no_noise(*texts: str) -> None:
    for text in texts:
        for noise in NOISE:
            assert noise not in text, text


# -- the helper, in a fresh process -------------------------------------------------------


def test_without_the_helper_the_imports_are_noisy() -> None:
    """The premise: this environment's pybullet and gym do print (else the tests below
    would prove nothing)."""
    result = python("from trifinger_rl_datasets import PolicyBase")
    assert result.returncode == 0, result.stderr
    output = result.stdout + result.stderr
    assert BANNER in output
    assert GYM_NOTICE in output


def test_after_install_importing_the_robot_stack_prints_nothing() -> None:
    result = python(
        """
        from trifinger_cluster.policy_interface import quiet_imports
        quiet_imports.install()
        from trifinger_rl_datasets import PolicyBase, PolicyConfig
        import gym, pybullet, trifinger_simulation
        # each module got its real loader back
        assert type(pybullet.__loader__).__name__ == "ExtensionFileLoader", pybullet.__loader__
        assert type(gym.__spec__.loader).__name__ == "SourceFileLoader", gym.__spec__.loader
        # gym_notices' table is intact for anyone who reads it
        import gym_notices.notices
        assert gym_notices.notices.notices
        """
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout == ""
    assert result.stderr == ""


def test_install_is_idempotent_and_the_helper_is_light() -> None:
    result = python(
        """
        import sys
        from trifinger_cluster.policy_interface import quiet_imports
        quiet_imports.install()
        quiet_imports.install()
        finders = [f for f in sys.meta_path if isinstance(f, quiet_imports.QuietFinder)]
        heavy = [m for m in ("pybullet", "gym", "trifinger_simulation",
                             "trifinger_rl_datasets") if m in sys.modules]
        print(len(finders), heavy)
        """
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == "1 []"


def _shadow(tmp_path: Path, name: str, source: str) -> Path:
    """A module of that name that comes before the installed one on PYTHONPATH."""
    folder = tmp_path / "shadow"
    folder.mkdir(exist_ok=True)
    (folder / f"{name}.py").write_text(textwrap.dedent(source), encoding="utf-8")
    return folder


def test_a_broken_pybullet_import_still_shows_its_error_and_its_other_output(
    tmp_path: Path,
) -> None:
    shadow = _shadow(
        tmp_path,
        "pybullet",
        """
        import os
        os.write(2, b"pybullet build time: Jan  1 2000 00:00:00\\n")
        os.write(1, b"kept on stdout\\n")
        os.write(2, b"kept on stderr\\n")
        raise ImportError("libGL.so.1: cannot open shared object file")
        """,
    )
    result = python(
        """
        from trifinger_cluster.policy_interface import quiet_imports
        quiet_imports.install()
        print("before", flush=True)
        import pybullet
        """,
        PYTHONPATH=str(shadow),
    )
    assert result.returncode == 1
    assert result.stdout == "before\nkept on stdout\n"
    assert "kept on stderr\n" in result.stderr
    assert "ImportError: libGL.so.1: cannot open shared object file" in result.stderr
    assert "Traceback" in result.stderr
    assert BANNER not in result.stderr


def test_only_gyms_notice_is_hidden_not_warnings_or_errors(tmp_path: Path) -> None:
    # gym's own way of printing the notice (the end of gym/__init__.py), then a warning,
    # some output and an import error
    shadow = _shadow(
        tmp_path,
        "gym",
        """
        import sys
        import warnings
        import gym_notices.notices as notices
        notice = notices.notices.get("0.26.2")
        if notice:
            print(notice, file=sys.stderr)
        warnings.warn("a real warning from gym", UserWarning)
        print("gym says hello", file=sys.stderr)
        raise RuntimeError("gym is broken")
        """,
    )
    result = python(
        """
        from trifinger_cluster.policy_interface import quiet_imports
        quiet_imports.install()
        try:
            import gym
        except RuntimeError as error:
            print("caught", error)
        import gym_notices.notices
        print("table restored", bool(gym_notices.notices.notices.get("0.26.2")))
        """,
        PYTHONPATH=str(shadow),
    )
    assert result.returncode == 0, result.stderr
    assert result.stdout == "caught gym is broken\ntable restored True\n"
    assert "UserWarning: a real warning from gym" in result.stderr
    assert "gym says hello" in result.stderr
    assert GYM_NOTICE not in result.stderr


# -- trifinger-worker ---------------------------------------------------------------------


@pytest.mark.parametrize(
    "args",
    [
        ["--help"],
        ["run-local", "--help"],
        ["run-job", "--help"],
        ["validate", "--help"],
        ["serve", "--help"],
        ["run-local", "/no/such/policy", "--out", "/tmp/unused"],  # a usage error
    ],
    ids=["help", "run-local-help", "run-job-help", "validate-help", "serve-help", "usage"],
)
def test_worker_commands_show_no_robot_noise(args: list[str]) -> None:
    result = run([str(CLI), *args])
    assert result.returncode in (0, 2), result.stderr
    assert "Usage" in result.stdout + result.stderr or "error" in result.stderr
    assert_no_noise(result.stdout, result.stderr)


USER_LINE = "hello from the policy on stderr"

RL_DATASETS_POLICY = f"""
class Policy(RLPolicyBase):
    def __init__(self, action_space, observation_space, episode_length):
        super().__init__(action_space, observation_space, episode_length)
        print({USER_LINE!r}, file=sys.stderr)

    @staticmethod
    def get_policy_config():
        return PolicyConfig()

    def get_action(self, observation):
        return np.zeros(9)
"""


@pytest.fixture(scope="module")
def run_local_job(
    tmp_path_factory: pytest.TempPathFactory,
) -> tuple[subprocess.CompletedProcess[str], Path]:
    """One short run-local of a policy written against trifinger_rl_datasets."""
    tmp_path = tmp_path_factory.mktemp("quiet")
    policy = write_policy(
        tmp_path,
        RL_DATASETS_POLICY,
        extra="from trifinger_rl_datasets import PolicyBase as RLPolicyBase, PolicyConfig\n",
    )
    out = tmp_path / "out"
    result = run(
        [
            str(CLI),
            "run-local",
            str(policy.path),
            "--task",
            "push",
            "--episodes",
            "1",
            "--episode-length",
            "5",
            "--clock",
            "fast",
            "--out",
            str(out),
        ],
        timeout=300,
    )
    assert result.returncode == 0, result.stdout + result.stderr
    return result, out


def test_run_local_output_has_no_robot_noise(
    run_local_job: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    result, _out = run_local_job
    assert "succeeded" in result.stdout
    assert_no_noise(result.stdout, result.stderr)


def test_user_stderr_holds_only_what_the_policy_wrote(
    run_local_job: tuple[subprocess.CompletedProcess[str], Path],
) -> None:
    _result, out = run_local_job
    assert (out / "user_stderr.txt").read_text() == USER_LINE + "\n"
    assert (out / "user_stdout.txt").read_text() == ""
