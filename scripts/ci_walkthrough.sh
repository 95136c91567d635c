#!/usr/bin/env bash
# Runs the README's one service command (scripts/serve.sh) on a spare port with a fresh data
# directory, then the README's curl walkthrough (scripts/walkthrough.sh) against it.
set -euo pipefail
cd "$(dirname "$0")/.."
PORT="${CI_PORT:-8765}"
DATA_DIR="$(mktemp -d)"
export HANDEYE_DATA_DIR="$DATA_DIR"
export HANDEYE_REDIS_URL="${CI_REDIS_URL:-redis://127.0.0.1:6379/12}"
scripts/serve.sh --port "$PORT" > "$DATA_DIR/serve.log" 2>&1 &
SERVE_PID=$!
cleanup() {
    kill -TERM "$SERVE_PID" 2>/dev/null || true
    wait "$SERVE_PID" 2>/dev/null || true
    rm -rf "$DATA_DIR"
}
trap cleanup EXIT
for _ in $(seq 120); do
    curl -sf "http://127.0.0.1:$PORT/healthz" >/dev/null && break
    kill -0 "$SERVE_PID" 2>/dev/null || { cat "$DATA_DIR/serve.log"; exit 1; }
    sleep 1
done
scripts/walkthrough.sh "http://127.0.0.1:$PORT" || { echo "--- serve.log"; tail -50 "$DATA_DIR/serve.log"; exit 1; }
