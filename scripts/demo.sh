#!/usr/bin/env bash
# Installs trifinger-cluster and runs the example TorchScript policy on a simulated robot.
set -euo pipefail
cd "$(dirname "$0")/.."

bash scripts/install.sh torch

OUT="${OUT:-out/demo-push}"
rm -rf "$OUT"
.venv/bin/trifinger-worker run-local examples/torchscript_mlp \
    --task push --robot-id 1 --episodes "${EPISODES:-2}" --clock "${CLOCK:-fast}" --out "$OUT"
