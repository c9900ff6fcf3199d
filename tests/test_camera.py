"""Camera frames over Zenoh between two processes on loopback (the publisher is tests/proc_camera.py)."""

from __future__ import annotations

import contextlib
import logging
import struct
import threading
import time

import can
import numpy as np
import pytest
from proc_camera import ROBOT, pattern

from drivers.camera import (
    ENCODINGS,
    HEADER_SIZE,
    CameraInfo,
    CameraPublisher,
    CameraSubscriber,
    CameraTimeout,
    FrameTimeout,
    encode_frame,
    image_key,
    parse_header,
)
from drivers.camera_config import CameraConfig
from drivers.clock import Clock, ClockPublisher
from drivers.robot import RobotConfig
from drivers.robot_client import RobotClient
from drivers.zenoh_session import ZenohConfig, open_session

W, H = 320, 240


def header(seq: int, w: int, h: int, encoding: str, n: int) -> bytes:
    """A frame header as the wire format describes it (drivers/camera.py), written independently."""
    return struct.pack("<4sBBHQdHHI", b"CFRM", 1, ENCODINGS.index(encoding), 0, seq, float(seq), w, h, n)


def wait_until(cond, timeout: float = 20.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, "condition not met in time"
        time.sleep(0.005)


def test_frames_arrive_intact_in_order(session, proc):
    with CameraSubscriber(session, ROBOT, "left") as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        proc.send("frames left 40 100")
        seen = []
        last = 0.0
        while last < 40:
            frame = sub.frame_after(last, timeout=20)
            assert frame.seq > (seen[-1] if seen else 0)
            assert frame.stamp == float(frame.seq)
            assert (frame.width, frame.height, frame.encoding) == (W, H, "rgb8")
            np.testing.assert_array_equal(frame.image, pattern(frame.seq, W, H))
            seen.append(frame.seq)
            last = frame.stamp
        assert proc.reply() == "ok 40"
        assert seen[-1] == 40 and len(seen) > 1
        assert sub.malformed == 0 and sub.received >= len(seen)


def test_slow_subscriber_gets_newest_not_backlog(session, proc):
    with CameraSubscriber(session, ROBOT, "left") as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        assert proc.cmd("frames left 100 0") == "ok 101"  # a burst of 100, then the newest
        newest = sub.frame_after(100.0, timeout=20)
        assert newest.seq == 101
        # nothing was read during the burst, yet the first frame after t=0 is the newest, not frame 1
        assert sub.frame_after(0.0, timeout=1).seq == 101
        assert sub.latest().seq == 101
        with pytest.raises(FrameTimeout):
            sub.frame_after(101.0, timeout=0.3)  # no queued older frames behind it
        np.testing.assert_array_equal(newest.image, pattern(101, W, H))


def test_frame_after_never_returns_an_older_frame(session, proc):
    with CameraSubscriber(session, ROBOT, "left") as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        proc.send("frames left 30 50")
        for t in (0.0, 4.5, 10.0, 17.25, 29.0):
            assert sub.frame_after(t, timeout=20).stamp > t
        assert proc.reply() == "ok 30"
        assert sub.latest().seq == 30
        with pytest.raises(FrameTimeout) as e:
            sub.frame_after(30.0, timeout=0.3)
        msg = str(e.value)
        assert ROBOT in msg and "left" in msg and "t=30.000000" in msg and "newest stamp seen: 30.000000" in msg


def test_frame_after_times_out_without_frames(session):
    with CameraSubscriber(session, ROBOT, "nobody") as sub:
        assert sub.latest() is None
        with pytest.raises(FrameTimeout, match="newest stamp seen: none"):
            sub.frame_after(0.0, timeout=0.2)


def test_malformed_payloads_are_counted_and_skipped(session, proc, caplog):
    with CameraSubscriber(session, ROBOT, "left") as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        first = None
        for _ in range(20):  # a frame published before our subscription is routed is lost: send another
            n = int(proc.cmd("frames left 1 100").split()[1])
            with contextlib.suppress(FrameTimeout):
                first = sub.frame_after(0.0, timeout=1.0).seq
                break
        assert first == n
        caplog.set_level(logging.WARNING, logger="drivers.camera")
        kinds = ["short", "version", "size", "magic", "jpeg"]
        for i, kind in enumerate(kinds, 1):
            before = sub.received
            proc.cmd(f"raw left {kind}")
            wait_until(lambda before=before: sub.received > before)
            assert sub.latest().seq == first  # skipped: the last good frame stays the newest
            assert sub.malformed == i, kind
        assert len([r for r in caplog.records if "malformed" in r.getMessage()]) == len(kinds)
        proc.cmd("frames left 1 100")
        frame = sub.frame_after(float(first), timeout=20)
        assert frame.seq == first + 1 and sub.malformed == len(kinds)


def test_info_queryable(session, proc):
    proc.cmd("camera left 640 480 rgb8")
    with CameraSubscriber(session, ROBOT, "left") as sub:
        deadline = time.monotonic() + 20
        while True:  # the queryable may not be routed to us the instant the camera is declared
            try:
                info = sub.info(timeout=1.0)
                break
            except CameraTimeout:
                assert time.monotonic() < deadline
        assert info == CameraInfo(640, 480, 220.0, 220.0, 319.5, 239.5, "rgb8", 30.0)
    with CameraSubscriber(session, ROBOT, "absent") as sub, pytest.raises(CameraTimeout, match="absent"):
        sub.info(timeout=0.3)


def test_jpeg_round_trip(session, proc):
    with CameraSubscriber(session, ROBOT, "jpg") as sub:
        proc.cmd(f"camera jpg {W} {H} jpeg")
        assert proc.cmd("frames jpg 3 50") == "ok 3"
        frame = sub.frame_after(2.0, timeout=20)
        assert frame.encoding == "jpeg" and frame.seq == 3 and frame.image.shape == (H, W, 3)
        err = np.abs(frame.image.astype(int) - pattern(3, W, H, smooth=True))
        assert err.mean() < 2.0 and err.max() < 40


def test_header_round_trip_and_errors():
    rgb = pattern(7, 4, 3)
    data = encode_frame(7, 1.25, rgb)
    assert len(data) == HEADER_SIZE + rgb.nbytes
    assert parse_header(data) == (7, 1.25, 4, 3, "rgb8")
    with pytest.raises(ValueError, match="short"):
        parse_header(data[: HEADER_SIZE - 1])
    with pytest.raises(ValueError, match="size mismatch"):
        parse_header(data + b"x")
    with pytest.raises(ValueError, match="version"):
        parse_header(data[:4] + b"\x02" + data[5:])
    with pytest.raises(ValueError, match="no pixel bytes"):  # an empty JPEG
        parse_header(header(7, 4, 3, "jpeg", 0))


def test_publish_rejects_wrong_images(session):
    with CameraPublisher(session, ROBOT, "left", CameraConfig(width=W, height=H)) as pub:
        with pytest.raises(ValueError, match="240x320x3"):
            pub.publish(np.zeros((H, W + 1, 3), np.uint8), 0.0)
        with pytest.raises(ValueError, match="uint8"):
            pub.publish(np.zeros((H, W, 3), np.float32), 0.0)
        assert pub.publish(pub.buffer, 0.0) == 1  # rendering into the buffer needs no copy


def test_on_demand_subscriber_matches_only_while_waiting(session):
    """A driver that renders only for matching subscribers renders nothing between on-demand reads."""
    cfg = CameraConfig(width=W, height=H)
    published = []
    stop = threading.Event()
    with (
        CameraPublisher(session, ROBOT, "od", cfg) as pub,
        CameraSubscriber(session, ROBOT, "od", on_demand=True) as sub,
    ):

        def camera() -> None:  # a 1 kHz "camera" that, like the simulator, skips frames nobody subscribes to
            stamp = 0.0
            while not stop.wait(0.001):
                stamp += 1.0
                if pub.subscribed:
                    published.append(stamp)  # before publishing: the frame may arrive before publish returns
                    pub.publish(pattern(len(published), W, H), stamp)

        thread = threading.Thread(target=camera)
        thread.start()
        try:
            time.sleep(0.2)
            assert not published and not pub.subscribed
            frame = sub.frame_after(10.0, timeout=20)
            assert frame.stamp > 10.0
            n = len(published)
            assert n >= 1
            time.sleep(0.2)
            assert not pub.subscribed and len(published) <= n + 1  # at most one already in flight
            assert sub.frame_after(frame.stamp, timeout=20).stamp > frame.stamp
        finally:
            stop.set()
            thread.join()


def test_on_demand_subscriber_serves_threads_waiting_at_once(session):
    """Tasks in several threads read one on-demand camera: they share the subscription, and it ends
    when the last of them has its frame."""
    cfg = CameraConfig(width=W, height=H)
    stop = threading.Event()
    with (
        CameraPublisher(session, ROBOT, "shared", cfg) as pub,
        CameraSubscriber(session, ROBOT, "shared", on_demand=True) as sub,
    ):

        def camera() -> None:
            stamp = 0.0
            while not stop.wait(0.001):
                stamp += 1.0
                if pub.subscribed:
                    pub.publish(pattern(int(stamp), W, H), stamp)

        def reader(out: list) -> None:
            t = 0.0
            try:
                for _ in range(15):
                    t = sub.frame_after(t, timeout=20).stamp
                    out.append(t)
            except Exception as e:  # noqa: BLE001 (reported by the assertion below)
                out.append(e)

        results = [[] for _ in range(4)]
        threads = [threading.Thread(target=camera)] + [threading.Thread(target=reader, args=(r,)) for r in results]
        for th in threads:
            th.start()
        try:
            for th in threads[1:]:
                th.join(60)
        finally:
            stop.set()
            threads[0].join()
        for r in results:
            assert len(r) == 15 and all(isinstance(x, float) for x in r), r
            assert r == sorted(r) and len(set(r)) == 15  # never an older frame
        wait_until(lambda: not pub.subscribed)


def test_on_frame_gets_every_frame_intact_in_order(session, proc):
    frames = []
    with CameraSubscriber(session, ROBOT, "left", on_frame=frames.append) as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        assert proc.cmd("frames left 40 100") == "ok 40"
        wait_until(lambda: frames and frames[-1].seq == 40)
        seqs = [f.seq for f in frames]
        assert seqs == sorted(set(seqs)) and len(frames) == sub.received  # each arrival once, in order
        for frame in frames:
            assert frame.stamp == float(frame.seq) and (frame.width, frame.height, frame.encoding) == (W, H, "rgb8")
            np.testing.assert_array_equal(frame.image, pattern(frame.seq, W, H))
        assert sub.latest() is frames[-1] and sub.frame_after(39.0, timeout=1) is frames[-1]
        assert sub.malformed == 0 and sub.callback_errors == 0


def test_on_frame_errors_are_logged_and_counted(session, caplog):
    seen = []

    def on_frame(frame):
        seen.append(frame.seq)
        if frame.seq % 2:
            raise RuntimeError(f"user bug on {frame.seq}")

    caplog.set_level(logging.ERROR, logger="drivers.camera")
    with (
        CameraPublisher(session, ROBOT, "cb", CameraConfig(width=W, height=H)) as pub,
        CameraSubscriber(session, ROBOT, "cb", on_frame=on_frame) as sub,
    ):
        wait_until(lambda: pub.subscribed)
        for seq in range(1, 6):
            pub.publish(pattern(seq, W, H), float(seq))

        def logged() -> list[logging.LogRecord]:
            return [r for r in caplog.records if "on_frame raised" in r.getMessage()]

        # A frame is counted received before its callback runs, and the error is logged after it is counted:
        # wait for the last callback's log record, not for the count (under load it comes later).
        wait_until(lambda: sub.received == 5 and len(seen) == 5 and len(logged()) == 3)
        assert seen == [1, 2, 3, 4, 5] and sub.callback_errors == 3 and sub.malformed == 0
        assert sub.latest().seq == 5
    assert len(logged()) == 3 and all(r.exc_info for r in logged())


def test_on_frame_skips_malformed_payloads(session, caplog):
    seen = []
    good = encode_frame(1, 1.0, pattern(1, W, H))
    bad = [good[:10], good[:4] + b"\x63" + good[5:], good[:-100], b"XXXX" + good[4:], header(2, W, H, "jpeg", 0)]
    caplog.set_level(logging.WARNING, logger="drivers.camera")
    with CameraSubscriber(session, ROBOT, "cb", on_frame=lambda f: seen.append(f.seq)) as sub:
        key = image_key(ROBOT, "cb")
        for payload in [good, *bad]:
            session.put(key, payload)
        wait_until(lambda: sub.received == 1 + len(bad))
        assert seen == [1] and sub.malformed == len(bad) and sub.callback_errors == 0
        assert sub.latest().seq == 1
    assert len([r for r in caplog.records if "malformed" in r.getMessage()]) == len(bad)


def test_on_frame_needs_a_standing_subscription(session):
    with pytest.raises(ValueError, match="on_demand"):
        CameraSubscriber(session, ROBOT, "cb", on_demand=True, on_frame=print)


# ---------------------------------------------------------------- bad input (issue #13 point 4)


def put(session, name: str, seq: int, stamp: float, w: int = W, h: int = H, encoding: str = "rgb8") -> None:
    session.put(image_key(ROBOT, name), encode_frame(seq, stamp, np.zeros((h, w, 3), np.uint8), encoding))


def test_frames_that_disagree_with_the_camera_info_or_carry_a_bad_stamp_are_rejected(session, caplog):
    """Old code: a 64x48 frame from a 320x240 camera, or one stamped NaN, went to the learner."""
    info = CameraInfo(W, H, 200.0, 200.0, W / 2, H / 2, "rgb8", 30.0)
    caplog.set_level(logging.WARNING, logger="drivers.camera")
    with CameraSubscriber(session, ROBOT, "checked", info=info) as sub:
        put(session, "checked", 1, 1.0)
        assert sub.frame_after(0.0, timeout=20).seq == 1
        bad = [
            ("size", dict(w=64, h=48)),
            ("encoding", dict(encoding="jpeg")),
            ("stamp", dict(stamp=float("nan"))),
            ("stamp", dict(stamp=float("inf"))),
        ]
        for n, (kind, kw) in enumerate(bad, 2):
            before = sub.received
            put(session, "checked", n, **({"stamp": float(n)} | kw))
            wait_until(lambda before=before: sub.received > before)
            assert sub.latest().seq == 1, kind  # rejected: the last good frame stays the newest
        assert sub.rejected == {"size": 1, "encoding": 1, "stamp": 2} and sub.malformed == 0
        # the first rejection of each kind is logged, not every frame (a forged stream must not flood the log)
        assert len([r for r in caplog.records if "rejected frame" in r.getMessage()]) == 3
        put(session, "checked", 9, 9.0)
        assert sub.frame_after(1.0, timeout=20).seq == 9


@contextlib.contextmanager
def robot_clock(session, t: float):
    """A `Clock` on this session at robot time `t`, free running (its robot side ticks `t` until it has it)."""
    pub = ClockPublisher(session, ROBOT)
    stop = threading.Event()

    def tick() -> None:
        while not stop.wait(0.005):
            pub.publish(t)

    thread = threading.Thread(target=tick)
    thread.start()
    try:
        with Clock(session, ROBOT, first_timeout=20) as clock:
            assert clock.now() == t
            stop.set()
            thread.join()
            yield clock
    finally:
        stop.set()
        thread.join()
        pub.close()


def test_a_frame_stamped_more_than_a_frame_period_ahead_of_robot_time_is_rejected_and_counted(session, caplog):
    """Old code let a frame stamped up to 1 s ahead through: a forged stream at now + 0.5 s hid every real frame.
    Now an arrival stamped more than one frame period (1/30 s here, plus TICK_LAG) after the clock's robot time
    is rejected on the way in and never displaces the real newest frame; a frame one period ahead, where a
    lockstep world's next stop puts it, still passes."""
    info = CameraInfo(W, H, 200.0, 200.0, W / 2, H / 2, "rgb8", 30.0)
    caplog.set_level(logging.WARNING, logger="drivers.camera")
    with (
        robot_clock(session, 100.0) as clock,
        CameraSubscriber(session, ROBOT, "future", clock=clock, info=info) as sub,
    ):
        n = 50
        for i in range(1, n + 1):  # real frames at robot time, each chased by a forged one at now + 0.5 s
            put(session, "future", 2 * i - 1, 99.0 + i * 0.01)
            put(session, "future", 2 * i, 100.5)
        wait_until(lambda: sub.received == 2 * n)
        assert sub.rejected == {"future": n}
        frame = sub.frame_after(99.0, timeout=20)
        assert (frame.seq, frame.stamp) == (2 * n - 1, 99.0 + n * 0.01)  # the last real frame, not a forged one
        put(session, "future", 1000, 100.0 + 1 / 30.0)  # a lockstep world's next stop: one frame period ahead
        assert sub.frame_after(frame.stamp, timeout=20).seq == 1000
        put(session, "future", 1001, 100.0 + 2 / 30.0)  # two periods ahead
        put(session, "future", 1002, 100.0 + 3600.0)  # an hour ahead
        wait_until(lambda: sub.received == 2 * n + 3)
        assert sub.rejected == {"future": n + 2} and sub.latest().seq == 1000
        with pytest.raises(FrameTimeout, match=rf"{n + 2} rejected \(future\)"):
            sub.frame_after(100.0 + 1 / 30.0, timeout=0.3)
    logged = [r.getMessage() for r in caplog.records if "rejected frame" in r.getMessage()]
    assert len(logged) == 1 and image_key(ROBOT, "future") in logged[0] and "frame period" in logged[0]


def test_a_subscriber_with_a_clock_needs_the_camera_info(session):
    with robot_clock(session, 100.0) as clock, pytest.raises(ValueError, match="info"):
        CameraSubscriber(session, ROBOT, "noinfo", clock=clock)


def test_the_learners_camera_rejects_frames_that_differ_from_the_robot_config(session, caplog):
    """Old code: `RobotClient.camera` gave its subscriber no info, so on a free-running robot (an on-demand
    subscription) forged 2x2 frames were returned as the newest. Now each frame is checked against the robot
    config's camera; mismatches are counted, and one warning line names the camera."""
    robot = RobotConfig(name=ROBOT, cameras={"eye": CameraConfig(width=W, height=H)})
    caplog.set_level(logging.WARNING, logger="drivers.camera")
    forged = 997
    with (
        robot_clock(session, 100.0) as clock,
        can.Bus(interface="virtual", channel=f"cam-{id(session)}") as bus,
        RobotClient(robot, session=session, bus=bus, clock=clock) as client,
        CameraPublisher(session, ROBOT, "eye", robot.cameras["eye"]) as real,
    ):
        sub = client.camera("eye")
        assert sub.on_demand and sub.expected == CameraInfo.from_config(robot.cameras["eye"])
        forger = session.declare_publisher(image_key(ROBOT, "eye"))

        def forge() -> None:  # once the learner subscribes: a burst of forged frames, then the camera's own
            wait_until(lambda: forger.matching_status.matching and real.subscribed)
            for i in range(forged):
                forger.put(encode_frame(i + 1, 99.5, np.zeros((2, 2, 3), np.uint8)))
            real.publish(pattern(7, W, H), 99.9)

        thread = threading.Thread(target=forge)
        thread.start()
        try:
            frame = sub.frame_after(99.0, timeout=20)
        finally:
            thread.join()
            forger.undeclare()
        assert (frame.width, frame.height, frame.stamp) == (W, H, 99.9)
        np.testing.assert_array_equal(frame.image, pattern(7, W, H))
        assert 0 < sub.rejected["size"] == sub.received - 1 and set(sub.rejected) == {"size"}
    logged = [r.getMessage() for r in caplog.records if "rejected frame" in r.getMessage()]
    assert len(logged) == 1 and image_key(ROBOT, "eye") in logged[0] and "2x2" in logged[0]


def test_the_first_info_answer_becomes_what_frames_are_checked_against(session, proc):
    with CameraSubscriber(session, ROBOT, "left") as sub:
        proc.cmd(f"camera left {W} {H} rgb8")
        assert sub.expected is None
        info = sub.info(timeout=20)
        assert sub.expected == info and (info.width, info.height) == (W, H)


def _publish_counting_drops(pub: CameraPublisher, n: int) -> list[int]:
    """Publish `n` frames; the sequence numbers of those the publisher dropped."""
    lost = []
    for i in range(n):
        before = pub.dropped
        seq = pub.publish(pattern(i, pub.cfg.width, pub.cfg.height), float(i + 1))
        if pub.dropped > before:
            lost.append(seq)
    return lost


def test_a_seeded_drop_loses_that_share_of_frames_and_the_subscriber_sees_the_gaps(session):
    """Camera drop-outs (issue #13 point 3): `drop: 0.1` loses about 10 % of the frames, the same ones for
    one seed; the lost frames never reach a subscriber, the rest arrive with their own sequence numbers."""
    n, rate = 2000, 0.1
    cfg = CameraConfig(width=4, height=3, drop=rate, drop_seed=7)
    got: list[int] = []
    with (
        CameraPublisher(session, ROBOT, "lossy", cfg) as pub,
        CameraSubscriber(session, ROBOT, "lossy", on_frame=lambda f: got.append(f.seq)) as sub,
    ):
        wait_until(lambda: pub.subscribed)
        lost = _publish_counting_drops(pub, n)
        wait_until(lambda: sub.received >= n - len(lost))
    sd = (n * rate * (1 - rate)) ** 0.5
    assert abs(len(lost) - n * rate) < 4 * sd  # binomial(2000, 0.1): 200 +- 13.4
    assert pub.dropped == len(lost)
    gone = set(lost)
    assert got == [s for s in range(1, n + 1) if s not in gone]
    with CameraPublisher(session, ROBOT, "lossy2", cfg) as again:
        assert _publish_counting_drops(again, n) == lost  # one seed, the same frames lost
    with CameraPublisher(session, ROBOT, "lossy3", CameraConfig(width=4, height=3, drop=rate, drop_seed=8)) as other:
        assert _publish_counting_drops(other, n) != lost
    with pytest.raises(ValueError, match="drop"):
        CameraConfig(drop=1.0).validate()


@pytest.mark.parametrize("awaited", [True, False])
def test_a_frame_a_lockstep_learner_awaits_is_never_dropped_by_a_congested_link(zenoh_endpoint, session, awaited):
    """Across TCP, a subscriber that cannot keep up fills Zenoh's queue: a camera's frames are dropped (DROP: it
    never blocks), but the frames a lockstep world publishes for a waiting learner (`awaited`) wait for the
    queue and all arrive: a dropped one would cost the learner its barrier and the run its determinism."""
    n = 500  # 115 MB of 320x240 frames: far more than the sockets and Zenoh's queues hold (about 60 MB here)
    release, got = threading.Event(), []

    def held(sample) -> None:
        release.wait(10)  # Zenoh's receiving thread stops here, so the link backs up
        got.append(parse_header(bytes(sample.payload))[0])

    with (
        contextlib.closing(open_session(ZenohConfig(connect=[zenoh_endpoint]))) as far,
        CameraPublisher(session, ROBOT, "eye", CameraConfig(width=W, height=H)) as pub,
    ):
        sub = far.declare_subscriber(image_key(ROBOT, "eye"), held)
        try:
            wait_until(lambda: pub.subscribed)
            sender = threading.Thread(target=lambda: [pub.publish(pub.buffer, i + 1.0, awaited) for i in range(n)])
            sender.start()
            sender.join(1.0)  # BLOCK holds it here; released before Zenoh closes a link blocked for 5 s
            release.set()
            sender.join(10)
            assert not sender.is_alive()
            if awaited:
                wait_until(lambda: len(got) == n, timeout=10)
                assert got == list(range(1, n + 1))
            else:  # once sent, a frame not queued is gone: fewer arrive whenever they do
                time.sleep(0.5)
                assert 0 < len(got) < n and got == sorted(got)
        finally:
            release.set()
            sub.undeclare()
