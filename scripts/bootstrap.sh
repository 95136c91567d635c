#!/usr/bin/env bash
# Creates .venv (Python 3.11+) if it is missing and installs the project into it.
#   scripts/bootstrap.sh [EXTRAS]      e.g. scripts/bootstrap.sh test
# torch is pinned to 2.13.0, the CPU build: a wheel pip already has on this machine first, then
# PyTorch's CPU index, and PyPI's build (much larger, with CUDA) only when neither is there.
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
    WHEELS="$(mktemp -d)"
    if "${PIP[@]}" download --no-index --no-deps -d "$WHEELS" torch==2.13.0 >/dev/null 2>&1; then
        "${PIP[@]}" install torch==2.13.0  # a wheel this machine's pip already has (find-links)
    else
        "${PIP[@]}" install torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
            || "${PIP[@]}" install torch==2.13.0
    fi
    rm -rf "$WHEELS"
fi
"${PIP[@]}" install -e ".${1:+[$1]}"
