"""The bus factory: every python-can bus in the project is opened here, from config.

`make_bus(cfg.can.bus)` is `can.Bus(**kwargs)`: any interface python-can knows (`virtual`,
`socketcan`, `udp_multicast`, `zenoh`, a real adapter) is a config change away.
"""

from __future__ import annotations

from typing import Any

import can


def make_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """Open the python-can bus described by `kwargs` (the robot config's `can.bus`)."""
    return can.Bus(**kwargs)
