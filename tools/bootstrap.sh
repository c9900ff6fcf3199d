#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with the project and its dev tools.
# torch is pinned to the CPU build that lies on these machines; an unpinned torch pulls GBs of CUDA.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
if ! .venv/bin/python -c "import confsm, torch, mujoco, zenoh, can, cv2, icub_models, hypothesis" 2>/dev/null; then
    .venv/bin/pip install --quiet --upgrade pip
    .venv/bin/pip install --quiet "torch==2.13.0"
    .venv/bin/pip install --quiet -e ".[dev]"
fi
