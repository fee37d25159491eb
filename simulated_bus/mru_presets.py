"""The MRU presets of ``hil platform --mru``: each unit's published accuracy split into the
error terms the model applies, every number with where it comes from.

A preset's error budget (simulated_bus.mru_model applies it; docs/mru.md, "The MRU model"):
- real-time heave: the heave filter (simulated_bus.heave_filter) whose gain and phase error
  |1 - H| reaches the datasheet's 5 % at the datasheet's longest period, plus white noise;
- pitch: the datasheet's roll/pitch accuracy (RMS) split equally in variance between white
  noise and a slow Gauss-Markov bias (sigma_white = sigma_bias = accuracy / sqrt(2): our split);
- rates: white noise; latency; independent dropouts; the output rate.

Sources: Kongsberg Seatex, "5th generation MRU products" (product overview, 2013: roll/pitch
0.01 deg MRU 5+, 0.02 deg MRU 5, 0.08 deg MRU 3; heave 5 cm or 5 % to 25 s, to 18 s for the MRU
3; 200 Hz output) and the MRU 5 / 5+ / 3 datasheets; SBG Systems, Ellipse hardware manual and
knowledge base "Ship motion measurements" (real-time heave computed at 50 Hz from doubly
integrated, high-pass filtered acceleration, 5 cm or 5 %, valid for swell periods up to 15 s
on an Ellipse; roll/pitch 0.05 deg with GNSS aiding). No vendor publishes a heave latency, a
heave noise level or a bias time constant: those numbers are ours, and say so.

The "5 cm" absolute floor of the heave figures is a bound for seagoing heave (metres of
motion), not a noise level: real-time heave is integrated acceleration, smooth from sample to
sample, and its white noise is set at 2 mm (ours; the gateway's own jump check, 20 mm between
samples, assumes a feed that smooth).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from simulated_bus.heave_filter import BUTTERWORTH_ZETA, corner_for_error
from simulated_bus.stewart_legs import PlanarStewart

__all__ = ["PRESETS", "MruPreset", "preset"]

_DEG = math.pi / 180.0
_SPLIT = 1.0 / math.sqrt(2.0)        # accuracy^2 = white^2 + bias^2, split equally (ours)


@dataclass(frozen=True, slots=True)
class MruPreset:
    """One MRU's error terms (SI). ``heave_period_max_s`` None: no heave filter (the platform's
    legs measure position, not acceleration). ``legs``: the ``stewart`` preset's sensors."""

    name: str
    rate_hz: float                       # output rate (Hz)
    latency_s: float                     # each output describes the motion this long before it is sent
    heave_period_max_s: float | None     # the datasheet's longest period for its heave figure (s)
    heave_filter_error: float            # |1 - H(j 2 pi / heave_period_max_s)| (gain and phase together)
    heave_noise_m: float                 # white noise std, heave (m)
    heave_rate_noise_m_s: float          # white noise std, heave rate (m/s)
    pitch_noise_rad: float               # white noise std, pitch (rad)
    pitch_rate_noise_rad_s: float        # white noise std, pitch rate (rad/s)
    pitch_bias_rad: float                # Gauss-Markov bias std, pitch (rad)
    pitch_bias_tau_s: float              # its correlation time (s)
    dropout_prob: float                  # each output lost with this probability
    legs: PlanarStewart | None = None
    controller_period_s: float = 0.0     # legs: the platform controller's step (s), rates differentiated over it
    sources: tuple[tuple[str, str], ...] = ()   # (field, where its number comes from)

    @property
    def heave_corner_rad_s(self) -> float | None:
        """The heave filter's corner (rad/s), from the datasheet's period and error."""
        if self.heave_period_max_s is None:
            return None
        return corner_for_error(self.heave_period_max_s, self.heave_filter_error, BUTTERWORTH_ZETA)

    def pitch_accuracy_rad(self) -> float:
        """The pitch error's total std (white and bias together), rad."""
        return math.hypot(self.pitch_noise_rad, self.pitch_bias_rad)


_KONGSBERG = "Kongsberg Seatex 5th generation MRU products (2013) and the unit's datasheet"
_HEAVE_NOISE = ("heave_noise_m, heave_rate_noise_m_s", "ours: 2 mm and 2 mm/s (real-time heave is integrated "
                                                        "acceleration, smooth from sample to sample)")
_RATE_NOISE = ("pitch_rate_noise_rad_s", "ours: the pitch white noise per second")
_BIAS = ("pitch_bias_tau_s", "ours: 600 s (a MEMS gyro's bias drifts over minutes)")
_DROP = ("dropout_prob", "ours: one output in a thousand lost (UDP on a lab network)")


def _kongsberg(name: str, accuracy_deg: float, period_s: float) -> MruPreset:
    sigma = accuracy_deg * _DEG * _SPLIT
    return MruPreset(
        name=name, rate_hz=200.0, latency_s=0.010, heave_period_max_s=period_s, heave_filter_error=0.05,
        heave_noise_m=0.002, heave_rate_noise_m_s=0.002, pitch_noise_rad=sigma, pitch_rate_noise_rad_s=sigma,
        pitch_bias_rad=sigma, pitch_bias_tau_s=600.0, dropout_prob=0.001,
        sources=(("rate_hz", f"{_KONGSBERG}: output up to 200 Hz"),
                 ("latency_s", "ours: 10 ms (no vendor publishes one; output, UDP and a bridge)"),
                 ("heave_period_max_s, heave_filter_error", f"{_KONGSBERG}: heave 5 cm or 5 % to {period_s:g} s"),
                 ("pitch_noise_rad, pitch_bias_rad", f"{_KONGSBERG}: roll/pitch {accuracy_deg:g} deg RMS, split "
                                                     "equally between white noise and bias (ours)"),
                 _HEAVE_NOISE, _RATE_NOISE, _BIAS, _DROP))


def _ellipse() -> MruPreset:
    sigma = 0.05 * _DEG * _SPLIT
    sbg = "SBG Systems Ellipse hardware manual and knowledge base, ship motion measurements"
    return MruPreset(
        name="ellipse", rate_hz=50.0, latency_s=0.020, heave_period_max_s=15.0, heave_filter_error=0.05,
        heave_noise_m=0.002, heave_rate_noise_m_s=0.002, pitch_noise_rad=sigma, pitch_rate_noise_rad_s=sigma,
        pitch_bias_rad=sigma, pitch_bias_tau_s=600.0, dropout_prob=0.001,
        sources=(("rate_hz", f"{sbg}: real-time heave computed at 50 Hz"),
                 ("latency_s", "ours: 20 ms (half a 50 Hz output period held, transport and a bridge)"),
                 ("heave_period_max_s, heave_filter_error", f"{sbg}: real-time heave 5 cm or 5 %, swell periods up "
                                                            "to 15 s on an Ellipse"),
                 ("pitch_noise_rad, pitch_bias_rad", f"{sbg}: roll/pitch 0.05 deg (GNSS aided), split equally "
                                                     "between white noise and bias (ours)"),
                 _HEAVE_NOISE, _RATE_NOISE, _BIAS, _DROP))


def _stewart() -> MruPreset:
    return MruPreset(
        name="stewart", rate_hz=100.0, latency_s=0.001, heave_period_max_s=None, heave_filter_error=0.0,
        heave_noise_m=0.0, heave_rate_noise_m_s=0.0, pitch_noise_rad=0.0, pitch_rate_noise_rad_s=0.0,
        pitch_bias_rad=0.0, pitch_bias_tau_s=600.0, dropout_prob=0.0, legs=PlanarStewart(), controller_period_s=0.001,
        sources=(("rate_hz", "hil platform's rate (the paper does not give its platform's)"),
                 ("latency_s, controller_period_s", "ours: one cycle of a 1 kHz platform controller"),
                 ("legs", "ours: a lab-sized planar section, 1 um encoders (simulated_bus.stewart_legs)")))


PRESETS: dict[str, MruPreset] = {
    "ideal": MruPreset(name="ideal", rate_hz=100.0, latency_s=0.0, heave_period_max_s=None, heave_filter_error=0.0,
                       heave_noise_m=0.0, heave_rate_noise_m_s=0.0, pitch_noise_rad=0.0, pitch_rate_noise_rad_s=0.0,
                       pitch_bias_rad=0.0, pitch_bias_tau_s=600.0, dropout_prob=0.0,
                       sources=(("all", "the platform's exact motion, as hil platform publishes it without --mru"),)),
    "mru5": _kongsberg("mru5", 0.02, 25.0),
    "mru5plus": _kongsberg("mru5plus", 0.01, 25.0),
    "mru3": _kongsberg("mru3", 0.08, 18.0),
    "ellipse": _ellipse(),
    "stewart": _stewart(),
}
"""The presets by name: ``hil platform --mru NAME``."""


def preset(name: str) -> MruPreset:
    """The preset called ``name``; ValueError naming the choices otherwise."""
    try:
        return PRESETS[name]
    except KeyError:
        raise ValueError(f"--mru: {name!r} is not one of {', '.join(PRESETS)}") from None
