"""A one-line text progress bar on stderr (no dependency).

On a terminal the line is redrawn in place (``\\r``) at most every 0.1 s. When the
stream is not a terminal (piped to a file or a CI log) a redraw would be a new line
each time, so it writes one plain line at most every ``line_every_s`` (default 5 s)
and one at the end: a 30 s run writes about 7 lines, not 300.
"""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressBar"]


def _is_tty(stream: TextIO) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):       # no isatty, or a closed stream
        return False


class ProgressBar:
    """Call with the fraction done (0..1). On a terminal it redraws at most every
    ``redraw_s`` (0.1 s); otherwise one line at most every ``line_every_s`` (5 s) and at
    1.0. ``close()`` ends the line (terminal) or writes the last line (not yet written)."""

    def __init__(self, label: str, enabled: bool = True, stream: TextIO | None = None, width: int = 30,
                 redraw_s: float = 0.1, line_every_s: float = 5.0, clock=time.monotonic) -> None:
        self.label = label
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.tty = _is_tty(self.stream)
        self.width = width
        self.min_gap_s = redraw_s if self.tty else line_every_s
        self._clock = clock
        self._t0 = clock()
        self._last = -float("inf")
        self._done = False
        self._frac = 0.0
        self.writes = 0

    def _text(self, frac: float, now: float) -> str:
        n = int(self.width * min(max(frac, 0.0), 1.0))
        elapsed = now - self._t0
        eta = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
        return (f"{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * frac:5.1f} % "
                f"{elapsed:6.1f} s elapsed, {eta:6.1f} s left")

    def __call__(self, frac: float) -> None:
        if not self.enabled or self._done:
            return
        self._frac = frac
        now = self._clock()
        final = frac >= 1.0
        if not final and now - self._last < self.min_gap_s:
            return
        self._last = now
        self._done = final and not self.tty      # a file gets the 100 % line once
        self.writes += 1
        self.stream.write(("\r" if self.tty else "") + self._text(frac, now) + ("" if self.tty else "\n"))
        self.stream.flush()

    def close(self) -> None:
        if not self.enabled:
            return
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
        elif not self._done:
            self._done = True
            self.writes += 1
            self.stream.write(self._text(self._frac, self._clock()) + "\n")
            self.stream.flush()
