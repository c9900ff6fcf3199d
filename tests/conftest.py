import os

# Renders on CPU-only machines; set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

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
