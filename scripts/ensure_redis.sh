#!/usr/bin/env bash
# Makes sure a Redis answers at HANDEYE_REDIS_URL (default redis://127.0.0.1:6379/0): if none does,
# installs redis-server with apt-get when it is missing and that is possible, and starts one in the
# background on the URL's port (no persistence). Otherwise says exactly what to do, and fails.
set -euo pipefail
cd "$(dirname "$0")/.."
URL="${HANDEYE_REDIS_URL:-redis://127.0.0.1:6379/0}"
PORT="$(python3 -c "import sys; from urllib.parse import urlparse; print(urlparse(sys.argv[1]).port or 6379)" "$URL")"
HOST="$(python3 -c "import sys; from urllib.parse import urlparse; print(urlparse(sys.argv[1]).hostname or '127.0.0.1')" "$URL")"
redis_up() { python3 - "$HOST" "$PORT" <<'PY'
import socket, sys
try:
    s = socket.create_connection((sys.argv[1], int(sys.argv[2])), timeout=1)
    s.sendall(b"PING\r\n")
    sys.exit(0 if s.recv(16).startswith(b"+PONG") else 1)
except OSError:
    sys.exit(1)
PY
}
redis_up && exit 0
if [[ "$HOST" != "127.0.0.1" && "$HOST" != "localhost" ]]; then
    echo "No Redis answers at $URL (a remote host: start it there, or change HANDEYE_REDIS_URL)." >&2
    exit 1
fi
if ! command -v redis-server >/dev/null; then
    if command -v apt-get >/dev/null && [[ $(id -u) -eq 0 ]]; then
        echo "installing redis-server with apt-get"
        (apt-get update -qq && apt-get install -y -qq redis-server) >/dev/null
    elif command -v apt-get >/dev/null && command -v sudo >/dev/null; then
        echo "installing redis-server with sudo apt-get"
        (sudo apt-get update -qq && sudo apt-get install -y -qq redis-server) >/dev/null
    else
        cat >&2 <<MSG
No Redis answers at $URL and redis-server is not installed. Either
  - install it: apt-get install redis-server  |  brew install redis  |  dnf install redis
  - or run one: docker run -d -p $PORT:6379 redis:7-alpine
  - or point HANDEYE_REDIS_URL at an existing Redis,
then run this again.
MSG
        exit 1
    fi
fi
echo "starting redis-server on 127.0.0.1:$PORT"
redis-server --daemonize yes --bind 127.0.0.1 --port "$PORT" --save "" --appendonly no >/dev/null
for _ in $(seq 50); do redis_up && exit 0; sleep 0.2; done
echo "redis-server did not come up on port $PORT" >&2
exit 1
