"""A one-line text progress bar on stderr (no dependency)."""

from __future__ import annotations

import sys
import time
from typing import TextIO

__all__ = ["ProgressBar"]


class ProgressBar:
    """Call with the fraction done (0..1); redraws at most every 0.1 s. ``close()`` ends the line."""

    def __init__(self, label: str, enabled: bool = True, stream: TextIO | None = None, width: int = 30) -> None:
        self.label = label
        self.enabled = enabled
        self.stream = stream if stream is not None else sys.stderr
        self.width = width
        self._t0 = time.monotonic()
        self._last = -1.0

    def __call__(self, frac: float) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if frac < 1.0 and now - self._last < 0.1:
            return
        self._last = now
        n = int(self.width * min(max(frac, 0.0), 1.0))
        elapsed = now - self._t0
        eta = elapsed * (1.0 - frac) / frac if frac > 0 else float("nan")
        self.stream.write(f"\r{self.label} [{'#' * n}{'.' * (self.width - n)}] {100 * frac:5.1f} % "
                          f"{elapsed:6.1f} s elapsed, {eta:6.1f} s left")
        self.stream.flush()

    def close(self) -> None:
        if self.enabled:
            self.stream.write("\n")
            self.stream.flush()
