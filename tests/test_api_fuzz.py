"""schemathesis against the served OpenAPI: no request gets a 5xx, and every answer is one
the schema declares (status code, content type, headers, body).

The API runs for real: uvicorn on a free port, on a migrated database (SQLite, and
PostgreSQL) seeded with what the routes act on (a researcher's finished job with an
artifact, a cancelled one, a robot, an alert, an operator's command). schemathesis runs
once per caller, with a researcher's, an operator's (admin role) and a robot's token, so
each route is tried by a caller it serves and by callers it refuses; it also sends
requests without the token. Generation is bounded and seeded: ``MAX_EXAMPLES`` per route
of positive and negative data, plus the coverage phase's boundary values.

schemathesis runs as its CLI, in a process of its own: its pytest plugin does not work
with this pytest. On a failure the assertion shows its report, with a ``curl`` line
reproducing each failing request.

The two event streams (``/jobs/{id}/events``, ``/dashboard/events``) stay open by design,
so they are left out here; ``test_no_server_errors.py`` sends them what broke them.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pg
import pytest
import server_fixtures as sf
from fastapi.testclient import TestClient
from migrated_db import migrate
from served_app import serve_in_thread

from trifinger_cluster.server import alerts
from trifinger_cluster.server.app import create_app
from trifinger_cluster.server.db import Database
from trifinger_cluster.server.models import Robot, Role

#: Generated cases per route and phase, for each of the three callers.
MAX_EXAMPLES = 10
#: examples and coverage (boundary values, negative cases), then random fuzzing
PHASES = "examples,coverage,fuzzing"
#: One run's bound (a run takes well under a minute on a quiet machine).
TIMEOUT_S = 240
#: The streams that stay open (see the module's docstring).
STREAMS = ["job_events", "dashboard_events"]
CHECKS = [
    "not_a_server_error",
    "status_code_conformance",
    "content_type_conformance",
    "response_headers_conformance",
    "response_schema_conformance",
]


def _seed(cluster: sf.Cluster) -> dict[str, dict[str, str]]:
    """Users, a robot and what they act on; returns each caller's headers."""
    researcher = cluster.user("rita")
    admin = cluster.user("ada", Role.ADMIN)
    robot = cluster.robot("sim-0")
    job_id = cluster.submit_ok(researcher)
    assert [a.job_id for a in cluster.dispatch()] == [job_id]
    assert robot.claim(job_id).status_code == 200
    assert robot.upload(job_id, "report.json", b"{}").status_code == 200
    robot.finish(job_id, results={"success": 0.5})
    queued = cluster.submit_ok(researcher)
    assert cluster.cancel(researcher, queued).status_code == 200
    command = cluster.client.post(f"{sf.API}/robots/sim-0/selftest", headers=admin.headers)
    assert command.status_code == 200, command.text
    with cluster.db.write() as session:
        row = session.get(Robot, robot.id)
        assert row is not None
        alerts.raise_alert(
            session,
            row,
            "self_test_failed",
            "self-test failed",
            "joint 4",
            {},
            job_id,
            cluster.settings,
        )
    return {"researcher": researcher.headers, "admin": admin.headers, "robot": robot.headers}


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def served(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[tuple[str, dict[str, dict[str, str]]]]:
    """The API under uvicorn on a seeded database: its URL and the callers' headers."""
    folder = tmp_path_factory.mktemp("fuzz")
    if request.param == "sqlite":
        url = f"sqlite:///{folder / 'server.db'}"
    else:
        url = pg.fresh_database_url(request.getfixturevalue("postgres_server"))
    server_settings = sf.test_settings(url, folder / "artifacts", max_queued_jobs_per_user=50)
    migrate(url)
    db = Database(url)
    with TestClient(create_app(server_settings, db)) as client:
        callers = _seed(sf.Cluster(server_settings, db, client))
    try:
        with serve_in_thread(create_app(server_settings, db), name="uvicorn-fuzz") as url:
            yield url, callers
    finally:
        db.dispose()


def _schemathesis(base_url: str, headers: dict[str, str], seed: int) -> list[str]:
    program = Path(sys.executable).parent / "schemathesis"
    assert program.exists(), f"{program} is missing: pip install -e '.[test]'"
    command = [str(program), "run", f"{base_url}/openapi.json"]
    command += ["--checks", ",".join(CHECKS), "--mode", "all", "--phases", PHASES]
    command += ["--max-examples", str(MAX_EXAMPLES), "--seed", str(seed), "--workers", "1"]
    command += ["--request-timeout", "30", "--suppress-health-check", "all"]
    command += ["--output-truncate", "false", "--warnings", "off"]
    for operation_id in STREAMS:
        command += ["--exclude-operation-id", operation_id]
    for name, value in headers.items():
        command += ["--header", f"{name}: {value}"]
    return command


@pytest.mark.parametrize("caller", ["researcher", "admin", "robot"])
def test_no_5xx_and_every_answer_in_the_schema(
    served: tuple[str, dict[str, dict[str, str]]], caller: str, tmp_path: Path
) -> None:
    base_url, callers = served
    command = _schemathesis(base_url, callers[caller], seed=10)
    started = time.monotonic()
    done = subprocess.run(
        command,
        capture_output=True,
        text=True,
        timeout=TIMEOUT_S,
        cwd=tmp_path,
        env={**os.environ, "NO_COLOR": "1"},
    )
    took = time.monotonic() - started
    output = done.stdout + done.stderr
    assert done.returncode == 0, f"schemathesis as {caller} ({took:.0f} s):\n{output}"
