"""Server settings: one pydantic-settings class, validated at start (``TRIFINGER_*``)."""

from __future__ import annotations

from pathlib import Path

from pydantic import model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from trifinger_cluster.policy_interface.repository_url import RepositoryPolicy

#: Names that must never reach production as secrets.
_PLACEHOLDERS = {"", "changeme", "change-me", "secret", "development"}


class ServerSettings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRIFINGER_", extra="ignore")

    #: "development" allows embedded defaults; "production" refuses placeholders.
    environment: str = "development"
    #: SQLite file by default (embedded); postgresql+psycopg://... in production.
    database_url: str = "sqlite:///./trifinger-cluster.db"
    #: Celery broker: a SQLite-backed kombu transport needs no daemon; redis:// in production.
    broker_url: str = "sqla+sqlite:///./trifinger-cluster-broker.db"
    artifact_dir: Path = Path("./trifinger-artifacts")
    #: Secret mixed into token hashes; must be set outside development.
    token_pepper: str = "development"
    allowed_hosts: tuple[str, ...] = ("github.com",)
    allow_local_repositories: bool = False
    max_queued_jobs_per_user: int = 20
    max_running_jobs_per_user: int = 4
    #: Whole job, from claim to final state; then timed_out.
    job_wall_time_s: float = 3600.0
    #: A robot silent this long is offline; its running job is re-queued.
    heartbeat_timeout_s: float = 30.0
    #: A job at most this many host errors before it counts as failed.
    max_host_errors: int = 2
    max_request_bytes: int = 1024 * 1024
    #: Uploads from workers (artifacts) may be larger.
    max_artifact_bytes: int = 2 * 1024**3
    #: Seconds the dispatcher sleeps between rounds.
    dispatch_interval_s: float = 0.2
    #: How long an evaluation's job waits for its robot (its goals are that robot's)
    #: while the robot is out of service (draining, deactivated, offline); then the job
    #: is cancelled and the evaluation counts that robot's trial as missing.
    evaluation_robot_wait_s: float = 3600.0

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

    @model_validator(mode="after")
    def _refuse_placeholders(self) -> ServerSettings:
        if self.environment != "development" and self.token_pepper.lower() in _PLACEHOLDERS:
            raise ValueError(
                "TRIFINGER_TOKEN_PEPPER is a placeholder; set a long random secret outside "
                "development"
            )
        return self

    def repository_policy(self) -> RepositoryPolicy:
        return RepositoryPolicy(
            allowed_hosts=tuple(h.lower() for h in self.allowed_hosts),
            allow_local=self.allow_local_repositories,
        )

    def robot_queue(self, robot_name: str) -> str:
        return f"robot.{robot_name}"
