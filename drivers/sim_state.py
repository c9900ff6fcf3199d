"""A simulated world's state over Zenoh: fetched at a checkpoint, loaded to resume the same run.

A simulator (`sim_bridge.daemon.SimBridge`) answers queries on `<robot>/sim/state`:
- without a payload: the world's state at its current stop (physics, cards, camera schedules, robot
  time), as opaque bytes. In lockstep the world is held while a learner thread computes, so a learner
  that asks between its steps gets exactly the state the run goes on from.
- with a state as payload: the world arms it and starts the next lockstep client from it (a learner
  resuming a run attaches right after). Refused while a lockstep client is attached: one commander at
  a time.
A real robot has no such queryable: `fetch_state` returns None, and a resumed run on hardware promises
only that nothing is lost and nothing duplicated.

The state is msgpack of plain values (never pickle: a state comes over the network).
"""

from __future__ import annotations

import time

import zenoh

STATE_VERSION = 1


def state_key(robot: str) -> str:
    return f"{robot}/sim/state"


class SimStateError(RuntimeError):
    """The simulator refused a state, or did not answer."""


def _get(session: zenoh.Session, robot: str, payload: bytes | None, timeout: float) -> bytes | None:
    """The first ok reply's payload; None if no queryable matched; SimStateError on an error reply."""
    for reply in session.get(state_key(robot), payload=payload, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raise SimStateError(f"{state_key(robot)}: {reply.err.payload.to_string()}")
    return None


def fetch_state(session: zenoh.Session, robot: str, timeout: float = 10.0) -> bytes | None:
    """The world's state at its current stop, or None when the robot side keeps no state (a real robot)."""
    return _get(session, robot, None, timeout)


def load_state(session: zenoh.Session, robot: str, state: bytes, timeout: float = 10.0) -> None:
    """Arm the world to start its next lockstep client from `state`; SimStateError if it cannot.

    A simulator that is still starting has not declared its queryable yet: asked again until `timeout`."""
    deadline = time.monotonic() + timeout
    while True:
        left = deadline - time.monotonic()
        if _get(session, robot, state, max(left, 0.1)) is not None:
            return
        if left <= 0:
            raise SimStateError(f"{state_key(robot)}: no simulator answered within {timeout:g} s")
        time.sleep(0.05)
