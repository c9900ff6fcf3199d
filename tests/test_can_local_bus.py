"""The `local` python-can interface: what python-can's `virtual` does for this project, plus burst fast paths."""

from __future__ import annotations

import threading
import time
import uuid

import can
import pytest

from drivers.can.bus import BurstReceiver, BurstSender, make_bus, rx_empty, waiting_frames
from drivers.can.local_bus import LocalBus


def frame(i: int, **kw) -> can.Message:
    return can.Message(arbitration_id=0x100 + i, data=[i, 1, 2], is_extended_id=False, **kw)


@pytest.fixture
def channel() -> str:
    return f"local-{uuid.uuid4().hex[:12]}"


@pytest.mark.parametrize("interface", ["local", "virtual"])
def test_buses_of_one_channel_see_each_others_frames_as_copies_not_their_own(interface, channel):
    with (
        can.Bus(interface=interface, channel=channel) as a,
        can.Bus(interface=interface, channel=channel) as b,
        can.Bus(interface=interface, channel=channel, preserve_timestamps=True) as c,
        can.Bus(interface=interface, channel=channel + "-other") as other,
        can.Bus(interface=interface, channel=channel, receive_own_messages=True) as own,
    ):
        sent = frame(1, timestamp=12.5)
        a.send(sent)
        got_b, got_own = b.recv(1.0), own.recv(1.0)
        assert got_b is not sent and got_b.equals(sent, timestamp_delta=None, check_channel=False)
        assert got_b.is_rx and got_b.channel == channel and got_b.timestamp != 12.5  # restamped: the send time
        assert own.recv(0) is None and a.recv(0) is None and other.recv(0) is None
        assert got_own is not got_b and got_own.equals(got_b)
        c.send(sent)
        assert a.recv(1.0).timestamp == 12.5  # the sender's preserve_timestamps keeps the frame's stamp
        assert own.recv(1.0).timestamp == 12.5
        own.send(frame(2))
        assert not own.recv(1.0).is_rx and b.recv(1.0).is_rx  # its own frame comes back as sent, not received
        assert sent.timestamp == 12.5 and sent.channel is None  # the sender's message is left as it was


@pytest.mark.parametrize("interface", ["local", "virtual"])
def test_filters_are_honoured(interface, channel):
    with (
        can.Bus(interface=interface, channel=channel) as a,
        can.Bus(interface=interface, channel=channel, can_filters=[{"can_id": 0x102, "can_mask": 0x7FF}]) as b,
    ):
        for i in range(4):
            a.send(frame(i))
        assert b.recv(1.0).arbitration_id == 0x102 and b.recv(0.05) is None


@pytest.mark.parametrize("interface", ["local", "virtual"])
def test_a_shut_down_bus_raises_and_leaves_the_channel(interface, channel):
    with can.Bus(interface=interface, channel=channel) as a, can.Bus(interface=interface, channel=channel) as b:
        b.shutdown()
        a.send(frame(0))  # nobody left to receive: nothing to refuse
        with pytest.raises(can.CanOperationError):
            b.recv(0)
        with pytest.raises(can.CanOperationError):
            b.send(frame(0))


def test_a_full_receive_queue_is_a_named_error_and_never_a_wait(channel):
    with LocalBus(channel) as a, LocalBus(channel, rx_queue_size=2) as small, LocalBus(channel) as big:
        a.send(frame(0))
        a.send(frame(1))
        t0 = time.monotonic()
        with pytest.raises(can.CanOperationError, match="one or more recipients .* receive queue is full"):
            a.send(frame(2))
        assert time.monotonic() - t0 < 0.5
        assert [small.recv(0).arbitration_id for _ in range(2)] == [0x100, 0x101] and small.recv(0) is None
        assert [big.recv(0).arbitration_id for _ in range(3)] == [0x100, 0x101, 0x102]  # the others got it


def test_only_the_local_bus_declares_the_burst_fast_paths(channel):
    with (
        make_bus({"interface": "local", "channel": channel}) as a,
        make_bus({"interface": "local", "channel": channel}) as b,
    ):
        assert isinstance(b, BurstReceiver) and isinstance(b, BurstSender) and b.preserve_timestamps
        empty, take = rx_empty(b), waiting_frames(b)
        assert empty() and take(10) == []
        a.send_many(frame(i, timestamp=float(i)) for i in range(5))
        assert not empty()
        assert [m.timestamp for m in take(3)] == [0.0, 1.0, 2.0]  # kept: make_bus's preserve_timestamps
        assert [m.arbitration_id for m in take(10)] == [0x103, 0x104] and empty()
    with can.Bus(interface="local", channel=channel, can_filters=[{"can_id": 1, "can_mask": 0x7FF}]) as f:
        assert rx_empty(f) is not None and waiting_frames(f) is None  # filters apply only in recv
    with can.Bus(interface="virtual", channel=channel) as v:
        assert not isinstance(v, BurstReceiver) and not isinstance(v, BurstSender)
        assert rx_empty(v) is None and waiting_frames(v) is None


def test_a_waiting_receiver_wakes_for_a_frame_and_for_a_shutdown(channel):
    with LocalBus(channel) as a, LocalBus(channel) as b:
        got: list = []
        t = threading.Thread(target=lambda: got.append(b.recv(10.0)))
        t.start()
        time.sleep(0.05)
        a.send(frame(7))
        t.join(5.0)
        assert got[0].arbitration_id == 0x107

        def wait_and_fail() -> None:
            try:
                b.recv(10.0)
            except can.CanOperationError as e:
                got.append(e)

        t = threading.Thread(target=wait_and_fail)
        t.start()
        time.sleep(0.05)
        t0 = time.monotonic()
        b.shutdown()
        t.join(5.0)
        assert isinstance(got[1], can.CanOperationError) and time.monotonic() - t0 < 1.0
