#!/usr/bin/env bash
# The test command: sets up .venv (scripts/bootstrap.sh) and runs the whole suite.
# Needs Redis on 127.0.0.1:6379 (the suite uses its database 13) and PostgreSQL on
# 127.0.0.1:5432 for the PostgreSQL run; .ci/run starts Redis when none answers.
set -euo pipefail
cd "$(dirname "$0")/.."
scripts/bootstrap.sh test
exec .venv/bin/python -m pytest "$@"
