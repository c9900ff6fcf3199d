"""The daemons' stop on SIGINT/SIGTERM: set from a thread, never from the handler inside `wait()`."""

from __future__ import annotations

import signal
import subprocess
import sys
import textwrap

from transport_rigs import ROOT, WAIT, readline

# A main thread that spends nearly all its time inside the event's wait(), where a handler that set the
# event itself could deadlock; SIGUSR1 has a Python handler of its own and must not stop it.
SCRIPT = textwrap.dedent(
    """
    import signal, sys
    from drivers.teardown import stop_on_signals

    stop = stop_on_signals()
    signal.signal(signal.SIGUSR1, lambda *_: print("usr1", flush=True))
    print("ready", flush=True)
    for line in sys.stdin:
        break  # the test has sent SIGUSR1 and seen it handled
    print("still running" if not stop.is_set() else "stopped by SIGUSR1", flush=True)
    while not stop.wait(0.0001):
        pass
    print("stopped", flush=True)
    """
)


def test_a_daemon_stops_on_sigterm_and_not_on_another_handled_signal():
    proc = subprocess.Popen(
        [sys.executable, "-c", SCRIPT], cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True
    )
    try:
        assert readline(proc).strip() == "ready"
        proc.send_signal(signal.SIGUSR1)
        assert readline(proc).strip() == "usr1"
        proc.stdin.write("go\n")
        proc.stdin.flush()
        assert readline(proc).strip() == "still running"
        proc.send_signal(signal.SIGTERM)
        assert readline(proc).strip() == "stopped"
        assert proc.wait(WAIT) == 0
    finally:
        proc.kill()
        proc.wait(WAIT)
