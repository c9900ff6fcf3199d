"""A plain Zenoh router in a process of its own, for the benchmarks' router hop (loopback only).

python tools/zenoh_router.py tcp/127.0.0.1:7447    # prints "ready", runs until SIGTERM or SIGINT
"""

from __future__ import annotations

import select
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def start_router(endpoint: str, timeout: float = 30.0) -> subprocess.Popen:
    """Start the router listening on `endpoint`; returns once it says it is ready."""
    proc = subprocess.Popen([sys.executable, __file__, endpoint], stdout=subprocess.PIPE, text=True, cwd=ROOT)
    if not select.select([proc.stdout], [], [], timeout)[0] or proc.stdout.readline().strip() != "ready":
        proc.kill()
        raise RuntimeError(f"router on {endpoint} did not start within {timeout:g} s")
    return proc


def main(endpoint: str) -> None:
    sys.path.insert(0, str(ROOT))
    from drivers.teardown import stop_on_signals
    from drivers.zenoh_session import ZenohConfig, open_session

    session = open_session(ZenohConfig(mode="router", listen=[endpoint]))
    stop = stop_on_signals()
    print("ready", flush=True)
    stop.wait()
    session.close()


if __name__ == "__main__":
    main(sys.argv[1])
