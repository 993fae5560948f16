#!/usr/bin/env bash
# Installs what the tests need into .venv and runs every check: lint, types, tests.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install.sh "test,torch"
.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/pytest -q "$@"
