#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with the project and every extra
# ([all] = sim, learn, dev, tools, cluster). torch is pinned first, to the CPU build that lies on
# these machines; an unpinned torch pulls GBs of CUDA. The middleware alone is `pip install .`.
set -euo pipefail
cd "$(dirname "$0")/.."
[ -x .venv/bin/python ] || python3 -m venv .venv
# Reinstall when a dependency is missing or an entry point (python-can interfaces, simulator models) is not
# registered yet.
check='import confsm, torch, mujoco, zenoh, can, cv2, icub_models, hypothesis, scipy, numba, cryptography, matplotlib, mcap, rerun, distributed
from importlib.metadata import entry_points
assert {"zenoh", "faulty"} <= set(entry_points(group="can.interface").names)
assert {"james", "icub", "pantilt"} <= set(entry_points(group="confsm.sim_models").names)'
if ! .venv/bin/python -c "$check" 2>/dev/null; then
    .venv/bin/pip install --quiet --upgrade pip
    .venv/bin/pip install --quiet "torch==2.13.0"
    .venv/bin/pip install --quiet -e ".[all]"
fi
