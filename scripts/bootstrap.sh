#!/usr/bin/env bash
# Creates .venv (Python 3.11+) if it is missing and installs the project into it.
#   scripts/bootstrap.sh [EXTRAS]      e.g. scripts/bootstrap.sh test
# torch is pinned to the CPU build (torch==2.13.0): PyTorch's CPU index first, PyPI's build
# (much larger, with CUDA) only when that index cannot be reached.
set -euo pipefail
cd "$(dirname "$0")/.."
if [[ ! -x .venv/bin/python ]]; then
    PY="$(command -v python3.11 || command -v python3)"
    "$PY" -c 'import sys; assert sys.version_info >= (3, 11), sys.version' \
        || { echo "Python 3.11+ is needed (found $("$PY" --version))" >&2; exit 1; }
    echo "creating .venv with $PY"
    "$PY" -m venv .venv
fi
PIP=(.venv/bin/python -m pip --disable-pip-version-check --quiet)
if ! .venv/bin/python -c 'import torch, sys; sys.exit(torch.__version__.split("+")[0] != "2.13.0")' 2>/dev/null; then
    echo "installing torch 2.13.0 (CPU)"
    "${PIP[@]}" install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu --retries 1 --timeout 15 \
        || "${PIP[@]}" install torch==2.13.0
fi
"${PIP[@]}" install -e ".${1:+[$1]}"
