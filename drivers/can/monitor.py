"""`cantools monitor` that decodes every iCub motor-control frame, short polling commands included.

    python -m drivers.can.monitor -i zenoh -c james drivers/can/icub_mc.dbc    # cantools monitor's options

A DBC message has one length, and a polling ID carries commands and replies of 1 to 7 bytes:
drivers/can/icub_mc.dbc gives the polling messages their longest command's length, 7, and
`cantools monitor` reports every shorter frame as "N bytes too short" (cantools checks the length
before it decodes; cantools issue #401). This is cantools' own monitor (its screen, keys and
options) with one rule added for multiplexed messages: a frame is as long as its command, i.e. it
ends where the last signal of its multiplexer branch ends (the DBC's little-endian layout), or is
zero-padded to the message's length (as cantools encodes it; a board takes it). A frame of exactly
that length is padded to the message's length and decoded by cantools as before; a frame of any
other length, or padded with nonzero bytes, is a decode error naming both lengths. Other messages
are cantools' business.
"""

from __future__ import annotations

import argparse
import contextlib
import curses
import sys
from typing import Any

import can
from cantools.database.can import Message
from cantools.subparsers import monitor


def frame_length(message: Message, data: bytes) -> int:
    """The length the DBC gives this frame: the message's, or where its multiplexer branch's last signal ends."""
    if not message.is_multiplexed():
        return message.length
    mux = next(s for s in message.signals if s.is_multiplexer)
    code = (int.from_bytes(data, "little") >> mux.start) & ((1 << mux.length) - 1)
    used = [s for s in message.signals if s.multiplexer_ids is None or code in s.multiplexer_ids]
    return -(-max(s.start + s.length for s in used) // 8)


class Monitor(monitor.Monitor):
    """cantools' monitor, holding multiplexed frames to their command's length instead of the message's."""

    def try_update_message(self, raw_message: can.Message) -> monitor.MessageFormattingResult:
        try:
            message = self._dbase.get_message_by_frame_id(raw_message.arbitration_id, raw_message.is_extended_id)
        except KeyError:
            return super().try_update_message(raw_message)
        if not message.is_multiplexed():
            return super().try_update_message(raw_message)
        data = bytes(raw_message.data)
        length = frame_length(message, data)
        if len(data) != length and (len(data) != message.length or any(data[length:])):
            if self._basetime is None:
                self._basetime = raw_message.timestamp
            error = f"{len(data)} bytes, its command has {length}"
            self._update_message_error(raw_message.timestamp - self._basetime, message.name, data, error)
            return monitor.MessageFormattingResult.DecodeError
        # cantools decodes every branch at the message's length: pad past the command's last signal.
        padded = can.Message(
            timestamp=raw_message.timestamp,
            arbitration_id=raw_message.arbitration_id,
            is_extended_id=raw_message.is_extended_id,
            channel=raw_message.channel,
            data=data.ljust(message.length, b"\0"),
        )
        return super().try_update_message(padded)


class _OneParser:
    """Stands in for argparse subparsers, so cantools' `add_subparser` builds this command's parser."""

    def __init__(self) -> None:
        self.parser: argparse.ArgumentParser | None = None

    def add_parser(self, name: str, **kwargs: Any) -> argparse.ArgumentParser:
        kwargs["description"] = __doc__.splitlines()[0]
        self.parser = argparse.ArgumentParser(prog="python -m drivers.can.monitor", **kwargs)
        return self.parser


def main(argv: list[str] | None = None) -> int:
    """Run the monitor with `cantools monitor`'s arguments."""
    one = _OneParser()
    monitor.add_subparser(one)
    args = one.parser.parse_args(sys.argv[1:] if argv is None else argv)
    with contextlib.suppress(KeyboardInterrupt):
        curses.wrapper(lambda stdscr: Monitor(stdscr, args).run())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
