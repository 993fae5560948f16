"""The plain install is the researcher's: a fresh venv with ``pip install trifinger-cluster``
(no extra, not editable, from this checkout) runs ``trifinger-submit`` and imports the
policy interface, has none of the simulator, queue, web framework or database driver, and
the robot's and the operator's commands say which extra they need.

One venv for every check (about 10 s of pip, most of it numpy and the build backend).
"""

from __future__ import annotations

import subprocess
import sys
import venv
from pathlib import Path

import pytest
from served_app import free_port

from trifinger_cluster.client.exit_codes import ExitCode

ROOT = Path(__file__).resolve().parents[1]

# a fresh install: slow, so one of the few marked tests that CI runs all the same
pytestmark = pytest.mark.slow


def copy_checkout(to: Path) -> Path:
    """The checkout's files (tracked and new, not ignored) without .venv or build output,
    so that pip's in-tree build writes nothing into the working tree."""
    listed = subprocess.run(
        ["git", "ls-files", "-z", "--cached", "--others", "--exclude-standard"],
        cwd=ROOT,
        check=True,
        capture_output=True,
    ).stdout.decode()
    for name in filter(None, listed.split("\0")):
        source = ROOT / name
        if not source.is_file():  # deleted in the working tree, not yet staged
            continue
        target = to / name
        target.parent.mkdir(parents=True, exist_ok=True)
        target.write_bytes(source.read_bytes())
    return to


@pytest.fixture(scope="module")
def plain(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``bin`` folder of a fresh venv with the plain install."""
    base = tmp_path_factory.mktemp("plain-install")
    source = copy_checkout(base / "src")
    env_dir = base / "venv"
    venv.create(env_dir, with_pip=True, system_site_packages=False)
    done = subprocess.run(
        [str(env_dir / "bin" / "python"), "-m", "pip", "install", "--quiet", str(source)],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert done.returncode == 0, done.stdout + done.stderr
    return env_dir / "bin"


def run(
    bin_dir: Path, *args: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(bin_dir / args[0]), *args[1:]],
        capture_output=True,
        text=True,
        timeout=120,
        env=env,
        cwd=bin_dir,
    )


def test_the_venv_is_not_the_test_venv(plain: Path) -> None:
    done = run(plain, "python", "-c", "import sys; print(sys.prefix)")
    assert Path(done.stdout.strip()) == plain.parent
    assert plain.parent != Path(sys.prefix)


def test_submit_help_runs(plain: Path) -> None:
    for args in (["--help"], ["submit", "--help"]):
        done = run(plain, "trifinger-submit", *args)
        assert done.returncode == 0, done.stdout + done.stderr
        assert "Usage: trifinger-submit" in done.stdout


def test_policy_interface_and_clients_import(plain: Path) -> None:
    code = (
        "import trifinger_cluster.policy_interface as p, trifinger_cluster.client.api, "
        "trifinger_cluster.client.robot_client; print(p.PolicyBase.__name__)"
    )
    done = run(plain, "python", "-c", code)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "PolicyBase"


@pytest.mark.parametrize(
    "module", ["pybullet", "trifinger_simulation", "celery", "sqlalchemy", "fastapi", "psycopg"]
)
def test_no_robot_or_server_packages(plain: Path, module: str) -> None:
    done = run(plain, "python", "-c", f"import {module}")
    assert done.returncode != 0
    assert f"No module named '{module}'" in done.stderr


def test_submit_to_an_unreachable_server_says_so(plain: Path, tmp_path: Path) -> None:
    port = free_port()  # closed again: nothing listens there
    env = {
        "PATH": f"{plain}:/usr/bin:/bin",
        "HOME": str(tmp_path),
        "TRIFINGER_URL": f"http://127.0.0.1:{port}",
        "TRIFINGER_TOKEN": "tfr_not-checked",
    }
    done = run(
        plain,
        "trifinger-submit",
        "submit",
        "--repo",
        "https://example.invalid/policy.git",
        "--ref",
        "main",
        "--task",
        "push",
        env=env,
    )
    output = done.stdout + done.stderr
    assert done.returncode == ExitCode.UNREACHABLE, output
    assert f"127.0.0.1:{port}" in done.stderr
    assert "Traceback" not in output and "ImportError" not in output


@pytest.mark.parametrize(
    ("command", "extra"), [("trifinger-worker", "worker"), ("trifinger-cluster", "server")]
)
def test_a_command_without_its_extra_names_it(plain: Path, command: str, extra: str) -> None:
    done = run(plain, command, "--help")
    assert done.returncode == ExitCode.USAGE
    assert done.stdout == ""
    assert done.stderr.startswith(
        f"{command} needs the {extra} extra: pip install 'trifinger-cluster[{extra}]'"
    )
    assert "Traceback" not in done.stderr


def test_validate_without_the_worker_names_the_extra(plain: Path, tmp_path: Path) -> None:
    policy = tmp_path / "policy"
    policy.mkdir()
    (policy / "trifinger.toml").write_text(
        '[trifinger_rl_experiment]\ntask = "push"\n'
        'push_policy = "pkg.policies.Push"\nlift_policy = "pkg.policies.Lift"\n'
    )
    done = run(plain, "trifinger-submit", "validate", str(policy))
    output = done.stdout + done.stderr
    assert done.returncode == ExitCode.USAGE, output
    assert "pip install 'trifinger-cluster[worker]'" in " ".join(output.split())
    assert "Traceback" not in output
