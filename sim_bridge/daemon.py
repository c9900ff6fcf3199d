"""The simulator daemon: a MuJoCo robot behind emulated control cards on CAN and cameras on Zenoh.

`SimBridge(robot_cfg)` is the robot driver a robot config names (`driver:
sim_bridge.daemon:SimBridge`); `confsm sim` loads it by name, and

    python -m sim_bridge.daemon configs/robots/james.yaml [--set key=value ...]

runs it on its own. One world thread does everything in robot time, 1 ms per iteration:
the card rack drains the bus, ticks every card (which reads and drives its `MujocoJoint`s)
and sends the broadcasts stamped with robot time; physics advances 1 ms; cameras due are
rendered and published. Robot time is absolute: `sim.epoch` (default: the wall time at start)
plus the simulated time.

`sim.sync` chooses how the world keeps time with its learners:
- `free`: the loop is paced to `sim.realtime_factor` robot seconds per wall second, or runs
  unpaced ("max"); the clock is published every `sim.clock_period_ms`; a camera is rendered
  when due while someone subscribes.
- `lockstep` (`drivers.lockstep`): the world holds still until every client waits, then advances
  to the earliest deadline or until it renders a frame a client waits for, and ticks the clock
  there; queries are answered at once, at the current robot time. A camera is rendered when due
  while a client waits for it. The frames the cards emit during an advance (stamped when emitted)
  go onto the bus as one burst just before the tick: nobody can act on them earlier, and a host
  taking them in while physics runs would trade the GIL with every `mj_step` (which releases it).
  With no client the world holds still.
- `auto` (`confsm sim`'s default): paced as `free` while no lockstep client is attached, so loggers,
  viewers and recorders see a live robot (but for a world holding a state armed for its next client);
  lockstep while one is. Its paced ticks say so, and a
  lockstep client waits for the first lockstep tick. The first client of a world nobody has
  commanded starts it as it was built (epoch moved to the present), so a learner against
  `confsm sim` takes the embedded run's samples.

The world's state (`drivers.sim_state`, `<robot>/sim/state`): a lockstep or auto world answers a
query with its state at the current stop, and arms a state sent to it as the start of its next
lockstep client (a resumed run is then the run it continues).
"""

from __future__ import annotations

import argparse
import collections
import logging
import math
import os
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import can
import msgpack
import zenoh

from drivers.camera import CameraPublisher
from drivers.can.bus import make_bus
from drivers.can.card import cards_for
from drivers.can.rack import CardRack
from drivers.clock import ClockPublisher
from drivers.config import ConfigError
from drivers.liveliness import LivelinessWatcher, declare_alive
from drivers.lockstep import LockstepServer
from drivers.robot import RobotConfig, close_outlets, load_robot, start_outlets, unsecured_line
from drivers.sim_state import STATE_VERSION, state_key
from drivers.teardown import release, stop_on_signals
from drivers.zenoh_session import open_session

log = logging.getLogger("sim_bridge")

DAEMON = "sim"  # liveliness token <robot>/alive/sim
# How the daemon's process renders (`main`; `confsm sim` chooses the same). MuJoCo picks its OpenGL backend at
# import: EGL renders headless (Mesa llvmpipe on CPU-only machines). llvmpipe rasterises in the calling thread:
# an eye frame (320x240) is too small to gain from its worker threads, which cost more in hand-offs (iCub eye
# frame on 2 cores: 1.5 ms in the thread, 2.2 ms with workers).
RENDERING = {"MUJOCO_GL": "egl", "LP_NUM_THREADS": "0"}
MAX_LAG = 0.5  # wall s behind schedule before a paced loop stops trying to catch up
HOLD_WAIT = 0.05  # wall s a holding lockstep world waits between looks at the bus (strangers' queries)
RETICK = 0.1  # wall s a client may stay behind the latest tick before the world publishes it again
STATE_WAIT = 10.0  # wall s a state query waits for the world loop to take it


@dataclass
class LoopStats:
    """What the world loop did so far (for tools and logs)."""

    robot_time: float = 0.0  # s
    wall_time: float = 0.0  # s the loop has been running
    frames: dict[str, int] = field(default_factory=dict)  # published, per camera
    skipped: dict[str, int] = field(default_factory=dict)  # due but not rendered: nobody subscribed
    resyncs: int = 0  # times a paced loop gave up catching up
    ticks: int = 0  # lockstep: stops the world made

    @property
    def realtime_factor(self) -> float:
        return self.robot_time / self.wall_time if self.wall_time > 0 else 0.0


@dataclass
class _StateRequest:
    """A `<robot>/sim/state` query handed to the world thread: fetch (no payload) or arm `payload`."""

    payload: bytes | None
    result: bytes = b""
    error: str | None = None
    done: threading.Event = field(default_factory=threading.Event)


class SimBridge:
    """A simulated robot on the configured bus and Zenoh network. Start it, then stop it (or use `with`).

    A `session` passed in is used and left open; otherwise one is opened from `robot_cfg.zenoh`
    and closed by `stop()`.
    """

    def __init__(self, robot_cfg: RobotConfig, session: zenoh.Session | None = None):
        from sim_bridge.world import World  # MuJoCo: imported once a bridge is made, after `main` chose the renderer

        self.cfg = robot_cfg
        self.world = World(robot_cfg)
        self.sim = self.world.sim
        self.epoch = self.sim.epoch if self.sim.epoch is not None else round(time.time(), 3)
        joints = [j for part in robot_cfg.can.parts.values() for j in part.joints]
        self.cards = cards_for(joints, lambda j: self.world.joints[j.name])
        self._own_session = session is None
        self.session = session
        self.bus = None
        self.cameras: dict[str, CameraPublisher] = {}
        self.clock: ClockPublisher | None = None
        self.sync: LockstepServer | None = None
        self._token = None
        self._state_queryable = None
        self.outlets: list = []  # ROS 2 and Foxglove, by config (drivers.robot.start_outlets)
        try:
            self.bus = make_bus(robot_cfg.can.bus)
            # A MuJoCo actuator's set point is a plain write: cards holding still skip the steps between
            # their broadcasts (the same frames and set points as stepping them every ms).
            self.rack = CardRack(self.bus, self.cards, epoch=self.epoch, skip_still=True)
            if self.session is None:
                self.session = open_session(robot_cfg.zenoh)
            for name, cam in robot_cfg.cameras.items():
                self.cameras[name] = CameraPublisher(self.session, robot_cfg.name, name, cam)
            self.clock = ClockPublisher(self.session, robot_cfg.name)
            if self.sim.sync != "free":
                self.sync = LockstepServer(self.session, robot_cfg.name)
                self._state_queryable = self.session.declare_queryable(state_key(robot_cfg.name), self._on_state)
        except BaseException:
            self._release()
            raise
        self.stats = LoopStats(frames=dict.fromkeys(self.cameras, 0), skipped=dict.fromkeys(self.cameras, 0))
        self.error: BaseException | None = None  # what ended the world loop, if it failed
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._period_ms = {name: 1000.0 / cam.rate_hz for name, cam in robot_cfg.cameras.items()}
        self._due_ms = dict.fromkeys(self.cameras, 0.0)  # first frame right away
        self._next_due = min(self._due_ms.values(), default=math.inf)
        self._seq = 0  # lockstep stops made
        self._burst = (0, 0)  # CAN and camera frames sent during the advance to the latest stop
        self._ticked = (0, 0)  # the cards' frames sent and the bus's frames lost when the latest stop was published
        self._last_tick: tuple = ()  # what that stop's `ClockPublisher.publish` was given
        self._requests: collections.deque[_StateRequest] = collections.deque()
        # The state the next lockstep client starts from, and whether its epoch moves to the present: an auto
        # world starts its first client as it was built unless someone commanded it before (frames came in).
        self._start: tuple[dict, bool] | None = (self._state(), True) if self.sim.sync == "auto" else None

    # ------------------------------------------------------------ life cycle

    def start(self) -> SimBridge:
        if self._thread is not None:
            raise RuntimeError("sim bridge already started")
        self._token = declare_alive(self.session, self.cfg.name, DAEMON)
        try:
            self.outlets = start_outlets(self.cfg, self.session)
        except BaseException:
            release(self, ("_token", "undeclare"))
            raise
        self._thread = threading.Thread(target=self._run, name=f"SimBridge-{self.cfg.name}", daemon=True)
        self._thread.start()
        if (unsecured := unsecured_line(self.cfg, own_session=self._own_session)) is not None:
            log.warning("%s", unsecured)
        return self

    def wait(self, timeout: float | None = None) -> bool:
        """Block until the world loop ends (stop() or a failure); True if it has ended."""
        if self._thread is None:
            return True
        self._thread.join(timeout)
        return not self._thread.is_alive()

    def stop(self, timeout: float = 10.0) -> None:
        """End the loop, then undeclare, shut the bus down and close an own session. Idempotent."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
            if self._thread.is_alive():
                log.error("%s: world loop did not stop within %s s", self.cfg.name, timeout)
            self._thread = None
        self._release()

    def _release(self) -> None:
        close_outlets(self.outlets)
        release(self, ("_state_queryable", "undeclare"), ("sync", "close"), ("_token", "undeclare"))
        for pub in self.cameras.values():
            pub.close()
        self.cameras = {}
        release(self, ("clock", "close"), ("bus", "shutdown"))
        if self._own_session and self.session is not None:
            self.session.close()
        self.session = None

    def __enter__(self) -> SimBridge:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------ the world loop

    def _run(self) -> None:
        try:
            self._loop()
        except Exception as e:
            self.error = e
            log.debug("%s: world loop failed", self.cfg.name, exc_info=True)
            release(self, ("_token", "undeclare"))  # the robot is gone: learners hear it from its liveliness
        finally:
            self.world.close()  # the renderers' OpenGL contexts belong to this thread

    def _loop(self) -> None:
        if self.sync is not None:
            self._loop_lockstep()
        else:
            self._loop_free()
        self.stats.robot_time = self.world.time

    def _due(self) -> list[tuple[str, CameraPublisher]]:
        """The cameras whose next frame is due at the world's current ms (their schedule moves on)."""
        if self.world.ms < self._next_due - 1e-6:  # the common case, every ms: no camera due
            return []
        out = []
        for name, pub in self.cameras.items():
            if self.world.ms >= self._due_ms[name] - 1e-6:
                self._due_ms[name] += self._period_ms[name]
                out.append((name, pub))
        self._next_due = min(self._due_ms.values(), default=math.inf)
        return out

    def _images(self) -> int:
        """Frames put on the wire: the clock's count that a lockstep learner waits to receive (a frame the
        publisher dropped, `CameraConfig.drop`, never arrives)."""
        return sum(self.stats.frames.values()) - sum(pub.dropped for pub in self.cameras.values())

    def _publish_frame(self, name: str, pub: CameraPublisher, awaited: bool = False) -> None:
        """Render in place (no copy) and publish; `awaited`: a lockstep client waits for it (never dropped)."""
        pub.publish(self.world.render(name, out=pub.buffer), self.epoch + self.world.time, awaited)
        self.stats.frames[name] += 1

    # ------------------------------------------------------------ the world's state

    def _state(self) -> dict:
        """Everything the next steps depend on, as plain values (`drivers.sim_state`); not the counters of
        frames sent and received, which clients count on and which only grow."""
        return {
            "version": STATE_VERSION,
            "robot": self.cfg.name,
            "model": self.sim.model,
            "epoch": self.epoch,
            "world": self.world.get_state(),
            "rack": self.rack.get_state(),
            "cameras": {n: {"due_ms": self._due_ms[n], **pub.get_state()} for n, pub in self.cameras.items()},
        }

    def _check_state(self, state: dict) -> None:
        """ValueError unless `state` is one of this world's (the same robot, model, boards and cameras)."""
        if not isinstance(state, dict) or state.get("version") != STATE_VERSION:
            raise ValueError(f"expected a version {STATE_VERSION} state")
        if (state["robot"], state["model"]) != (self.cfg.name, self.sim.model):
            raise ValueError(f"a state of robot {state['robot']} ({state['model']}), this is {self.cfg.name}")
        if sorted(state["cameras"]) != sorted(self.cameras):
            raise ValueError(f"a state of cameras {sorted(state['cameras'])}, this robot has {sorted(self.cameras)}")
        self.world.check_state(state["world"])
        self.rack.check_state(state["rack"])

    def _apply_state(self, state: dict, rebase: bool) -> None:
        """Bring the world back to `state`; with `rebase`, its robot time starts at the present (time never
        runs backwards for whoever watches), else at the state's own."""
        epoch = round(self.epoch + self.world.time, 3) if rebase else state["epoch"]
        self.world.set_state(state["world"])
        self.rack.set_state(state["rack"])
        self.epoch = self.rack.epoch = epoch
        for name, pub in self.cameras.items():
            self._due_ms[name] = state["cameras"][name]["due_ms"]
            pub.set_state(state["cameras"][name])
        self._next_due = min(self._due_ms.values(), default=math.inf)

    def _on_state(self, query: zenoh.Query) -> None:
        """`<robot>/sim/state` (Zenoh's thread): the world thread answers between its steps."""
        req = _StateRequest(query.payload.to_bytes() if query.payload is not None else None)
        self._requests.append(req)
        if not req.done.wait(STATE_WAIT):
            query.reply_err(f"the world loop of {self.cfg.name} did not take the query within {STATE_WAIT:g} s")
        elif req.error is not None:
            query.reply_err(req.error)
        else:
            query.reply(state_key(self.cfg.name), req.result)

    def _serve_states(self) -> None:
        """Answer the state queries that came in (world thread, at a stop)."""
        while self._requests:
            req = self._requests.popleft()
            try:
                if req.payload is None:
                    req.result = msgpack.packb(self._state())
                elif self.sync.clients():
                    req.error = f"{self.cfg.name}: a lockstep client is attached (one commander at a time)"
                else:
                    state = msgpack.unpackb(req.payload, strict_map_key=False)
                    self._check_state(state)
                    self._start = (state, False)
                    req.result = b"armed"
                    log.info(
                        "%s: a state at robot time %.3f armed for the next learner",
                        self.cfg.name,
                        state["epoch"] + state["world"]["ms"] / 1000,
                    )
            except (ValueError, KeyError, TypeError, msgpack.UnpackException) as e:
                req.error = f"{self.cfg.name}: not a state of this world ({e})"
            finally:
                req.done.set()

    def _armed(self) -> bool:
        """Whether a state sent to the world waits for its learner: the world holds still until it attaches
        (running on, it would send frames stamped after the state's time to a learner about to start)."""
        return self._start is not None and not self._start[1]

    def _attach(self) -> None:
        """The first lockstep client arrived: start it from the armed state, if any, and tick."""
        start, self._start = self._start, None
        if start is not None:
            state, rebase = start
            if rebase and self.rack.frames_received:
                log.info("%s: commanded before a learner attached: it goes on from where it is", self.cfg.name)
            else:
                self._apply_state(state, rebase)
        self.sync.rebase(self.rack.frames_received)  # frames before now are nobody's to wait for
        self._seq += 1
        self._burst = (0, 0)
        self._tick()

    def _tick(self, paced: bool = False, lost: bool = False) -> None:
        """Publish the stop (`drivers.clock.Tick`) with what the advance to it sent (`_burst`)."""
        burst, images = self._burst
        t, frames = self.epoch + self.world.time, self.rack.frames_sent
        self._ticked = (frames, self.rack.frames_lost)
        self._last_tick = (t, self._seq, frames, self._images(), True, paced, burst, images, lost)
        self.clock.publish(*self._last_tick)

    def _quiet_ms(self, target: int | float) -> int:
        """How many ms physics may advance in one call from now: up to the next ms at which a card needs a
        control step, a camera is due, or `target` (at least 1). Only a lockstep advance does this: its
        clients wait, so no frame comes in between (a stranger's is answered at the next stop)."""
        step = self.rack.next_step()
        if step <= self.world.time:  # a card steps now (-inf: every tick), the common case while one moves
            return 1
        ms = self.world.ms
        nxt = target
        if step != math.inf:
            nxt = min(nxt, math.ceil(step * 1000.0 - 1e-4))
        if self._next_due != math.inf:
            nxt = min(nxt, math.ceil(self._next_due - 1e-6))
        return max(1, int(nxt) - ms) if nxt != math.inf else 1

    def _loop_free(self) -> None:
        wall0 = time.monotonic()
        self._run_paced(lambda: False, wall0)
        self.stats.wall_time = time.monotonic() - wall0

    def _run_paced(self, attached: Callable[[], bool], wall0: float) -> None:
        """Step at `realtime_factor` (free, or an auto world with no lockstep client) until stopped or, looked
        at with every clock tick, `attached()`. An auto world's ticks say they are paced (lockstep clients
        wait for a lockstep one)."""
        world, rack, stats = self.world, self.rack, self.stats
        rtf = None if self.sim.realtime_factor == "max" else float(self.sim.realtime_factor)
        on_demand = self.sim.render_on_demand
        clock_every = self.sim.clock_period_ms
        auto = self.sync is not None
        base_wall, base_ms = time.monotonic(), world.ms
        while not self._stop.is_set():
            if self._requests:
                self._serve_states()
            rack.tick(world.time)
            world.step_ms()
            ms = world.ms
            for name, pub in self._due():
                if on_demand and not pub.subscribed:
                    stats.skipped[name] += 1
                else:
                    self._publish_frame(name, pub)
            if ms % clock_every == 0:
                if auto:
                    self._tick(paced=True)
                else:
                    self.clock.publish(self.epoch + world.time, frames=rack.frames_sent, images=self._images())
                stats.robot_time = world.time
                stats.wall_time = time.monotonic() - wall0
                if attached():
                    return
            if rtf is not None:
                ahead = base_wall + (ms - base_ms) * 1e-3 / rtf - time.monotonic()
                if ahead > 1e-3:
                    self._stop.wait(ahead)
                elif ahead < -MAX_LAG:  # e.g. the process was suspended: do not sprint to catch up
                    base_wall, base_ms = time.monotonic(), ms
                    stats.resyncs += 1

    def _loop_lockstep(self) -> None:
        world, rack, stats, sync = self.world, self.rack, self.stats, self.sync
        wall0 = time.monotonic()
        auto = self.sim.sync == "auto"
        attached = False
        ticked = time.monotonic()
        if not auto:
            self._tick()
        while not self._stop.is_set():
            if self._requests:
                self._serve_states()
            if bool(sync.clients()) != attached:
                attached = not attached
                if attached:
                    self._attach()
                    ticked = time.monotonic()
            if auto and not attached and not self._armed():
                self._run_paced(lambda: sync.clients() or self._armed(), wall0)
                continue
            rack.service(world.time)  # queries are answered at the current robot time
            plan = sync.plan(self._seq, rack.frames_received)
            if plan is None:
                if rack.frames_received < sync.frames_sent():
                    rack.service(world.time, timeout=HOLD_WAIT)  # a client's frames are on their way
                    continue
                if rack.frames_lost != self._ticked[1] and sync.holding(self._seq):
                    # Every frame is answered and the bus lost one: the holders give up (`Tick.lost`).
                    self._seq += 1
                    self._burst = (rack.frames_sent - self._ticked[0], 0)
                    self._tick(lost=True)
                    ticked = time.monotonic()
                    continue
                if sync.stale(self._seq) and time.monotonic() - ticked > RETICK:
                    self.clock.publish(*self._last_tick)  # the same stop again, for a client that missed it
                    ticked = time.monotonic()
                sync.wait(HOLD_WAIT)
                continue
            target = plan.target_ms(self.epoch)
            awaited = plan.cameras & self.cameras.keys()
            if target == math.inf and not awaited:
                sync.wait(HOLD_WAIT)  # waits for a camera this robot does not have: only a timeout ends it
                continue
            stopped = self._stop.is_set
            frames0, images0 = rack.frames_sent, self._images()
            rack.hold()  # this advance's frames, sent as one burst before the tick (module docstring)
            while world.ms < target and not stopped():
                world.step_ms(self._quiet_ms(target))
                rack.tick(world.time)
                if world.ms < self._next_due - 1e-6:  # `_due`'s common case, inlined: no camera due
                    continue
                frame = False
                for name, pub in self._due():
                    if name in awaited:
                        self._publish_frame(name, pub, awaited=True)
                        frame = True
                    else:
                        stats.skipped[name] += 1
                if frame:
                    break
            rack.flush()
            self._seq += 1
            self._burst = (rack.frames_sent - frames0, self._images() - images0)
            self._tick()
            ticked = time.monotonic()
            stats.ticks, stats.robot_time, stats.wall_time = self._seq, world.time, time.monotonic() - wall0
        stats.wall_time = time.monotonic() - wall0


def main(argv: list[str] | None = None) -> int:
    """`python -m sim_bridge.daemon`: the process's choices (rendering, signals), then the bridge until a stop."""
    for name, value in RENDERING.items():
        os.environ.setdefault(name, value)
    parser = argparse.ArgumentParser(prog="python -m sim_bridge.daemon", description=__doc__.splitlines()[0])
    parser.add_argument("robot", help="robot YAML, e.g. configs/robots/james.yaml")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config value")
    parser.add_argument("-v", "--verbose", action="store_true", help="debug logging")
    args = parser.parse_args(argv)
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO, format="%(levelname)s %(name)s: %(message)s"
    )
    logging.getLogger("OpenGL").setLevel(logging.WARNING)  # PyOpenGL's notes on optional accelerators
    stop = stop_on_signals()
    try:
        robot_cfg = load_robot(args.robot, args.set)
        bridge = SimBridge(robot_cfg).start()
    except ConfigError as e:
        print(f"sim_bridge: config error: {e}", file=sys.stderr)
        return 2
    except can.CanInitializationError as e:  # the configured bus does not open (make_bus names why)
        print(f"sim_bridge: {e}", file=sys.stderr)
        return 2

    def on_change(daemon: str, alive: bool) -> None:  # learners (lockstep clients) and daemons coming and going
        if daemon == DAEMON:
            return
        who = f"learner {daemon.removeprefix('client-')}" if daemon.startswith("client-") else f"daemon {daemon}"
        log.info("%s %s (%s/alive/%s)", who, "connected" if alive else "left", robot_cfg.name, daemon)

    watcher = LivelinessWatcher(bridge.session, robot_cfg.name, on_change)
    try:
        print(
            f"sim_bridge: {robot_cfg.name} ready (bus {robot_cfg.can.bus}, zenoh listen {robot_cfg.zenoh.listen}, "
            f"cameras {sorted(robot_cfg.cameras)}, realtime_factor {bridge.sim.realtime_factor})",
            flush=True,
        )
        while not stop.is_set() and not bridge.wait(0.2):
            pass
    finally:
        watcher.close()
        bridge.stop()
    if bridge.error is not None:
        print(f"sim_bridge: world loop failed: {bridge.error!r}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
