#!/usr/bin/env bash
# Installs what the tests need into .venv and runs every check: lint, types, tests.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-system-deps.sh

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch==2.13.0 (CPU) is the policy runtime's; see pyproject.toml's "torch" extra.
.venv/bin/python -m pip install --quiet -e '.[test,torch]'

.venv/bin/ruff check .
.venv/bin/mypy
.venv/bin/pytest -q "$@"
