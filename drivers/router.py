"""`python -m drivers.router ROBOT.yaml --router tls/0.0.0.0:7447`: a Zenoh router with a robot config's
security (`drivers.security`: TLS, user/password, ACL), for a routed deployment (docs/deployment.md)."""

from __future__ import annotations

import argparse
import sys

from drivers import config
from drivers.teardown import stop_on_signals


def main(argv: list[str] | None = None) -> int:
    """A Zenoh router on the `--router` endpoints with the robot config's security; until SIGINT or SIGTERM."""
    ap = argparse.ArgumentParser(prog="python -m drivers.router", description=main.__doc__)
    ap.add_argument("robot", help="robot config YAML with a security: section")
    ap.add_argument("--router", action="append", required=True, metavar="ENDPOINT", help="endpoint to listen on")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override")
    args = ap.parse_args(argv)
    import zenoh

    from drivers.robot import load_robot
    from drivers.zenoh_session import ZenohConfig, open_session

    try:
        robot = load_robot(args.robot, args.set)
        if robot.zenoh.security is None:
            raise config.ConfigError(args.robot, "security", "a security section (a router without one is open)", None)
        cfg = ZenohConfig(mode="router", listen=list(args.router), security=robot.zenoh.security)
        session = open_session(cfg)
    except (config.ConfigError, ValueError, zenoh.ZError) as e:
        print(f"zenoh router: {e}", file=sys.stderr)
        return 2
    stop = stop_on_signals()
    try:
        print(f"zenoh router: {robot.name} on {', '.join(args.router)} ({robot.zenoh.security}): ready", flush=True)
        stop.wait()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
