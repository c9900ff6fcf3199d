#!/usr/bin/env bash
# Idempotent set-up: a virtual environment in .venv with the project (editable) and every extra
# ([all] = sim, learn, dev, tools, cluster, ros2, foxglove). torch==2.13.0 goes first, from pip's configured indexes: the CPU
# build on these machines; elsewhere run it as `PIP_EXTRA_INDEX_URL=https://download.pytorch.org/whl/cpu bash
# tools/bootstrap.sh` (README, "Install"), or pip pulls a CUDA build of several GB. The middleware alone is `pip install .`. Each step says
# what it installs before it starts (a few minutes on a fresh machine).
set -euo pipefail
cd "$(dirname "$0")/.."
say() { echo "bootstrap: $*" >&2; }
if [ ! -x .venv/bin/python ]; then
    say "creating .venv ($(python3 --version))"
    python3 -m venv .venv
fi
# Reinstall when a dependency is missing or an entry point (python-can interfaces, simulator models) is not
# registered yet.
check='import confsm, torch, mujoco, zenoh, can, cv2, icub_models, hypothesis, scipy, numba, cryptography, matplotlib, mcap, rerun, distributed, rosbags, foxglove, websockets, jsonschema, zenoh_ros2_sdk, xdist
from importlib.metadata import entry_points
assert {"zenoh", "faulty"} <= set(entry_points(group="can.interface").names)
assert {"james", "icub", "pantilt"} <= set(entry_points(group="confsm.sim_models").names)'
if .venv/bin/python -c "$check" 2>/dev/null; then
    say ".venv is complete (confsm, torch $(.venv/bin/python -c 'import torch; print(torch.__version__)'), every extra)"
    exit 0
fi
say "upgrading pip"
.venv/bin/pip install --quiet --upgrade pip
say "installing torch==2.13.0 (the CPU build where pip's index has it)"
.venv/bin/pip install --quiet "torch==2.13.0"
say "installing confsm (editable) with [all]: numpy, python-can, eclipse-zenoh, opencv, scipy, cantools (base);"
say "  mujoco, icub-models [sim]; numba, matplotlib [learn]; pytest, pytest-xdist, hypothesis, ruff [dev]; mcap, rerun-sdk [tools];"
say "  dask[distributed] [cluster]; rosbags [ros2]; foxglove-sdk [foxglove]; zenoh-ros2-sdk, websockets [dev]"
.venv/bin/pip install --quiet -e ".[all]"
say "done: $(.venv/bin/python -c 'import torch, confsm; print("torch", torch.__version__, "confsm", confsm.__file__)')"
