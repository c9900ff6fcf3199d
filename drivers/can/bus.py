"""The CAN bus factory: python-can buses from config, with the project's defaults per interface.

`make_bus(cfg.can.bus)` is the only way the project opens a bus, so that a config change
(`interface: virtual` -> `socketcan`, `udp_multicast`, `zenoh`, or any adapter python-can knows)
is all it takes to move the cards and the host onto another transport.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Any

import can

# Per interface, what the project wants unless the config says otherwise.
DEFAULTS: dict[str, dict[str, Any]] = {
    # Cards stamp their frames with robot time; the host must see those stamps, not send times.
    "virtual": {"preserve_timestamps": True, "receive_own_messages": False},
    "zenoh": {"preserve_timestamps": True, "receive_own_messages": False},
    # python-can's IPv6 default group failed inside a network namespace here; IPv4 works.
    "udp_multicast": {"channel": "239.74.163.2"},
}

# What usually fixes a bus that will not open, per interface.
HINTS: dict[str, str] = {
    "socketcan": (
        "the kernel needs CAN support (AF_CAN) and the device must exist and be up; for a virtual one: "
        "`ip link add dev vcan0 type vcan && ip link set up vcan0`"
    ),
    "udp_multicast": (
        "needs msgpack and a multicast route (`ip route add 224.0.0.0/4 dev lo` inside a private "
        "network namespace on machines that allow only loopback)"
    ),
    "zenoh": "check the listen/connect endpoints or zenoh_config, and that the port is not taken by another program",
}


class BusOpenError(can.CanInitializationError):
    """A configured bus that python-can could not open; the message names interface, channel and cause."""


def make_bus(kwargs: dict[str, Any]) -> can.BusABC:
    """`can.Bus(**kwargs)` with `DEFAULTS` for the interface filled in where `kwargs` leaves them out."""
    if "interface" not in kwargs:
        raise BusOpenError("CAN bus config needs 'interface' (virtual, socketcan, udp_multicast, zenoh, ...)")
    interface = kwargs["interface"]
    full = {**DEFAULTS.get(interface, {}), **kwargs}
    where = f"interface={interface!r} channel={full.get('channel')!r}"
    try:
        return can.Bus(**full)
    except can.CanInterfaceNotImplementedError as e:
        known = ", ".join(sorted(can.VALID_INTERFACES))
        raise BusOpenError(f"cannot open CAN bus {where}: {e} (python-can knows: {known})") from e
    except (can.CanError, OSError, ImportError, ValueError, TypeError) as e:
        hint = HINTS.get(interface)
        more = f"; {hint}" if hint else ""
        raise BusOpenError(f"cannot open CAN bus {where}: {type(e).__name__}: {e}{more}") from e


def send_all(bus: can.BusABC, msgs: Iterable[can.Message]) -> None:
    """Send a burst in order: as few Zenoh samples where the bus batches (`send_many`), else one by one."""
    send_many = getattr(bus, "send_many", None)
    if send_many is not None:
        send_many(msgs)
        return
    for msg in msgs:
        bus.send(msg)
