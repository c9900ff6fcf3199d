"""Emulated MC4-class motor-control card firmware (the rack that puts many cards on one bus: `drivers.can.rack`).

`MotorCard` is pure logic: no threads, no bus, no clock of its own. `handle(msg, now)`
answers one received frame, `tick(now)` runs one 1 ms control step at robot time `now`
(seconds); both return the frames the board sends. The card works in encoder ticks, as
the firmware does, and drives a `JointBackend` in degrees.

Behaviour (the parts of real firmware this project needs):
- boots idle; SET_CONTROL_MODE selects idle / position / velocity / force-idle (force-idle
  also clears a hardware fault);
- POSITION_MOVE (position mode only; ignored otherwise) plans a minimum-jerk trajectory
  from the current reference state (position, velocity, acceleration stay continuous when a
  move interrupts another) to the target clamped to the limits, lasting distance / speed:
  the commanded speed is the move's average speed (speed 0 = the joint's `ref_speed`). The card owns
  the limits: this is the one place a commanded target meets them (the host sends targets as asked);
- VELOCITY_MOVE in velocity mode, ramped at `acc` and stopped at the limits;
- SET_MIN/MAX_POSITION narrow the limits, never beyond the configured ones; the reference is
  clamped to the configured limits on every tick, so no frame can drive a joint past them;
- guards: every move is capped at the joint's `max_speed` (a POSITION_MOVE or VELOCITY_MOVE asking
  more gets it, counted in `guards`), and a joint whose measured angle leaves the configured limits by
  more than `overtravel` degrees faults in any mode, idle included (Fault.OVERTRAVEL, hw-fault mode: it
  stops);
- POSITION broadcast every 5 ms, STATUS on change (at most once per tick) and every 5 s,
  both as SET_BCAST_POLICY enables (default both);
- a malformed frame addressed to the board is counted (STATUS d7, saturating at 255, plus
  `errors` by kind) and otherwise ignored; well-formed commands the current mode does not
  accept are counted in `ignored`;
- a command padded with zeros to the longest command's length (protocol.COMMAND_LENGTH, the DBC's
  message length: what cantools encodes) acts as the short one and is counted in `padded`, as real
  ECUs take it; nonzero padding is malformed.
The backend's set point is written on every tick while an axis is driven (position or
velocity mode) and never while it is idle or faulted.
"""

from __future__ import annotations

import collections
import logging
import math
import struct
from collections.abc import Callable, Iterable

import can

from drivers.can import protocol as p
from drivers.can.backend import IdealJoint, JointBackend
from drivers.can.config import JointConfig

log = logging.getLogger(__name__)

CONTROL_PERIOD = 0.001
STATUS_PERIOD = 5.0
FIRMWARE = (1, 0, 0)  # major, minor, build reported by this emulation
_EPS = 1e-9
_INT32 = (-(2**31), 2**31 - 1)
_POSITION_BIT = p.policy_bit(p.Periodic.POSITION)
_STATUS_BIT = p.policy_bit(p.Periodic.STATUS)
_SETTABLE_MODES = frozenset({p.ControlMode.IDLE, p.ControlMode.POSITION, p.ControlMode.VELOCITY})
_STILL_MODES = frozenset({p.ControlMode.IDLE, p.ControlMode.HW_FAULT})
_EARLY = 1e-7  # s: a still card is due this much before its next broadcast (its own tick decides on time)
_POSITION, _VELOCITY = p.ControlMode.POSITION, p.ControlMode.VELOCITY  # looked up every ms
_HW_FAULT = p.ControlMode.HW_FAULT
# p.encode_position's payload without its per-frame checks (the ticks are saturated to int32 here).
_POSITION_PACK = struct.Struct("<" + "".join(c for _, c in p.PERIODIC[p.Periodic.POSITION].fields)).pack


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else hi if x > hi else x


def _sat(x: float, bounds: tuple[int, int]) -> int:
    return int(_clamp(round(x), *bounds))


# What changes while an axis runs (`Axis.get_state`): a simulator's snapshot brings it back exactly.
_AXIS_STATE = ("lo", "hi", "mode", "faults", "ref", "target", "speed", "moving", "t0", "duration")
_AXIS_STATE += ("coef", "vel", "vel_target", "acc", "last_now", "meas_speed", "sample")


class Axis:
    """One channel's firmware state, in encoder ticks: its minimum-jerk trajectory, limits and mode, driving
    one `JointBackend` (a `MotorCard` has one or two; `sim_bridge.direct` runs them without a card)."""

    def __init__(self, cfg: JointConfig, backend: JointBackend):
        self.cfg, self.backend, self.tpd = cfg, backend, cfg.ticks_per_deg
        a, b = cfg.min * self.tpd, cfg.max * self.tpd
        self.cfg_lo, self.cfg_hi = min(a, b), max(a, b)  # hard limits, never exceeded
        self.lo, self.hi = self.cfg_lo, self.cfg_hi  # soft limits, narrowed by the host
        self.ref_speed = abs(cfg.ref_speed * self.tpd)  # ticks/s
        self.max_speed = abs(cfg.max_speed * self.tpd)  # ticks/s, the firmware's speed cap
        margin = abs(cfg.overtravel * self.tpd)
        self.travel_lo, self.travel_hi = self.cfg_lo - margin, self.cfg_hi + margin  # measured beyond: fault
        self.mode = p.ControlMode.IDLE
        self.faults = 0
        self.ref = 0.0  # reference position, ticks
        self.target = 0.0
        self.speed = self.ref_speed  # of the current move
        self.moving = False
        self.t0 = 0.0
        self.duration = 0.0
        self.coef = (0.0,) * 6
        self.vel = 0.0  # velocity mode: reference velocity and its target, ticks/s
        self.vel_target = 0.0
        self.acc = 0.0  # ticks/s^2, 0 = step
        self.last_now: float | None = None
        self.meas_speed = 0.0  # ticks/s, from the 5 ms encoder samples
        self.sample: tuple[float, float] | None = None  # (time, ticks) of the last 5 ms sample

    def get_state(self) -> dict:
        """The axis's firmware state as plain values (not its configuration or backend)."""
        return {k: getattr(self, k) for k in _AXIS_STATE}

    def set_state(self, state: dict) -> None:
        for k in _AXIS_STATE:
            setattr(self, k, state[k])
        self.mode = p.ControlMode(self.mode)
        self.coef = tuple(self.coef)
        self.sample = tuple(self.sample) if self.sample is not None else None

    def encoder(self) -> int:
        return _sat(self.backend.read_position() * self.tpd, _INT32)

    def drive(self) -> None:
        self.backend.set_desired_position(self.ref / self.tpd)  # the reference is within the limits

    def limited(self, ticks: float) -> float:
        """`ticks` within the configured limits: the reference never leaves them (an interrupted
        minimum-jerk move can overshoot its target)."""
        return _clamp(ticks, self.cfg_lo, self.cfg_hi)

    def state(self, now: float) -> tuple[float, float, float]:
        """Reference position, velocity, acceleration at `now`."""
        if self.mode == p.ControlMode.VELOCITY:
            return self.ref, self.vel, 0.0
        if not self.moving:
            return self.ref, 0.0, 0.0
        s = _clamp(now - self.t0, 0.0, self.duration)
        c0, c1, c2, c3, c4, c5 = self.coef
        x = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
        v = c1 + s * (2 * c2 + s * (3 * c3 + s * (4 * c4 + s * 5 * c5)))
        a = 2 * c2 + s * (6 * c3 + s * (12 * c4 + s * 20 * c5))
        return x, v, a

    @property
    def ends_at(self) -> float:
        """The time from which a control step ends the current move (at its target, `moving` False)."""
        return self.t0 + self.duration - _EPS

    def move(self, now: float, target: float, speed: float) -> None:
        """POSITION_MOVE to `target` (ticks) at `speed` (ticks/s): a target beyond the limits the host set
        ends at the limit."""
        self.plan(now, _clamp(target, self.lo, self.hi), speed)

    def plan(self, now: float, target: float, speed: float) -> None:
        """Minimum-jerk move from the reference state at `now` to rest at `target`."""
        x0, v0, a0 = self.state(now)
        d = target - x0
        T = max(abs(d) / speed, CONTROL_PERIOD)
        self.coef = (
            x0,
            v0,
            a0 / 2,
            (20 * d - 12 * v0 * T - 3 * a0 * T * T) / (2 * T**3),
            (-30 * d + 16 * v0 * T + 3 * a0 * T * T) / (2 * T**4),
            (12 * d - 6 * v0 * T - a0 * T * T) / (2 * T**5),
        )
        self.ref, self.target, self.speed = x0, target, speed
        self.t0, self.duration, self.moving = now, T, True

    def hold(self, now: float) -> None:
        """Stop where the reference is now (STOP_TRAJECTORY)."""
        self.ref = self.limited(self.state(now)[0])
        self.moving = False
        self.vel = self.vel_target = 0.0

    def enter(self, mode: p.ControlMode, now: float) -> None:
        if mode in (p.ControlMode.POSITION, p.ControlMode.VELOCITY):
            if self.mode == p.ControlMode.IDLE:
                # Take over from wherever the joint is: no jump of the set point.
                self.ref = self.limited(self.encoder())
            else:
                self.ref = self.limited(self.state(now)[0])
        self.moving = False
        self.vel = self.vel_target = 0.0
        self.mode = mode
        self.last_now = now

    def step(self, now: float) -> None:
        mode = self.mode
        if mode == _POSITION:
            if self.moving:
                s = now - self.t0
                if s >= self.duration - _EPS:
                    self.ref, self.moving = self.target, False
                else:
                    # state(now)[0] and limited(), inlined: this runs every ms of a move.
                    s = s if s > 0.0 else 0.0
                    c0, c1, c2, c3, c4, c5 = self.coef
                    x = c0 + s * (c1 + s * (c2 + s * (c3 + s * (c4 + s * c5))))
                    lo, hi = self.cfg_lo, self.cfg_hi
                    self.ref = lo if x < lo else hi if x > hi else x
            self.backend.set_desired_position(self.ref / self.tpd)
        elif mode == _VELOCITY:
            dt = _clamp(now - (self.last_now if self.last_now is not None else now), 0.0, 10 * CONTROL_PERIOD)
            if self.acc > 0:
                dv = _clamp(self.vel_target - self.vel, -self.acc * dt, self.acc * dt)
                self.vel += dv
            else:
                self.vel = self.vel_target
            ref = self.ref + self.vel * dt
            if ref < self.lo or ref > self.hi:  # the soft limits lie within the configured ones
                ref = _clamp(ref, self.lo, self.hi)
                self.vel = 0.0
            self.ref = ref
            self.drive()
        self.last_now = now

    def done(self) -> bool:
        if self.mode == p.ControlMode.VELOCITY:
            return self.vel == 0.0 and self.vel_target == 0.0
        return not self.moving

    def set_limit(self, which: p.Cmd, ticks: int, now: float) -> bool:
        """Narrow (or restore within the configured range) one limit; False if it would cross the other."""
        t = self.limited(float(ticks))
        lo, hi = (t, self.hi) if which == p.Cmd.SET_MIN_POSITION else (self.lo, t)
        if lo > hi:
            return False
        self.lo, self.hi = lo, hi
        if self.mode == p.ControlMode.POSITION:
            goal = self.target if self.moving else self.ref
            if not lo <= goal <= hi:
                self.move(now, goal, self.speed)
        return True


class MotorCard:
    """One emulated board (address 1..14) with its joints (one or two channels). A rack may skip the control
    steps that change nothing (`next_step_due`, `status_pending`)."""

    def __init__(
        self,
        address: int,
        joints: list[JointConfig],
        backends: dict[int, JointBackend],
        board_type: int = p.BoardType.MC4,
        firmware: tuple[int, int, int] = FIRMWARE,
    ):
        if address not in p.BOARD_ADDRESSES:
            raise ValueError(f"board address {address} not in 1..14")
        self.address = address
        self.axes: dict[int, Axis] = {}
        for j in joints:
            if j.board != address:
                raise ValueError(f"joint {j.name} is on board {j.board}, not {address}")
            if j.channel in self.axes:
                raise ValueError(f"board {address} channel {j.channel} given twice")
            if j.channel not in backends:
                raise ValueError(f"no backend for joint {j.name} (board {address} channel {j.channel})")
            self.axes[j.channel] = Axis(j, backends[j.channel])
        if not self.axes:
            raise ValueError(f"board {address} has no joints")
        self.info = p.BoardInfo(address, int(board_type), *firmware)
        self.policy = p.DEFAULT_BCAST_POLICY
        self.can_status = 0
        self.tx_errors = 0
        self.rx_errors = 0
        self.padded = 0  # well-formed commands that came padded with zeros (protocol.COMMAND_LENGTH)
        self.errors: collections.Counter[str] = collections.Counter()  # malformed frames by kind
        self.guards: collections.Counter[str] = collections.Counter()  # speed_capped, overtravel
        self.ignored: collections.Counter[str] = collections.Counter()  # valid commands not accepted now
        # A STATUS broadcast goes out at the next control step (a change to announce). The first announces boot.
        self.status_pending = True
        self._next_position: float | None = None
        self._position_id = p.make_id(p.MsgClass.PERIODIC_MC, address, p.Periodic.POSITION)
        self._next_status = 0.0
        self._handlers: dict[p.Cmd, Callable[[Axis, p.Polling, float], dict[str, int] | None]] = {
            p.Cmd.GET_CONTROL_MODE: lambda ax, r, now: {"mode": ax.mode},
            p.Cmd.MOTION_DONE: lambda ax, r, now: {"done": int(ax.done())},
            p.Cmd.SET_CONTROL_MODE: self._set_mode,
            p.Cmd.GET_ENCODER_POSITION: lambda ax, r, now: {
                "ticks": ax.encoder(),
                "speed": p.velocity_field(ax.meas_speed),
            },
            p.Cmd.POSITION_MOVE: self._position_move,
            p.Cmd.VELOCITY_MOVE: self._velocity_move,
            p.Cmd.STOP_TRAJECTORY: self._stop,
            p.Cmd.GET_ERROR_STATUS: lambda ax, r, now: {
                "faults": ax.faults,
                "mode": ax.mode,
                "can_status": self.can_status,
                "board_status": 0,
                "tx_errors": self.tx_errors,
                "rx_errors": self.rx_errors,
            },
            p.Cmd.SET_MIN_POSITION: self._set_limit,
            p.Cmd.SET_MAX_POSITION: self._set_limit,
            p.Cmd.SET_BCAST_POLICY: self._set_policy,
            p.Cmd.GET_FIRMWARE_VERSION: lambda ax, r, now: {
                "board_type": self.info.board_type,
                "fw_major": self.info.fw_major,
                "fw_minor": self.info.fw_minor,
                "build": self.info.build,
                "proto_major": p.PROTOCOL_VERSION[0],
                "proto_minor": p.PROTOCOL_VERSION[1],
            },
        }

    # ------------------------------------------------------------ frames in

    def handle(self, msg: can.Message, now: float) -> list[can.Message]:
        """Process one received frame; returns the replies (frames for other boards are ignored)."""
        dst = p.destination(msg)
        if dst is None or (dst != self.address and dst != p.BROADCAST):
            return []
        try:
            cls = p.parse_id(msg.arbitration_id)[0]
            if cls == p.MsgClass.BOOTLOADER:
                return [p.encode_discovery_reply(self.info, dst=p.decode_discovery(msg))]
            if cls != p.MsgClass.POLLING_MC:
                raise p.ProtocolError("bad_class", f"class {cls} is not for a motor-control board")
            req = p.decode_request(msg)
            ax = self.axes.get(req.joint)
            if ax is None:
                raise p.ProtocolError("bad_joint", f"board {self.address} has no channel {req.joint}")
            values = self._handlers[req.cmd](ax, req, now)
        except p.ProtocolError as e:
            self._malformed(e.kind)
            return []
        self.padded += req.padded
        if values is None:
            return []
        return [p.encode_reply(self.address, req.cmd, req.joint, dst=req.src, **values)]

    def _malformed(self, kind: str) -> None:
        self.errors[kind] += 1
        if self.rx_errors < 255:
            self.rx_errors += 1
            self.status_pending = True

    def _set_mode(self, ax: Axis, req: p.Polling, now: float) -> None:
        raw = req.values["mode"]
        try:
            mode = p.ControlMode(raw)
        except ValueError:
            raise p.ProtocolError("bad_value", f"control mode {raw:#x}") from None
        if mode == p.ControlMode.FORCE_IDLE:
            ax.faults = 0
            mode = p.ControlMode.IDLE
        elif mode not in _SETTABLE_MODES:
            raise p.ProtocolError("unsupported_mode", f"control mode {mode.name} is not emulated")
        elif ax.mode == p.ControlMode.HW_FAULT:
            self.ignored["mode_while_faulted"] += 1
            return None
        if mode != ax.mode:  # re-selecting the current mode changes nothing (a move goes on)
            self.status_pending = True
            ax.enter(mode, now)
        return None

    def _position_move(self, ax: Axis, req: p.Polling, now: float) -> None:
        speed = req.values["speed"]
        if speed < 0:
            raise p.ProtocolError("bad_value", f"negative speed {speed}")
        if ax.mode != p.ControlMode.POSITION:
            self.ignored["position_move_not_in_position_mode"] += 1
            return None
        speed = p.speed_ticks(speed) if speed else ax.ref_speed
        if speed > ax.max_speed:
            self.guards["speed_capped"] += 1
            speed = ax.max_speed
        ax.move(now, float(req.values["target"]), speed)
        return None

    def _velocity_move(self, ax: Axis, req: p.Polling, now: float) -> None:
        if req.values["acc"] < 0:
            raise p.ProtocolError("bad_value", f"negative acceleration {req.values['acc']}")
        if ax.mode != p.ControlMode.VELOCITY:
            self.ignored["velocity_move_not_in_velocity_mode"] += 1
            return None
        vel = p.speed_ticks(req.values["vel"])
        if abs(vel) > ax.max_speed:
            self.guards["speed_capped"] += 1
            vel = math.copysign(ax.max_speed, vel)
        ax.vel_target = vel
        ax.acc = p.speed_ticks(req.values["acc"])
        return None

    def _stop(self, ax: Axis, req: p.Polling, now: float) -> None:
        if ax.mode in (p.ControlMode.POSITION, p.ControlMode.VELOCITY):
            ax.hold(now)
        return None

    def _set_limit(self, ax: Axis, req: p.Polling, now: float) -> None:
        if not ax.set_limit(req.cmd, req.values["ticks"], now):
            raise p.ProtocolError("bad_value", f"{req.cmd.name} {req.values['ticks']} crosses the other limit")
        return None

    def _set_policy(self, ax: Axis, req: p.Polling, now: float) -> None:
        self.policy = req.values["mask"]
        self.status_pending = True  # announce the state at once if STATUS was just enabled
        return None

    # ------------------------------------------------------------ control loop

    def tick(self, now: float) -> list[can.Message]:
        """One 1 ms control step at robot time `now`; returns the broadcasts due."""
        for ax in self.axes.values():
            ax.step(now)
        out = []
        if self._next_position is None:
            self._next_position = now
        if now >= self._next_position - _EPS:
            ticks = [0, 0]
            for ch, ax in self.axes.items():
                exact = ax.backend.read_position() * ax.tpd  # unrounded: a speed from whole ticks is too coarse
                t = round(exact)  # _sat(exact, _INT32), inlined: 200 broadcasts per robot second
                ticks[ch] = _INT32[0] if t < _INT32[0] else _INT32[1] if t > _INT32[1] else t
                # Every mode, idle included: a joint let go mid-move coasts (the guard a real card has).
                if not ax.travel_lo <= exact <= ax.travel_hi and ax.mode != _HW_FAULT:
                    self._overtravel(ch, ax, exact)
                sample = ax.sample
                if sample is not None and now > sample[0]:
                    ax.meas_speed = (exact - sample[1]) / (now - sample[0])
                ax.sample = (now, exact)
            if self.policy & _POSITION_BIT:
                # p.encode_position(self.address, *ticks), built directly: 200 frames per robot second.
                out.append(
                    can.Message(arbitration_id=self._position_id, data=_POSITION_PACK(*ticks), is_extended_id=False)
                )
            self._next_position += p.POSITION_PERIOD
            if self._next_position <= now:  # fell behind (a paused clock): restart the grid
                self._next_position = now + p.POSITION_PERIOD
        if self.policy & _STATUS_BIT and (self.status_pending or now >= self._next_status):
            out.append(p.encode_status(self.address, self.status()))
            self.status_pending = False
            self._next_status = now + STATUS_PERIOD
            if self.can_status:
                self.can_status = 0  # latched bits clear once reported
                self.status_pending = True
        return out

    def next_step_due(self, now: float) -> float:
        """When this card, just stepped at `now`, next needs a control step: `now` unless every axis is idle,
        faulted or holding a position and no STATUS is pending; then just before its next POSITION or
        periodic STATUS broadcast (the steps before it would only rewrite the set points it wrote last). After
        a frame it handles, or once `status_pending`, a step is due at once whatever this said."""
        if self.status_pending:
            return now
        for ax in self.axes.values():
            if not (ax.mode in _STILL_MODES or (ax.mode == _POSITION and not ax.moving)):
                return now
        due = self._next_position if self._next_position is not None else now
        if self.policy & _STATUS_BIT:
            due = min(due, self._next_status)
        return due - _EARLY

    def _overtravel(self, ch: int, ax: Axis, exact: float) -> None:
        self.guards["overtravel"] += 1
        log.error(
            "board %d channel %d: over-travel, measured %.2f deg outside %.2f..%.2f (+-%.2f): stopped",
            self.address,
            ch,
            exact / ax.tpd,
            ax.cfg.min,
            ax.cfg.max,
            ax.cfg.overtravel,
        )
        self._fault(ax, p.Fault.OVERTRAVEL)

    def status(self) -> p.Status:
        """What the next STATUS broadcast says."""
        a0, a1 = self.axes.get(0), self.axes.get(1)
        missing = p.ControlMode.NOT_CONFIGURED
        return p.Status(
            faults0=a0.faults if a0 else 0,
            mode0=a0.mode if a0 else missing,
            faults1=a1.faults if a1 else 0,
            mode1=a1.mode if a1 else missing,
            can_status=self.can_status,
            board_status=0,
            tx_errors=self.tx_errors,
            rx_errors=self.rx_errors,
        )

    # ------------------------------------------------------------ hooks for the rack and for tests

    def get_state(self) -> dict:
        """The board's firmware state as plain values (msgpack-able): a simulator's snapshot."""
        return {
            "address": self.address,
            "axes": {ch: ax.get_state() for ch, ax in self.axes.items()},
            "policy": self.policy,
            "can_status": self.can_status,
            "tx_errors": self.tx_errors,
            "rx_errors": self.rx_errors,
            "padded": self.padded,
            "errors": dict(self.errors),
            "guards": dict(self.guards),
            "ignored": dict(self.ignored),
            "status_dirty": self.status_pending,
            "next_position": self._next_position,
            "next_status": self._next_status,
        }

    def set_state(self, state: dict) -> None:
        """Bring back a `get_state` of this board (same address and channels; ValueError otherwise)."""
        axes = {int(ch): a for ch, a in state["axes"].items()}
        if state["address"] != self.address or axes.keys() != self.axes.keys():
            raise ValueError(f"a state of board {state['address']} channels {sorted(axes)} for board {self.address}")
        for ch, ax in self.axes.items():
            ax.set_state(axes[ch])
        self.policy, self.can_status = state["policy"], state["can_status"]
        self.tx_errors, self.rx_errors = state["tx_errors"], state["rx_errors"]
        self.padded = state.get("padded", 0)  # a snapshot from before padded commands were counted has none
        self.errors = collections.Counter(state["errors"])
        self.guards = collections.Counter(state["guards"])
        self.ignored = collections.Counter(state["ignored"])
        self.status_pending = state["status_dirty"]
        self._next_position, self._next_status = state["next_position"], state["next_status"]

    def note_tx_error(self) -> None:
        """A frame this board emitted could not be sent (the rack calls this)."""
        self.tx_errors = min(255, self.tx_errors + 1)
        self.can_status |= p.CanStatus.TX_OVERFLOW
        self.status_pending = True

    def inject_fault(self, channel: int, bits: int) -> None:
        """Raise hardware fault `bits` (protocol.Fault) on one axis: it stops and enters hw-fault mode."""
        if channel not in self.axes:
            raise ValueError(f"board {self.address} has no channel {channel}")
        bits = int(bits)
        if not 0 < bits <= 0x7F:
            raise ValueError(f"fault bits {bits:#x} (protocol.Fault)")
        self._fault(self.axes[channel], bits)

    def _fault(self, ax: Axis, bits: int) -> None:
        ax.faults |= bits
        ax.moving = False
        ax.vel = ax.vel_target = 0.0
        ax.mode = p.ControlMode.HW_FAULT
        self.status_pending = True

    def position(self, channel: int) -> float:
        """The joint's measured angle, degrees (for tests and tools)."""
        ax = self.axes[channel]
        return ax.backend.read_position()

    def limits(self, channel: int) -> tuple[float, float]:
        """The current (possibly narrowed) limits in ticks."""
        ax = self.axes[channel]
        return ax.lo, ax.hi


def cards_for(
    joints: Iterable[JointConfig], backend: Callable[[JointConfig], JointBackend] | None = None
) -> list[MotorCard]:
    """One card per board address for `joints`; `backend(joint)` makes each joint's physics
    (default: an IdealJoint at the joint's home)."""
    make = backend or (lambda j: IdealJoint(j.home))
    boards: dict[int, list[JointConfig]] = collections.defaultdict(list)
    for j in joints:
        boards[j.board].append(j)
    return [MotorCard(a, js, {j.channel: make(j) for j in js}) for a, js in sorted(boards.items())]
