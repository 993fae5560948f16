"""The import rules between the packages hold: ``lint-imports`` (import-linter) checks the
contracts of ``pyproject.toml``'s ``[tool.importlinter]``, one run per contract so that a
failure names its rule. Two more tests keep the check honest: the contracts are the rules
the architecture states (none dropped or weakened), and a rule that the code breaks is
reported as broken, so the linter really sees the imports between the folders (it finds
``trifinger_cluster.*`` through the installed package's folder mapping).
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
LINT_IMPORTS = Path(sys.executable).parent / "lint-imports"

PROJECT = "trifinger_cluster"
PACKAGES = ("policy_interface", "client", "datasets", "worker", "server")
ROUTE_MODULES = (
    "benchmark_setup",
    "campaigns",
    "collections",
    "dashboard",
    "evaluations",
    "internal",
    "jobs",
    "leaderboards",
    "operators",
    "robots",
)


def config() -> dict[str, Any]:
    document = tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))
    linter: dict[str, Any] = document["tool"]["importlinter"]
    return linter


def contracts() -> list[dict[str, Any]]:
    found: list[dict[str, Any]] = config()["contracts"]
    return found


def lint_imports(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(LINT_IMPORTS), "--no-cache", "--no-logo", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )


@pytest.mark.parametrize("contract_id", [contract["id"] for contract in contracts()])
def test_contract_is_kept(contract_id: str) -> None:
    done = lint_imports("--contract", contract_id)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "1 kept, 0 broken" in done.stdout


def forbidden_pairs() -> set[tuple[str, str]]:
    pairs = set()
    for contract in contracts():
        if contract["type"] == "forbidden":
            for source in contract["source_modules"]:
                pairs |= {(source, target) for target in contract["forbidden_modules"]}
    return pairs


def test_the_contracts_are_the_architecture_rules() -> None:
    def name(package: str) -> str:
        return f"{PROJECT}.{package}"

    assert set(config()["root_packages"]) == {name(p) for p in PACKAGES}
    rules = {
        "policy_interface": {"client", "datasets", "worker", "server"},
        "client": {"datasets", "worker", "server"},
        "datasets": {"client", "worker", "server"},
        "server": {"worker"},
        "worker": {"server"},
    }
    required = {(name(s), name(t)) for s, targets in rules.items() for t in targets}
    assert required <= forbidden_pairs()
    # the researcher's install: the simulator, the queue, the web framework, the database
    for heavy in ("pybullet", "celery", "fastapi", "sqlalchemy", "psycopg"):
        assert (name("client"), heavy) in forbidden_pairs()
        assert (name("policy_interface"), heavy) in forbidden_pairs()
    independent = [c["modules"] for c in contracts() if c["type"] == "independence"]
    assert [name(f"server.api.{route}") for route in ROUTE_MODULES] in independent
    # the contracts do not leave an import out: none is ignored
    assert not any(contract.get("ignore_imports") for contract in contracts())


def test_a_broken_rule_is_reported(tmp_path: Path) -> None:
    """A contract the code breaks on purpose (the client uses the policy interface)."""
    broken = tmp_path / "broken.toml"
    broken.write_text(
        "[tool.importlinter]\n"
        f"root_packages = {list(config()['root_packages'])!r}\n"
        "[[tool.importlinter.contracts]]\n"
        'name = "client never imports policy_interface (false on purpose)"\n'
        'type = "forbidden"\n'
        f'source_modules = ["{PROJECT}.client"]\n'
        f'forbidden_modules = ["{PROJECT}.policy_interface"]\n',
        encoding="utf-8",
    )
    done = lint_imports(str(broken))
    assert done.returncode != 0
    assert "0 kept, 1 broken" in done.stdout
    # an import across two top-level folders, found through the package mapping
    assert f"{PROJECT}.client.api -> " in done.stdout
