"""Teardown helpers shared by the classes that hold resources: the `with` protocol of anything with a
`close()`, releasing resources held in optional attributes, the daemons' stop on SIGINT or SIGTERM, and a child
process that ends with its parent."""

from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import TypeVar

_C = TypeVar("_C", bound="Closing")


class Closing:
    """`with obj:` for a class with `close()`: enters as the object itself, closes it on the way out."""

    def close(self) -> None:
        raise NotImplementedError

    def __enter__(self: _C) -> _C:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def release(owner: object, *steps: tuple[str, str]) -> None:
    """For each `(attribute, method)` in order: if `owner.attribute` is not None, call its `method` and set
    the attribute to None. An exception from a method stops there: the attributes of that step and of the
    steps after it keep their resources."""
    for attr, method in steps:
        resource = getattr(owner, attr)
        if resource is not None:
            getattr(resource, method)()
            setattr(owner, attr, None)


class SignalStop(threading.Event):
    """The event `stop_on_signals` returns; `signum` is the first of its signals that arrived (None before)."""

    signum: int | None = None


def stop_on_signals(*signals: int) -> SignalStop:
    """An event set once one of `signals` (default: SIGINT, SIGTERM) arrives; call from the main thread.

    The Python handler does not set it: that handler runs in the main thread, which may be inside the
    event's own `wait()` holding its lock, and `set()` would deadlock there (a daemon that never exits).
    The interpreter's C handler writes each signal's number to a pipe (`signal.set_wakeup_fd`); a thread
    reads it and sets the event."""
    wanted = frozenset(signals or (signal.SIGINT, signal.SIGTERM))
    stop = SignalStop()
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w)
    for sig in wanted:
        signal.signal(sig, lambda *_: None)  # a Python handler: the signal no longer kills, and reaches the pipe

    def watch() -> None:
        while got := os.read(r, 64):
            for sig in got:
                if sig in wanted:  # other signals with Python handlers (SIGUSR1) write there too
                    stop.signum = stop.signum or sig
                    stop.set()

    threading.Thread(target=watch, name="signals", daemon=True).start()
    return stop


def die_with_parent() -> Callable[[], None] | None:
    """A `preexec_fn` that has Linux kill the child when the thread that started it dies (`PR_SET_PDEATHSIG`): a
    run whose cluster worker was killed must not go on writing its folder next to the resubmitted one, nor a run's
    twin (`confsm.evaluation.beside`) outlive a killed run. None elsewhere."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        prctl = ctypes.CDLL(None, use_errno=True).prctl  # resolved here, not between fork and exec
    except (OSError, AttributeError):
        return None
    pr_set_pdeathsig, sigkill = 1, int(signal.SIGKILL)
    return lambda: prctl(pr_set_pdeathsig, sigkill, 0, 0, 0) and None
