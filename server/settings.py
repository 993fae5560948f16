"""Server settings: one pydantic-settings class, validated at start (``TRIFINGER_*``)."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Literal
from urllib.parse import unquote, urlsplit

from pydantic import model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy

#: Values known to be weak: this repository's former defaults, its examples'
#: placeholders, and the usual guesses. Refused as a secret in every mode, development too
#: (compared without case, and without '-', '_' and spaces: "Change_Me" is "changeme").
KNOWN_WEAK_SECRETS = frozenset(
    {
        "",
        "changeme",
        "changethis",
        "replaceme",
        "secret",
        "mysecret",
        "supersecret",
        "development",
        "dev",
        "devel",
        "test",
        "testing",
        "testpepper",
        "pepper",
        "tokenpepper",
        "bench",
        "benchpepper",
        "benchpeppernotasecret0123456789",
        "password",
        "passw0rd",
        "p4ssw0rd",
        "admin",
        "root",
        "default",
        "example",
        "trifinger",
        "trifingercluster",
        "postgres",
        "redis",
        "guest",
        "letmein",
        "insecure",
        "notasecret",
        "xxx",
        "todo",
        "none",
        "null",
        "123456",
        "12345678",
        "1234567890",
        "qwerty",
    }
)
#: A token pepper shorter than this is refused (``secrets.token_urlsafe(32)`` has 43).
MIN_PEPPER_LENGTH = 32
#: ... and so is one with fewer distinct characters ("aaaa...", "0101...").
MIN_PEPPER_DISTINCT = 10
#: How to make a good secret; every refusal says it.
GENERATE_HINT = 'python -c "import secrets; print(secrets.token_urlsafe(32))"'


def _normalised(value: str) -> str:
    return re.sub(r"[-_\s]", "", value).lower()


def is_known_weak(value: str) -> bool:
    """Whether ``value`` is one of :data:`KNOWN_WEAK_SECRETS` (or one repeated character)."""
    folded = _normalised(value)
    return folded in KNOWN_WEAK_SECRETS or len(set(folded)) <= 1


def pepper_problem(pepper: str) -> str | None:
    """Why ``pepper`` is not a usable token pepper, or None."""
    if not pepper:
        return (
            "TRIFINGER_TOKEN_PEPPER is not set: set it to a long random secret, made with "
            f"{GENERATE_HINT} (`trifinger-cluster up` makes one per data folder)"
        )
    if is_known_weak(pepper):
        return (
            "TRIFINGER_TOKEN_PEPPER is a placeholder or a known weak value; set it to a long "
            f"random secret, made with {GENERATE_HINT}"
        )
    if len(pepper) < MIN_PEPPER_LENGTH or len(set(pepper)) < MIN_PEPPER_DISTINCT:
        return (
            f"TRIFINGER_TOKEN_PEPPER is too weak (at least {MIN_PEPPER_LENGTH} characters, "
            f"{MIN_PEPPER_DISTINCT} of them different); set it to a long random secret, made "
            f"with {GENERATE_HINT}"
        )
    return None


def metrics_token_problem(token: str) -> str | None:
    """Why ``token`` is not a usable scrape token for ``/metrics``, or None."""
    if not token:
        return "TRIFINGER_METRICS_TOKEN is not set"
    if (
        is_known_weak(token)
        or len(token) < MIN_PEPPER_LENGTH
        or len(set(token)) < MIN_PEPPER_DISTINCT
    ):
        return (
            f"TRIFINGER_METRICS_TOKEN is too weak (at least {MIN_PEPPER_LENGTH} characters, "
            f"{MIN_PEPPER_DISTINCT} of them different, no placeholder); set it to a long "
            f"random secret, made with {GENERATE_HINT}"
        )
    return None


def url_password(url: str) -> str | None:
    """The password in a database or broker URL, if it has one."""
    try:
        password = urlsplit(url).password
    except ValueError:
        return None
    return None if password is None else unquote(password)


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRIFINGER_", extra="ignore")

    #: "development" allows embedded defaults (a SQLite file, a broker on SQLite in the
    #: current folder); "production" requires every location to be set. Weak secrets are
    #: refused in both.
    environment: str = "development"
    #: SQLite file by default (embedded); postgresql+psycopg://... in production.
    database_url: str = "sqlite:///./trifinger-cluster.db"
    #: Celery broker: a SQLite-backed kombu transport needs no daemon; redis:// in production.
    broker_url: str = "sqla+sqlite:///./trifinger-cluster-broker.db"
    artifact_dir: Path = Path("./trifinger-artifacts")
    #: Secret mixed into token hashes and the key of the dashboard's tickets; no default
    #: (a default is a secret everybody knows): set it, in every mode, to a long random
    #: value (``secrets.token_urlsafe(32)``). ``trifinger-cluster up`` makes one per data
    #: folder. Changing it voids every token.
    token_pepper: str = ""
    allowed_hosts: tuple[str, ...] = ("github.com",)
    allow_local_repositories: bool = False
    max_queued_jobs_per_user: int = 20
    max_running_jobs_per_user: int = 4
    #: Whole job, from claim to final state; then timed_out.
    job_wall_time_s: float = 3600.0
    #: after a job's wall time, how long its worker has to stop it, self-test and send
    #: the end; then the server ends it as a host error and alerts (``overdue_jobs.py``)
    job_end_grace_s: float = 900.0
    #: A robot silent this long is offline; its running job is re-queued.
    heartbeat_timeout_s: float = 30.0
    #: A job at most this many host errors before it counts as failed.
    max_host_errors: int = 2
    max_request_bytes: int = 1024 * 1024
    #: Uploads from workers (artifacts) may be larger.
    max_artifact_bytes: int = 2 * 1024**3
    #: Seconds the dispatcher sleeps between rounds, unless a wake-up comes first (a job
    #: queued, a robot free: ``wakeups``); the rounds are the durable path, a wake-up that
    #: gets lost only waits for the next one.
    dispatch_interval_s: float = 0.2
    #: Wake the dispatcher and the job event streams right after a commit that concerns
    #: them (server/wakeup.py). False: polling only (the benchmarks' baseline).
    wakeups: bool = True
    #: How wake-ups reach other processes: "auto" (PostgreSQL NOTIFY on a PostgreSQL
    #: database, else Redis pub/sub with a Redis broker, else Unix sockets beside the
    #: SQLite file), "postgresql", "redis", "socket", or "in-process" (this process only).
    wakeup_transport: Literal["auto", "postgresql", "redis", "socket", "in-process"] = "auto"
    #: How long an evaluation's job waits for its robot (its goals are that robot's)
    #: while the robot is out of service (draining, deactivated, offline); then the job
    #: is cancelled and the evaluation counts that robot's trial as missing.
    evaluation_robot_wait_s: float = 3600.0
    #: How long a job's videos (pending or rendering) may go without news from its robot
    #: after the job's end before they are unavailable (the robot renders at idle
    #: priority, between realtime jobs: a day leaves it room). A late delivery still counts.
    video_wait_s: float = 24 * 3600.0
    #: a user's ended jobs whose videos are still to come (asked for or by default):
    #: beyond this, a request for an old job's videos is refused until some are done
    max_video_requests_per_user: int = 4
    #: a robot's ended jobs whose videos it still has to render: beyond this, requests
    #: for its old jobs' videos are refused (its spool is bounded too, on the robot PC)
    max_video_backlog_per_robot: int = 8

    # -- alerts (server/alerts.py, server/notify.py) --------------------------------------
    #: SMTP server for alert mails; no mail is sent while it is empty
    smtp_host: str = ""
    smtp_port: int = 587
    #: STARTTLS after connecting (port 587), or TLS from the start (``smtp_ssl``, port 465;
    #: then ``smtp_starttls`` is not used)
    smtp_starttls: bool = True
    smtp_ssl: bool = False
    smtp_username: str = ""
    smtp_password: str = ""
    smtp_timeout_s: float = 10.0
    alert_email_from: str = "trifinger-cluster@localhost"
    #: recipients (JSON list in the environment: '["ops@example.org"]')
    alert_email_to: tuple[str, ...] = ()
    #: JSON POST with a Slack-compatible "text" field; none while empty
    alert_webhook_url: str = ""
    alert_webhook_timeout_s: float = 10.0
    #: a repeat of an open alert (same robot, same kind) is mailed again at most this often
    alert_cooldown_s: float = 3600.0
    #: this many host errors on one robot within the window raise an alert
    host_error_alert_count: int = 2
    host_error_alert_window_s: float = 3600.0
    #: failed deliveries are retried after 5 s, 10 s, 20 s, ... up to the maximum
    alert_retry_base_s: float = 5.0
    alert_retry_max_s: float = 600.0
    alert_max_attempts: int = 10
    #: the API process sends pending deliveries from a background thread this often
    #: (0 switches the thread off, e.g. when ``trifinger-cluster notifier`` runs instead)
    alert_delivery_interval_s: float = 2.0
    #: how far back /metrics looks at finished jobs for the duration/latency histograms
    metrics_window_s: float = 7 * 24 * 3600.0
    #: the bearer token Prometheus scrapes ``/metrics`` with (the metrics name users and
    #: robots); empty: ``/metrics`` is closed (403). ``trifinger-cluster up`` makes one per
    #: data folder.
    metrics_token: str = ""

    @model_validator(mode="after")
    def _refuse_weak_secrets(self) -> ServerSettings:
        # In every mode: a development cluster listens on a port too, and a known pepper
        # lets anyone sign a dashboard ticket (server/api/dashboard.py).
        problems = [pepper_problem(self.token_pepper)]
        if self.metrics_token:
            problems.append(metrics_token_problem(self.metrics_token))
        for field in ("database_url", "broker_url"):
            password = url_password(getattr(self, field))
            if password is not None and is_known_weak(password):
                problems.append(
                    f"TRIFINGER_{field.upper()} has a placeholder or known weak password; "
                    f"set a random one (e.g. {GENERATE_HINT}, or openssl rand -hex 16)"
                )
        if self.smtp_password and is_known_weak(self.smtp_password):
            problems.append(
                "TRIFINGER_SMTP_PASSWORD is a placeholder or a known weak value; set the mail "
                "account's real password (or leave it empty for no login)"
            )
        found = [problem for problem in problems if problem is not None]
        if found:
            raise ValueError("; ".join(found))
        return self

    def repository_policy(self) -> RepositoryPolicy:
        return RepositoryPolicy(
            allowed_hosts=tuple(h.lower() for h in self.allowed_hosts),
            allow_local=self.allow_local_repositories,
        )
