"""Simulated robots (MuJoCo James and iCub) behind emulated CAN cards and Zenoh cameras."""

import os

# MuJoCo picks its OpenGL backend at import: EGL renders headless (Mesa llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")
