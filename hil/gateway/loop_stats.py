"""The control loop's timing statistics: each cycle's stages, lateness, compute and MRU age in
preallocated ring buffers, and their percentiles outside the cycle.
"""

from __future__ import annotations

from array import array

import numpy as np

__all__ = ["COMPUTE_FROM", "COMPUTE_TO", "STAGES", "LoopStats"]


#: the stages of one cycle, in order, each timed every cycle (LoopStats.stage):
#: sync = start_cycle (SYNC and master heartbeat out), telemetry = the state sample of the
#: cycle before built, encoded and handed to the publisher (every telemetry_hz-th cycle, 0
#: otherwise), wait = waiting for the cycle's inputs, read = receive and decode, checks =
#: conditioning, velocity estimate, commands and fault checks, law = the tool-point law,
#: write = encode and send the valve commands.
#: The sample goes out right after SYNC because the cycle's TPDOs need the wire for at least
#: its floor (``hil busload``: 855 us for SYNC and the TPDOs of the shipped layout at 1 Mbit/s)
#: before they can all be in: there it costs the cycle nothing, where after ``write`` it came
#: on top of the cycle, and often past the next deadline.
STAGES = ("sync", "telemetry", "wait", "read", "checks", "law", "write")
COMPUTE_FROM, COMPUTE_TO = STAGES.index("read"), STAGES.index("write") + 1
"""The cycle's compute is ``ts[COMPUTE_TO] - ts[COMPUTE_FROM]`` of its stage boundaries:
read .. write, the work between the inputs and the valves."""


class LoopStats:
    """Per-cycle timing in preallocated ring buffers (seconds), plus counters."""

    def __init__(self, size: int = 65536) -> None:
        self.size = size
        self.lateness = array("d", bytes(8 * size))
        self.compute = array("d", bytes(8 * size))
        self.mru_age = array("d", bytes(8 * size))
        self.stage = {name: array("d", bytes(8 * size)) for name in STAGES}
        self._stage_list = [self.stage[name] for name in STAGES]
        self.n = 0
        self.overruns = 0          # cycles that ended after the next deadline
        self.skipped = 0           # deadlines skipped because of them (>= overruns)
        self.incomplete = 0        # cycles whose inputs were not all there by the collect deadline
        self.nonfinite = 0         # cycles with a non-finite input (its last good value held)
        self.degraded = 0          # cycles with an input missing or non-finite (degraded mode)

    def record(self, lateness: float, compute: float, mru_age: float) -> None:
        i = self.n % self.size
        self.lateness[i] = lateness
        self.compute[i] = compute
        self.mru_age[i] = mru_age
        self.n += 1

    def record_stages(self, t: list[float]) -> None:
        """The cycle's stage boundaries (perf_counter s): ``len(STAGES) + 1`` of them; call
        before :meth:`record` of the same cycle."""
        i = self.n % self.size
        for k, buf in enumerate(self._stage_list):
            buf[i] = t[k + 1] - t[k]

    def _window(self, a: array, last: int | None = None) -> np.ndarray:
        n = min(self.n, self.size)
        if last is not None and last < n:        # the most recent ``last`` entries of the ring
            i = self.n % self.size
            idx = np.arange(i - last, i) % self.size
            return np.frombuffer(a, dtype=float)[idx]
        return np.frombuffer(a, dtype=float)[:n].copy()

    def stages_us(self, last: int | None = None) -> dict[str, dict[str, float]]:
        """p50 and p99 of each stage (us), over the last ``last`` cycles (default: the ring)."""
        out = {}
        for name in STAGES:
            x = self._window(self.stage[name], last)
            out[name] = ({"p50": round(float(np.percentile(x, 50)) * 1e6, 1),
                          "p99": round(float(np.percentile(x, 99)) * 1e6, 1)} if x.size else
                         {"p50": float("nan"), "p99": float("nan")})
        return out

    def summary(self) -> dict:
        """Percentiles over the last ``size`` cycles (computed here, outside the cycle)."""
        lat, comp, age = self._window(self.lateness), self._window(self.compute), self._window(self.mru_age)
        age = age[np.isfinite(age)]

        def pct(x: np.ndarray, p: float, scale: float) -> float:
            return float(np.percentile(x, p) * scale) if x.size else float("nan")

        deadlines = self.n + self.skipped
        return {
            "cycles": self.n,
            "overruns": self.overruns,
            "overrun_frac": self.overruns / self.n if self.n else 0.0,
            "skipped": self.skipped,
            "skipped_frac": self.skipped / deadlines if deadlines else 0.0,
            "incomplete": self.incomplete,
            "nonfinite": self.nonfinite,
            "degraded": self.degraded,
            "loop_lateness_p50_us": pct(lat, 50, 1e6),
            "loop_lateness_p99_us": pct(lat, 99, 1e6),
            "loop_lateness_max_us": float(lat.max() * 1e6) if lat.size else float("nan"),
            "compute_p50_us": pct(comp, 50, 1e6),
            "compute_p99_us": pct(comp, 99, 1e6),
            "mru_age_p50_ms": pct(age, 50, 1e3),
            "mru_age_p99_ms": pct(age, 99, 1e3),
            "stages_us": self.stages_us(),
        }
