#!/usr/bin/env bash
# The test command: creates the virtualenv if needed, installs the project, runs the whole suite.
# Needs Redis on HANDEYE_REDIS_URL (default 127.0.0.1:6379) and, for the PostgreSQL run,
# PostgreSQL on 127.0.0.1:5432 (tests that need it say so and skip when it is absent).
set -euo pipefail
cd "$(dirname "$0")/.."
PYTHON=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PYTHON" -m venv .venv
fi
. .venv/bin/activate
# torch first and pinned: the CPU build (a plain `torch` requirement would pull a CUDA build).
python -m pip install --quiet --disable-pip-version-check torch==2.13.0 \
  || python -m pip install --quiet --disable-pip-version-check torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu
python -m pip install --quiet --disable-pip-version-check -e ".[test]"
exec python -m pytest "$@"
