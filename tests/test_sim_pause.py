"""SimBridge.paused(): robot time stands still inside the block and the cards broadcast again after it."""

import time
import uuid

from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl
from drivers.clock import Clock
from drivers.robot import load_robot
from drivers.zenoh_session import open_session
from sim_bridge.daemon import SimBridge


def test_paused_world_stands_still_and_resumes_with_fresh_encoders():
    cfg = load_robot(
        "configs/robots/james.yaml",
        [f"can.bus.channel=pause-{uuid.uuid4().hex[:8]}", "zenoh.listen=[]", "sim.realtime_factor=max"],
    )
    session = open_session(cfg.zenoh)
    bus = None
    try:
        with SimBridge(cfg, session=session) as sim:
            bus = make_bus(cfg.can.bus)
            clock = Clock(session, cfg.name)
            with MotionControl("right_arm", cfg.can.parts["right_arm"].joints, bus, clock=clock.now) as mc:
                clock.sleep_until(0.1, timeout=20)
                with sim.paused():
                    t0 = sim.world.ms
                    time.sleep(0.3)  # longer than MotionControl's stale_after: broadcasts stop too
                    assert sim.world.ms == t0
                assert sim.world.ms >= t0 + 20
                pos, stamps = mc.encoders()  # fresh again: no StaleEncoders
                assert stamps.min() > t0 / 1000.0
            clock.close()
    finally:
        if bus is not None:
            bus.shutdown()
        session.close()
