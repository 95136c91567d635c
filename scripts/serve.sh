#!/usr/bin/env bash
# Run the calibration service on this machine with one command: API on http://127.0.0.1:8000
# (docs at /docs) and one training worker, in the foreground; Ctrl-C stops both.
#   scripts/serve.sh [--host H] [--port P]
# Creates .venv if missing and installs the project into it (scripts/bootstrap.sh); starts a local Redis if none answers
# at HANDEYE_REDIS_URL (scripts/ensure_redis.sh); applies the database migrations. Settings: HANDEYE_* variables or .env.
set -euo pipefail
cd "$(dirname "$0")/.."

HOST=127.0.0.1
PORT=8000
while [[ $# -gt 0 ]]; do
    case "$1" in
        --host) HOST="$2"; shift 2 ;;
        --port) PORT="$2"; shift 2 ;;
        *) echo "usage: $0 [--host H] [--port P]" >&2; exit 2 ;;
    esac
done

if ! .venv/bin/python -c 'import services, api, worker, torch' 2>/dev/null; then
    scripts/bootstrap.sh
fi
# shellcheck disable=SC1091
. .venv/bin/activate

scripts/ensure_redis.sh

handeye db upgrade

PIDS=()
stop() {
    trap - INT TERM EXIT
    echo "stopping"
    for pid in "${PIDS[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
}
trap stop INT TERM EXIT

handeye worker &
PIDS+=($!)
handeye serve --host "$HOST" --port "$PORT" &
PIDS+=($!)
# Say where the API is once it answers, not before.
for _ in $(seq 120); do
    if [[ "$(curl -s -o /dev/null -w '%{http_code}' "http://127.0.0.1:$PORT/healthz")" != 000 ]]; then
        echo "API on http://$HOST:$PORT (docs: http://$HOST:$PORT/docs); Ctrl-C stops it"
        break
    fi
    kill -0 "${PIDS[1]}" 2>/dev/null || break
    sleep 0.5
done
# Either process ending (a crash) ends the script, and the trap stops the other.
wait -n "${PIDS[@]}"
