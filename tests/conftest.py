import os
import signal

# The rendering `confsm` and `python -m sim_bridge.daemon` choose for their processes (`RENDERING` there), for
# the simulators the tests start in theirs: set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

# A suite started as a background job (`cmd &` in a non-interactive shell) inherits SIGINT ignored, and so
# would every process a test starts and then stops with SIGINT (`can.logger`, `confsm sim`): they would
# never exit. A handled signal is reset to its default in a child, so handling it here gives them Ctrl-C.
if signal.getsignal(signal.SIGINT) == signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)

import pytest  # noqa: E402
from proc_camera import ROBOT, Proc  # noqa: E402

from drivers.zenoh_session import ZenohConfig, free_tcp_endpoint, open_session  # noqa: E402


@pytest.fixture
def zenoh_endpoint() -> str:
    """A free loopback TCP endpoint for one test's Zenoh sessions."""
    return free_tcp_endpoint()


@pytest.fixture
def session(zenoh_endpoint):
    """A Zenoh session listening on `zenoh_endpoint`, closed after the test."""
    s = open_session(ZenohConfig(listen=[zenoh_endpoint]))
    try:
        yield s
    finally:
        s.close()


@pytest.fixture
def proc(zenoh_endpoint, session):
    """The helper process of tests/proc_camera.py for robot ROBOT, connected to `session`; killed after."""
    p = Proc(zenoh_endpoint, ROBOT)
    try:
        yield p
    finally:
        p.kill()
