"""Text from a policy or a repository is made safe once, where it enters, for every sink.

The reproductions of the attack report, through the real path: a sandboxed policy whose
exception message holds a lone surrogate (which UTF-8 cannot encode: the job's end could
not be reported, and an episode's log record could not be written) or terminal control
sequences (a window title, a clipboard write, a cleared screen); a real git repository
with a file name longer than the file system allows (once a host error on every robot);
and a robot's report quoting ``<!channel>`` to the operators' chat webhook.
"""

from __future__ import annotations

import json
import subprocess
import textwrap
from pathlib import Path

import httpx
import pytest
from alert_receivers import WebhookReceiver
from hostile_repos import git_repo, policy_files, policy_repo, run_repo
from server_fixtures import API, ClusterFactory
from suite_report import missing_on_host

from trifinger_cluster.client.terminal_text import escape
from trifinger_cluster.datasets.episode_log import read_episodes
from trifinger_cluster.policy_interface.protocol.names import JobStatus
from trifinger_cluster.policy_interface.protocol.robot_api import LogReport, StateReport
from trifinger_cluster.policy_interface.untrusted_text import CUT_MARK, is_safe_text, safe_text
from trifinger_cluster.server.models import Role
from trifinger_cluster.server.notify import deliver_pending
from trifinger_cluster.worker.sandbox import Sandbox, SandboxUnavailable

SURROGATE = chr(0xD800)
#: OSC 0 (window title), OSC 52 (clipboard write), CSI 2J (clear screen), a C1 CSI, CR
TERMINAL_TRICKS = "\x1b]0;owned\x07\x1b]52;c;aGk=\x07\x1b[2J\x9b31m\roverwritten"

try:
    Sandbox().probe()
    _NO_SANDBOX = ""
except SandboxUnavailable as error:  # pragma: no cover - depends on the host
    _NO_SANDBOX = missing_on_host(f"the bubblewrap sandbox: {error}")
needs_sandbox = pytest.mark.skipif(bool(_NO_SANDBOX), reason=_NO_SANDBOX)


def encodable_everywhere(text: str) -> None:
    """What the sinks need: UTF-8 (httpx, HDF5, PostgreSQL), no control characters."""
    text.encode("utf-8")
    httpx.Request("POST", "http://127.0.0.1/", json={"message": text})
    assert is_safe_text(text), repr(text)


# -- the function ------------------------------------------------------------------------


def test_unsafe_characters_are_shown_as_escapes_and_the_rest_is_kept() -> None:
    shown = safe_text(f"x{SURROGATE} {TERMINAL_TRICKS}\n\tünïcödé \u202eevil\x00\x7f")
    assert shown == (
        "x\\ud800 \\x1b]0;owned\\x07\\x1b]52;c;aGk=\\x07\\x1b[2J\\x9b31m\\x0doverwritten"
        "\n\tünïcödé \\u202eevil\\x00\\x7f"
    )
    encodable_everywhere(shown)
    assert safe_text(shown) == shown  # made safe twice is made safe once


def test_a_long_text_is_cut_with_a_mark() -> None:
    assert safe_text("a" * 50, limit=10) == "a" * 9 + CUT_MARK
    assert safe_text("a" * 10, limit=10) == "a" * 10


def test_the_robot_api_makes_a_stolen_tokens_text_safe_too() -> None:
    report = StateReport.model_validate({"state": "failed", "message": f"a{SURROGATE}\x1b[2J"})
    assert report.message == "a\\ud800\\x1b[2J"
    logs = LogReport.model_validate({"lines": [TERMINAL_TRICKS]})
    encodable_everywhere(logs.lines[0])


def test_the_terminal_client_shows_no_control_sequence() -> None:
    printed = escape(f"[bold]{TERMINAL_TRICKS}")
    assert "\x1b" not in printed and "\x9b" not in printed and "\r" not in printed
    assert printed.startswith("\\[bold]")


# -- the chat webhook --------------------------------------------------------------------


def test_an_alert_quoting_chat_markup_cannot_ping_or_link(make_cluster: ClusterFactory) -> None:
    with WebhookReceiver(fail_first=0) as hook:
        cluster = make_cluster(
            alert_webhook_url=hook.url, alert_delivery_interval_s=0, max_host_errors=5
        )
        alice = cluster.user("alice")
        olga = cluster.user("olga", Role.OPERATOR)
        r1 = cluster.robot("r1")
        reason = "git: <!channel> <https://evil.example|the logs> & more"
        for _ in range(2):
            job_id = cluster.submit_ok(alice, robot="r1")
            assert cluster.dispatch()
            assert r1.claim(job_id).status_code == 200
            assert r1.report(job_id, "host_error", message=reason).status_code == 204
            cluster.cancel(alice, job_id)
        assert deliver_pending(cluster.db, cluster.settings)["sent"] == 1
        (received,) = hook.wait(1)
    text = received["text"]
    assert "<" not in text and ">" not in text, text
    assert "&lt;!channel&gt; &lt;https://evil.example|the logs&gt; &amp; more" in text
    # the alert's own fields stay the plain values, for a receiver that escapes itself
    assert reason in received["alert"]["details"]["reasons"]
    alerts = cluster.client.get(f"{API}/alerts", headers=olga.headers).json()["data"]
    assert reason in alerts[0]["details"]["reasons"]


# -- a sandboxed policy's words ------------------------------------------------------------


def _raising(message: str) -> str:
    return f"raise ValueError({message!r})"


def _job(tmp_path: Path) -> Path:
    return tmp_path / "work" / "job"


@needs_sandbox
@pytest.mark.parametrize("where", ["warm_up", "episode"])
def test_a_lone_surrogate_in_an_exception_fails_the_job_and_is_reported(
    tmp_path: Path, where: str
) -> None:
    """The issue's one line: ``raise ValueError('x' + chr(0xD800))``. Raised in the
    warm-up, the end could not be sent (the robot stayed busy, for ever, resent at every
    restart); raised in an episode, the episode's record could not be written (a host
    error, and a second robot blamed). Now both are the user's failure, reported."""
    code = textwrap.dedent(
        f"""
        if {"True" if where == "warm_up" else "self.step == 3"}:
            raise ValueError("x" + chr(0xD800) + " and " + {TERMINAL_TRICKS!r})
        return np.zeros(9)
        """
    )
    body = {"warm_up": code} if where == "warm_up" else {"get_action": code}
    repo = policy_repo(tmp_path / "repo", packaging=None, **body)
    outcome = run_repo(repo.url, _job(tmp_path))
    assert outcome.status is JobStatus.FAILED, outcome.message
    assert "ValueError: x\\ud800 and \\x1b]0;owned\\x07" in outcome.message, outcome.message
    encodable_everywhere(outcome.message)
    report = json.loads((outcome.out_dir / "report.json").read_text())
    assert report["message"] == outcome.message
    if where == "episode":
        assert report["episodes_completed"] == 0 and report["self_test"]["passed"]
        log = read_episodes(outcome.out_dir / "episodes.hdf5")
        assert log.n_episodes == 1
        assert "ValueError: x\\ud800" in log.message[0]


# -- a repository's content ------------------------------------------------------------------


def _with_long_file_name(repo_path: Path) -> str:
    """Commit a tree entry whose name no Linux file system takes (300 bytes, with an
    escape sequence in it), as an attacker builds it with git's plumbing."""
    name = "\x1b[2J" + "n" * 296

    def git(*args: str, stdin: str | None = None) -> str:
        return subprocess.run(
            ["git", *args], cwd=repo_path, input=stdin, capture_output=True, text=True, check=True
        ).stdout.strip()

    blob = git("hash-object", "-w", "--stdin", stdin="data\n")
    git("update-index", "--add", "--cacheinfo", f"100644,{blob},{name}")
    git("-c", "user.name=a", "-c", "user.email=a@example.org", "commit", "-qm", "long name")
    return name


@needs_sandbox
def test_a_file_name_too_long_for_the_file_system_is_the_users_failure(tmp_path: Path) -> None:
    repo = git_repo(tmp_path / "repo", policy_files())
    _with_long_file_name(repo.path)
    outcome = run_repo(repo.url, _job(tmp_path))
    assert outcome.status is JobStatus.FAILED, outcome.message  # not a host error
    assert "cannot be checked out" in outcome.message, outcome.message
    assert "File name too long" in outcome.message, outcome.message
    assert "rename or remove that file" in outcome.message
    encodable_everywhere(outcome.message)
    assert not (_job(tmp_path) / "sandbox").exists()


# -- a robot token's reports ---------------------------------------------------------------


def _nested(depth: int) -> dict[str, object]:
    value: dict[str, object] = {"leaf": 1}
    for _ in range(depth):
        value = {"deeper": value}
    return value


def test_a_self_test_nested_900_levels_deep_is_refused(make_cluster: ClusterFactory) -> None:
    """Accepted before (``checks: list[dict]``), it made the fleet's pages answer 500
    ("Maximum serialization depth exceeded") from then on."""
    cluster = make_cluster()
    olga = cluster.user("olga", Role.OPERATOR)
    r1 = cluster.robot("r1")
    deep = {"name": "reach_pose_0", "passed": True, "detail": _nested(900)}
    refused = r1._post(
        "/robots/self-test", json={"passed": True, "summary": "ok", "checks": [deep]}
    )
    assert refused.status_code == 422, refused.text
    extra = {"name": "reach_pose_0", "passed": True, "more": _nested(3)}
    refused = r1._post(
        "/robots/self-test", json={"passed": True, "summary": "ok", "checks": [extra]}
    )
    assert refused.status_code == 422, refused.text
    # a real check is kept as sent, and every page of the fleet still answers
    check = {"name": "reach_pose_0", "passed": True, "value": 0.01, "threshold": 0.2,
             "bound": "max", "detail": f"error {TERMINAL_TRICKS}"}  # fmt: skip
    stored = r1._post(
        "/robots/self-test", json={"passed": True, "summary": "ok", "checks": [check]}
    )
    assert stored.status_code == 204, stored.text
    for path in ("/operators/robots", "/robots/r1/self-tests"):
        response = cluster.client.get(f"{API}{path}", headers=olga.headers)
        assert response.status_code == 200, (path, response.text)
    (kept,) = cluster.client.get(f"{API}/robots/r1/self-tests", headers=olga.headers).json()[
        "data"
    ][0]["checks"]
    assert kept == {**check, "detail": safe_text(check["detail"])}
