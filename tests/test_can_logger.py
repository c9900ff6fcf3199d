"""python-can's own logger, as a separate process on the `zenoh` interface, records the cards; the DBC decodes it."""

import os
import subprocess
import sys
import time

import can
import cantools
import pytest
from can_contract import CONTRACT_JOINTS, fresh_encoders
from transport_rigs import ROOT, WAIT, CardServer, free_zenoh_channel, readline, stop_process

from drivers.can import protocol as p
from drivers.can.bus import make_bus
from drivers.can.motion_control import MotionControl

DBC = ROOT / "drivers" / "can" / "icub_mc.dbc"


@pytest.mark.slow
def test_can_logger_on_zenoh_records_card_broadcasts_that_the_dbc_decodes_like_the_code(tmp_path):
    bus_cfg = {"interface": "zenoh", "channel": free_zenoh_channel("log")}
    server = CardServer(tmp_path, bus_cfg, CONTRACT_JOINTS).start()
    log = tmp_path / "cards.blf"
    logger = subprocess.Popen(
        [sys.executable, "-m", "can.logger", "-i", "zenoh", "-c", bus_cfg["channel"], "-f", str(log)],
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    targets = [20.0, -20.0, 40.0]
    try:
        assert readline(logger).startswith("Connected to ZenohBus")
        host = make_bus(bus_cfg)
        try:
            with MotionControl("arm", CONTRACT_JOINTS, host, reply_timeout=2.0) as mc:
                mc.set_control_mode("position")
                mc.position_move(targets)
                done_at = mc.wait_motion_done(timeout=WAIT)
                assert fresh_encoders(mc, after=done_at) == pytest.approx(targets, abs=0.25)
                # Half a second of broadcasts at the final position: the logger hears them as the host does.
                while mc.encoders()[1].min() < done_at + 0.5:
                    time.sleep(0.01)
        finally:
            host.shutdown()
        assert stop_process(logger) == 0  # SIGINT: the logger closes the file
    finally:
        stop_process(logger)
        server.stop()

    db = cantools.database.load_file(str(DBC))
    positions: dict[int, list[tuple[int, int]]] = {}
    statuses: dict[int, list[p.Status]] = {}
    with can.BLFReader(str(log)) as reader:
        for msg in reader:
            cls, _, typ = p.parse_id(msg.arbitration_id)
            if cls != p.MsgClass.PERIODIC_MC:
                continue
            theirs = db.decode_message(msg.arbitration_id, bytes(msg.data), decode_choices=False)
            if typ == p.Periodic.POSITION:
                board, t0, t1 = p.decode_position(msg)
                assert theirs == {"ticks0": t0, "ticks1": t1}
                positions.setdefault(board, []).append((t0, t1))
            elif typ == p.Periodic.STATUS:
                board, status = p.decode_status(msg)
                assert theirs == {n: getattr(status, n) for n in p.STATUS_FIELDS}
                statuses.setdefault(board, []).append(status)
    assert set(positions) == set(statuses) == {1, 2}
    # The recording followed the move to its end, in encoder ticks.
    j0, j1, j2 = CONTRACT_JOINTS
    final = {1: positions[1][-1], 2: positions[2][-1][1]}
    assert final[1] == pytest.approx((targets[0] * j0.ticks_per_deg, targets[1] * j1.ticks_per_deg), abs=3)
    assert final[2] == pytest.approx(targets[2] * j2.ticks_per_deg, abs=25)
    assert len({t for t, _ in positions[1]}) > 10, "no intermediate positions recorded"
    # ...and the switch to position control, which each board announces in a STATUS.
    assert any(s.mode0 == s.mode1 == p.ControlMode.POSITION for s in statuses[1])
    assert any(s.mode1 == p.ControlMode.POSITION for s in statuses[2])
