"""One commander per part: a client claims a part's command interface with a Zenoh liveliness token.

As ros2_control's controllers claim command interfaces (or YARP's exclusive control-board access), the
client that commands a part declares `<robot>/claim/<part>` and, beside it, `<robot>/claim/<part>/<holder>`
naming itself. A client that finds the claim held is read-only on that part (encoders, status and queries
work); its commands raise `NotCommander`, one line naming the holder. A claim lives as long as the session
that declared it (drivers/liveliness.py): it ends when its holder releases it, exits or dies, and a refused
client claims the part at its next command once the claim is free.

Clients connect to the robot side only, and a Zenoh peer does not pass one peer's tokens on to another:
the robot side (whose alive token is declared with `drivers.liveliness.declare_alive`) runs a
`drivers.liveliness.ClaimMirror` that declares `<robot>/claim/<part>/<holder>/mirror` beside each claim it
sees, so that every client sees every claim, and drops it when the claim ends.

Two clients claiming at one moment may both find the part free: each watches the part's holders, and of
two holders the one whose name sorts first keeps the claim; the other loses it within the tokens'
propagation time (milliseconds) and is read-only from then on.
"""

from __future__ import annotations

import logging
import os
import threading

import zenoh

from drivers.can.motion_control import NotCommander
from drivers.liveliness import claim_key

log = logging.getLogger(__name__)


def holder_name(role: str) -> str:
    """A name for one client's claims: its role and a random id (`learner-1a2b3c4d`), new for every client."""
    return f"{role}-{os.urandom(4).hex()}"


class PartClaim:
    """`holder`'s claim of `part` of `robot` on `session`; `check` is a `MotionControl.guard`."""

    def __init__(self, session: zenoh.Session, robot: str, part: str, holder: str, timeout: float = 1.0):
        if "/" in holder or any(c in holder for c in "*$?#"):
            raise ValueError(f"claim holder {holder!r} must be one Zenoh key chunk")
        self.session, self.part, self.holder, self.timeout = session, part, holder, timeout
        self.key = claim_key(robot, part)
        self._lock = threading.Lock()
        self._seen: set[str] = set()  # the keys of other holders' claims and their copies alive now
        self._tokens: tuple[zenoh.LivelinessToken, ...] = ()
        self._sub = session.liveliness().declare_subscriber(f"{self.key}/**", self._on_sample, history=True)

    @property
    def held(self) -> bool:
        with self._lock:
            return bool(self._tokens)

    def _holder(self, key: str) -> str:
        """The holder a claim's key (or its copy's) names; '' for the part's own token."""
        return key.removeprefix(self.key).strip("/").partition("/")[0]

    def _others(self) -> set[str]:
        return {h for h in map(self._holder, self._seen) if h and h != self.holder}

    def holders(self) -> list[str]:
        """Every holder alive now (a liveliness query answered within `timeout` wall s), sorted."""
        found = set()
        for reply in self.session.liveliness().get(f"{self.key}/**", timeout=self.timeout):
            if reply.ok is not None:
                found.add(self._holder(str(reply.ok.key_expr)))
        return sorted(found - {""})

    def acquire(self) -> bool:
        """Claim the part unless another holder has it; whether this client holds it now."""
        with self._lock:
            if self._tokens or self._others():  # the watch already knows
                return bool(self._tokens)
        if [h for h in self.holders() if h != self.holder]:
            return False
        with self._lock:
            if self._tokens or self._others():
                return bool(self._tokens)
            # The holder's token first: whoever sees the part claimed finds its holder already there.
            liveliness = self.session.liveliness()
            mine = liveliness.declare_token(f"{self.key}/{self.holder}")
            self._tokens = (mine, liveliness.declare_token(self.key))
        log.debug("%s claimed by %s", self.part, self.holder)
        return True

    def check(self) -> None:
        """Raise NotCommander unless this client holds the claim (taking it where it is free now)."""
        if self.held or self.acquire():
            return
        with self._lock:
            by = min(self._others(), default=None)
        if by is None:  # seen by the query, not yet by the watch
            by = next((h for h in self.holders() if h != self.holder), "another client")
        raise NotCommander(self.part, f"{self.part} is commanded by {by} (claim {self.key}); this client is read-only")

    def _on_sample(self, sample: zenoh.Sample) -> None:
        # A Zenoh thread: keep it short.
        key = str(sample.key_expr)
        holder = self._holder(key)
        if not holder or holder == self.holder:
            return
        lost = ()
        with self._lock:
            if sample.kind != zenoh.SampleKind.PUT:
                self._seen.discard(key)
                return
            self._seen.add(key)
            if self._tokens and holder < self.holder:  # claimed at the same moment: the first name keeps it
                lost, self._tokens = self._tokens, ()
        for token in lost:
            token.undeclare()
        if lost:
            log.warning("%s: claimed by %s at the same moment; %s is read-only", self.part, holder, self.holder)

    def release(self) -> None:
        """End the claim (the part stays watched: a later command may claim it again)."""
        with self._lock:
            tokens, self._tokens = self._tokens, ()
        for token in reversed(tokens):
            token.undeclare()

    def close(self) -> None:
        self.release()
        self._sub.undeclare()
