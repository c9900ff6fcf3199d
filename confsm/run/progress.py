"""Progress on stderr: one line per epoch, and a live line (rewritten in place on a terminal).

`say` writes any other message on a line of its own: it clears the live line first, so that no message
is written over the end of one."""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO

_drawn: Progress | None = None  # the Progress whose live line is on the terminal now


class Progress:
    """Thread-safe; the live line is only drawn on a terminal and at most every `min_interval` s."""

    def __init__(self, enabled: bool = True, stream: TextIO | None = None, min_interval: float = 0.1):
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self._tty = enabled and hasattr(self.stream, "isatty") and self.stream.isatty()
        self._lock = threading.Lock()
        self._last = 0.0
        self._width = 0
        self.min_interval = min_interval

    def live(self, text: str) -> None:
        global _drawn
        if not self._tty:
            return
        now = time.monotonic()
        with self._lock:
            if now - self._last < self.min_interval:
                return
            self._last = now
            self.stream.write("\r" + text.ljust(self._width))
            self._width = len(text)
            self.stream.flush()
            _drawn = self

    def clear(self) -> None:
        """Erase the live line, if one is drawn."""
        with self._lock:
            self._clear()

    def _clear(self) -> None:
        if self._tty and self._width:
            self.stream.write("\r" + " " * self._width + "\r")
            self.stream.flush()
            self._width = 0

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        with self._lock:
            self._clear()
            self.stream.write(text + "\n")
            self.stream.flush()


def clear_live() -> None:
    """Erase whichever live line is on the terminal."""
    drawn = _drawn
    if drawn is not None:
        drawn.clear()


def say(text: str, stream: TextIO | None = None) -> None:
    """Write one message line (to stderr by default), on a line of its own."""
    clear_live()
    print(text, file=stream if stream is not None else sys.stderr, flush=True)
