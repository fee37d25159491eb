"""The MRU conditioning's settings (``[mru.conditioning]`` of the configuration) as a validated
frozen dataclass, SI units; a value out of range raises ConfigError naming the field.

What the settings mean is hil.gateway.mru_conditioning's (docs/mru.md, "Conditioning"): the
feed's latency and white noise (the MRU's own figures, from its datasheet or measured at
commissioning), the wave motion's band and size, which the oscillator bank stands for, and the
MRU's real-time heave filter where it is known.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from hil.core.errors import ConfigError
from hil.core.values import is_int, is_number

__all__ = ["MruConditioning", "conditioning_from_table"]


@dataclass(frozen=True, slots=True)
class MruConditioning:
    """Prediction across the feed's latency and filtering of its noise (off by default: the
    feed used as it comes, predicted forward with its rates)."""

    enabled: bool = False
    latency_s: float = 0.0                  # each sample describes the motion this long before its t_s
    heave_noise_m: float = 0.0              # the feed's white noise std per field
    heave_rate_noise_m_s: float = 0.0
    pitch_noise_rad: float = 0.0
    pitch_rate_noise_rad_s: float = 0.0
    band_rad_s: tuple[float, float] = (0.2, 3.0)   # the wave band the oscillators span
    oscillators: int = 12
    heave_std_m: float = 0.05               # the motion's std in the band (the oscillators' prior)
    pitch_std_rad: float = 0.05
    heave_level_drift_m: float = 0.001      # how far the slow level (a bias, a tilted mounting) may wander
    pitch_level_drift_rad: float = 0.0005   # in an hour
    heave_filter_corner_rad_s: float = 0.0  # the MRU's real-time heave filter, where known (0: not corrected):
    heave_filter_zeta: float = 0.7071067811865476   # s^2 / (s^2 + 2 zeta w_c s + w_c^2), undone per oscillator


def _num(t: dict[str, Any], key: str, lo: float, hi: float, lo_open: bool = False) -> float:
    v = t[key]
    where = f"mru.conditioning.{key}"
    if not is_number(v, finite=True):
        raise ConfigError(f"{where}: {v!r} must be a finite number")
    v = float(v)
    if (lo_open and not v > lo) or (not lo_open and not v >= lo) or not v <= hi:
        raise ConfigError(f"{where}: {v:g} must be in {'(' if lo_open else '['}{lo:g}, {hi:g}]")
    return v


def conditioning_from_table(t: dict[str, Any]) -> MruConditioning:
    """Validate the ``[mru.conditioning]`` table (every key present: the defaults' shape)."""
    known = set(MruConditioning.__slots__)
    for k in t:
        if k not in known:
            raise ConfigError(f"mru.conditioning.{k}: unknown key (known: {', '.join(sorted(known))})")
    if not isinstance(t["enabled"], bool):
        raise ConfigError(f"mru.conditioning.enabled: {t['enabled']!r} must be true or false")
    band = t["band_rad_s"]
    if not isinstance(band, (list, tuple)) or len(band) != 2:
        raise ConfigError(f"mru.conditioning.band_rad_s: {band!r} must be a list of 2 numbers")
    lo = _num({"band_rad_s[0]": band[0]}, "band_rad_s[0]", 0.0, 100.0, lo_open=True)
    hi = _num({"band_rad_s[1]": band[1]}, "band_rad_s[1]", 0.0, 100.0, lo_open=True)
    if not hi > lo:
        raise ConfigError(f"mru.conditioning.band_rad_s: [{lo:g}, {hi:g}] must rise (low edge first)")
    corner = _num(t, "heave_filter_corner_rad_s", 0.0, 100.0)
    if not corner < lo:
        raise ConfigError(f"mru.conditioning.heave_filter_corner_rad_s: {corner:g} must be below the band's low edge "
                          f"mru.conditioning.band_rad_s[0] = {lo:g} (the filter is undone inside the band)")
    n = t["oscillators"]
    if not is_int(n) or not 1 <= n <= 64:
        raise ConfigError(f"mru.conditioning.oscillators: {n!r} must be an integer in [1, 64]")
    return MruConditioning(
        enabled=t["enabled"],
        latency_s=_num(t, "latency_s", 0.0, 0.5),
        heave_noise_m=_num(t, "heave_noise_m", 0.0, 1.0),
        heave_rate_noise_m_s=_num(t, "heave_rate_noise_m_s", 0.0, 1.0),
        pitch_noise_rad=_num(t, "pitch_noise_rad", 0.0, 0.5),
        pitch_rate_noise_rad_s=_num(t, "pitch_rate_noise_rad_s", 0.0, 0.5),
        band_rad_s=(lo, hi),
        oscillators=n,
        heave_std_m=_num(t, "heave_std_m", 0.0, 10.0, lo_open=True),
        pitch_std_rad=_num(t, "pitch_std_rad", 0.0, 1.0, lo_open=True),
        heave_level_drift_m=_num(t, "heave_level_drift_m", 0.0, 10.0, lo_open=True),
        pitch_level_drift_rad=_num(t, "pitch_level_drift_rad", 0.0, 1.0, lo_open=True),
        heave_filter_corner_rad_s=corner,
        heave_filter_zeta=_num(t, "heave_filter_zeta", 0.0, 5.0, lo_open=True),
    )
