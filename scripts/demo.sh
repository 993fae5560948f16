#!/usr/bin/env bash
# Installs trifinger-cluster and runs the example TorchScript policy on a simulated robot.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install-system-deps.sh

PYTHON="${PYTHON:-python3}"
if [ ! -x .venv/bin/python ]; then
    "$PYTHON" -m venv .venv
fi
.venv/bin/python -m pip install --quiet --upgrade pip
.venv/bin/python -m pip install --quiet -e '.[torch]'

OUT="${OUT:-out/demo-push}"
rm -rf "$OUT"
.venv/bin/trifinger-worker run-local examples/torchscript_mlp \
    --task push --robot-id 1 --episodes "${EPISODES:-2}" --clock "${CLOCK:-fast}" --out "$OUT"
