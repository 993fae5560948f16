#!/usr/bin/env bash
# Installs what the tests need into .venv and runs every check: lint, types, tests.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install.sh "test,torch"   # on top of "all"
.venv/bin/ruff check .
.venv/bin/mypy
# the import rules between the packages (pyproject.toml [tool.importlinter])
.venv/bin/lint-imports --no-cache --no-logo
# the slowest tests are listed at the end, so that the suite's time has no surprises
.venv/bin/pytest -q --durations=25 "$@"
