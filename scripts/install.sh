#!/usr/bin/env bash
# Installs the system packages and the project into .venv: install.sh [EXTRAS]
# This machine is a whole cluster (robot workers and the server), so the "all" extra is
# always installed; EXTRAS (as in pyproject.toml) come on top, default "torch" (the
# policy runtime); the tests add "test".
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-system-deps.sh

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
# torch==2.13.0 (CPU) is the policy runtime's; see pyproject.toml's "torch" extra.
.venv/bin/python -m pip install --quiet -e ".[all,${1:-torch}]"
