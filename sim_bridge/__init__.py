"""Simulated robots (MuJoCo James and iCub) behind emulated CAN cards and Zenoh cameras."""

import os

# MuJoCo picks its OpenGL backend at import: EGL renders headless (Mesa llvmpipe on CPU-only machines).
os.environ.setdefault("MUJOCO_GL", "egl")
# llvmpipe rasterises in the calling thread: an eye frame (320x240) is too small to gain from its worker
# threads, which cost more in hand-offs (iCub eye frame on 2 cores: 1.5 ms in the thread, 2.2 ms with workers).
os.environ.setdefault("LP_NUM_THREADS", "0")
