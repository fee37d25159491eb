"""The runs of ``hil tune`` and their cost: sea states, seeds, the gain-margin runs, and the
cost c_s of one run's summary (see :mod:`hil.tools.tune`)."""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from hil.core.params import ConfigError
from hil.core.toml_tables import merge_overrides

__all__ = ["DEFAULT_SEAS", "FAILED_COST", "FEEDBACK_KEYS", "Scenario", "parse_ints", "parse_seas", "scenario_cost",
           "scenario_raw", "scenarios_for", "sea_label"]

FAILED_COST = 10.0
"""Cost of a scenario whose run failed (non-finite figures, or the model raised)."""

@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: a sea state (``[sea]`` overrides), a seed, a duration."""

    sea: tuple[tuple[str, Any], ...]
    seed: int
    duration_s: float
    gain_scale: float = 1.0
    """Every feedback gain (FEEDBACK_KEYS) of the candidate times this: the gain-margin runs."""

    @property
    def label(self) -> str:
        return sea_label(dict(self.sea)) + (f" gains x{self.gain_scale:g}" if self.gain_scale != 1.0 else "")


FEEDBACK_KEYS = ("kp_task_1_s", "kd_task", "pi_kp_1_m_s", "pi_ki_1_m")
"""The feedback gains a gain-margin run scales (not the feed-forward or the null-space gain)."""


DEFAULT_SEAS: tuple[dict[str, Any], ...] = (
    {"significant_height_m": 2.0, "mean_period_s": 7.0, "spectrum": "pm"},
    {"significant_height_m": 2.5, "mean_period_s": 8.0, "spectrum": "pm"},
    {"significant_height_m": 3.0, "mean_period_s": 9.0, "spectrum": "jonswap"},
)
"""Default sea states: the H = 2-3 m, T = 7-9 s, the shipped one in the middle."""


def sea_label(sea: dict[str, Any]) -> str:
    return (f"H={sea.get('significant_height_m', '?'):g} m T={sea.get('mean_period_s', '?'):g} s "
            f"{sea.get('spectrum', 'pm')}")


def parse_seas(text: str) -> list[dict[str, Any]]:
    """``H:T[:spectrum],...`` (m, s, pm|jonswap) -> ``[sea]`` override tables."""
    out = []
    for part in text.split(","):
        bits = part.strip().split(":")
        if not part.strip():
            continue
        if len(bits) not in (2, 3):
            raise ConfigError(f"tune.seas: {part!r} must be H:T or H:T:spectrum")
        try:
            h, t = float(bits[0]), float(bits[1])
        except ValueError:
            raise ConfigError(f"tune.seas: {part!r}: H and T must be numbers") from None
        spec = bits[2] if len(bits) == 3 else "pm"
        out.append({"significant_height_m": h, "mean_period_s": t, "spectrum": spec})
    if not out:
        raise ConfigError("tune.seas: no sea state")
    return out


def parse_ints(text: str, what: str) -> list[int]:
    try:
        vals = [int(p) for p in text.split(",") if p.strip()]
    except ValueError:
        raise ConfigError(f"tune.{what}: {text!r} must be comma-separated integers") from None
    if not vals or any(v < 0 for v in vals):
        raise ConfigError(f"tune.{what}: {text!r} must name at least one seed >= 0")
    return vals


def scenarios_for(seas: Sequence[dict[str, Any]], seeds: Sequence[int], duration_s: float,
                  gain_scale: float = 1.0) -> list[Scenario]:
    """Every (sea state, seed) pair, sea-state-major."""
    return [Scenario(tuple(sorted(sea.items())), int(seed), float(duration_s), float(gain_scale))
            for sea in seas for seed in seeds]


def scenario_raw(raw: dict[str, Any], sc: Scenario) -> dict[str, Any]:
    """The raw configuration of one run: sea state, seed, duration, and the gain-margin scaling."""
    over: dict[str, Any] = {"sea": dict(sc.sea), "sim": {"seed": sc.seed, "duration_s": sc.duration_s}}
    if sc.gain_scale != 1.0:
        c = raw["controller"]
        g = sc.gain_scale
        over["controller"] = {
            "kp_task_1_s": g * c["kp_task_1_s"], "kd_task": min(1.0, g * c["kd_task"]),
            "pi_kp_1_m_s": [g * v for v in c["pi_kp_1_m_s"]], "pi_ki_1_m": [g * v for v in c["pi_ki_1_m"]]}
    return merge_overrides(raw, over)


def scenario_cost(summary: dict | None, margin_m: Sequence[float], max_saturation: float,
                  w_sat: float = 1.0, w_lim: float = 1.0) -> float:
    """c_s of the module docstring for one run's summary (None or non-finite: FAILED_COST)."""
    if summary is None:
        return FAILED_COST
    ratio = summary.get("error_ratio", math.nan)
    sat = summary.get("spool_saturated_frac", math.nan)
    margins = summary.get("min_limit_margin", [math.nan] * 3)
    if not (math.isfinite(ratio) and math.isfinite(sat) and all(math.isfinite(m) for m in margins)):
        return FAILED_COST
    cost = min(ratio, 1.0)
    cost += w_sat * max(0.0, sat - max_saturation)
    for need, have in zip(margin_m, margins):
        if need > 0.0:
            cost += w_lim * max(0.0, need - have) / need
        elif have < 0.0:
            cost += w_lim * 1.0
    return cost
