"""A second process on a `zenoh` CAN bus, for tests: `python tests/zenoh_peer.py MODE CHANNEL ARG`.

Opens `can.Bus(interface="zenoh", channel=CHANNEL)` with no other argument, prints `ready`, then
- `burst N`: answers PING with PONG until it has received N DATA frames, sends N DATA frames back
  (half with `send`, half with one `send_many`), prints a JSON summary of what it received;
- `echo TAG`: answers every PING with ECHO carrying TAG and the ping's data, until SIGINT.
DATA frames carry their sequence number (uint32 LE) in data[0:4].
"""

import json
import struct
import sys

import can

PING, PONG, DATA, ECHO = 0x7F0, 0x7F1, 0x100, 0x7F2
WAIT = 20.0


def data_frame(i: int) -> can.Message:
    return can.Message(arbitration_id=DATA, data=struct.pack("<II", i, ~i & 0xFFFFFFFF), is_extended_id=False)


def burst(bus: can.BusABC, n: int) -> None:
    got = []
    while len(got) < n:
        msg = bus.recv(WAIT)
        if msg is None:
            break
        if msg.arbitration_id == PING:
            bus.send(can.Message(arbitration_id=PONG, is_extended_id=False))
        elif msg.arbitration_id == DATA:
            got.append(struct.unpack_from("<I", msg.data)[0])
    frames = [data_frame(i) for i in range(n)]
    for msg in frames[: n // 2]:
        bus.send(msg)
    bus.send_many(frames[n // 2 :])
    summary = {"in_order": got == list(range(n)), "received": len(got), "lost": bus.frames_lost}
    print(json.dumps(summary), flush=True)


def echo(bus: can.BusABC, tag: int) -> None:
    while True:
        msg = bus.recv(1.0)
        if msg is not None and msg.arbitration_id == PING:
            bus.send(can.Message(arbitration_id=ECHO, data=bytes([tag]) + bytes(msg.data), is_extended_id=False))


def main() -> None:
    mode, channel, arg = sys.argv[1], sys.argv[2], int(sys.argv[3])
    bus = can.Bus(interface="zenoh", channel=channel)
    try:
        print("ready", flush=True)
        (burst if mode == "burst" else echo)(bus, arg)
    except KeyboardInterrupt:
        pass
    finally:
        bus.shutdown()


if __name__ == "__main__":
    main()
