#!/usr/bin/env bash
# Installs trifinger-cluster, brings up a local cluster (API, dispatcher, two simulated
# robots; SQLite and a daemon-less broker), submits the bundled TorchScript example policy
# over HTTP with trifinger-submit, waits for it, prints its results and downloads them,
# with the episode videos the robot renders after the job.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT="$PWD"

bash scripts/install.sh torch

DATA="${DATA:-$PWD/out/demo-cluster}"
PORT="${PORT:-8765}"
EPISODES="${EPISODES:-2}"
rm -rf "$DATA"
mkdir -p "$DATA"

# The policy goes in as a git repository, as a researcher's would.
POLICY="$DATA/policy"
cp -r examples/torchscript_mlp "$POLICY"
rm -rf "$POLICY"/build "$POLICY"/*.egg-info
git -C "$POLICY" init -q -b main
git -C "$POLICY" add -A
git -C "$POLICY" -c user.name=demo -c user.email=demo@localhost commit -q -m "example policy"
git clone -q --bare "$POLICY" "$DATA/policy-remote.git"
git -C "$POLICY" remote add origin "file://$DATA/policy-remote.git"
git -C "$POLICY" fetch -q origin

.venv/bin/trifinger-cluster up --robots 2 --port "$PORT" --data-dir "$DATA/cluster" \
    > "$DATA/up.json" 2> "$DATA/up.log" &
UP_PID=$!
trap 'kill -TERM $UP_PID 2>/dev/null || true; wait $UP_PID 2>/dev/null || true' EXIT
for _ in $(seq 1 120); do
    if [ -s "$DATA/up.json" ]; then break; fi
    if ! kill -0 "$UP_PID" 2>/dev/null; then cat "$DATA/up.log" >&2; exit 1; fi
    sleep 0.5
done
TRIFINGER_URL="$(.venv/bin/python -c 'import json,sys; print(json.load(open(sys.argv[1]))["url"])' "$DATA/up.json")"
TRIFINGER_TOKEN="$(.venv/bin/python -c 'import json,sys; print(json.load(open(sys.argv[1]))["admin_token"])' "$DATA/up.json")"
export TRIFINGER_URL TRIFINGER_TOKEN
echo "cluster at $TRIFINGER_URL (admin token in $DATA/up.json)"

cd "$POLICY"
JOB="$("$ROOT"/.venv/bin/trifinger-submit submit . --task push --episodes "$EPISODES" \
    --clock fast --json | "$ROOT"/.venv/bin/python -c 'import json,sys; print(json.load(sys.stdin)["id"])')"
cd - > /dev/null
.venv/bin/trifinger-submit watch "$JOB"
.venv/bin/trifinger-submit results "$JOB"
# the videos come after the job's end: the robot renders them in its idle time
.venv/bin/trifinger-submit download "$JOB" --to "$DATA/results" --wait-videos --timeout 900
echo "outputs of job $JOB in $DATA/results (episode-000.mp4, ... are its videos)"
echo "job page: $(.venv/bin/trifinger-submit open "$JOB" --print)"
