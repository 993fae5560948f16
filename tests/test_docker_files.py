"""Static checks of docker/: no Docker engine runs on these machines, so the compose
file and the images are validated by reading them."""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import yaml

DOCKER = Path(__file__).resolve().parent.parent / "docker"
REQUIRED_SERVICES = {
    "postgres",
    "redis",
    "api",
    "dispatcher",
    "worker-sim-1",
    "worker-sim-2",
    "flower",
}


def _compose() -> dict[str, Any]:
    document = yaml.safe_load((DOCKER / "compose.yml").read_text())
    assert isinstance(document, dict)
    return document


def test_compose_has_the_stack_with_health_checks() -> None:
    services = _compose()["services"]
    assert set(services) >= REQUIRED_SERVICES
    for name in REQUIRED_SERVICES - {"dispatcher"}:
        assert "healthcheck" in services[name], f"{name} has no health check"
        assert services[name]["healthcheck"]["test"], name


def test_api_waits_for_healthy_database_and_broker_and_migrates() -> None:
    services = _compose()["services"]
    depends = services["api"]["depends_on"]
    assert depends["postgres"]["condition"] == "service_healthy"
    assert depends["redis"]["condition"] == "service_healthy"
    start = (DOCKER / "start-api.sh").read_text()
    assert "trifinger-cluster db upgrade" in start
    assert start.index("db upgrade") < start.index("exec trifinger-cluster serve")


def test_workers_get_no_database_credentials() -> None:
    services = _compose()["services"]
    for name in ("worker-sim-1", "worker-sim-2"):
        env = services[name]["environment"]
        assert not any("DATABASE" in key for key in env), name
        assert env["TRIFINGER_WORKER_QUEUE"] == f"robot.{name.removeprefix('worker-')}"
        assert "TRIFINGER_WORKER_ROBOT_TOKEN" in env


def test_referenced_files_exist_and_volumes_are_declared() -> None:
    document = _compose()
    declared = set(document["volumes"])
    for name, service in document["services"].items():
        build = service.get("build")
        if build:
            assert (DOCKER / build["context"] / build["dockerfile"]).is_file(), name
        for volume in service.get("volumes", []):
            source = volume.split(":", 1)[0]
            if not source.startswith(("/", ".")):
                assert source in declared, f"{name} uses undeclared volume {source}"


def test_secrets_are_required_not_defaulted() -> None:
    text = (DOCKER / "compose.yml").read_text()
    for secret in ("POSTGRES_PASSWORD", "TRIFINGER_TOKEN_PEPPER", "ROBOT_TOKEN_SIM_1"):
        assert re.search(r"\$\{" + secret + r":\?", text), f"{secret} must be required"


def test_worker_image_has_the_policy_runtime_and_bubblewrap() -> None:
    dockerfile = (DOCKER / "Dockerfile.worker").read_text()
    assert "bubblewrap" in dockerfile
    assert "torch==2.13.0" in dockerfile
    assert '".[worker,torch]"' in dockerfile
    cmd = re.search(r"^CMD (.+)$", dockerfile, re.MULTILINE)
    assert cmd is not None and "trifinger-worker" in cmd.group(1)
