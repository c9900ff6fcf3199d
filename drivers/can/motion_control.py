"""The host motor driver: a YARP-like position-control interface over the iCub CAN protocol.

`MotionControl` drives one part (a list of joints, in config order) through the boards
that carry them, in degrees. It is the counterpart of YARP's IPositionControl /
IEncoders / IControlMode on a `CanBusMotionControl` device:

    with MotionControl("right_arm", cfg.can.parts["right_arm"].joints, bus) as mc:
        mc.set_control_mode("position")
        mc.position_move([10.0, -20.0])
        mc.wait_motion_done(timeout=5.0)
        deg, stamps = mc.encoders()

A `can.Notifier` (one per bus, shared by the parts on it) keeps the latest POSITION
broadcast of every joint with the robot time the board stamped it with, the latest STATUS of
every board, and the replies to queries. The host stamps what it sends with `clock.now()`.
Every wait goes through `clock` (`drivers.clock.RobotTime`: robot time from a simulator, in
lockstep or not, or the wall clock on a real robot): staleness (`stale_after`), the polling of
MOTION_DONE and the 80 ms command-rate warning are robot time; `reply_timeout` and
`wait_motion_done(timeout)` are wall seconds, so nothing hangs when the robot stops.
Every error is a `MotionControlError` naming the part, the joint and the reason.
The driver does not shut the bus down: whoever opened it does.

Nothing is taken on trust (a frame can be lost, delayed, duplicated or corrupted on its way):
- a query whose reply does not come is sent again, `retries` times, waiting `retry_after` robot
  seconds, then twice that, ...; a lost MOTION_DONE poll is just polled again;
- a control mode is read back and set again if the board reports another one;
- a move is done only once MOTION_DONE says so *and* the encoders are within the joint's
  `tolerance` of the target (within `settle` robot seconds); a joint that is not gets its
  POSITION_MOVE again (`move_retries` times); then `MotionNotConfirmed` (or `JointFault` if the
  board reports one);
- two boards answering to one address (POSITION broadcasts of one board at more than
  ADDRESS_CONFLICT_RATE times the broadcast rate) raise `AddressConflict` from the API calls until
  a RATE_WINDOW of the board's broadcasts comes at its own rate again (the second sender gone);
- over a bus that says who sent each frame (`zenoh`: `ZenohMessage.sender`) each board is pinned to the
  sender of the first frame heard from it; a board silent from it for RATE_WINDOW robot s that comes back
  from another sender is a fault: those frames are not taken (counted in `board_moved`) and the API calls
  for its joints raise `SenderChanged` until the part is opened again (`close()`, `open()`: pins anew).
  A second sender while the pinned one still talks is two boards at one address (above);
- `open()` sets the broadcast policy back to POSITION + STATUS, whatever a previous user or a
  storm of bad frames left.
A `guard` (drivers/claims.py: this client's claim of the part) is asked before every frame that
commands a board; one that raises `NotCommander` leaves the part read-only: encoders, status and
queries work, and `open()` sends neither limits nor broadcast policy.
The counts of what was retried are in `retried` (by kind).
"""

from __future__ import annotations

import logging
import math
import threading
import time
import warnings
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass

import can
import numpy as np

from drivers.can import protocol as p
from drivers.can.bus import rx_empty, waiting_frames, watch_faults
from drivers.can.config import JointConfig
from drivers.clock import ClockTimeout, RobotTime, WallClock

log = logging.getLogger(__name__)

MIN_COMMAND_INTERVAL = 0.080  # s between POSITION_MOVEs to one joint before the host warns (as YARP does)
SPEED_WINDOW = 0.05  # clock s that encoder_speeds() averages over: reception stamps jitter by ms
RATE_WINDOW = 0.5  # robot s over which a board's POSITION broadcasts are counted (address conflicts)
ADDRESS_CONFLICT_RATE = 1.6  # broadcasts above this many times the board's rate: two senders, one address
MAX_UNCOUNTED = 64  # frames from the boards the host processed before its clocks hear of them, at most
# Held while a bus's one listener is found or made, and while the last part leaving it stops its notifier.
_attach_lock = threading.Lock()
# What a read-only client may still send: queries (their replies change nothing on the board).
QUERIES = frozenset(
    {p.Cmd.GET_CONTROL_MODE, p.Cmd.MOTION_DONE, p.Cmd.GET_ENCODER_POSITION, p.Cmd.GET_ERROR_STATUS}
    | {p.Cmd.GET_FIRMWARE_VERSION}
)
# The clock that counted the frame this thread is sending: a bus that loses or doubles it says so within `send`.
_sending = threading.local()


class MotionControlError(RuntimeError):
    """A motor-control failure; `joint` is the joint's name (None when it concerns the whole part)."""

    def __init__(self, part: str, joint: str | None, reason: str):
        self.part, self.joint, self.reason = part, joint, reason
        super().__init__(f"{part}/{joint or '*'}: {reason}")


class ReplyTimeout(MotionControlError):
    """A board did not answer a query within `reply_timeout`."""


class StaleEncoders(MotionControlError):
    """No POSITION broadcast for a joint within `stale_after` robot seconds."""


class JointFault(MotionControlError):
    """A board reported hardware-fault bits for a joint."""

    def __init__(self, part: str, joint: str, faults: int):
        self.faults = p.Fault(faults)
        names = "|".join(f.name for f in p.Fault if f & faults) or f"{faults:#x}"
        super().__init__(part, joint, f"hardware fault {names}")


class MotionNotConfirmed(MotionControlError):
    """A move the encoders do not confirm: the joint is not at its target (reason says where it is)."""


class MotionTimeout(MotionNotConfirmed):
    """wait_motion_done() ran out of time."""


class AddressConflict(MotionControlError):
    """POSITION broadcasts of one board come from two senders (two boards set to one address)."""


class SenderChanged(MotionControlError):
    """A board went silent and came back from another sender (another bus): an impostor, or a moved rack."""


class NotCommander(MotionControlError):
    """Another client holds the part's command interface: this one is read-only (the message is the whole line)."""

    def __init__(self, part: str, line: str):
        super().__init__(part, None, line)
        self.args = (line,)


class CommandRateWarning(RuntimeWarning):
    """POSITION_MOVE commands to one joint closer together than 80 ms."""


@dataclass(frozen=True)
class JointStatus:
    faults: p.Fault
    mode: int  # protocol.ControlMode value


@dataclass(frozen=True)
class BoardStatus:
    """One board's state as GET_ERROR_STATUS reports it, for the joints of this part."""

    address: int
    joints: dict[str, JointStatus]
    can_status: p.CanStatus
    board_status: int
    tx_errors: int
    rx_errors: int


Joints = Iterable[int | str] | None


def _at(values: list[float], idx: list[int]) -> np.ndarray:
    """`values` at `idx`, as a new array."""
    return np.array([values[i] for i in idx], dtype=float)


class _BusListener(can.Listener):
    """The one `can.Notifier` of a bus and its listener, shared by every MotionControl on the bus: each frame
    goes to all. `attach` finds it through python-can's own registry (`can.Notifier.find_instances`).

    Several parts of one robot share one bus node (one per process, as on a real CAN segment); two
    receivers calling `recv` on one bus would each get only some of the frames. Once every part has taken
    a frame from a board, the clocks of the parts count it (the lockstep barrier).
    """

    def __init__(self, bus: can.BusABC):
        self.bus = bus
        # Each listener takes a chunk of frames, in arrival order.
        self.listeners: list[Callable[[Sequence[can.Message]], None]] = []
        self.clocks: list[RobotTime] = []
        # The notifier hands over one frame; where the bus lets us, the rest of its burst is taken at once
        # (`waiting_frames`) and handed on in chunks. Frames from the boards are counted once per chunk (when
        # the receive queue is empty, where the bus can tell): one clock call, not one per frame; only the
        # notifier's thread touches `_uncounted`.
        self._waiting = waiting_frames(bus)
        self._rx_empty = rx_empty(bus)
        self._uncounted: list[float] = []  # stamps of the boards' frames taken but not yet counted
        self._doubled: list[float] = []  # stamps of boards' frames the bus doubled: the second copy is not counted
        self.lost: Counter[tuple[int, int]] = Counter()  # queries and replies the bus said it lost, by reply key
        self._unwatch = watch_faults(bus, self._on_fault)
        self.notifier = can.Notifier(bus, [], timeout=0.05)
        self.notifier.add_listener(self)  # once `notifier` is set: on_error uses it

    @staticmethod
    def attach(bus: can.BusABC, listener: Callable[[Sequence[can.Message]], None], clock: RobotTime) -> _BusListener:
        with _attach_lock:
            # A stopped notifier (its bus failed) has left python-can's registry or is leaving it: a new one.
            found = (
                x
                for notifier in can.Notifier.find_instances(bus)
                if not notifier.stopped
                for x in notifier.listeners
                if isinstance(x, _BusListener)
            )
            shared = next(found, None)
            if shared is None:
                shared = _BusListener(bus)
            shared.listeners = [*shared.listeners, listener]  # copy on write: the notifier iterates unlocked
            if all(c is not clock for c in shared.clocks):
                clock.track(can=True)
                shared.clocks = [*shared.clocks, clock]
            return shared

    def detach(self, listener: Callable[[Sequence[can.Message]], None]) -> None:
        with _attach_lock:  # stopped before another part can find it: python-can allows one notifier per bus
            self.listeners = [x for x in self.listeners if x != listener]
            if not self.listeners:
                self.notifier.stop(5.0)
                self._unwatch()

    def _on_fault(self, direction: str, msg: can.Message, copies: int) -> None:
        """A frame the bus lost or doubled: the lockstep counts follow what the wire carried. A lost frame
        from a board counts as taken (it was on the wire); a lost or doubled frame of ours corrects the
        count of the clock that sent it. A query or its reply lost (`lost`) ends the wait for that reply at once."""
        if direction == "send":
            clock = getattr(_sending, "clock", None)
            if clock is not None:
                clock.count(sent=copies - 1)
        else:
            stamps = p.board_stamps((msg,))
            if copies == 0:  # from the notifier's thread, the frames before it taken: count it now
                self._uncounted += stamps
                self._count()
            else:
                self._doubled += stamps
        if copies == 0 and (key := _reply_key_of(msg)) is not None:
            self.lost[key] += 1
            for clock in self.clocks:
                clock.notify()

    def on_message_received(self, msg: can.Message) -> None:
        chunk = [msg]
        while chunk:  # what is waiting, a chunk at a time (frames that keep coming join a later chunk)
            self._take(chunk)
            chunk = self._waiting(MAX_UNCOUNTED) if self._waiting is not None else []

    def _take(self, chunk: list[can.Message]) -> None:
        for listener in self.listeners:
            try:
                listener(chunk)
            except Exception:  # one part's bug must not deafen the others
                log.exception("CAN listener failed on %d frame(s) from %s", len(chunk), chunk[0])
        stamps = p.board_stamps(chunk)
        if self._doubled:
            for i in range(len(stamps) - 1, -1, -1):
                if stamps[i] in self._doubled:
                    self._doubled.remove(stamps[i])
                    del stamps[i]
        self._uncounted += stamps
        if self._uncounted and (self._rx_empty is None or len(self._uncounted) >= MAX_UNCOUNTED or self._rx_empty()):
            self._count()

    def _count(self) -> None:
        uncounted, self._uncounted = self._uncounted, []
        for clock in self.clocks:
            clock.count(received=uncounted)

    def on_error(self, exc: Exception) -> None:
        """The bus was shut down under us: stop receiving (the next attach on this bus starts afresh)."""
        if not self.notifier.stopped:
            log.error("CAN receiver stopped: %s", exc)
        self.notifier.stop(0.0)  # from the receiving thread itself: do not wait for it


def _reply_key_of(msg: can.Message) -> tuple[int, int] | None:
    """Where the reply to a query, or the reply itself, is counted (`MotionControl._reply_key`): (board, data[0])
    of a polling frame to or from a board; None for any other frame."""
    if not p.standard(msg) or not msg.data:
        return None
    cls, src, dst = p.parse_id(msg.arbitration_id)
    if cls != p.MsgClass.POLLING_MC:
        return None
    return (dst if src == p.HOST else src), msg.data[0]


class MotionControl:
    def __init__(
        self,
        part: str,
        joints: Sequence[JointConfig],
        bus: can.BusABC,
        clock: RobotTime | None = None,
        reply_timeout: float = 0.5,
        stale_after: float = 0.25,
        retries: int = 3,
        retry_after: float = 0.05,
        move_retries: int = 2,
        settle: float = 0.25,
    ):
        if not joints:
            raise ValueError(f"part {part} has no joints")
        self.part = part
        self.joints = list(joints)
        self.bus = bus
        self.clock = clock if clock is not None else WallClock()
        self.reply_timeout = reply_timeout
        self.stale_after = stale_after
        self.retries, self.retry_after = retries, retry_after
        self.move_retries, self.settle = move_retries, settle
        self.retried: Counter[str] = Counter()  # queries, mode switches and moves sent again, by command
        self._index = {(j.board, j.channel): i for i, j in enumerate(self.joints)}
        if len(self._index) != len(self.joints):
            raise ValueError(f"part {part}: two joints on one board channel")
        self._names = {j.name: i for i, j in enumerate(self.joints)}
        self.boards = sorted({j.board for j in self.joints})
        self._board_set = frozenset(self.boards)
        n = len(self.joints)
        self._tpd = np.array([j.ticks_per_deg for j in self.joints])
        self._min = np.array([j.min for j in self.joints])
        self._max = np.array([j.max for j in self.joints])
        self.ref_speeds = np.array([j.ref_speed for j in self.joints])
        self.tolerance = np.array([j.tolerance for j in self.joints])
        self._sent = np.full(n, np.nan)  # the latest POSITION_MOVE targets as asked, deg
        self._targets = np.full(n, np.nan)  # where they stop the joints, deg (NaN: no move to confirm)
        self.outside_limits: Counter[str] = Counter()  # POSITION_MOVE targets beyond the joint's limits, by joint
        self._rate: dict[int, list[float]] = {}  # board -> stamps of its recent POSITION broadcasts
        self._last_bcast: dict[int, tuple[float, int, int]] = {}
        self.address_conflicts: Counter[int] = Counter()  # board -> times two senders were seen
        self._conflicted: set[int] = set()  # boards whose latest complete rate window had two senders
        # board -> [sender, stamp of its latest frame]: the bus it was first heard from (buses that say who sent)
        self._pins: dict[int, list[int | float]] = {}
        self._moved: dict[int, int] = {}  # board -> the sender it came back from after going silent
        self.board_moved: Counter[int] = Counter()  # board -> times it came back from another sender
        # The latest POSITION broadcast per joint: plain lists of floats, written 200 times per robot second
        # per board (numpy scalars cost more there); readers take numpy copies.
        self._pos = [math.nan] * n
        self._stamp = [math.nan] * n
        self._speed = [math.nan] * n
        self._anchor_deg = [math.nan] * n  # where the current speed window began
        self._anchor_stamp = [math.nan] * n
        self._channels: dict[int, tuple[tuple[int, int, float], ...]] = {  # board -> (joint, channel, ticks/deg)
            b: tuple((i, j.channel, float(j.ticks_per_deg)) for i, j in enumerate(self.joints) if j.board == b)
            for b in self.boards
        }
        self._faults = np.zeros(n, dtype=int)
        self._last_move = np.full(n, -np.inf)
        self._status: dict[int, p.Status] = {}
        self._replies: dict[tuple[int, int], tuple[int, p.Polling]] = {}
        self._found: dict[int, p.BoardInfo] = {}
        self.rx_errors: Counter[str] = Counter()  # malformed frames the host received, by kind
        self._mutex = threading.RLock()  # `_cond`'s lock, taken directly where every POSITION broadcast passes
        self._cond = threading.Condition(self._mutex)
        self._reader: _BusListener | None = None
        self._opened_at = 0.0  # robot time
        self.guard: Callable[[], None] | None = None  # raises NotCommander where this client may not command

    # ------------------------------------------------------------ life cycle

    def open(self) -> MotionControl:
        """Start receiving and send every joint's configured limits to its board."""
        if self._reader is not None:
            return self
        self._opened_at = self.clock.now()
        with self._cond:
            self._rate.clear()
            self._last_bcast.clear()
            self.address_conflicts.clear()
            self._conflicted.clear()
            self._pins.clear()
            self._moved.clear()
            self.board_moved.clear()
        self._reader = _BusListener.attach(self.bus, self._on_frames, self.clock)
        try:
            self._may_command()
        except NotCommander:
            return self  # read-only: the boards' limits and policy are their commander's
        try:
            for i, j in enumerate(self.joints):
                lo, hi = p.limit_ticks(j.min, j.max, j.ticks_per_deg)
                self._send(i, p.Cmd.SET_MIN_POSITION, ticks=lo)
                self._send(i, p.Cmd.SET_MAX_POSITION, ticks=hi)
            # Broadcasts back on, whatever a previous user (or a storm of bad frames) turned off.
            self.set_broadcast_policy([p.Periodic.POSITION, p.Periodic.STATUS])
        except MotionControlError:
            self.close()
            raise
        return self

    def close(self) -> None:
        if self._reader is None:
            return
        self._reader.detach(self._on_frames)
        self._reader = None

    def __enter__(self) -> MotionControl:
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------ receiving

    def _on_frames(self, frames: Sequence[can.Message]) -> None:
        """Received frames, in order: runs of well-formed POSITION broadcasts (nearly every frame) under one
        lock, any other frame on its own. Frames that name their sender (one bus: all or none) are checked
        against the board's pin: one lookup and compare per frame."""
        i, n = 0, len(frames)
        boards = self._board_set
        pins = self._pins if getattr(frames[0], "sender", None) is not None else None
        while i < n:
            first = i
            run, i = p.decode_positions(frames, i)
            if run and pins is None:
                with self._mutex:
                    for stamp, board, ticks0, ticks1 in run:
                        if board in boards:
                            self._position(stamp, board, ticks0, ticks1)
            elif run:
                with self._mutex:
                    for k, (stamp, board, ticks0, ticks1) in enumerate(run, first):
                        if board in boards:
                            pin = pins.get(board)
                            sender = frames[k].sender
                            if pin is not None and pin[0] == sender:
                                pin[1] = stamp
                            elif not self._pin(board, sender, stamp):
                                continue
                            self._position(stamp, board, ticks0, ticks1)
            if i < n:
                self._on_message(frames[i])
                i += 1

    def _on_message(self, msg: can.Message) -> None:
        """Any frame but a well-formed POSITION broadcast (`p.decode_positions` takes those)."""
        if not p.standard(msg):
            return
        cls, src, low = p.parse_id(msg.arbitration_id)
        sender = getattr(msg, "sender", None)
        if sender is not None and src in self._board_set:
            with self._mutex:
                if not self._pin(src, sender, msg.timestamp):
                    return
        try:
            if cls == p.MsgClass.PERIODIC_MC:
                if low == p.Periodic.POSITION:
                    stamp, (board, ticks0, ticks1) = msg.timestamp, p.decode_position(msg)  # raises what is wrong
                    with self._mutex:
                        if board in self._board_set:
                            self._position(stamp, board, ticks0, ticks1)
                elif low == p.Periodic.STATUS:
                    self._on_status(*p.decode_status(msg))
                return
            if cls == p.MsgClass.POLLING_MC and low == p.HOST:
                rep = p.decode_reply(msg)
                key = (rep.src, rep.head)
                with self._cond:
                    self._replies[key] = (self._replies.get(key, (0, None))[0] + 1, rep)
            elif cls == p.MsgClass.BOOTLOADER and low == p.HOST:
                info = p.decode_discovery_reply(msg)
                with self._cond:
                    self._found[info.address] = info
            else:
                return
        except p.ProtocolError as e:
            self.rx_errors[e.kind] += 1
            return
        self.clock.notify()  # outside our lock: the clock looks at the replies under its own

    def _pin(self, board: int, sender: int, stamp: float) -> bool:
        """Whether to take a frame of `board` from `sender` (the lock held): pins the board to the first sender
        heard. Another sender is taken while the pinned one still talks (two boards at one address: the rate
        counts it); after RATE_WINDOW robot s of silence from the pinned one it is refused, and the board faulted."""
        pin = self._pins.get(board)
        if pin is None:
            self._pins[board] = [sender, stamp]
            return True
        if pin[0] == sender:
            pin[1] = stamp
            return True
        if board in self._moved:
            return False
        if stamp - pin[1] < RATE_WINDOW:
            return True
        self._moved[board] = sender
        self.board_moved[board] += 1
        log.error(
            "%s: board %d silent for %.3f s from sender %08x comes back from sender %08x: its frames are not taken",
            self.part,
            board,
            stamp - pin[1],
            pin[0],
            sender,
        )
        return False

    def _position(self, stamp: float, board: int, ticks0: int, ticks1: int) -> None:
        """One POSITION broadcast of one of our boards (the lock held)."""
        self._count_broadcast(stamp, board, ticks0, ticks1)
        for i, ch, tpd in self._channels[board]:
            deg = (ticks1 if ch else ticks0) / tpd
            a_stamp = self._anchor_stamp[i]
            if not stamp - a_stamp < SPEED_WINDOW:  # window complete, or the first frame (NaN)
                if stamp > a_stamp:
                    self._speed[i] = (deg - self._anchor_deg[i]) / (stamp - a_stamp)
                self._anchor_deg[i], self._anchor_stamp[i] = deg, stamp
            self._pos[i], self._stamp[i] = deg, stamp

    def _count_broadcast(self, stamp: float, board: int, ticks0: int, ticks1: int) -> None:
        """Two boards at one address both broadcast POSITION: the board's rate doubles (a driver on a
        real bus can count that; the same frame delivered twice, by a gateway, counts once)."""
        frame = (stamp, ticks0, ticks1)
        if self._last_bcast.get(board) == frame:
            return
        self._last_bcast[board] = frame
        win = self._rate.setdefault(board, [])
        win.append(stamp)
        if stamp - win[0] < RATE_WINDOW:
            return
        if len(win) > ADDRESS_CONFLICT_RATE * RATE_WINDOW / p.POSITION_PERIOD:
            self.address_conflicts[board] += 1
            self._conflicted.add(board)
            log.error(
                "%s: %d POSITION broadcasts of board %d in %.3f s (one board sends %d): two boards at address %d?",
                self.part,
                len(win),
                board,
                stamp - win[0],
                round(RATE_WINDOW / p.POSITION_PERIOD),
                board,
            )
        elif board in self._conflicted:
            # A whole window at one board's rate: the second sender is gone, the API serves this board again.
            self._conflicted.discard(board)
            log.warning("%s: board %d broadcasts at its own rate again: address conflict over", self.part, board)
        win.clear()

    def _on_status(self, board: int, status: p.Status) -> None:
        with self._cond:
            self._status[board] = status
            for ch in (0, 1):
                i = self._index.get((board, ch))
                if i is not None:
                    self._faults[i] = status.faults(ch)

    # ------------------------------------------------------------ frames out and queries

    def _indices(self, joints: Joints) -> list[int]:
        if joints is None:
            return list(range(len(self.joints)))
        out = []
        for j in joints:
            if isinstance(j, str):
                if j not in self._names:
                    raise KeyError(f"{self.part} has no joint {j!r}")
                out.append(self._names[j])
            else:
                if not 0 <= int(j) < len(self.joints):
                    raise IndexError(f"{self.part} has no joint {j}")
                out.append(int(j))
        return out

    def _send_frame(self, joint: str | None, msg: can.Message) -> None:
        msg.timestamp = self.clock.now()
        # Counted before it goes (a count announced meanwhile may be ahead of the wire, never behind it); a bus
        # that loses or doubles it corrects the count from within `send` (`_BusListener._on_fault`).
        self.clock.count(sent=1)
        _sending.clock = self.clock
        try:
            self.bus.send(msg)
        except can.CanError as e:
            self.clock.count(sent=-1)
            raise MotionControlError(self.part, joint, f"send failed: {e}") from e
        finally:
            _sending.clock = None

    def _may_command(self) -> None:
        """Raise NotCommander where the guard says another client commands this part; called before a
        command changes what the host expects of the joints, and by every command frame."""
        if self.guard is not None:
            self.guard()

    def _send(self, i: int, cmd: p.Cmd, **values: int) -> None:
        if cmd not in QUERIES:
            self._may_command()
        j = self.joints[i]
        self._send_frame(j.name, p.encode_request(j.board, cmd, j.channel, **values))

    def _reply_key(self, i: int, cmd: p.Cmd) -> tuple[int, int]:
        """Where the replies to joint `i`'s `cmd` queries are counted: (board, data[0] of the reply)."""
        j = self.joints[i]
        return j.board, p.head(j.channel, cmd)

    def _query(self, idx: list[int], cmd: p.Cmd) -> list[dict[str, int]]:
        """Send one query per joint, then wait for all replies (pipelined: one round trip in all).

        A reply that does not come within `retry_after` robot seconds (doubling each time) is asked
        for again, `retries` times; all within `reply_timeout` wall seconds.
        """
        self._check_pins(idx)
        keys = [self._reply_key(i, cmd) for i in idx]
        with self._cond:
            seen = [self._replies.get(k, (0, None))[0] for k in keys]
        lost = self._reader.lost if self._reader is not None else Counter()

        def missing() -> list[int]:
            with self._cond:
                return [
                    n
                    for n, (k, s0) in enumerate(zip(keys, seen, strict=True))
                    if self._replies.get(k, (0, None))[0] <= s0
                ]

        deadline = time.monotonic() + self.reply_timeout
        pending = list(range(len(idx)))
        wait = self.retry_after
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried[cmd.name] += len(pending)
            lost0 = [lost[k] for k in keys]
            for n in pending:
                self._send(idx[n], cmd)
            left = deadline - time.monotonic()
            if attempt == 0 and self.clock.lockstep:
                # A lockstep world answers at the current robot time and would run on to any `until`: wait
                # for the answers there (a share of reply_timeout; a query or reply the bus says it lost is not
                # waited for), then back off in robot time: a lost frame costs one `retry_after`.
                def answered(lost0: list[int] = lost0) -> bool:
                    gone = [n for n in missing() if lost[keys[n]] == lost0[n]]
                    return not gone

                if left > 0:
                    self.clock.wait_for(answered, min(left, self.reply_timeout / (self.retries + 1)))
            elif left > 0:
                # At least `wait` robot seconds and `wait` wall seconds: an unpaced simulator's robot time
                # runs far ahead of the bus, a paused one behind it.
                start = time.monotonic()
                self.clock.wait_for(lambda: not missing(), left, until=self.clock.now() + wait)
                more = min(wait, left) - (time.monotonic() - start)
                if more > 0 and missing():
                    self.clock.wait_for(lambda: not missing(), more)
            pending = missing()
            if not pending or left <= 0:
                break
            if attempt or not self.clock.lockstep:  # after a lockstep hold the first wait in robot time is `wait`
                wait *= 2
        if pending:
            j = self.joints[idx[pending[0]]]
            tries = f" (asked {attempt + 1} times)" if attempt else ""
            raise ReplyTimeout(
                self.part,
                j.name,
                f"no {cmd.name} reply from board {j.board} channel {j.channel} within {self.reply_timeout} s{tries}",
            )
        with self._cond:
            return [self._replies[k][1].values for k in keys]

    def _check_pins(self, idx: list[int]) -> None:
        with self._cond:
            moved = [(i, self._pins[b][0], self._moved[b]) for i in idx if (b := self.joints[i].board) in self._moved]
        if moved:
            i, pinned, sender = moved[0]
            j = self.joints[i]
            raise SenderChanged(
                self.part,
                j.name,
                f"board {j.board} went silent and came back from another sender ({pinned:08x}, then {sender:08x}): "
                f"its frames are not taken; close and open {self.part} again to pin it anew",
            )

    def _check_conflicts(self, idx: list[int]) -> None:
        with self._cond:
            conflict = [i for i in idx if self.joints[i].board in self._conflicted]
        if conflict:
            j = self.joints[conflict[0]]
            raise AddressConflict(
                self.part,
                j.name,
                f"POSITION broadcasts of board {j.board} come from two senders "
                f"({self.address_conflicts[j.board]} times): two boards at address {j.board}",
            )

    def _check_faults(self, idx: list[int]) -> None:
        self._check_pins(idx)
        self._check_conflicts(idx)
        with self._cond:
            faulted = [(i, int(self._faults[i])) for i in idx if self._faults[i]]
        if faulted:
            i, bits = faulted[0]
            raise JointFault(self.part, self.joints[i].name, bits)

    # ------------------------------------------------------------ the API

    def discover(self, timeout: float = 0.5) -> dict[int, p.BoardInfo]:
        """Boards that answer bootloader discovery; returns early once every board of this part answered."""
        with self._cond:
            self._found.clear()
        self._send_frame(None, p.encode_discovery())

        def all_found() -> bool:
            with self._cond:
                return set(self.boards) <= set(self._found)

        self.clock.wait_for(all_found, timeout)
        with self._cond:
            return dict(sorted(self._found.items()))

    def set_control_mode(self, mode: p.ControlMode | str, joints: Joints = None) -> None:
        """Set and confirm a control mode ('idle', 'position', 'velocity', 'force_idle' clears faults)."""
        mode = p.ControlMode[mode.upper()] if isinstance(mode, str) else p.ControlMode(mode)
        idx = self._indices(joints)
        want = p.ControlMode.IDLE if mode == p.ControlMode.FORCE_IDLE else mode
        pending = idx
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried[p.Cmd.SET_CONTROL_MODE.name] += len(pending)
            for i in pending:
                self._send(i, p.Cmd.SET_CONTROL_MODE, mode=mode)
            wrong = []
            for i, got in zip(pending, self._query(pending, p.Cmd.GET_CONTROL_MODE), strict=True):
                name = self.joints[i].name
                if got["mode"] == p.ControlMode.HW_FAULT:
                    with self._cond:
                        bits = int(self._faults[i])
                    raise (
                        JointFault(self.part, name, bits)
                        if bits
                        else MotionControlError(
                            self.part, name, f"{mode.name} refused: board is in hardware-fault mode"
                        )
                    )
                if got["mode"] != want:
                    wrong.append((i, got["mode"]))
            if not wrong:
                break
            pending = [i for i, _ in wrong]  # the switch may have been lost: ask again
        else:
            i, got = wrong[0]
            raise MotionControlError(
                self.part, self.joints[i].name, f"{mode.name} refused: board reports mode {got:#x}"
            )
        if mode == p.ControlMode.FORCE_IDLE:
            # The board cleared the faults; any STATUS saying otherwise came before our confirmation.
            with self._cond:
                for i in idx:
                    self._faults[i] = 0

    def control_modes(self, joints: Joints = None) -> list[p.ControlMode | int]:
        out = []
        for r in self._query(self._indices(joints), p.Cmd.GET_CONTROL_MODE):
            try:
                out.append(p.ControlMode(r["mode"]))
            except ValueError:
                out.append(r["mode"])
        return out

    def set_ref_speeds(self, speeds: Sequence[float], joints: Joints = None) -> None:
        """Average speed of later moves, deg/s (positive)."""
        idx = self._indices(joints)
        speeds = np.asarray(speeds, dtype=float)
        if speeds.shape != (len(idx),) or not np.all(speeds > 0):
            raise ValueError(f"{self.part}: {len(idx)} positive speeds, got {speeds}")
        self.ref_speeds[idx] = speeds

    def position_move(self, targets: Sequence[float], joints: Joints = None) -> np.ndarray:
        """Move to `targets` (deg); returns where the joints will stop: the target, or the limit it lies beyond.

        The boards own the limits (open() sends them): a target goes out as asked and its board stops the
        joint at the limit. The host counts such targets in `outside_limits` (by joint) and confirms the
        move at the limit.
        """
        idx = self._indices(joints)
        targets = np.asarray(targets, dtype=float)
        if (
            targets.shape != (len(idx),)
            or not np.all(np.isfinite(targets))
            or not np.all(np.abs(targets * self._tpd[idx]) < 2**31)
        ):
            raise ValueError(f"{self.part}: {len(idx)} finite targets within the 32-bit tick range, got {targets}")
        self._check_faults(idx)
        self._may_command()
        lo, hi = self._min[idx], self._max[idx]
        for i, outside in zip(idx, (targets < lo) | (targets > hi), strict=True):
            if outside:
                self.outside_limits[self.joints[i].name] += 1
        ends = np.clip(targets, lo, hi)  # where the board will stop the joint, not what is sent
        now = self.clock.now()
        since = now - self._last_move[idx]
        fast = [self.joints[i].name for i, dt in zip(idx, since, strict=True) if dt < MIN_COMMAND_INTERVAL]
        if fast:
            warnings.warn(
                f"{self.part}: POSITION_MOVE to {', '.join(fast)} {min(since) * 1000:.0f} ms after the previous one "
                f"(boards expect at least {MIN_COMMAND_INTERVAL * 1000:.0f} ms)",
                CommandRateWarning,
                stacklevel=2,
            )
        self._last_move[idx] = now
        self._sent[idx] = targets
        self._targets[idx] = ends
        self._send_moves(idx)
        return ends

    def _send_moves(self, idx: list[int]) -> None:
        for i in idx:
            j = self.joints[i]
            speed = p.speed_field(self.ref_speeds[i] * j.ticks_per_deg)
            self._send(i, p.Cmd.POSITION_MOVE, target=round(self._sent[i] * j.ticks_per_deg), speed=speed)

    def velocity_move(self, speeds: Sequence[float], joints: Joints = None, acc: float = 0.0) -> None:
        """In velocity mode: run at `speeds` (deg/s), reached at `acc` deg/s^2 (0: at once); stops at the limits."""
        idx = self._indices(joints)
        speeds = np.asarray(speeds, dtype=float)
        if speeds.shape != (len(idx),) or not np.all(np.isfinite(speeds)) or acc < 0:
            raise ValueError(f"{self.part}: {len(idx)} finite speeds and acc >= 0, got {speeds}, {acc}")
        self._check_faults(idx)
        self._may_command()
        self._targets[idx] = np.nan  # nothing to confirm in velocity mode
        for i, v in zip(idx, speeds, strict=True):
            tpd = self.joints[i].ticks_per_deg
            self._send(i, p.Cmd.VELOCITY_MOVE, vel=p.velocity_field(v * tpd), acc=p.velocity_field(acc * abs(tpd)))

    def relative_move(self, deltas: Sequence[float], joints: Joints = None) -> np.ndarray:
        """Move by `deltas` (deg) from the current encoder positions; returns the targets sent."""
        idx = self._indices(joints)
        return self.position_move(self.encoders()[0][idx] + np.asarray(deltas, dtype=float), idx)

    def motion_done(self, joints: Joints = None) -> bool:
        """True when every joint's board reports its trajectory finished (MOTION_DONE)."""
        return not self._not_done(self._indices(joints))

    def _not_done(self, idx: list[int]) -> list[int]:
        self._check_faults(idx)
        replies = self._query(idx, p.Cmd.MOTION_DONE)
        self._check_faults(idx)
        return [i for i, r in zip(idx, replies, strict=True) if not r["done"]]

    def wait_motion_done(self, timeout: float = 10.0, poll: float = 0.005, joints: Joints = None) -> float:
        """Poll MOTION_DONE every `poll` robot seconds until all joints are done and the encoders confirm
        the targets of the latest position_move (called as the move is sent: from when its trajectories
        can have ended); returns the robot time then.

        Raises MotionNotConfirmed (MotionTimeout after `timeout` wall seconds) when they do not, or
        JointFault when the board reports a fault for a joint that did not get there.
        """
        idx = self._indices(joints)
        deadline = time.monotonic() + timeout
        self._check_faults(idx)
        now = self.clock.now()
        with self._cond:
            moved_now = bool(np.all(now - self._last_move[idx] < poll))
            ahead = np.abs(self._targets[idx] - _at(self._pos, idx))
        travel = float(np.nan_to_num(ahead / self.ref_speeds[idx], nan=0.0).max(initial=0.0))
        if moved_now and travel > poll:
            # Called as the move was sent: a board's trajectory lasts distance / speed, so no poll says done
            # before the slowest joint's ends (its start, the board's reference, is within a tolerance of the
            # encoder: this sleep may end up to tolerance / speed after it, while the encoders still settle).
            # One sleep, not a poll every `poll` from the start (each a stop of a lockstep world). If robot
            # time stops, the polls below time out.
            self.clock.wait_for(lambda: False, timeout, until=now + travel)
        resends = 0
        keys = [self._reply_key(i, p.Cmd.MOTION_DONE) for i in idx]
        asked: list[int] | None = None  # reply counts before the MOTION_DONE queries sent ahead of a sleep
        while True:
            pending = None
            if asked is not None:  # the boards answered at the time they were asked, before the sleep
                with self._cond:
                    if all(self._replies.get(k, (0, None))[0] > s0 for k, s0 in zip(keys, asked, strict=True)):
                        pending = [i for i, k in zip(idx, keys, strict=True) if not self._replies[k][1].values["done"]]
                asked = None
                if pending is not None:
                    self._check_faults(idx)
            if pending is None:  # the first poll, or an answer missing: ask now (with retries)
                try:
                    pending = self._not_done(idx)
                except ReplyTimeout:  # a poll lost even after its retries: poll again, within the timeout
                    self.retried["MOTION_DONE_poll"] += 1
                    pending = idx
            if not pending:
                off = self._unconfirmed(idx, poll, deadline)
                if not off:
                    self._targets[idx] = np.nan  # confirmed: a later wait has nothing to confirm
                    return self.clock.now()
                if resends >= self.move_retries:
                    target = float(self._targets[off[0]])
                    self._targets[idx] = np.nan
                    self._not_confirmed(off[0], target, resends)
                resends += 1
                self.retried[p.Cmd.POSITION_MOVE.name] += len(off)
                self._send_moves(off)  # the move may have been lost or corrupted on its way: send it again
                continue
            left = deadline - time.monotonic()
            if left <= 0:
                raise MotionTimeout(self.part, self.joints[pending[0]].name, f"motion not done after {timeout} s")
            # Ask the next poll's question now and read the answers after the sleep: one wait per poll, not
            # two (a lockstep world answers at the current robot time before it advances).
            self._check_faults(idx)
            with self._cond:
                asked = [self._replies.get(k, (0, None))[0] for k in keys]
            for i in idx:
                self._send(i, p.Cmd.MOTION_DONE)
            try:
                self.clock.sleep_until(self.clock.now() + poll, timeout=left)
            except ClockTimeout:
                raise MotionTimeout(
                    self.part, self.joints[pending[0]].name, f"motion not done after {timeout} s (robot time stopped)"
                ) from None

    def _off_target(self, idx: list[int]) -> list[int]:
        pos = self.encoders(idx)[0]
        with self._cond:
            err = np.abs(pos - self._targets[idx])
        return [i for i, e in zip(idx, err, strict=True) if e > self.tolerance[i]]  # NaN target: nothing to confirm

    def _unconfirmed(self, idx: list[int], poll: float, deadline: float) -> list[int]:
        """Joints whose encoders are not within tolerance of their targets after up to `settle` robot s."""
        until = self.clock.now() + self.settle
        while True:
            off = self._off_target(idx)
            left = deadline - time.monotonic()
            if not off or left <= 0 or self.clock.now() >= until:
                return off
            try:
                self.clock.sleep_until(self.clock.now() + poll, timeout=left)
            except ClockTimeout:
                return off

    def _not_confirmed(self, i: int, target: float, resends: int) -> None:
        j = self.joints[i]
        try:
            st = self._query([i], p.Cmd.GET_ERROR_STATUS)[0]
        except ReplyTimeout:
            st = None
        if st is not None and st["faults"]:
            with self._cond:
                self._faults[i] = st["faults"]
            raise JointFault(self.part, j.name, st["faults"])
        with self._cond:
            pos = float(self._pos[i])
        mode = "" if st is None else f", board mode {st['mode']:#x}"
        raise MotionNotConfirmed(
            self.part,
            j.name,
            f"MOTION_DONE but encoder at {pos:.2f} deg, target {target:.2f} deg "
            f"(tolerance {self.tolerance[i]:g}, move sent {resends + 1} times{mode})",
        )

    def stop(self, joints: Joints = None) -> None:
        """Halt the joints where their trajectories are now."""
        idx = self._indices(joints)
        self._may_command()
        self._targets[idx] = np.nan  # the stop is the target now: nothing to confirm
        for i in idx:
            self._send(i, p.Cmd.STOP_TRAJECTORY)

    def _fresh(self, idx: list[int]) -> None:
        """Raise StaleEncoders unless every joint had a POSITION stamped within stale_after robot seconds."""

        def received() -> bool:
            with self._cond:
                return not any(math.isnan(self._stamp[i]) for i in idx)

        # Right after open() the first broadcast may still be on its way: look every broadcast period.
        while not received() and not self.clock.now() - self._opened_at > self.stale_after:
            try:
                self.clock.sleep_until(self.clock.now() + p.POSITION_PERIOD, timeout=self.reply_timeout)
            except ClockTimeout:
                break
        asked = self.clock.now()

        def fresh() -> bool:  # called under the clock's lock: no clock call in here
            with self._cond:
                return all(asked - self._stamp[i] <= self.stale_after for i in idx)  # NaN fails

        # A robot running far faster than real time can be stale by the clock for a moment while this
        # host takes in its broadcasts: stale means none fresh as of the call arrives within reply_timeout.
        if not fresh():
            self.clock.wait_for(fresh, self.reply_timeout)
        now = asked
        with self._cond:
            for i in idx:
                age = now - self._stamp[i]
                if not age <= self.stale_after:  # NaN (never received) fails too
                    j = self.joints[i]
                    since = "since open" if math.isnan(age) else f"for {age:.3f} s"
                    raise StaleEncoders(
                        self.part,
                        j.name,
                        f"no POSITION broadcast from board {j.board} {since} (stale after {self.stale_after} s)",
                    )

    def encoders(self, joints: Joints = None) -> tuple[np.ndarray, np.ndarray]:
        """(positions deg, reception stamps in clock()) from the latest POSITION broadcasts."""
        idx = self._indices(joints)
        self._check_pins(idx)
        self._fresh(idx)
        self._check_conflicts(idx)
        with self._cond:
            return _at(self._pos, idx), _at(self._stamp, idx)

    def encoder_speeds(self, joints: Joints = None) -> np.ndarray:
        """deg per clock() second, from the broadcasts over the last SPEED_WINDOW (updated that often)."""
        idx = self._indices(joints)
        self._check_pins(idx)
        self._fresh(idx)
        with self._cond:
            return _at(self._speed, idx)

    def read_encoders(self, joints: Joints = None) -> np.ndarray:
        """Positions (deg) queried with GET_ENCODER_POSITION instead of taken from the broadcasts."""
        idx = self._indices(joints)
        return np.array([r["ticks"] for r in self._query(idx, p.Cmd.GET_ENCODER_POSITION)]) / self._tpd[idx]

    def set_broadcast_policy(self, types: Iterable[p.Periodic]) -> None:
        """Which periodic messages every board of this part sends (SET_BCAST_POLICY)."""
        mask = 0
        for t in types:
            mask |= p.policy_bit(p.Periodic(t))
        for b in self.boards:
            i = next(i for i, j in enumerate(self.joints) if j.board == b)
            self._send(i, p.Cmd.SET_BCAST_POLICY, mask=mask)

    def faults(self) -> dict[str, p.Fault]:
        """Fault bits per joint as the latest STATUS broadcasts say (no query)."""
        with self._cond:
            return {j.name: p.Fault(int(self._faults[i])) for i, j in enumerate(self.joints)}

    def status(self) -> dict[int, BoardStatus]:
        """Every board's state, queried now with GET_ERROR_STATUS."""
        idx = self._indices(None)
        replies = self._query(idx, p.Cmd.GET_ERROR_STATUS)
        out: dict[int, BoardStatus] = {}
        for i, r in zip(idx, replies, strict=True):
            j = self.joints[i]
            prev = out.get(j.board)
            joints = dict(prev.joints) if prev else {}
            joints[j.name] = JointStatus(p.Fault(r["faults"]), r["mode"])
            out[j.board] = BoardStatus(
                j.board, joints, p.CanStatus(r["can_status"]), r["board_status"], r["tx_errors"], r["rx_errors"]
            )
        return dict(sorted(out.items()))
