"""Progress on stderr: one line per epoch, and a live line (rewritten in place on a terminal)."""

from __future__ import annotations

import sys
import threading
import time
from typing import TextIO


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

    def line(self, text: str) -> None:
        if not self.enabled:
            return
        with self._lock:
            if self._tty and self._width:
                self.stream.write("\r" + " " * self._width + "\r")
                self._width = 0
            self.stream.write(text + "\n")
            self.stream.flush()
