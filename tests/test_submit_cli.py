"""``trifinger-submit`` end to end against a live cluster: the real server under uvicorn,
the real dispatcher, a real ``trifinger-worker serve`` on a simulated robot, real Redis
(``live_cluster``), and real git checkouts whose ``origin`` is a bare repository in the
test's folder (``file://``, allowed by the test settings).

Output is checked with typer's ``CliRunner`` (rich writes to the captured streams), and
``watch`` also in a real pseudo-terminal, where rich draws its live view.
"""

from __future__ import annotations

import fcntl
import json
import os
import pty
import re
import select
import struct
import subprocess
import sys
import termios
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import h5py
import pytest
from hostile_repos import policy_files
from live_cluster import Cluster, RedisServer, start_cluster, wait_for
from typer.testing import CliRunner, Result

from trifinger_cluster.client.cli import app
from trifinger_cluster.client.exit_codes import ExitCode
from trifinger_cluster.client.git_checkout import submit_url

ROBOT = "sim-test-1"
SHORT = ["--episodes", "1", "--episode-length", "10", "--clock", "fast"]
GIT_ENV = {
    "GIT_CONFIG_NOSYSTEM": "1",
    "GIT_CONFIG_GLOBAL": "/dev/null",
    "GIT_AUTHOR_NAME": "Researcher",
    "GIT_AUTHOR_EMAIL": "researcher@example.org",
    "GIT_COMMITTER_NAME": "Researcher",
    "GIT_COMMITTER_EMAIL": "researcher@example.org",
}


# -- fixtures ---------------------------------------------------------------------------------


@pytest.fixture(autouse=True)
def _isolated_config(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No real config file, no real environment, git without the user's configuration."""
    monkeypatch.setenv("TRIFINGER_SUBMIT_CONFIG", str(tmp_path / "config" / "config.toml"))
    monkeypatch.delenv("TRIFINGER_URL", raising=False)
    monkeypatch.delenv("TRIFINGER_TOKEN", raising=False)
    monkeypatch.setenv("COLUMNS", "200")
    for key, value in GIT_ENV.items():
        monkeypatch.setenv(key, value)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cluster]:
    """One cluster with one simulated robot for the module (each test its own repos)."""
    folder = tmp_path_factory.mktemp("live")
    with (
        RedisServer(folder / "redis") as redis,
        start_cluster(folder / "cluster", redis.url, robots=[ROBOT]) as cluster,
    ):
        yield cluster


@pytest.fixture
def idle(tmp_path: Path) -> Iterator[Cluster]:
    """A cluster of this test only, whose robot has no worker: jobs stay queued. Quota: 2
    queued jobs per user."""
    with (
        RedisServer(tmp_path / "redis") as redis,
        start_cluster(
            tmp_path / "cluster",
            redis.url,
            robots=[ROBOT],
            start_workers=False,
            max_queued_jobs_per_user=2,
        ) as cluster,
    ):
        yield cluster


def git(cwd: Path, *args: str) -> str:
    done = subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=False)
    assert done.returncode == 0, f"git {' '.join(args)}: {done.stderr}"
    return done.stdout.strip()


def checkout(tmp_path: Path, get_action: str = "return np.zeros(9)") -> tuple[Path, Path]:
    """A researcher's checkout (branch main, pushed) and its origin, a bare repository."""
    origin = tmp_path / "origin.git"
    git(tmp_path, "init", "-q", "--bare", "-b", "main", str(origin))
    work = tmp_path / "policy"
    work.mkdir()
    git(work, "init", "-q", "-b", "main")
    for name, content in policy_files(get_action, packaging=None).items():
        (work / name).parent.mkdir(parents=True, exist_ok=True)
        (work / name).write_text(content)
    git(work, "add", "-A")
    git(work, "commit", "-q", "--no-gpg-sign", "-m", "policy")
    git(work, "remote", "add", "origin", origin.as_uri())
    git(work, "push", "-q", "-u", "origin", "main")
    return work, origin


def env_for(cluster: Cluster, token: str | None = None) -> dict[str, str]:
    return {
        "TRIFINGER_URL": cluster.base_url,
        "TRIFINGER_TOKEN": token if token is not None else cluster.user_tokens["alice"],
    }


def run(args: list[str], env: dict[str, str] | None = None) -> Result:
    return CliRunner().invoke(app, args, env=env, catch_exceptions=False)


def parsed(result: Result) -> Any:
    return json.loads(result.stdout)


# -- the happy path ---------------------------------------------------------------------------


def test_submit_wait_results_download_from_a_checkout(live: Cluster, tmp_path: Path) -> None:
    work, origin = checkout(tmp_path)
    commit = git(work, "rev-parse", "HEAD")
    env = env_for(live)

    submitted = run(["submit", str(work), *SHORT, "--wait"], env)
    assert submitted.exit_code == 0, submitted.output + live.worker_tail()
    assert "Submitted job" in submitted.stdout and "position" in submitted.stdout
    assert "warning" not in submitted.stderr  # clean tree, pushed commit
    assert "episode 1/1:" in submitted.stdout  # the per-episode line of the watch
    assert "succeeded" in submitted.stdout
    assert "mean ± std" in submitted.stdout  # the results table after --wait
    job_id = int(submitted.stdout.split("Submitted job ")[1].split()[0])
    assert f"job page: {live.base_url}/dashboard/jobs/{job_id}\n" in submitted.stdout

    status = parsed(run(["status", str(job_id), "--json"], env))
    assert status["state"] == "succeeded" and status["commit"] == commit
    assert status["repository"] == origin.as_uri() and status["ref"] == commit
    assert status["robot"] == ROBOT

    table = run(["results", str(job_id)], env)
    assert table.exit_code == 0, table.output
    for header in ("Episode", "Success", "Transient success", "Return", "Late steps"):
        assert header in table.stdout
    assert "mean ± std" in table.stdout and "1/1 completed" in table.stdout
    # the latency of the real run, against the task's budget
    assert "policy latency per episode" in table.stdout and "┄┄ budget" in table.stdout
    assert re.search(r"\d+ steps over the [\d.]+ ms budget, \d+ late", table.stdout)
    document = parsed(run(["results", str(job_id), "--json"], env))
    (episode,) = document["results"]["episodes"]
    assert episode["n_steps"] == 10 and episode["success"] in (0, 1)
    assert {"success", "transient_success", "return", "late_steps"} <= set(episode)
    assert document["job"]["results"]["n_episodes"] == 1

    listing = parsed(run(["list", "--json"], env))
    assert job_id in [j["id"] for j in listing["data"]]
    assert str(job_id) in run(["list", "--state", "succeeded"], env).stdout

    logs = run(["logs", str(job_id)], env)
    assert "episode 1/1 started" in logs.stdout
    assert any("succeeded" in e["line"] for e in parsed(run(["logs", str(job_id), "--json"], env)))

    out = tmp_path / "out"
    fetched = run(["download", str(job_id), "--to", str(out)], env)
    assert fetched.exit_code == 0, fetched.output
    assert "sha256 verified" in fetched.stdout
    with h5py.File(out / "episodes.hdf5", "r") as hdf5:
        assert len(hdf5.keys()) > 0
    assert json.loads((out / "results.json").read_text())["episodes"][0]["n_steps"] == 10

    # an interrupted download: half the file is there; only the rest is fetched
    full = (out / "episodes.hdf5").read_bytes()
    (out / "episodes.hdf5").unlink()
    (out / "episodes.hdf5.part").write_bytes(full[: len(full) // 2])
    resumed = parsed(
        run(["download", str(job_id), "--to", str(out), "--only", "episodes.hdf5", "--json"], env)
    )
    (entry,) = resumed["files"]
    assert entry["resumed_from"] == len(full) // 2 and entry["verified"] is True
    assert (out / "episodes.hdf5").read_bytes() == full
    assert not (out / "episodes.hdf5.part").exists()
    # a corrupt partial file fails the checksum: exit 1 and nothing left behind
    (out / "episodes.hdf5").unlink()
    (out / "episodes.hdf5.part").write_bytes(b"x" * (len(full) // 2))
    corrupt = run(["download", str(job_id), "--to", str(out), "--only", "episodes.hdf5"], env)
    assert corrupt.exit_code == 1 and "does not match" in corrupt.stderr
    assert not (out / "episodes.hdf5.part").exists() and not (out / "episodes.hdf5").exists()

    missing = run(["download", str(job_id), "--only", "nope.bin", "--to", str(out)], env)
    assert missing.exit_code == 2 and "episodes.hdf5" in missing.stderr


def test_submit_json_wait_and_failed_job_exits_1(live: Cluster, tmp_path: Path) -> None:
    work, _ = checkout(tmp_path, get_action="raise RuntimeError('policy exploded')")
    result = run(["submit", str(work), *SHORT, "--wait", "--json"], env_for(live))
    assert result.exit_code == 1, result.output + live.worker_tail()
    document = parsed(result)
    assert document["job"]["state"] == "failed" and document["job"]["error"]
    assert document["queue_position"] >= 0 and document["task"] == "push"

    human = run(["results", str(document["id"])], env_for(live))
    assert human.exit_code == 1 and "failed" in human.stdout
    watched = run(["watch", str(document["id"])], env_for(live))
    assert watched.exit_code == 1 and "failed" in watched.stdout


def test_watch_in_a_real_terminal_shows_the_live_view(live: Cluster, tmp_path: Path) -> None:
    _, origin = checkout(tmp_path)
    job_id = live.submit(origin.as_uri(), episode_length=20)
    code, screen = run_in_pty(["watch", str(job_id)], env_for(live), timeout=180)
    assert code == 0, screen + live.worker_tail()
    assert f"job {job_id}" in screen
    assert "episodes" in screen and "steps" in screen  # the two bars
    assert "20/20" in screen  # the step bar, full
    assert "episode 1/1:" in screen and "succeeded" in screen
    assert "\x1b[" in screen  # rich drew it with terminal control sequences


# -- the checkout -----------------------------------------------------------------------------


def test_dirty_tree_warns_and_unpushed_commit_is_refused(idle: Cluster, tmp_path: Path) -> None:
    work, _ = checkout(tmp_path)
    env = env_for(idle)
    (work / "notes.txt").write_text("scratch\n")
    dirty = run(["submit", str(work), *SHORT, "--json"], env)
    assert dirty.exit_code == 0, dirty.output
    assert "uncommitted changes (notes.txt)" in dirty.stderr
    assert "not your working tree" in dirty.stderr
    assert parsed(dirty)["queue_position"] == 1

    git(work, "add", "notes.txt")
    git(work, "commit", "-q", "--no-gpg-sign", "-m", "notes")
    refused = run(["submit", str(work), *SHORT], env)
    assert refused.exit_code == 2
    assert "is not on origin" in refused.stderr
    assert "git push origin main" in refused.stderr
    document = parsed(run(["submit", str(work), *SHORT, "--json"], env))
    assert document["error"]["push_command"] == "git push origin main"
    # the command it prints is the one that fixes it
    subprocess.run(document["error"]["push_command"].split(), cwd=work, check=True)
    assert run(["submit", str(work), *SHORT], env).exit_code == 0

    # a detached HEAD: push it to a branch of its own
    git(work, "checkout", "-q", "--detach")
    (work / "more.txt").write_text("x\n")
    git(work, "add", "more.txt")
    git(work, "commit", "-q", "--no-gpg-sign", "-m", "more")
    short = git(work, "rev-parse", "HEAD")[:8]
    detached = run(["submit", str(work), *SHORT], env)
    assert detached.exit_code == 2
    assert f"git push origin {git(work, 'rev-parse', 'HEAD')}:refs/heads/trifinger-{short}" in (
        detached.stderr
    )


def test_trifinger_toml_is_checked_before_sending(idle: Cluster, tmp_path: Path) -> None:
    work, _ = checkout(tmp_path)
    (work / "trifinger.toml").write_text("[trifinger_rl_experiment]\n")
    git(work, "commit", "-q", "--no-gpg-sign", "-am", "broken toml")
    git(work, "push", "-q", "origin", "main")
    result = run(["submit", str(work), *SHORT], env_for(idle))
    assert result.exit_code == 2 and "names no policy" in result.stderr
    assert idle.user.get("/api/v1/jobs").json()["count"] == 0
    lift = run(["submit", str(work), "--task", "lift"], env_for(idle))
    assert lift.exit_code == 2

    not_a_checkout = run(["submit", str(tmp_path / "origin.git" / "refs")], env_for(idle))
    assert not_a_checkout.exit_code == 2 and "not a git checkout" in not_a_checkout.stderr


def test_remote_urls_become_what_the_cluster_fetches(tmp_path: Path) -> None:
    assert submit_url("git@github.com:me/policy.git", tmp_path) == (
        "https://github.com/me/policy.git"
    )
    assert submit_url("ssh://git@GitHub.com/me/policy", tmp_path) == "https://github.com/me/policy"
    assert submit_url("https://github.com/me/p", tmp_path) == "https://github.com/me/p"
    assert submit_url("../bare.git", tmp_path / "work") == (tmp_path / "bare.git").as_uri()


# -- errors a person can act on ----------------------------------------------------------------


def test_unreachable_server_exits_3_naming_the_url(tmp_path: Path) -> None:
    from served_app import free_port

    url = f"http://127.0.0.1:{free_port()}"
    result = run(["status", "1", "--url", url, "--token", "tfr_x"])
    assert result.exit_code == 3
    assert f"cannot reach the server at {url}/api/v1/jobs/1" in result.stderr
    assert "--url" in result.stderr
    document = parsed(run(["list", "--json"], {"TRIFINGER_URL": url, "TRIFINGER_TOKEN": "x"}))
    assert document["error"]["exit_code"] == 3 and document["error"]["url"].startswith(url)
    assert "TRIFINGER_URL" in run(["list"], {"TRIFINGER_URL": url}).stderr

    no_url = run(["list"])
    assert no_url.exit_code == 2 and "trifinger-submit login" in no_url.stderr


def test_bad_or_missing_token_exits_auth_with_login_hint(idle: Cluster) -> None:
    bad = run(["list"], env_for(idle, token="tfr_not_a_token"))
    assert bad.exit_code == ExitCode.AUTH
    assert "rejected the token from TRIFINGER_TOKEN" in bad.stderr
    assert "trifinger-submit login" in bad.stderr
    missing = run(["list", "--url", idle.base_url])
    assert missing.exit_code == ExitCode.AUTH and "no API token" in missing.stderr
    assert "trifinger-submit login" in missing.stderr


def test_login_writes_a_private_config_used_afterwards(idle: Cluster, tmp_path: Path) -> None:
    path = tmp_path / "config" / "config.toml"
    refused = run(["login", "--url", idle.base_url, "--token", "tfr_wrong"])
    assert refused.exit_code == ExitCode.AUTH and not path.exists()
    token = idle.user_tokens["alice"]
    done = run(["login", "--url", idle.base_url, "--token", token])
    assert done.exit_code == 0, done.output
    assert "shell's history" in done.stderr and "--with-token" in done.stderr
    assert path.stat().st_mode & 0o777 == 0o600
    assert token in path.read_text()
    assert run(["list", "--json"]).exit_code == 0  # no --url, no environment
    prompted = CliRunner().invoke(app, ["login", "--json"], input=f"{token}\n")
    assert prompted.exit_code == 0 and json.loads(prompted.stdout)["url"] == idle.base_url


def test_login_with_token_reads_it_from_stdin(idle: Cluster, tmp_path: Path) -> None:
    path = tmp_path / "config" / "config.toml"
    token = idle.user_tokens["alice"]
    piped = CliRunner().invoke(
        app, ["login", "--url", idle.base_url, "--with-token"], input=f"{token}\n"
    )
    assert piped.exit_code == 0, piped.output
    assert token in path.read_text() and "history" not in piped.stderr
    wrong = CliRunner().invoke(
        app, ["login", "--url", idle.base_url, "--with-token"], input="tfr_wrong\n"
    )
    assert wrong.exit_code == ExitCode.AUTH and token in path.read_text()
    empty = CliRunner().invoke(app, ["login", "--url", idle.base_url, "--with-token"], input="")
    assert empty.exit_code == ExitCode.USAGE and "held no token" in empty.stderr
    assert "--with-token" in run(["login", "--help"]).stdout
    assert "--token" not in run(["login", "--help"]).stdout.replace("--with-token", "")


def test_version_completion_and_exit_codes_in_help() -> None:
    version = run(["--version"])
    assert version.exit_code == 0 and version.stdout.startswith("trifinger-submit ")
    top = run(["--help"])
    assert "--install-completion" in top.stdout and "Exit codes:" in top.stdout
    for command in ("submit", "status", "list", "watch", "logs", "results", "download", "open"):
        shown = run([command, "--help"]).stdout
        assert "Examples:" in shown and f"trifinger-submit {command}" in shown, command
        assert "7  the server refused" in shown, command
    submit_help = run(["submit", "--help"]).stdout
    assert "push|lift" in submit_help and "realtime|fast" in submit_help


def test_quota_exceeded_says_the_limit_and_what_is_running(idle: Cluster, tmp_path: Path) -> None:
    work, _ = checkout(tmp_path)
    env = env_for(idle)
    ids = [parsed(run(["submit", str(work), *SHORT, "--json"], env))["id"] for _ in range(2)]
    result = run(["submit", str(work), *SHORT], env)
    assert result.exit_code == ExitCode.REFUSED
    assert "quota exceeded" in result.stderr and "the limit is 2" in result.stderr
    assert f"{ids[0]} (queued), {ids[1]} (queued)" in result.stderr
    assert parsed(run(["submit", str(work), *SHORT, "--json"], env))["error"]["status"] == 429


def test_host_not_allowed_names_the_allowed_hosts(idle: Cluster) -> None:
    args = ["submit", "--repo", "https://gitlab.com/me/policy", "--ref", "main", "--task", "push"]
    result = run(args, env_for(idle))
    assert result.exit_code == ExitCode.REFUSED
    assert "gitlab.com is not allowed" in result.stderr
    assert "allowed hosts: github.com" in result.stderr
    assert "push the repository there" in result.stderr
    usage = run(["submit", "--repo", "https://github.com/me/p"], env_for(idle))
    assert usage.exit_code == 2 and "--ref" in usage.stderr
    assert run(["submit", "--task", "pull"], env_for(idle)).exit_code == 2


def test_cancelled_job_exits_4_and_wait_timeout_exits_4(idle: Cluster, tmp_path: Path) -> None:
    work, _ = checkout(tmp_path)
    env = env_for(idle)
    timed = run(["submit", str(work), *SHORT, "--wait", "--timeout", "1.5"], env)
    assert timed.exit_code == 4 and "has not ended after 1.5 s" in timed.stderr
    job_id = idle.user.get("/api/v1/jobs").json()["data"][0]["id"]
    cancelled = run(["cancel", str(job_id)], env)
    assert cancelled.exit_code == 0 and f"job {job_id} cancelled" in cancelled.stdout
    assert run(["watch", str(job_id)], env).exit_code == 4
    assert run(["results", str(job_id)], env).exit_code == 4
    again = run(["cancel", str(job_id), "--json"], env)
    assert again.exit_code == 0 and parsed(again)["state"] == "cancelled"
    assert run(["status", "999"], env).exit_code == ExitCode.REFUSED


def test_watch_in_a_terminal_shows_the_queue_position(idle: Cluster, tmp_path: Path) -> None:
    _, origin = checkout(tmp_path)
    first = idle.submit(origin.as_uri())
    second = idle.submit(origin.as_uri())

    def cancel_first_later(master: int, screen: str) -> None:
        if "position 2 in the queue" in screen and not cancelled:
            cancelled.append(idle.user.post(f"/api/v1/jobs/{first}/cancel").status_code)
        if "position 1 in the queue" in screen and cancelled and len(cancelled) == 1:
            cancelled.append(idle.user.post(f"/api/v1/jobs/{second}/cancel").status_code)

    cancelled: list[int] = []
    code, screen = run_in_pty(["watch", str(second)], env_for(idle), 60, cancel_first_later)
    assert cancelled == [200, 200], screen
    assert code == 4 and "cancelled" in screen


def test_status_overview_and_validate_without_the_worker(idle: Cluster, tmp_path: Path) -> None:
    overview = run(["status"], env_for(idle))
    assert overview.exit_code == 0 and ROBOT in overview.stdout
    assert parsed(run(["status", "--json"], env_for(idle)))["robots"][0]["name"] == ROBOT

    work, _ = checkout(tmp_path)
    # the quick check of trifinger.toml needs nothing installed; the validator itself is
    # the worker's, and its absence is said plainly
    from trifinger_cluster.client import cli_validate

    original = cli_validate._worker_command
    cli_validate._worker_command = lambda: None  # type: ignore[assignment]
    try:
        missing = run(["validate", str(work)])
    finally:
        cli_validate._worker_command = original  # type: ignore[assignment]
    assert missing.exit_code == 2 and "trifinger-worker validate" in missing.stderr
    assert "not installed" in missing.stderr
    broken = tmp_path / "broken"
    broken.mkdir()
    result = run(["validate", str(broken)])
    assert result.exit_code == 2 and "trifinger.toml" in result.stderr


def test_validate_runs_the_job_runners_validator(tmp_path: Path) -> None:
    work, _ = checkout(tmp_path)
    result = run(["validate", str(work), "--steps", "5", "--json"])
    assert result.exit_code == 0, result.output
    report = parsed(result)
    assert report["passed"] is True and report["task"] == "push"
    human = run(["validate", str(work), "--steps", "5"])
    assert human.exit_code == 0 and "ready to submit" in human.stdout


# -- a real pseudo-terminal -----------------------------------------------------------------------


def run_in_pty(
    args: list[str],
    env: dict[str, str],
    timeout: float,
    on_output: Any = None,
) -> tuple[int, str]:
    """Run ``trifinger-submit ARGS`` with a pseudo-terminal (120x40) as its stdin, stdout
    and stderr; returns its exit code and everything it wrote."""
    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, 120, 0, 0))
    full_env = {**os.environ, **env, "TERM": "xterm-256color"}
    full_env.pop("COLUMNS", None)
    process = subprocess.Popen(
        [sys.executable, "-m", "trifinger_cluster.client.cli", *args],
        stdin=slave,
        stdout=slave,
        stderr=slave,
        env=full_env,
        close_fds=True,
    )
    os.close(slave)
    chunks: list[bytes] = []
    deadline = time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    data = os.read(master, 65536)
                except OSError:  # EIO: the child closed the terminal
                    break
                if not data:
                    break
                chunks.append(data)
                if on_output is not None:
                    on_output(master, b"".join(chunks).decode(errors="replace"))
            elif process.poll() is not None:
                break
        else:
            raise AssertionError(
                f"{args} still running after {timeout} s:\n"
                + b"".join(chunks).decode(errors="replace")
            )
        code = wait_for(lambda: process.poll() is not None, 10, "the CLI to exit")
        assert code
    finally:
        if process.poll() is None:
            process.kill()
        process.wait()
        os.close(master)
    return process.returncode, b"".join(chunks).decode(errors="replace")
