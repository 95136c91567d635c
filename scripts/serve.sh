#!/usr/bin/env bash
# Run the calibration service on this machine with one command: API on http://127.0.0.1:8000
# (docs at /docs) and one training worker, in the foreground; Ctrl-C stops both.
#   scripts/serve.sh [--host H] [--port P]
# Creates .venv if missing and installs the project into it (scripts/bootstrap.sh); starts a local Redis if none answers
# at HANDEYE_REDIS_URL; applies the database migrations. Settings: HANDEYE_* variables or .env.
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

REDIS_URL="${HANDEYE_REDIS_URL:-redis://127.0.0.1:6379/0}"
redis_up() { python -c "import redis, sys; redis.Redis.from_url(sys.argv[1], socket_connect_timeout=1).ping()" "$REDIS_URL" 2>/dev/null; }
REDIS_PID=""
if ! redis_up; then
    if ! command -v redis-server >/dev/null; then
        if command -v apt-get >/dev/null && [[ $(id -u) -eq 0 ]]; then
            echo "installing redis-server with apt-get"
            apt-get update -qq && apt-get install -y -qq redis-server >/dev/null
        elif command -v apt-get >/dev/null && command -v sudo >/dev/null; then
            echo "installing redis-server with sudo apt-get"
            sudo apt-get update -qq && sudo apt-get install -y -qq redis-server >/dev/null
        else
            cat >&2 <<MSG
No Redis answers at $REDIS_URL and redis-server is not installed. Either
  - install it: apt-get install redis-server  |  brew install redis  |  dnf install redis
  - or run one: docker run -d -p 6379:6379 redis:7-alpine
  - or point HANDEYE_REDIS_URL at an existing Redis,
then run $0 again.
MSG
            exit 1
        fi
    fi
    REDIS_PORT="$(python -c "import sys; from urllib.parse import urlparse; print(urlparse(sys.argv[1]).port or 6379)" "$REDIS_URL")"
    echo "starting redis-server on port $REDIS_PORT"
    redis-server --port "$REDIS_PORT" --bind 127.0.0.1 --save '' --appendonly no >/dev/null &
    REDIS_PID=$!
    for _ in $(seq 50); do redis_up && break; sleep 0.1; done
    redis_up || { echo "redis-server did not come up on port $REDIS_PORT" >&2; exit 1; }
fi

handeye db upgrade

PIDS=()
stop() {
    trap - INT TERM EXIT
    echo "stopping"
    for pid in "${PIDS[@]}" $REDIS_PID; do kill -TERM "$pid" 2>/dev/null || true; done
    wait 2>/dev/null || true
}
trap stop INT TERM EXIT

handeye worker &
PIDS+=($!)
handeye serve --host "$HOST" --port "$PORT" &
PIDS+=($!)
echo "API on http://$HOST:$PORT (docs: http://$HOST:$PORT/docs); Ctrl-C stops it"
# Either process ending (a crash) ends the script, and the trap stops the other.
wait -n "${PIDS[@]}"
