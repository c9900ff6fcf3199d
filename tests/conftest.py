import os

# Renders on CPU-only machines; set before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")

import pytest  # noqa: E402

from drivers.zenoh_session import free_tcp_endpoint  # noqa: E402


@pytest.fixture
def zenoh_endpoint() -> str:
    """A free loopback TCP endpoint for one test's Zenoh sessions."""
    return free_tcp_endpoint()
