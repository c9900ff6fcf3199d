"""Robot clock and daemon liveliness over Zenoh, across two processes on loopback."""

from __future__ import annotations

import threading
import time

import pytest
from proc_camera import ROBOT

from drivers.clock import Clock, ClockPublisher, ClockTimeout, WallClock, WallClockPublisher
from drivers.liveliness import LivelinessTimeout, LivelinessWatcher, declare_alive, wait_for_alive
from drivers.turns import Cancelled
from drivers.zenoh_session import ZenohConfig, open_session


@pytest.fixture
def peer(zenoh_endpoint, session):
    """A second session in this process, connected to `session`."""
    s = open_session(ZenohConfig(connect=[zenoh_endpoint]))
    try:
        yield s
    finally:
        s.close()


def test_sleep_until_wakes_when_robot_time_passes(session, proc):
    with Clock(session, ROBOT, first_timeout=30) as clock:
        proc.send("clock 0.0 0.01 50 100")  # robot time 0 .. 0.49 s, one tick per 10 ms wall, then it stops
        t = clock.sleep_until(0.3, timeout=30)
        assert 0.3 <= t <= 0.49  # woken by the ticks as robot time passed, not by their end
        assert proc.reply() == "ok"
        proc.send("clock 0.5 0.01 50 100")  # 0.5 .. 0.99 s
        t2 = clock.wait(0.2, timeout=30)
        assert t + 0.2 - 1e-9 <= t2 <= 0.99
        assert proc.reply() == "ok"
        assert clock.now() == pytest.approx(0.99)


def test_sleep_until_times_out_when_the_clock_stops(session, peer):
    with Clock(session, ROBOT) as clock, ClockPublisher(peer, ROBOT) as pub:
        deadline = time.monotonic() + 20
        while True:  # until the subscription is routed
            pub.publish(1.0)
            try:
                assert clock.sleep_until(1.0, timeout=0.05) == 1.0
                break
            except ClockTimeout:
                assert time.monotonic() < deadline
        with pytest.raises(ClockTimeout, match=r"1\.000000 did not reach 5\.000000"):
            clock.sleep_until(5.0, timeout=0.2)


def test_now_without_a_clock_raises(session):
    with Clock(session, "nobody", first_timeout=0.2) as clock, pytest.raises(ClockTimeout, match="nobody/clock"):
        clock.now()


def test_sleeper_woken_by_a_late_publisher(session, peer):
    with Clock(session, ROBOT, first_timeout=20) as clock, ClockPublisher(peer, ROBOT) as pub:
        result = []
        sleeper = threading.Thread(target=lambda: result.append(clock.sleep_until(2.0, timeout=20)))
        sleeper.start()
        t = 0.0
        while sleeper.is_alive() and t < 1000:
            pub.publish(t)
            t += 0.5
            time.sleep(0.01)
        sleeper.join()
        assert result and result[0] >= 2.0


def test_wall_clock_and_wall_clock_publisher(session, peer):
    wall = WallClock()
    t0 = wall.now()
    assert wall.sleep_until(t0 + 0.05) >= t0 + 0.05
    assert wall.wait(0.01) >= t0 + 0.06
    with pytest.raises(ClockTimeout):
        wall.sleep_until(wall.now() + 60, timeout=0.01)
    with Clock(session, ROBOT, first_timeout=20) as clock, WallClockPublisher(peer, ROBOT, period=0.005):
        robot_now = clock.now()
        assert abs(robot_now - time.time()) < 5.0
        assert clock.wait(0.05, timeout=20) >= robot_now + 0.05


def routed(clock: Clock, pub: ClockPublisher, lockstep: bool = False) -> None:
    """Publish a tick at robot time 1.0 until the clock has it (the subscription is routed)."""
    deadline = time.monotonic() + 20
    while True:
        pub.publish(1.0, seq=1, lockstep=lockstep)
        try:
            clock.now()
            return
        except ClockTimeout:
            assert time.monotonic() < deadline


@pytest.mark.parametrize("lockstep", [False, True], ids=["free", "lockstep"])
def test_a_cancelled_clock_ends_the_waits_in_its_time(session, peer, lockstep):
    """A robot that is gone cancels its clock: a wait that would never end raises, and so does every later one
    (before its 30 s timeout: a ClockTimeout would fail `raises`)."""
    with Clock(session, ROBOT, first_timeout=0.05) as clock, ClockPublisher(peer, ROBOT) as pub:
        routed(clock, pub, lockstep)
        assert clock.lockstep == lockstep
        threading.Timer(0.2, clock.cancel, ("robot gone",)).start()
        with pytest.raises(Cancelled, match="robot gone"):
            clock.sleep_until(5.0, timeout=30)  # the robot's time stopped at 1.0
        with pytest.raises(Cancelled, match="robot gone"):
            clock.wait_for(lambda: False, timeout=30)
        assert clock.now() == 1.0  # the time it stopped at still reads


def test_a_cancel_raises_the_cancellers_error_in_every_thread(session, peer):
    class Gone(RuntimeError):
        pass

    with Clock(session, ROBOT, first_timeout=0.05) as clock, ClockPublisher(peer, ROBOT) as pub:
        routed(clock, pub, lockstep=True)
        raised: list[BaseException] = []

        def task() -> None:  # cancelled waiting for its first turn, or in its sleep
            try:
                with clock.participant("task"):
                    clock.sleep_until(5.0, timeout=30)
            except Gone as e:
                raised.append(e)

        with clock.fork(2):
            threads = [threading.Thread(target=task) for _ in range(2)]
            for t in threads:
                t.start()
            clock.cancel("robot gone", Gone)
            for t in threads:
                t.join(30)
        assert [str(e) for e in raised] == ["robot gone"] * 2


def test_a_cancelled_wall_clock_ends_its_waits():
    wall = WallClock()
    wall.cancel("robot gone")
    with pytest.raises(Cancelled, match="robot gone"):
        wall.sleep_until(wall.now() + 30)
    with pytest.raises(Cancelled, match="robot gone"):
        wall.wait_for(lambda: False, timeout=30)


def test_liveliness_reports_a_killed_daemon_gone(session, proc):
    changes = []
    with LivelinessWatcher(session, ROBOT, lambda d, a: changes.append((d, a))) as watcher:
        assert watcher.alive() == frozenset()
        proc.cmd("alive sim")
        wait_for_alive(session, ROBOT, "sim", timeout=20)
        watcher.wait("sim", True, timeout=20)
        assert watcher.alive() == {"sim"}
        proc.kill()
        watcher.wait("sim", False, timeout=20)
        assert watcher.alive() == frozenset()
        assert changes == [("sim", True), ("sim", False)]


def test_liveliness_history_and_undeclare(session, peer):
    token = declare_alive(peer, ROBOT, "cards")
    other = declare_alive(peer, "otherbot", "cards")
    try:
        wait_for_alive(session, ROBOT, "cards", timeout=20)  # declared before anyone watched
        with LivelinessWatcher(session, ROBOT) as watcher:
            watcher.wait("cards", True, timeout=20)
            assert watcher.alive() == {"cards"}  # not otherbot's
            token.undeclare()
            watcher.wait("cards", False, timeout=20)
    finally:
        other.undeclare()
    with pytest.raises(LivelinessTimeout, match="testbot/alive/learner"):
        wait_for_alive(session, ROBOT, "learner", timeout=0.2)
