"""The gain space of ``hil tune``: the tunable ``[controller]`` keys, their bounds and the
map of each gain to [0, 1] (log scale for the positive gains) that the search works in."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hil.core.params import ConfigError

__all__ = ["DEFAULT_GAINS", "GAIN_BOUNDS", "PER_JOINT", "Gain", "controller_overrides", "gain_space",
           "gains_from_raw", "round_sig"]


@dataclass(frozen=True)
class Gain:
    """One tuned scalar: ``controller.<key>`` (or its element ``index``), bounds, scale."""

    key: str
    index: int | None
    lo: float
    hi: float
    log: bool

    @property
    def name(self) -> str:
        return self.key if self.index is None else f"{self.key}[{self.index}]"

    def to_unit(self, value: float) -> float:
        v = min(max(value, self.lo), self.hi)
        if self.log:
            return (math.log(v) - math.log(self.lo)) / (math.log(self.hi) - math.log(self.lo))
        return (v - self.lo) / (self.hi - self.lo)

    def from_unit(self, u: float) -> float:
        u = min(max(u, 0.0), 1.0)
        if self.log:
            return math.exp(math.log(self.lo) + u * (math.log(self.hi) - math.log(self.lo)))
        return self.lo + u * (self.hi - self.lo)


GAIN_BOUNDS: dict[str, tuple[float, float, bool]] = {
    # key: (lo, hi, log scale); per-joint keys expand to one gain per joint
    "kp_task_1_s": (0.5, 40.0, True),
    "kd_task": (0.0, 0.5, False),
    "pi_kp_1_m_s": (0.002, 1.0, True),
    "pi_ki_1_m": (0.2, 100.0, True),
    "null_space_gain": (0.001, 0.5, True),
    "ff_weight": (0.7, 1.3, False),
    "velocity_filter_hz": (5.0, 200.0, True),
}
"""Tunable ``[controller]`` keys and their search bounds."""

PER_JOINT = ("pi_kp_1_m_s", "pi_ki_1_m")

DEFAULT_GAINS = ("kp_task_1_s", "kd_task", "pi_kp_1_m_s", "pi_ki_1_m", "null_space_gain", "ff_weight")
"""The default tuned set: 10 scalars (the PI gains per joint)."""


def gain_space(spec: Sequence[str] = DEFAULT_GAINS,
               bounds: dict[str, tuple[float, float]] | None = None) -> list[Gain]:
    """Gains from names: ``kp_task_1_s``, ``pi_ki_1_m`` (all three joints) or ``pi_ki_1_m[1]``.

    ``bounds`` overrides the search bounds of a key (lo, hi). Unknown names raise ConfigError.
    """
    out: list[Gain] = []
    for raw in spec:
        name = raw.strip()
        if not name:
            continue
        index: int | None = None
        key = name
        if name.endswith("]") and "[" in name:
            key, _, idx = name[:-1].partition("[")
            try:
                index = int(idx)
            except ValueError:
                raise ConfigError(f"tune.gains: {name!r}: index must be 0, 1 or 2") from None
            if key not in PER_JOINT or index not in (0, 1, 2):
                raise ConfigError(f"tune.gains: {name!r}: only {', '.join(PER_JOINT)} take an index 0..2")
        if key not in GAIN_BOUNDS:
            raise ConfigError(f"tune.gains: {name!r} is not tunable (known: {', '.join(GAIN_BOUNDS)})")
        lo, hi, log = GAIN_BOUNDS[key]
        if bounds and key in bounds:
            lo, hi = bounds[key]
        if not (hi > lo and (lo > 0.0 or not log)):
            raise ConfigError(f"tune.bounds.{key}: ({lo}, {hi}) must have hi > lo" + (" > 0" if log else ""))
        indices = [index] if index is not None else ([0, 1, 2] if key in PER_JOINT else [None])
        for i in indices:
            g = Gain(key, i, lo, hi, log)
            if any(o.name == g.name for o in out):
                raise ConfigError(f"tune.gains: {g.name} named twice")
            out.append(g)
    if not out:
        raise ConfigError("tune.gains: no gain to tune")
    return out


def gains_from_raw(raw: dict[str, Any], space: Sequence[Gain]) -> list[float]:
    """The current values of the gains in a raw configuration dictionary."""
    c = raw["controller"]
    return [float(c[g.key] if g.index is None else c[g.key][g.index]) for g in space]


def controller_overrides(raw: dict[str, Any], space: Sequence[Gain], values: Sequence[float]) -> dict[str, Any]:
    """``{"controller": {...}}`` setting the gains (per-joint keys as full 3-lists)."""
    c = raw["controller"]
    out: dict[str, Any] = {}
    for g, v in zip(space, values):
        if g.index is None:
            out[g.key] = float(v)
        else:
            lst = out.setdefault(g.key, [float(x) for x in c[g.key]])
            lst[g.index] = float(v)
    return {"controller": out}


def round_sig(x: float, digits: int = 4) -> float:
    """x rounded to ``digits`` significant digits (0 stays 0)."""
    if x == 0.0 or not math.isfinite(x):
        return x
    return float(f"{x:.{digits - 1}e}")
