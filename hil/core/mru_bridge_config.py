"""The ``[mru_bridge]`` configuration table: where a real MRU sits on the platform and how its
stream is turned into the gateway's MRU samples (``hil mru-bridge``, and ``hil platform
--format`` writing the same stream). Pure data, validated with errors naming the field.

    [mru_bridge]
    lever_forward_m = 0.0     # from the MRU's monitoring point to the platform's base frame
    lever_starboard_m = 0.0   # origin, in the vessel's axes (forward, starboard, down), m
    lever_down_m = 0.0
    x1_toward = "bow"         # the vessel direction the crane's x1 axis points to
    rate_filter_hz = 5.0      # low-pass cut-off of the rates differentiated from the stream
    rate_filter_coarse_hz = 1.0   # the same for the formats of 1 cm heave steps (em3000, tss1)
    rate_max_gap_s = 0.5      # a longer gap between samples starts the differentiation afresh

The lever arm is the vector from the point the MRU reports its motion at (its monitoring
point: the unit itself, or an output point configured in it) to the origin of the platform's
base frame, about which the paper's h_b and phi_b are defined (eq. 32). ``x1_toward`` says in
which of the vessel's horizontal directions the crane's x1 axis points, and so which of the
MRU's angles is the paper's phi_b and with which sign (docs/mru.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

from hil.core.errors import ConfigError, short_repr
from hil.core.values import is_number

__all__ = ["LEVER_MAX_M", "X1_DIRECTIONS", "MruBridgeSettings", "parse_mru_bridge"]

#: the crane's x1 axis toward one of the vessel's horizontal directions
X1_DIRECTIONS = ("bow", "stern", "port", "starboard")
#: a lever arm longer than this on one vessel is a typing error, not a geometry (m)
LEVER_MAX_M = 200.0


@dataclass(frozen=True, slots=True)
class MruBridgeSettings:
    """The validated ``[mru_bridge]`` table (module docstring); SI units."""

    lever_forward_m: float = 0.0
    lever_starboard_m: float = 0.0
    lever_down_m: float = 0.0
    x1_toward: str = "bow"
    rate_filter_hz: float = 5.0
    rate_filter_coarse_hz: float = 1.0
    rate_max_gap_s: float = 0.5

    @property
    def lever_m(self) -> tuple[float, float, float]:
        """(forward, starboard, down), m."""
        return (self.lever_forward_m, self.lever_starboard_m, self.lever_down_m)


def _number(t: dict[str, Any], key: str) -> float:
    v = t[key]
    if not is_number(v):
        raise ConfigError(f"mru_bridge.{key}: {short_repr(v)} must be a number")
    v = float(v)
    if not math.isfinite(v):
        raise ConfigError(f"mru_bridge.{key}: {v!r} must be finite")
    return v


def parse_mru_bridge(table: dict[str, Any]) -> MruBridgeSettings:
    """The ``[mru_bridge]`` table (already merged over the defaults, so every key is there and of
    the default's type) as :class:`MruBridgeSettings`; ConfigError naming ``mru_bridge.<field>``."""
    default = MruBridgeSettings()
    t = {**{k: getattr(default, k) for k in default.__slots__}, **table}
    levers = {}
    for key in ("lever_forward_m", "lever_starboard_m", "lever_down_m"):
        v = _number(t, key)
        if abs(v) > LEVER_MAX_M:
            raise ConfigError(f"mru_bridge.{key}: {v:g} must be within +-{LEVER_MAX_M:g} m (the lever arm from "
                              "the MRU's monitoring point to the platform's base frame)")
        levers[key] = v
    x1 = t["x1_toward"]
    if x1 not in X1_DIRECTIONS:
        raise ConfigError(f"mru_bridge.x1_toward: {short_repr(x1)} must be one of {', '.join(X1_DIRECTIONS)} (the "
                          "vessel direction of the crane's x1 axis)")
    fc = {}
    for key in ("rate_filter_hz", "rate_filter_coarse_hz"):
        fc[key] = _number(t, key)
        if not 0.0 < fc[key] <= 100.0:
            raise ConfigError(f"mru_bridge.{key}: {fc[key]:g} must be in (0, 100] Hz")
    gap = _number(t, "rate_max_gap_s")
    if not 0.0 < gap <= 60.0:
        raise ConfigError(f"mru_bridge.rate_max_gap_s: {gap:g} must be in (0, 60] s")
    return MruBridgeSettings(x1_toward=x1, rate_max_gap_s=gap, **fc, **levers)
