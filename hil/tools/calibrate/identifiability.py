"""Can the recording identify each parameter? Direct excitation checks and the Jacobian's 1-sigma.

Before fitting, :func:`excitation_problems` checks the recording itself (a valve never
commanded, a joint that does not move, pressures that never change); :func:`sigma_problems`
checks each parameter's 1-sigma from the information matrix (initial states eliminated,
inverted by :func:`covariance`) against a limit, naming the parameter it trades off
against. :func:`refusal` makes the one :class:`CalibrationError` that names every refused
parameter, its TOML key and the reason.
"""

from __future__ import annotations

import numpy as np

from hil.core.params import Manipulator
from hil.tools.calibrate.recording import Recording, sensor_sigma
from hil.tools.calibrate.specs import CalibrationError, ParamSpec

__all__ = ["covariance", "excitation_problems", "refusal", "sigma_problems"]

_MOVE_MIN = 30.0      # a joint "moves" if its range exceeds this many sensor sigmas
_PRESSURE_MIN = 10.0  # pressures are "excited" if some chamber's range exceeds this many sigmas
_U_MIN = 1e-3         # a valve is "commanded" if |u| exceeds this somewhere


def covariance(info: np.ndarray) -> np.ndarray:
    """inv(info), with null directions of a singular matrix given a huge variance."""
    d = np.sqrt(np.maximum(np.diag(info), 1e-300))
    lam, vec = np.linalg.eigh(info / np.outer(d, d))
    lam = np.maximum(lam, 1e-15 * max(lam.max(), 1e-300))
    return (vec / lam) @ vec.T / np.outer(d, d)


def excitation_problems(rec: Recording, specs: list[ParamSpec], m: Manipulator,
                        rows: slice) -> dict[str, str]:
    """Direct checks of the recording: parameter name -> why it cannot be identified."""
    sig = sensor_sigma(m)
    y, u = rec.y[rows], np.nan_to_num(rec.u[rows])
    units = ("rad", "rad", "m")
    out: dict[str, str] = {}
    for i in range(3):
        span = float(np.ptp(y[:, i]))
        umax = float(np.max(np.abs(u[:, i])))
        still = span < _MOVE_MIN * sig[i]
        why_still = (f"joint {i + 1} does not move (q{i + 1} spans {span:.3g} {units[i]}, "
                     f"{span / sig[i]:.1f} sensor sigmas; at least {_MOVE_MIN:g} needed)")
        for s in specs:
            if s.index != i:
                continue
            if s.group == "valve_flow" and umax < _U_MIN:
                out[s.name] = f"valve {i + 1} is never commanded (max |u{i + 1}_cmd| = {umax:.3g} < {_U_MIN:g})"
            elif s.group in ("valve_flow", "viscous", "coulomb") and still:
                out[s.name] = why_still
    p_span = np.ptp(y[:, 3:9], axis=0) / sig[3:9]
    if float(p_span.max()) < _PRESSURE_MIN:
        for s in specs:
            if s.group == "bulk_modulus":
                out[s.name] = (f"no pressure excitation (no chamber pressure varies by more than "
                               f"{p_span.max():.1f} sensor sigmas; at least {_PRESSURE_MIN:g} needed)")
    return out


def sigma_problems(specs: list[ParamSpec], values: np.ndarray, cov_theta: np.ndarray, scale: np.ndarray,
                   info: np.ndarray, max_rel_sigma: float, when: str) -> dict[str, str]:
    """Jacobian check: parameter name -> why (its 1-sigma exceeds the limit)."""
    sd = np.sqrt(np.maximum(np.diag(cov_theta), 0.0)) * scale
    corr = cov_theta / np.outer(np.sqrt(np.diag(cov_theta)), np.sqrt(np.diag(cov_theta)))
    colnorm = np.sqrt(np.maximum(np.diag(info), 0.0))
    out: dict[str, str] = {}
    for j, s in enumerate(specs):
        ref = abs(values[j]) if values[j] != 0.0 else scale[j]
        rel = sd[j] / ref
        if colnorm[j] <= 1e-9 * max(colnorm.max(), 1e-300):
            out[s.name] = f"it has no effect on the modelled q and pressures of this recording ({when})"
        elif not rel <= max_rel_sigma:
            others = [(abs(corr[j, k]), k) for k in range(len(specs)) if k != j]
            partner = max(others) if others else (0.0, -1)
            msg = (f"its 1-sigma would be {100 * rel:.3g} % of its value ({when}; limit "
                   f"{100 * max_rel_sigma:g} %): the recording hardly excites it")
            if partner[0] > 0.9:
                msg += f", and it trades off against {specs[partner[1]].name} (correlation {corr[j, partner[1]]:+.3f})"
            out[s.name] = msg
    return out


def refusal(problems: dict[str, str], specs: list[ParamSpec], rec: Recording) -> CalibrationError:
    """The one error naming every refused parameter (its TOML key, why) and what to do instead."""
    by_name = {s.name: s for s in specs}
    lines = [f"{by_name[n].path} ({n}): {why}" for n, why in problems.items()]
    keep = [s.name for s in specs if s.name not in problems]
    hint = (f"record with more excitation, or fit the others only (--fit {','.join(keep)})" if keep
            else "record with more excitation")
    msg = (f"{rec.path}: cannot identify {len(problems)} parameter(s) from this recording: "
           + "; ".join(lines) + f". Nothing was fitted: {hint}")
    return CalibrationError(msg, list(problems))
