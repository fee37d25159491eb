"""``hil calibrate``: fit the uncertain parameters of the rig model to a recording.

The paper's second step (section 4, Figs. 9 and 10): replay the recorded spool
commands and base motion into the time-domain model and adjust its uncertain
parameters until the modelled chamber pressures and joint positions match the
measured ones. The fitted set is configurable; by default

    valve_flow[i]   valve.nominal_flow_m3_s[i]   nominal flow Q_N of valve i (m^3/s)
    bulk_modulus    oil.bulk_modulus_pa          effective bulk modulus (Pa)
    viscous[i]      friction.viscous_n_s_m[i]    viscous friction of cylinder i (N s/m)
    coulomb[i]      friction.coulomb_n[i]        Coulomb friction of cylinder i (N)
    payload         mass.payload_kg              payload mass (kg)

(indices 0-based, as in the TOML lists). Everything else comes from the start
configuration and is held.

Method
------
* The recording is the CSV that ``hil sim --out DIR`` writes (``timeseries.csv``,
  columns of :data:`hil.tools.sim.COLUMNS`), or any CSV with those column names, one row
  per control cycle. Used: the measured q and chamber pressures (fitted), the spool
  commands u (inputs, held over each cycle as the gateway holds them), heave,
  pitch and their rates (the base motion). The base's accelerations are not
  recorded: they come from a Savitzky-Golay derivative of the recorded rates (21
  samples, cubic), which on the shipped sea states is exact to ~1e-5. The spool
  positions are the valves' modelled response to u (their dynamics are not
  fitted) from the first recorded spool position; the recorded ``qd`` columns are
  not used.
* Multiple shooting on short segments. An open-loop replay of a hydraulic arm
  drifts (the joints integrate the valve flow), so the recording is cut into
  segments of ``segment_s`` (default 1 s) and each is replayed from its own initial
  state (q, q_dot and the six pressures, 12 per segment). Those initial states are
  unknowns too, started from the measured values (q_dot from a smoothing
  derivative of q): the measurements at every sample anchor them, so no continuity
  constraint between segments is needed, and the noise of an initial sample cannot
  leak into the parameters. They are solved inside each evaluation (variable
  projection): for given parameters, Gauss-Newton on all segments at once,
  warm-started, with a weak prior on the initial velocities (1-sigma 3 mm/s or
  mrad/s; some are barely observable once the oil column has taken over).
* The model is :class:`simulated_bus.rig.RigModel`'s fixed-step integrator, run by
  :class:`BatchRig` over all segments and all forward-difference perturbations at
  once (numpy arrays instead of Python floats; the same operations, equal to
  ``RigModel.step`` to ~1e-12 relative, tested). One replay, of one segment's
  length with the segments side by side, gives the residual and the Jacobian in
  the parameters and in every segment's initial state.
* ``scipy.optimize.least_squares`` (trust-region reflective, bounds) sees the
  parameters only: its Jacobian is the parameters' columns projected orthogonally
  to each segment's initial-state columns (Kaufman's variable projection). The
  residuals are divided by each sensor's 1-sigma: the encoder quantisation step /
  sqrt(12) for q1, q2; the potentiometer noise and step for q3; the pressure
  transducers' noise and step for the pressures (``[sensors]`` of the start
  configuration), so they are dimensionless and, with the right parameters, have
  RMS about 1. Parameters are fitted as ratios to their start values, bounded to
  [1/10, 10] (friction and payload down to 0).
* 1-sigma confidence: from the projected Jacobian at the solution, J^T J of which
  is the parameters' information with the initial states eliminated (the Schur
  complement of the full J^T J), inverted and scaled by the residual variance per
  degree of freedom.
* Refusal. Before fitting, the recording's excitation is checked directly (a valve
  never commanded, a joint that does not move, pressures that never change), then
  the Jacobian at the start values predicts every parameter's 1-sigma at the
  sensor noise (the information matrix with the initial states eliminated; a
  parameter without effect on the signals has a zero column there): a parameter
  whose predicted 1-sigma exceeds 5 x ``max_rel_sigma`` is refused before the fit
  (the prediction is made at values that may be 30 % off), and after the fit one
  whose 1-sigma, at the fitted values and the actual residual level, exceeds
  ``max_rel_sigma`` (default 2 % of its value). Either way
  :class:`CalibrationError` (a :class:`hil.model.params.ConfigError`) names each such
  parameter, its TOML key and the reason (with the parameter it trades off
  against, if any), and no parameter file is written.

Outputs (in ``out_dir``): ``manipulator_calibrated.toml`` (every table and key of
``hil/data/manipulator.toml``, the fitted ones replaced, with their 1-sigma and
start values as comments: ``hil sim --config`` and :func:`hil.model.params.load_config`
read it), ``fig9_pressures_fit.png`` and ``fig10_joints_fit.png`` (recording
against the model at the start and fitted values), ``calibration.json``; the
residual RMS per signal, in SI units, is printed.

:func:`make_recording` makes a recording from the simulated rig (closed loop,
known parameters, sensor noise and quantisation on q and the pressures) for tests
and ``bench/calibrate.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import re
import sys
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hil.model.params import Config, ConfigError, Manipulator, build_config, merge_overrides, raw_defaults, read_toml

__all__ = [
    "DEFAULT_PARAMS",
    "PARAM_GROUPS",
    "BatchRig",
    "CalibrationError",
    "CalibrationResult",
    "Recording",
    "add_arguments",
    "format_result",
    "load_recording",
    "main_calibrate",
    "make_recording",
    "run_calibrate",
]

DEFAULT_PARAMS: tuple[str, ...] = ("valve_flow", "bulk_modulus", "viscous", "coulomb", "payload")

# group -> (toml table, toml key, Manipulator field, unit, per-valve/cylinder?, may be zero)
PARAM_GROUPS: dict[str, tuple[str, str, str, str, bool, bool]] = {
    "valve_flow": ("valve", "nominal_flow_m3_s", "valve_nominal_flow_m3_s", "m^3/s", True, False),
    "bulk_modulus": ("oil", "bulk_modulus_pa", "bulk_modulus_pa", "Pa", False, False),
    "viscous": ("friction", "viscous_n_s_m", "viscous_n_s_m", "N s/m", True, True),
    "coulomb": ("friction", "coulomb_n", "coulomb_n", "N", True, True),
    "payload": ("mass", "payload_kg", "payload_kg", "kg", False, True),
}

SIGNALS: tuple[str, ...] = ("q1_rad", "q2_rad", "q3_m", "pa1_pa", "pb1_pa", "pa2_pa", "pb2_pa", "pa3_pa", "pb3_pa")
"""The fitted signals, in the order of the model outputs (recording column names)."""

_BASE_COLUMNS = ("t_s", "heave_m", "pitch_rad", "u1_cmd", "u2_cmd", "u3_cmd")
_H_THETA = 1e-6       # finite-difference step of the parameter ratios
_H_STATE = 1e-3       # ... and of the initial states, in units of their scale
_V_SCALE = 3e-3       # scale and prior 1-sigma of the initial velocities (rad/s, rad/s, m/s)
_PREFIT_FACTOR = 5.0  # before the fit, refuse a parameter whose predicted 1-sigma exceeds this x the limit
_Z_ITER = 5           # at most this many replays to solve the initial states per evaluation
_Z_TOL = 1e-2         # the initial states are solved when their Gauss-Newton step is below this (scaled)
_MOVE_MIN = 30.0      # a joint "moves" if its range exceeds this many sensor sigmas
_PRESSURE_MIN = 10.0  # pressures are "excited" if some chamber's range exceeds this many sigmas
_U_MIN = 1e-3         # a valve is "commanded" if |u| exceeds this somewhere


class CalibrationError(ConfigError):
    """The recording cannot identify a parameter (or is unusable); names it and says why.

    ``params`` lists the refused parameters' names (e.g. ``viscous[1]``).
    """

    def __init__(self, message: str, params: Sequence[str] = ()) -> None:
        super().__init__(message)
        self.params = tuple(params)


# --------------------------------------------------------------------------- parameters


@dataclass(frozen=True)
class ParamSpec:
    """One fitted scalar."""

    name: str            # "viscous[1]"
    group: str
    index: int | None
    table: str
    key: str
    field: str
    unit: str
    may_be_zero: bool

    @property
    def path(self) -> str:
        """Its dotted TOML path, e.g. ``friction.viscous_n_s_m[1]``."""
        return f"{self.table}.{self.key}" + ("" if self.index is None else f"[{self.index}]")

    def get(self, m: Manipulator) -> float:
        v = getattr(m, self.field)
        return float(v if self.index is None else v[self.index])


def parse_params(names: Sequence[str] | str) -> list[ParamSpec]:
    """Parameter specs from group names (``viscous``), single entries (``viscous[1]``) or
    TOML paths (``friction.viscous_n_s_m[1]``); duplicates dropped, canonical order."""
    if isinstance(names, str):
        names = [n for n in names.split(",") if n.strip()]
    by_path = {f"{t}.{k}": g for g, (t, k, *_rest) in PARAM_GROUPS.items()}
    wanted: set[tuple[str, int | None]] = set()
    for raw in names:
        n = raw.strip()
        mt = re.fullmatch(r"([A-Za-z_.0-9]+?)(?:\[(\d+)\])?", n)
        if not mt:
            raise ConfigError(f"calibrate.params: {raw!r} is not a parameter name")
        g, idx = mt.group(1), mt.group(2)
        g = by_path.get(g, g)
        if g not in PARAM_GROUPS:
            raise ConfigError(f"calibrate.params: unknown parameter {raw!r} (known: {', '.join(PARAM_GROUPS)}, "
                              "optionally with [i] for one valve or cylinder)")
        per = PARAM_GROUPS[g][4]
        if idx is None:
            wanted.update((g, i) for i in (range(3) if per else [None]))
        else:
            if not per or int(idx) > 2:
                raise ConfigError(f"calibrate.params: {raw!r}: index out of range"
                                  + ("" if per else f" ({g} is a single value)"))
            wanted.add((g, int(idx)))
    if not wanted:
        raise ConfigError("calibrate.params: no parameter to fit")
    specs = []
    for g, (table, key, fld, unit, per, zero) in PARAM_GROUPS.items():
        for i in (range(3) if per else [None]):
            if (g, i) in wanted:
                specs.append(ParamSpec(g if i is None else f"{g}[{i}]", g, i, table, key, fld, unit, zero))
    return specs


def _with_values(m: Manipulator, specs: Sequence[ParamSpec], values: Sequence[float]) -> Manipulator:
    """``m`` with the fitted scalars replaced."""
    changes: dict[str, Any] = {}
    for s, v in zip(specs, values):
        if s.index is None:
            changes[s.field] = float(v)
        else:
            cur = list(changes.get(s.field, getattr(m, s.field)))
            cur[s.index] = float(v)
            changes[s.field] = tuple(cur)
    return dataclasses.replace(m, **changes)


# --------------------------------------------------------------------------- the batched model


class BatchRig:
    """:meth:`simulated_bus.rig.RigModel.step` over a batch of trajectories at once.

    The same model and the same operations as ``RigModel.step`` (mechanics
    semi-implicit in friction and stop damping, pressures linearly implicit, see
    ``simulated_bus/rig.py``), on numpy arrays: state arrays ``q``, ``w`` (joint
    velocities), ``pa``, ``pb`` have shape ``(3, *batch)``; the fitted parameters
    may differ per trajectory (``kv``, ``visc``, ``coul`` broadcast to ``(3, *batch)``,
    ``beta`` and ``payload`` to ``batch``). The spool is not integrated here: its
    opening (limited to [-1, 1]) after the step's spool update is an input, since it
    does not depend on the fitted parameters. ``tests/test_calibrate.py`` checks it
    against ``RigModel.step``.
    """

    def __init__(self, manip: Manipulator, dt_s: float, batch_ndim: int = 1) -> None:
        from hil.model.geometry import cylinder_length

        m = manip
        self.m = m
        self.dt = dt_s
        self.lev = [(lv.radius_m, lv.pivot_distance_m, lv.psi0_rad) for lv in m.levers]
        self.lmin = [cylinder_length(m.q_min[i], *self.lev[i]) for i in range(2)]
        lmax = [cylinder_length(m.q_max[i], *self.lev[i]) for i in range(2)]
        stroke = [lmax[0] - self.lmin[0], lmax[1] - self.lmin[1], m.q_max[2] - m.q_min[2]]
        shape = (3,) + (1,) * batch_ndim

        def col(v) -> np.ndarray:
            return np.asarray(v, dtype=float).reshape(shape)

        c = m.cylinders
        self.aa = col([x.area_a_m2 for x in c])
        self.ab = col([x.area_b_m2 for x in c])
        self.v0a = col([x.dead_volume_a_m3 for x in c])
        self.v0b = col([x.dead_volume_b_m3 for x in c])
        self.gl = col(m.valve_null_leakage_m3_s_pa)
        self.kst = col(m.stop_stiffness_n_m)
        self.cst = col(m.stop_damping_n_s_m)
        self.qlo = col(m.q_min)
        self.qhi = col(m.q_max)
        self.stroke = col(stroke)
        self.leak0 = self.gl * (m.supply_pa + m.tank_pa)
        # per lever: R^2 + d^2, 2 R d, cos(psi0), sin(psi0)
        self._trig = [(r * r + d * d, 2.0 * r * d, math.cos(p0), math.sin(p0)) for r, d, p0 in self.lev]

    def spool_coefficients(self) -> list[tuple[float, ...]]:
        """The exact ZOH discretisation of each spool (as ``RigModel``): e00, e01, e02, e10, e11, e12."""
        from scipy.linalg import expm

        m = self.m
        out = []
        for i in range(3):
            w = 2.0 * math.pi * m.valve_bandwidth_hz[i]
            z = m.valve_damping_ratio[i]
            a = np.array([[0.0, 1.0, 0.0], [-w * w, -2.0 * z * w, w * w], [0.0, 0.0, 0.0]])
            e = expm(a * self.dt)
            out.append(tuple(float(v) for v in (e[0, 0], e[0, 1], e[0, 2], e[1, 0], e[1, 1], e[1, 2])))
        return out

    def step(self, q: np.ndarray, w: np.ndarray, pa: np.ndarray, pb: np.ndarray, opening: np.ndarray,
             base: Sequence[np.ndarray], kv, beta, visc, coul, payload) -> None:
        """Advance the state arrays in place by one step. ``opening`` (3, ...) spool openings,
        ``base`` = (phi, phi_dot, phi_ddot, a_Ax, a_Ay), each broadcastable to the batch."""
        m = self.m
        dt = self.dt
        l1, l2 = m.link1_m, m.link2_m
        m1, lc1, i1 = m.link1_kg, m.link1_com_m, m.link1_inertia_kg_m2
        m2, lc2, i2 = m.link2_kg, m.link2_com_m, m.link2_inertia_kg_m2
        m3, lc3, i3 = m.telescope_kg, m.link2_m - m.telescope_com_from_tip_m, m.telescope_inertia_kg_m2
        mp = payload
        phi, phid, phidd, aax, aay = base
        cp, sp = np.cos(phi), np.sin(phi)
        gay = aay + 9.81
        gx = cp * aax + sp * gay
        gy = cp * gay - sp * aax
        q1, q2, q3 = q[0], q[1], q[2]
        w1, w2r, w3 = w[0], w[1], w[2]
        c1, s1 = np.cos(q1), np.sin(q1)
        cq2, sq2 = np.cos(q2), np.sin(q2)
        c12 = c1 * cq2 + s1 * sq2          # cos(q1 - q2)
        s12 = s1 * cq2 - c1 * sq2          # sin(q1 - q2)
        iz = i2 + i3
        s3 = lc3 + q3
        s4 = l2 + q3
        k0 = m2 + m3 + mp
        k1 = m2 * lc2 + m3 * s3 + mp * s4
        k2 = m2 * lc2 * lc2 + m3 * s3 * s3 + mp * s4 * s4
        d0 = m3 + mp
        d1 = m3 * s3 + mp * s4
        wa1 = w1 + phid
        wa2 = w1 - w2r + phid
        wa1s = wa1 * wa1
        wa2s = wa2 * wa2
        gn1 = c1 * gy - s1 * gx
        n0 = phidd * l1 * cq2 - l1 * wa1s * sq2 - s12 * gx + c12 * gy
        u0 = -l1 * wa1s * cq2 - phidd * l1 * sq2 + c12 * gx + s12 * gy
        cor = 2.0 * w3 * wa2
        t2 = k1 * n0 + k2 * phidd + d1 * cor
        f1 = (-m1 * lc1 * (gn1 + phidd * lc1) - (i1 + iz) * phidd
              - l1 * (k0 * (gn1 + phidd * l1) + k1 * (wa2s * sq2 + phidd * cq2) + d0 * cor * cq2) - t2)
        f2 = t2 + iz * phidd
        f3 = d1 * wa2s - d0 * u0
        m11 = i1 + m1 * lc1 * lc1 + iz + k0 * l1 * l1 + k2 + 2.0 * l1 * cq2 * k1
        m12 = -iz - k2 - l1 * cq2 * k1
        m13 = -l1 * sq2 * d0
        m22 = iz + k2
        m33 = d0
        # cylinders: geometry, friction, end stops (cylinder coordinates)
        (ra, da, pa0), (rb, db, pb0) = self.lev
        ka, kb_ = self._trig
        # cos and sin of psi = q + psi0 by angle addition
        la = np.sqrt(ka[0] - ka[1] * (c1 * ka[2] - s1 * ka[3]))
        lb = np.sqrt(kb_[0] - kb_[1] * (cq2 * kb_[2] - sq2 * kb_[3]))
        ca = 0.5 * ka[1] * (s1 * ka[2] + c1 * ka[3]) / la
        cb = 0.5 * kb_[1] * (sq2 * kb_[2] + cq2 * kb_[3]) / lb
        xc = np.stack([la - self.lmin[0], lb - self.lmin[1], q3 - m.q_min[2]])
        lever = np.stack([ca, cb, np.ones_like(ca)])
        vel = lever * w
        veps = m.tanh_velocity_m_s
        th = np.tanh(vel / veps)
        force = -visc * vel - coul * th
        slope = visc + coul / veps * (1.0 - th * th)
        pen_lo = self.qlo - q
        pen_hi = q - self.qhi
        lo = pen_lo > 0.0
        hi = pen_hi > 0.0
        if lo.any() or hi.any():
            force = (force + np.where(lo, self.kst * lever * pen_lo - self.cst * vel, 0.0)
                     - np.where(hi, self.kst * lever * pen_hi + self.cst * vel, 0.0))
            slope = slope + np.where(lo | hi, self.cst, 0.0)
        dsl = lever * lever * slope
        tau = lever * (force + pa * self.aa - pb * self.ab)
        b0 = dt * (f1 + tau[0])
        b1 = dt * (f2 + tau[1])
        b2 = dt * (f3 + tau[2])
        a22 = m22 + dt * dsl[1]
        a33 = m33 + dt * dsl[2]
        a11 = m11 + dt * dsl[0]
        y1 = (b0 - m12 * b1 / a22 - m13 * b2 / a33) / (a11 - m12 * m12 / a22 - m13 * m13 / a33)
        w[0] += y1
        w[1] += (b1 - m12 * y1) / a22
        w[2] += (b2 - m13 * y1) / a33
        q += dt * w
        # pressures, linearly implicit; piston displacement over mid-step volumes
        xn = np.stack([np.sqrt(ra * ra + da * da - 2.0 * ra * da * np.cos(q[0] + pa0)) - self.lmin[0],
                       np.sqrt(rb * rb + db * db - 2.0 * rb * db * np.cos(q[1] + pb0)) - self.lmin[1],
                       q[2] - m.q_min[2]])
        v = (xn - xc) * (1.0 / dt)
        xi = np.clip(0.5 * (xn + xc), 0.0, self.stroke)
        ps, pt, dptr = m.supply_pa, m.tank_pa, m.laminar_dp_pa
        pos = opening >= 0.0
        k = kv * np.abs(opening)
        qa, sa = _orifice(k, np.where(pos, ps - pa, pa - pt), dptr)
        qb, sb = _orifice(k, np.where(pos, pb - pt, ps - pb), dptr)
        gl = self.gl
        qa = np.where(pos, qa, -qa) + (self.leak0 - 2.0 * gl * pa) - self.aa * v
        qb = np.where(pos, -qb, qb) + (self.leak0 - 2.0 * gl * pb) + self.ab * v
        kb = dt * beta
        c_a = kb / (self.v0a + self.aa * xi)
        c_b = kb / (self.v0b + self.ab * (self.stroke - xi))
        pcav = m.cavitation_pa
        np.maximum(pa + c_a * qa / (1.0 + c_a * (sa + 2.0 * gl)), pcav, out=pa)
        np.maximum(pb + c_b * qb / (1.0 + c_b * (sb + 2.0 * gl)), pcav, out=pb)


def _orifice(k: np.ndarray, dp: np.ndarray, dptr: float) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised :func:`simulated_bus.hydraulics.orifice`: flow and dQ/d(dp) (>= 0)."""
    a = np.abs(dp)
    turb = a >= dptr
    r = np.sqrt(np.maximum(a, dptr))
    g = k * (1.0 / math.sqrt(dptr))
    return np.where(turb, np.copysign(k * r, dp), g * dp), np.where(turb, 0.5 * k / r, g)


# --------------------------------------------------------------------------- recordings


@dataclass
class Recording:
    """What the fit uses of a recording (SI, one row per control cycle)."""

    path: Path
    t_s: np.ndarray          # (N,)
    dt_s: float
    y: np.ndarray            # (N, 9) measured SIGNALS: q1, q2, q3, pa1, pb1, ..., pb3
    u: np.ndarray            # (N, 3) spool commands
    heave_m: np.ndarray
    heave_rate_m_s: np.ndarray
    pitch_rad: np.ndarray
    pitch_rate_rad_s: np.ndarray
    spool: np.ndarray | None  # (N, 3) reported spool positions, if recorded


def load_recording(path: str | Path) -> Recording:
    """Read a recording: ``timeseries.csv`` of ``hil sim --out DIR`` (or that directory)."""
    from hil.tools.report import read_csv

    p = Path(path)
    if p.is_dir():
        p = p / "timeseries.csv"
    try:
        data, cols = read_csv(p)
    except OSError as exc:
        raise CalibrationError(f"{p}: cannot read ({exc.strerror})") from None
    except ValueError as exc:
        raise CalibrationError(f"{p}: not a recording CSV ({exc})") from None
    need = list(_BASE_COLUMNS) + list(SIGNALS)
    missing = [c for c in need if c not in cols]
    if missing:
        raise CalibrationError(f"{p}: recording lacks the column(s) {', '.join(missing)} "
                               "(the CSV of `hil sim --out DIR` has them)")
    if len(data) < 50:
        raise CalibrationError(f"{p}: recording too short ({len(data)} rows)")

    def col(name: str) -> np.ndarray:
        return data[:, cols.index(name)].astype(float)

    used = need + [c for c in ("heave_rate_m_s", "pitch_rate_rad_s") if c in cols]
    for name in used:
        bad = np.flatnonzero(~np.isfinite(col(name)))
        if len(bad):
            raise CalibrationError(f"{p}: column {name} is not finite at row {bad[0] + 1} (and {len(bad) - 1} more)")
    t = col("t_s")
    dts = np.diff(t)
    dt = float(np.median(dts))
    if not dt > 0 or np.max(np.abs(dts - dt)) > 1e-3 * dt + 1e-9:
        raise CalibrationError(f"{p}: rows must be evenly spaced in t_s (one per control cycle); "
                               f"steps range {dts.min():.6g}..{dts.max():.6g} s")
    y = np.stack([col(c) for c in SIGNALS], axis=1)
    u = np.stack([col(f"u{i + 1}_cmd") for i in range(3)], axis=1)
    heave, pitch = col("heave_m"), col("pitch_rad")
    hd = col("heave_rate_m_s") if "heave_rate_m_s" in cols else _derivative(heave, dt, 1)
    phid = col("pitch_rate_rad_s") if "pitch_rate_rad_s" in cols else _derivative(pitch, dt, 1)
    spool = (np.stack([col(f"spool{i + 1}") for i in range(3)], axis=1)
             if all(f"spool{i + 1}" in cols for i in range(3)) else None)
    return Recording(p, t, dt, y, u, heave, hd, pitch, phid, spool)


def _derivative(x: np.ndarray, dt: float, order: int = 1) -> np.ndarray:
    """Savitzky-Golay derivative (21 samples, cubic), exact for cubics, smoothing noise."""
    from scipy.signal import savgol_filter

    n = len(x)
    win = min(21, n if n % 2 else n - 1)
    if win < 5:
        return np.gradient(x, dt) if order == 1 else np.gradient(np.gradient(x, dt), dt)
    return savgol_filter(x, win, min(3, win - 1), deriv=order, delta=dt, mode="interp")


def base_motion(rec: Recording, base_offset_m: float) -> np.ndarray:
    """(N, 5): the rig's base input (phi, phi_dot, phi_ddot, a_Ax, a_Ay) per row, the
    accelerations from the derivative of the recorded rates (see :mod:`simulated_bus.platform`)."""
    phi, phid = rec.pitch_rad, rec.pitch_rate_rad_s
    phidd = _derivative(phid, rec.dt_s)
    hdd = _derivative(rec.heave_rate_m_s, rec.dt_s)
    e = base_offset_m
    c, s = np.cos(phi), np.sin(phi)
    ax = e * (c * phid**2 + s * phidd)
    ay = hdd + e * (s * phid**2 - c * phidd)
    return np.stack([phi, phid, phidd, ax, ay], axis=1)


def spool_openings(u: np.ndarray, manip: Manipulator, dt_s: float, n_sub: int,
                   spool0: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """(N * n_sub, 3): each valve's opening after each rig step's spool update, the
    commands held over their cycle, the spools at ``spool0`` and at rest at row 0."""
    coeffs = BatchRig(manip, dt_s).spool_coefficients()
    n = len(u)
    out = np.empty((n * n_sub, 3))
    uc = np.nan_to_num(np.clip(u, -1.0, 1.0))
    for i in range(3):
        e00, e01, e02, e10, e11, e12 = coeffs[i]
        xs, vs = float(spool0[i]), 0.0
        col = np.empty(n * n_sub)
        j = 0
        for ui in uc[:, i].tolist():
            for _ in range(n_sub):
                xs, vs = e00 * xs + e01 * vs + e02 * ui, e10 * xs + e11 * vs + e12 * ui
                col[j] = xs
                j += 1
        out[:, i] = col
    return np.clip(out, -1.0, 1.0)


def sensor_sigma(m: Manipulator) -> np.ndarray:
    """(9,) each fitted signal's measurement 1-sigma (SI): quantisation step / sqrt(12)
    combined with the Gaussian noise of ``[sensors]`` (see :mod:`simulated_bus.sensors`)."""
    from simulated_bus.sensors import INT16_FULL_SCALE

    enc = 2.0 * math.pi / m.encoder_counts_per_rev / math.sqrt(12.0)
    pot = math.hypot(m.pot_noise_m, m.pot_range_m / INT16_FULL_SCALE / math.sqrt(12.0))
    pres = math.hypot(m.pressure_noise_pa, m.pressure_range_pa / INT16_FULL_SCALE / math.sqrt(12.0))
    return np.array([enc, enc, pot] + [pres] * 6)


def make_recording(cfg: Config, duration_s: float, seed: int, out_csv: str | Path) -> Path:
    """Run the simulated rig under the closed loop (:func:`hil.tools.sim.run_sim`, parameters of
    ``cfg``, sea state and sensor noise seeded by ``seed``) and write its time series as
    a recording: the CSV of ``hil sim --out``, with the measured columns (q1-q3 and the
    six chamber pressures) replaced by sensor readings (:class:`SensorModel`:
    encoder counts, potentiometer and pressure ADC steps, seeded Gaussian noise).
    Returns the CSV's path."""
    from hil.tools.report import write_csv
    from hil.tools.sim import COLUMNS, run_sim
    from simulated_bus.sensors import SensorModel

    run = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, duration_s=float(duration_s), seed=int(seed)))
    res = run_sim(run)
    data = res.data.copy()
    ci = [COLUMNS.index(c) for c in SIGNALS]
    sens = SensorModel(cfg.manipulator, seed=int(seed) + 7_654_321)
    x = [0.0] * 12
    for row in data:
        x[0:3] = row[ci[0:3]].tolist()
        x[6:12] = row[ci[3:9]].tolist()
        q, p = sens.measure(x)
        row[ci[0:3]] = q
        row[ci[3:9]] = p[:6]
    out = Path(out_csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out, data, COLUMNS)
    return out


# --------------------------------------------------------------------------- the fit


class _Problem:
    """Residuals and Jacobian of the multiple-shooting fit, by variable projection.

    Unknowns: theta (ng), the parameters over their scale (start values), and per
    segment its initial state z (12: q, q_dot, the six pressures), as (state -
    measured) / z_scale. Residual rows are ordered (segment, sample, signal); a
    segment's rows depend on theta and on its own z only. For each theta the
    segments' z are solved by Gauss-Newton (small, nearly linear, all segments at
    once), so the outer problem, the one ``least_squares`` sees, has the ng
    parameters only; its Jacobian is the parameters' columns projected orthogonally
    to the segment's state columns (Kaufman's variable projection), and J^T J of it
    is the parameters' information with the initial states eliminated.
    Every replay is one :class:`BatchRig` run of all segments and all forward-
    difference perturbations (1 + ng + 12 trajectories per segment).
    """

    def __init__(self, manip: Manipulator, specs: list[ParamSpec], rec: Recording, rig_dt_s: float,
                 segment_rows: int, n_segments: int, ftol: float = 1e-6) -> None:
        self.m = manip
        self.ftol = ftol
        self.specs = specs
        self.ng = len(specs)
        self.L = segment_rows
        self.S = n_segments
        self.n_sub = n_sub = round(rec.dt_s / rig_dt_s)
        self.rig = BatchRig(manip, rig_dt_s, batch_ndim=2)
        n = self.L * self.S
        rows = np.arange(n).reshape(self.S, self.L)   # segment s covers rows s*L .. s*L+L-1
        base = base_motion(rec, manip.base_offset_m)[:n]
        spool0 = rec.spool[0] if rec.spool is not None else (0.0, 0.0, 0.0)
        op = spool_openings(rec.u[:n], manip, rig_dt_s, n_sub, spool0)
        # per row of a segment: base (5, 1, S); per rig step of a segment: opening (3, 1, S)
        self.base = np.ascontiguousarray(base[rows].transpose(1, 2, 0)[:, :, None, :])
        op = op.reshape(n, n_sub, 3)[rows]                            # (S, L, n_sub, 3)
        self.op = np.ascontiguousarray(op.transpose(1, 2, 3, 0)[:, :, :, None, :])  # (L, n_sub, 3, 1, S)
        self.sigma = sensor_sigma(manip)
        self.meas = rec.y[rows]                                       # (S, L, 9)
        # reference initial states: measured q and p, q_dot from a smoothing derivative
        qd = np.stack([_derivative(rec.y[:, i], rec.dt_s) for i in range(3)], axis=1)
        first = rows[:, 0]
        self.z_ref = np.concatenate([rec.y[first, 0:3], qd[first], rec.y[first, 3:9]], axis=1)  # (S, 12)
        self.z_scale = np.concatenate([self.sigma[0:3], [_V_SCALE] * 3, self.sigma[3:9]])
        self.scale = np.array([self._scale(s) for s in specs])
        self.fixed = {
            "kv": np.array([manip.valve_gain(i) for i in range(3)]),
            "beta": manip.bulk_modulus_pa,
            "visc": np.array(manip.viscous_n_s_m, dtype=float),
            "coul": np.array(manip.coulomb_n, dtype=float),
            "payload": manip.payload_kg,
        }
        self.n_replays = 0
        self.sim_s = 0.0
        self.inner: list[int] = []   # Gauss-Newton iterations of the initial states per evaluation
        self.z_warm = np.zeros((self.S, 12))
        self._theta_warm: np.ndarray | None = None
        self._dz_dtheta: np.ndarray | None = None
        self._best = math.inf
        self._cache: dict[str, Any] = {}

    def _scale(self, s: ParamSpec) -> float:
        v = s.get(self.m)
        if v > 0.0:
            return v
        # a zero start value: scale by the shipped default's magnitude
        default = s.get(build_config(raw_defaults()).manipulator)
        return default if default > 0.0 else 1.0

    # ---- model
    def _param_arrays(self, theta_phys: np.ndarray):
        """theta_phys (P, ng) -> kv, beta, visc, coul, payload broadcastable arrays."""
        P = theta_phys.shape[0]
        f = self.fixed
        kv = np.repeat(f["kv"][:, None], P, axis=1)
        visc = np.repeat(f["visc"][:, None], P, axis=1)
        coul = np.repeat(f["coul"][:, None], P, axis=1)
        beta = np.full(P, float(f["beta"]))
        payload = np.full(P, float(f["payload"]))
        for j, s in enumerate(self.specs):
            col = theta_phys[:, j]
            if s.group == "valve_flow":
                kv[s.index] = col / math.sqrt(self.m.valve_nominal_dp_pa[s.index])
            elif s.group == "viscous":
                visc[s.index] = col
            elif s.group == "coulomb":
                coul[s.index] = col
            elif s.group == "bulk_modulus":
                beta = col.copy()
            elif s.group == "payload":
                payload = col.copy()
        return kv[:, :, None], beta[:, None], visc[:, :, None], coul[:, :, None], payload[:, None]

    def simulate(self, theta_phys: np.ndarray, z_state: np.ndarray) -> np.ndarray:
        """Replay every segment for every parameter row: theta_phys (P, ng), z_state (P, S, 12)
        (physical initial states) -> outputs (L, 9, P, S) at the segment's rows."""
        t0 = time.perf_counter()
        kv, beta, visc, coul, payload = self._param_arrays(theta_phys)
        zs = np.moveaxis(z_state, 2, 0)                   # (12, P, S)
        q = zs[0:3].copy()
        w = zs[3:6].copy()
        pa = zs[6:12:2].copy()
        pb = zs[7:12:2].copy()
        L, n_sub = self.L, self.n_sub
        out = np.empty((L, 9) + q.shape[1:])
        step = self.rig.step
        for k in range(L):
            out[k, 0:3] = q
            out[k, 3:9:2] = pa
            out[k, 4:9:2] = pb
            if k == L - 1:
                break
            b = self.base[k]
            base = (b[0], b[1], b[2], b[3], b[4])
            for j in range(n_sub):
                step(q, w, pa, pb, self.op[k, j], base, kv, beta, visc, coul, payload)
        self.n_replays += 1
        self.sim_s += time.perf_counter() - t0
        return out

    def states(self, z: np.ndarray) -> np.ndarray:
        """Physical initial states (S, 12) from normalised z."""
        return self.z_ref + z * self.z_scale

    def _linearise(self, theta: np.ndarray, z: np.ndarray):
        """One batched replay at (theta, z): residual r (S, L*9) and the forward-difference
        Jacobians Jt (S, L*9, ng) in theta and Jz (S, L*9, 12) in z."""
        ng, S, L = self.ng, self.S, self.L
        P = 1 + ng + 12
        th = np.repeat((theta * self.scale)[None, :], P, axis=0)
        th[1:ng + 1] += np.diag(_H_THETA * self.scale)
        zz = np.repeat(self.states(z)[None], P, axis=0)
        for c in range(12):
            zz[1 + ng + c, :, c] += _H_STATE * self.z_scale[c]
        y = self.simulate(th, zz)                                          # (L, 9, P, S)
        r = ((y[:, :, 0, :].transpose(2, 0, 1) - self.meas) / self.sigma).reshape(S, L * 9)
        h = np.concatenate([[_H_THETA] * ng, [_H_STATE] * 12])
        d = (y[:, :, 1:, :] - y[:, :, :1, :]) / h[None, None, :, None] / self.sigma[None, :, None, None]
        d = d.transpose(3, 0, 1, 2).reshape(S, L * 9, ng + 12)
        return r, d[:, :, :ng], d[:, :, ng:]

    def evaluate(self, theta: np.ndarray) -> dict[str, Any]:
        """Solve the segments' initial states for theta and return the residual, the projected
        Jacobian and the states; cached per theta.

        Gauss-Newton over all segments at once, warm-started from the best states so far,
        each segment backtracking on its own when a step does not lower its cost. The
        initial velocities carry a weak prior (their smoothed-derivative estimate, 1-sigma
        _V_SCALE): over a segment some are barely observable (the telescope's, once the
        oil column has taken over), and the prior keeps them from wandering through the
        Coulomb friction's tanh. The prior's rows are part of the residual.
        """
        key = theta.tobytes()
        if self._cache.get("key") == key:
            return self._cache
        S = self.S
        prior = np.zeros(12)
        prior[3:6] = 1.0
        jprior = np.broadcast_to(np.diag(prior), (S, 12, 12))

        def linearise(z):
            r, jt, jz = self._linearise(theta, z)
            if not (np.all(np.isfinite(r)) and np.all(np.isfinite(jt)) and np.all(np.isfinite(jz))):
                raise CalibrationError("the model replay diverged (non-finite states): start values too far "
                                       "off, or a recording of another rig")
            r = np.concatenate([r, z * prior], axis=1)
            jt = np.concatenate([jt, np.zeros((S, 12, self.ng))], axis=1)
            jz = np.concatenate([jz, jprior], axis=1)
            return r, jt, jz, 0.5 * np.sum(r * r, axis=1)

        # warm start: the best states so far, moved to first order with theta
        # (dz/dtheta = -(Jz^T Jz)^-1 Jz^T Jt at that point)
        z = self.z_warm.copy()
        if self._dz_dtheta is not None:
            z += self._dz_dtheta @ (theta - self._theta_warm)
        r, jt, jz, cost = linearise(z)
        alpha = np.ones(S)
        for it in range(_Z_ITER):
            # normal equations per segment (12 x 12, well scaled; LAPACK's QR on stacked
            # matrices is pathologically slow under OpenBLAS threading on a busy machine)
            gram = _gram(jz)
            g = (r[:, None, :] @ jz)[:, 0, :]                              # J^T r, (S, 12)
            dz = -np.linalg.solve(gram, g[:, :, None])[:, :, 0]
            pred = -0.5 * np.sum(g * dz, axis=1)
            # solved when a full step would lower the cost by well under the outer tolerance
            # (or by a few hundredths of the noise level: the projected Jacobian is
            # orthogonal to the states, so what is left of them does not bias the
            # parameters' step), or after two failed backtracks
            todo = ((pred > 0.05 / S + 0.1 * self.ftol * cost) & (np.max(np.abs(dz), axis=1) > _Z_TOL)
                    & (alpha > 0.1))
            if not todo.any() or it == _Z_ITER - 1:
                break
            zt = z + np.where(todo, alpha, 0.0)[:, None] * dz
            rt, jtt, jzt, ct = linearise(zt)
            better = todo & (ct < cost)
            z[better], r[better], jt[better], jz[better], cost[better] = (
                zt[better], rt[better], jtt[better], jzt[better], ct[better])
            alpha = np.where(better, 1.0, np.where(todo, 0.25 * alpha, alpha))
        self.inner.append(it + 1)
        sens = np.linalg.solve(gram, jz.transpose(0, 2, 1) @ jt)              # (S, 12, ng)
        jp = jt - jz @ sens
        total = float(np.sum(cost))
        if total < self._best:
            self._best = total
            self.z_warm = z + dz   # with the pending step: a warm start for the next theta
            self._theta_warm = theta.copy()
            self._dz_dtheta = -sens
        self._cache = {"key": key, "r": r.ravel(), "J": jp.reshape(-1, self.ng), "z": z.copy(), "cost": total}
        return self._cache

    def fun(self, theta: np.ndarray) -> np.ndarray:
        return self.evaluate(theta)["r"]

    def jac(self, theta: np.ndarray) -> np.ndarray:
        return self.evaluate(theta)["J"]

    def information(self, theta: np.ndarray) -> np.ndarray:
        """The parameters' information matrix (ng x ng, theta units), initial states eliminated."""
        j = self.jac(theta)
        return j.T @ j

    def outputs(self, theta: np.ndarray) -> np.ndarray:
        """Model outputs (S, L, 9) at theta (with its solved initial states)."""
        z = self.evaluate(theta)["z"]
        y = self.simulate((theta * self.scale)[None, :], self.states(z)[None])
        return y[:, :, 0, :].transpose(2, 0, 1)


def _gram(j: np.ndarray) -> np.ndarray:
    """J^T J per segment, with a relative ridge of 1e-12 against exact singularity."""
    g = j.transpose(0, 2, 1) @ j
    n = g.shape[-1]
    return g + np.eye(n) * (1e-12 * np.trace(g, axis1=1, axis2=2) / n + 1e-300)[:, None, None]


def _covariance(info: np.ndarray) -> np.ndarray:
    """inv(info), with null directions of a singular matrix given a huge variance."""
    d = np.sqrt(np.maximum(np.diag(info), 1e-300))
    lam, vec = np.linalg.eigh(info / np.outer(d, d))
    lam = np.maximum(lam, 1e-15 * max(lam.max(), 1e-300))
    return (vec / lam) @ vec.T / np.outer(d, d)


# --------------------------------------------------------------------------- excitation checks


def _excitation_problems(rec: Recording, specs: list[ParamSpec], m: Manipulator,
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


def _sigma_problems(specs: list[ParamSpec], values: np.ndarray, cov_theta: np.ndarray, scale: np.ndarray,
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


def _refuse(problems: dict[str, str], specs: list[ParamSpec], rec: Recording) -> CalibrationError:
    by_name = {s.name: s for s in specs}
    lines = [f"{by_name[n].path} ({n}): {why}" for n, why in problems.items()]
    keep = [s.name for s in specs if s.name not in problems]
    hint = (f"record with more excitation, or fit the others only (--fit {','.join(keep)})" if keep
            else "record with more excitation")
    msg = (f"{rec.path}: cannot identify {len(problems)} parameter(s) from this recording: "
           + "; ".join(lines) + f". Nothing was fitted: {hint}")
    return CalibrationError(msg, list(problems))


# --------------------------------------------------------------------------- results


@dataclass
class CalibrationResult:
    """The outcome of :func:`run_calibrate` (values in SI units of each parameter)."""

    recording: str
    params: list[str]
    paths: dict[str, str]                  # name -> TOML path
    units: dict[str, str]
    start: dict[str, float]
    fitted: dict[str, float]
    sigma: dict[str, float]                # 1-sigma (same unit as the value)
    correlation: list[list[float]]
    residual_rms: dict[str, float]         # per signal, fitted (SI)
    residual_rms_start: dict[str, float]   # per signal, start values (SI)
    sensor_sigma: dict[str, float]
    pressure_rms_pa: float                 # over all six chambers, fitted
    pressure_rms_start_pa: float
    manipulator: Manipulator = field(repr=False)
    n_segments: int = 0
    segment_s: float = 0.0
    rows_used: int = 0
    rows_total: int = 0
    nfev: int = 0
    njev: int = 0
    model_replays: int = 0
    wall_s: float = 0.0
    status: str = ""
    at_bound: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("manipulator")
        return d


def format_result(r: CalibrationResult) -> str:
    """The printed report: parameters with start, fitted, 1-sigma; residual RMS per signal."""
    lines = [f"hil calibrate: {r.recording}: {r.rows_used} of {r.rows_total} rows in {r.n_segments} segments of "
             f"{r.segment_s:g} s (multiple shooting, initial states fitted)",
             f"{'parameter':<15} {'TOML key':<30} {'start':>12} {'fitted':>12} {'1-sigma':>10} {'':>8}  unit"]
    for n in r.params:
        v, sd = r.fitted[n], r.sigma[n]
        rel = f"{100 * sd / abs(v):.2f} %" if v else ""
        flag = "  (at bound)" if n in r.at_bound else ""
        lines.append(f"{n:<15} {r.paths[n]:<30} {r.start[n]:>12.5g} {v:>12.5g} {sd:>10.3g} {rel:>8}  {r.units[n]}{flag}")
    lines.append(f"{'residual RMS':<15} {'start':>12} {'fitted':>12} {'sensor 1-sigma':>15} {'fitted/sensor':>14}")
    for s in SIGNALS:
        lines.append(f"{s:<15} {r.residual_rms_start[s]:>12.4g} {r.residual_rms[s]:>12.4g} "
                     f"{r.sensor_sigma[s]:>15.4g} {r.residual_rms[s] / r.sensor_sigma[s]:>14.2f}")
    ps = r.sensor_sigma["pa1_pa"]
    lines.append(f"{'pressures (Pa)':<15} {r.pressure_rms_start_pa:>12.4g} {r.pressure_rms_pa:>12.4g} "
                 f"{ps:>15.4g} {r.pressure_rms_pa / ps:>14.2f}")
    lines.append(f"{r.nfev} evaluations, {r.njev} Jacobians, {r.model_replays} batched replays, "
                 f"{r.wall_s:.1f} s; {r.status}")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    """A TOML value (numbers, booleans, strings, lists of those)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return json.dumps(v)


def _round(v: float, sd: float) -> float:
    """v to two significant digits of its 1-sigma (at least 6 of its own)."""
    if v == 0.0 or not math.isfinite(v):
        return v
    digits = max(6, int(math.ceil(math.log10(abs(v)) - math.log10(sd))) + 2) if sd > 0 and math.isfinite(sd) else 9
    return float(f"{v:.{min(digits, 15)}g}")


def write_calibrated_toml(path: Path, raw: dict[str, Any], res: CalibrationResult, specs: list[ParamSpec],
                          header: Sequence[str]) -> None:
    """hil/data/manipulator.toml, line by line, with the values of ``raw`` (the start
    configuration) and the fitted ones replaced: same tables, keys and comments, so the
    file reads like the shipped one and loads wherever a ``--config`` file does."""
    text = resources.files("hil").joinpath("data", "manipulator.toml").read_text(encoding="utf-8")
    shipped = tomllib.loads(text)
    fitted: dict[tuple[str, str], list[ParamSpec]] = {}
    for s in specs:
        fitted.setdefault((s.table, s.key), []).append(s)
    out = [f"# {h}" if h else "#" for h in header]
    table: list[str] = []
    line_re = re.compile(r"^(\s*)([A-Za-z_][A-Za-z_0-9]*)(\s*=\s*)([^#]*?)(\s*)(#.*)?$")
    for line in text.splitlines():
        head = re.match(r"^\s*\[([^\]]+)\]", line)
        if head:
            table = head.group(1).strip().split(".")
            out.append(line)
            continue
        mt = line_re.match(line)
        if not mt or not table:
            out.append(line)
            continue
        indent, key, eq, value_text, gap, comment = mt.groups()
        tname = ".".join(table)
        sv, rv = shipped, raw
        for t in table:
            sv, rv = sv[t], rv[t]
        new = rv[key]
        fs = fitted.get((tname, key))
        notes = []
        if fs:
            new = list(new) if isinstance(new, list) else new
            for s in fs:
                fv, sd, st = res.fitted[s.name], res.sigma[s.name], res.start[s.name]
                if s.index is None:
                    new = _round(fv, sd)
                else:
                    new[s.index] = _round(fv, sd)
                where = "" if s.index is None else f"[{s.index}] "
                rel = f" ({100 * sd / abs(fv):.2g} %)" if fv else ""
                notes.append(f"{where}1-sigma {sd:.2g}{rel}, start {st:.6g}")
        vtext = value_text if new == sv[key] and not fs else _fmt(new)
        if fs:
            was = (comment or "").lstrip("#").strip()
            comment = "# fitted by hil calibrate: " + "; ".join(notes) + (f" | shipped: {was}" if was else "")
            gap = "   "
        elif new != sv[key] and comment:
            comment = comment + " (value from the start configuration)"
        out.append(f"{indent}{key}{eq}{vtext}{gap if comment else ''}{comment or ''}")
    path.write_text("\n".join(out) + "\n", encoding="utf-8")


def _write_plots(out: Path, t: np.ndarray, meas: np.ndarray, fit: np.ndarray, start: np.ndarray,
                 seg_t: np.ndarray, m: Manipulator) -> list[Path]:
    """Fig. 9 (pressures) and Fig. 10 (joints) style: recording against the model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    def bounds(a) -> None:
        for tb in seg_t[1:]:
            a.axvline(tb, color="0.85", linewidth=0.5, zorder=0)

    sig = sensor_sigma(m)

    def residual_panel(a, ks, labels) -> None:
        bounds(a)
        for k, lab in zip(ks, labels):
            a.plot(t, (meas[:, k] - fit[:, k]) / sig[k], linewidth=0.5, label=lab)
        a.axhline(0.0, color="k", linewidth=0.5)
        a.set_ylabel("recorded - model\n(sensor sigmas)")
        a.legend(loc="upper right", fontsize=7, ncol=len(ks))

    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(9, 9), gridspec_kw={"height_ratios": [3, 3, 3, 2]})
    for i in range(3):
        a = ax[i]
        bounds(a)
        for j, (lab, colr) in enumerate((("p_A", "tab:blue"), ("p_B", "tab:red"))):
            k = 3 + 2 * i + j
            a.plot(t, 1e-5 * meas[:, k], color=colr, linewidth=0.8, alpha=0.55, label=f"{lab} recorded")
            a.plot(t, 1e-5 * start[:, k], color=colr, linewidth=0.6, linestyle=":", label=f"{lab} model, start")
            a.plot(t, 1e-5 * fit[:, k], color="k" if j == 0 else "0.35", linewidth=0.8, linestyle="--",
                   label=f"{lab} model, calibrated")
        a.set_ylabel(f"cylinder {i + 1} (bar)")
    ax[0].legend(loc="upper right", fontsize=7, ncol=2)
    residual_panel(ax[3], range(3, 9), [n[:3] for n in SIGNALS[3:]])
    ax[3].set_xlabel("time (s)")
    ax[0].set_title("Chamber pressures: recording vs model (cf. Fig. 9); grey lines: segment starts")
    save(fig, "fig9_pressures_fit.png")

    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(9, 9), gridspec_kw={"height_ratios": [3, 3, 3, 2]})
    names = ("q1 (rad)", "q2 (rad)", "q3 (m)")
    for i in range(3):
        a = ax[i]
        bounds(a)
        a.plot(t, meas[:, i], color="tab:blue", linewidth=0.9, alpha=0.6, label="recorded")
        a.plot(t, start[:, i], color="tab:orange", linewidth=0.7, linestyle=":", label="model, start")
        a.plot(t, fit[:, i], color="k", linewidth=0.8, linestyle="--", label="model, calibrated")
        a.axhline(m.q_min[i], linestyle=":", color="k", linewidth=0.6)
        a.axhline(m.q_max[i], linestyle=":", color="k", linewidth=0.6)
        lo = min(meas[:, i].min(), fit[:, i].min())
        hi = max(meas[:, i].max(), fit[:, i].max())
        pad = 0.15 * (hi - lo) + 1e-6
        a.set_ylim(lo - pad, hi + pad)
        a.set_ylabel(names[i])
    ax[0].legend(loc="upper right", fontsize=7)
    residual_panel(ax[3], range(3), ["q1", "q2", "q3"])
    ax[3].set_xlabel("time (s)")
    ax[0].set_title("Joint positions: recording vs model (cf. Fig. 10); grey lines: segment starts")
    save(fig, "fig10_joints_fit.png")
    return paths


# --------------------------------------------------------------------------- the entry point


def _start_raw(start: Any) -> dict[str, Any]:
    """Start values: None (shipped defaults), a TOML path, or a TOML-shaped dict of overrides."""
    if start is None:
        return raw_defaults()
    if isinstance(start, dict):
        return merge_overrides(raw_defaults(), start)
    return merge_overrides(raw_defaults(), read_toml(start))


def run_calibrate(recording_csv: str | Path, out_dir: str | Path | None,
                  params_to_fit: Sequence[str] | str = DEFAULT_PARAMS,
                  start: str | Path | dict[str, Any] | None = None, *,
                  segment_s: float = 1.0, max_rel_sigma: float = 0.02, max_nfev: int = 30, ftol: float = 1e-6,
                  plots: bool = True, verbose: bool = True,
                  log: Callable[[str], None] | None = None) -> CalibrationResult:
    """Fit ``params_to_fit`` to the recording, starting from ``start``; see the module docstring.

    ``start``: None (shipped defaults), the path of a TOML file like ``hil sim --config``
    takes, or a dict of the same shape; its ``[sensors]`` give the residual scaling.
    ``out_dir`` (None: write nothing) receives ``manipulator_calibrated.toml``, the two
    plots and ``calibration.json``. Raises :class:`CalibrationError` for a recording that
    cannot identify a parameter (naming it), :class:`hil.model.params.ConfigError` for bad
    arguments. Prints the report when ``verbose``.
    """
    from scipy.optimize import least_squares

    wall0 = time.perf_counter()
    say = log if log is not None else (lambda s: print(s, file=sys.stderr, flush=True))
    if not verbose:
        say = lambda s: None  # noqa: E731
    specs = parse_params(params_to_fit)
    raw = _start_raw(start)
    cfg = build_config(raw)
    m = cfg.manipulator
    if not segment_s > 0 or not math.isfinite(segment_s):
        raise ConfigError(f"calibrate.segment_s: {segment_s!r} must be > 0")
    if not max_rel_sigma > 0:
        raise ConfigError(f"calibrate.max_rel_sigma: {max_rel_sigma!r} must be > 0")
    rec = load_recording(recording_csv)
    rig_dt = cfg.sim.rig_step_s
    ratio = rec.dt_s / rig_dt
    if abs(ratio - round(ratio)) > 1e-3 or round(ratio) < 1:
        raise CalibrationError(f"{rec.path}: row spacing {rec.dt_s:g} s is not a multiple of the rig step "
                               f"sim.rig_step_s = {rig_dt:g} s")
    n_rows = len(rec.t_s)
    L = max(2, round(segment_s / rec.dt_s))
    S = n_rows // L
    if S < 1:
        raise CalibrationError(f"{rec.path}: recording ({n_rows * rec.dt_s:.3g} s) shorter than one segment "
                               f"({segment_s:g} s)")
    used = slice(0, S * L)

    problems = _excitation_problems(rec, specs, m, used)
    if problems:
        raise _refuse(problems, specs, rec)

    prob = _Problem(m, specs, rec, rig_dt, L, S, ftol)
    ng = len(specs)
    start_vals = np.array([s.get(m) for s in specs])
    # parameters in units of their start value, within [1/10, 10] (friction and payload down to 0)
    lo = np.array([0.0 if s.may_be_zero else 0.1 for s in specs])
    hi = np.full(ng, 10.0)
    x0 = np.clip(start_vals / prob.scale, lo, hi)
    say(f"hil calibrate: {ng} parameters, {S} segments x {L} rows ({12 * S} initial states solved per evaluation)")
    # identifiability at the start values, at the sensor noise
    info0 = prob.information(x0)
    # (a prediction at parameters that may be 30 % off: refuse only gross cases here, the
    # check at the solution below applies the limit itself)
    problems = _sigma_problems(specs, start_vals, _covariance(info0), prob.scale, info0,
                               _PREFIT_FACTOR * max_rel_sigma, "predicted at the start values and the sensor noise")
    if problems:
        raise _refuse(problems, specs, rec)
    y_start = prob.outputs(x0)
    say(f"  start: cost {prob.evaluate(x0)['cost']:.6g} ({prob.n_replays} replays, {time.perf_counter() - wall0:.1f} s)")
    n_jac = [0]

    def jac(x):
        n_jac[0] += 1
        ev = prob.evaluate(x)
        say(f"  iteration {n_jac[0]}: cost {ev['cost']:.6g}, parameters / start "
            + " ".join(f"{v:.4f}" for v in x) + f"  ({time.perf_counter() - wall0:.1f} s)")
        return ev["J"]

    sol = least_squares(prob.fun, x0, jac=jac, bounds=(lo, hi), method="trf", tr_solver="exact",
                        x_scale="jac", ftol=ftol, xtol=1e-8, gtol=1e-8, max_nfev=max_nfev)
    x = sol.x
    ev = prob.evaluate(x)
    r = ev["r"]
    info = prob.information(x)
    dof = max(1, S * L * 9 + 3 * S - ng - 12 * S)   # data rows + velocity priors - unknowns
    s2 = float(r @ r) / dof
    cov = _covariance(info) * s2
    values = x * prob.scale
    problems = _sigma_problems(specs, values, cov, prob.scale, info, max_rel_sigma,
                               "at the fitted values and the actual residuals")
    if problems:
        raise _refuse(problems, specs, rec)
    y_fit = prob.outputs(x)
    meas = prob.meas

    def rms(y):
        e = (y - meas).reshape(-1, 9)
        return np.sqrt(np.mean(e * e, axis=0))

    rms_fit, rms_start = rms(y_fit), rms(y_start)
    sd = np.sqrt(np.diag(cov)) * prob.scale
    corr = cov / np.outer(np.sqrt(np.diag(cov)), np.sqrt(np.diag(cov)))
    at_bound = [s.name for j, s in enumerate(specs) if sol.active_mask[j] != 0]
    res = CalibrationResult(
        recording=str(rec.path), params=[s.name for s in specs], paths={s.name: s.path for s in specs},
        units={s.name: s.unit for s in specs},
        start={s.name: float(v) for s, v in zip(specs, start_vals)},
        fitted={s.name: float(v) for s, v in zip(specs, values)},
        sigma={s.name: float(v) for s, v in zip(specs, sd)},
        correlation=[[float(c) for c in row] for row in corr],
        residual_rms={n: float(v) for n, v in zip(SIGNALS, rms_fit)},
        residual_rms_start={n: float(v) for n, v in zip(SIGNALS, rms_start)},
        sensor_sigma={n: float(v) for n, v in zip(SIGNALS, prob.sigma)},
        pressure_rms_pa=float(np.sqrt(np.mean(rms_fit[3:] ** 2))),
        pressure_rms_start_pa=float(np.sqrt(np.mean(rms_start[3:] ** 2))),
        manipulator=_with_values(m, specs, values),
        n_segments=S, segment_s=L * rec.dt_s, rows_used=S * L, rows_total=n_rows,
        nfev=int(sol.nfev), njev=int(sol.njev or 0), model_replays=prob.n_replays,
        status=sol.message, at_bound=at_bound,
    )
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        toml_path = out / "manipulator_calibrated.toml"
        header = [
            "Calibrated rig parameters: written by `hil calibrate` (hil/tools/calibrate.py).",
            f"Recording: {rec.path} ({S * L} rows, {S} segments of {L * rec.dt_s:g} s, multiple shooting).",
            "Same shape as hil/data/manipulator.toml: `hil sim --config THIS_FILE` and load_config() read it.",
            "Fitted keys carry their 1-sigma (from the Jacobian, scaled by the residual variance) and start value.",
            "Residual RMS (start -> fitted): " + ", ".join(
                f"{n} {rms_start[k]:.3g} -> {rms_fit[k]:.3g}" for k, n in enumerate(SIGNALS)),
            "",
        ]
        write_calibrated_toml(toml_path, raw, res, specs, header)
        res.files["toml"] = str(toml_path)
        if plots:
            t = rec.t_s[used]
            seg_t = rec.t_s[np.arange(S) * L]
            for p in _write_plots(out, t, meas.reshape(-1, 9), y_fit.reshape(-1, 9), y_start.reshape(-1, 9),
                                  seg_t, m):
                res.files[p.stem] = str(p)
        res.wall_s = time.perf_counter() - wall0
        js = out / "calibration.json"
        res.files["json"] = str(js)
        js.write_text(json.dumps(res.as_dict(), indent=2) + "\n", encoding="utf-8")
    res.wall_s = time.perf_counter() - wall0
    if verbose:
        print(format_result(res))
        for p in res.files.values():
            print(f"wrote {p}")
    return res


# --------------------------------------------------------------------------- command line

DESCRIPTION = (
    "Fits the uncertain parameters of the rig model (valve nominal flows, effective bulk modulus, "
    "viscous and Coulomb friction per cylinder, payload; --fit chooses) to a recording by replaying its "
    "spool commands and base motion into the model on short segments (multiple shooting) and minimising "
    "the joint-position and chamber-pressure errors, scaled by the sensor noise. Writes "
    "manipulator_calibrated.toml (readable by --config), fig9_pressures_fit.png, fig10_joints_fit.png and "
    "calibration.json, and prints the residual RMS per signal. Refuses (exit 2) a recording that cannot "
    "identify a parameter, naming it.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``hil calibrate`` options."""
    p.add_argument("recording", metavar="RECORDING",
                   help="timeseries.csv of `hil sim --out DIR` (or DIR), or a CSV with its columns")
    p.add_argument("--config", metavar="FILE", help="start values and sensors (TOML, as for hil sim; default: shipped)")
    p.add_argument("--fit", default=",".join(DEFAULT_PARAMS), metavar="LIST",
                   help="comma-separated parameters: " + ", ".join(PARAM_GROUPS)
                        + "; one valve/cylinder as e.g. viscous[1] (default: all)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: calibration/ next to the recording)")
    p.add_argument("--segment", type=float, default=1.0, metavar="S", help="shooting segment length (default 1 s)")
    p.add_argument("--max-rel-sigma", type=float, default=0.02, metavar="X",
                   help="refuse a parameter whose 1-sigma exceeds this fraction of its value (default 0.02)")
    p.add_argument("--max-nfev", type=int, default=30, metavar="N", help="evaluation budget of the outer fit (default 30)")
    p.add_argument("--no-plots", action="store_true", help="do not write the PNG plots")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def main_calibrate(a: argparse.Namespace) -> int:
    """``hil calibrate``: returns the exit code (a CalibrationError/ConfigError propagates to the CLI)."""
    rec = Path(a.recording)
    out = Path(a.out) if a.out else (rec if rec.is_dir() else rec.parent) / "calibration"
    res = run_calibrate(rec, out, a.fit, a.config, segment_s=a.segment, max_rel_sigma=a.max_rel_sigma,
                        max_nfev=a.max_nfev, plots=not a.no_plots, verbose=not a.json,
                        log=(lambda s: None) if a.quiet or a.json else None)
    if a.json:
        print(json.dumps(res.as_dict()))
    return 0


if __name__ == "__main__":  # python -m hil.tools.calibrate RECORDING ...
    ap = argparse.ArgumentParser(prog="hil calibrate", description=DESCRIPTION)
    add_arguments(ap)
    try:
        sys.exit(main_calibrate(ap.parse_args()))
    except ConfigError as exc:
        print(f"hil: config error: {exc}", file=sys.stderr)
        sys.exit(2)
