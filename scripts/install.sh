#!/usr/bin/env bash
# Installs the system packages and the project into .venv: install.sh [EXTRAS]
# (EXTRAS as in pyproject.toml, e.g. "torch" or "test,torch").
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-system-deps.sh

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch==2.13.0 (CPU) is the policy runtime's; see pyproject.toml's "torch" extra.
.venv/bin/python -m pip install --quiet -e ".[${1:-torch}]"
