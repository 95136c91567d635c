#!/usr/bin/env bash
# The test command: sets up .venv (scripts/bootstrap.sh) and runs the whole suite.
# Starts Redis on 127.0.0.1:6379 when none answers (the suite uses its database 13); the
# PostgreSQL runs use the server on 127.0.0.1:5432.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh test
HANDEYE_REDIS_URL=redis://127.0.0.1:6379/0 scripts/ensure_redis.sh
exec .venv/bin/python -m pytest "$@"
