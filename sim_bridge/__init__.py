"""Simulated robots (MuJoCo James and iCub) behind emulated CAN cards and Zenoh cameras.

MuJoCo picks its OpenGL backend when it is imported (`MUJOCO_GL`): the entry points that start a simulator
choose it for their process (`confsm sim` / `confsm run`, `python -m sim_bridge.daemon`: EGL, headless); a
program of one's own sets `MUJOCO_GL=egl` (and `LP_NUM_THREADS=0`, see `sim_bridge.daemon.RENDERING`) itself.
"""
