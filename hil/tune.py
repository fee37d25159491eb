"""``hil tune``: tune the controller's gains on the rig model, over several sea states and seeds.

What it does
    Minimises, over a configurable set of gains (default: task-space Kp and Kd,
    the actuator PI's proportional and integral gain per joint, the null-space
    gain and the feed-forward weighting), the objective

        J = mean over scenarios s of  c_s,
        c_s = min(error_rms / heave_rms, 1)                               the earth-frame
                                                                           tool-point error
            + w_sat  * max(0, spool_saturated_frac - max_saturation)       spool saturation bound
            + w_lim  * sum_i max(0, m_i - min_limit_margin_i) / m_i        margin to the limits

    where a scenario is (sea state, seed, duration) run in closed loop on the
    model (:func:`hil.sim.run_sim`), m_i the required margin to joint i's limits
    (default: ``loop.limit_margin``, the margin at which the live loop faults) and a
    run that fails (non-finite result, or an exception from the model) costs
    :data:`FAILED_COST`. The penalties are large against the error term (a good
    run has c_s of a few 1e-3), so they act as constraints; an unstable candidate
    (the lightly damped oil-column modes go unstable at high Kp, Kd or PI gains)
    shows as a large error ratio, saturation or a limit hit, and is simply a bad
    point, never an exception. The same seeds are used for every candidate (common
    random numbers), so J is deterministic, but rough: quantised sensors, noise and
    stability cliffs make it non-smooth.

Method: parallel coordinate pattern search in normalised gain space
    Each gain is mapped to [0, 1] between its bounds, in log space for the positive
    gains (they act multiplicatively and span decades), linearly for Kd and the
    feed-forward weight (which include or sit near 0 and 1). Each iteration polls
    the 2n points x +- h_i e_i, plus the Hooke-Jeeves pattern point x + (x - x_prev)
    after a successful move and the sum of the last poll's other improving steps,
    all evaluated at once; it moves to the best point if it lowers J by more than
    a relative tolerance, and halves h_i of every coordinate whose two polls did not
    improve. Bounds are honoured by clipping.
    Why this and not scipy's Nelder-Mead / Powell / differential evolution:
    - it needs no gradient and no smoothness (J is piecewise flat at the
      quantisation level and has cliffs where the loop goes unstable); a poll that
      lands on an unstable point just fails, and the step shrinks away from it;
    - one iteration is 2n + 2 independent candidates, so the whole iteration is one
      parallel batch (Nelder-Mead and Powell are sequential: one or two points at a
      time, which would leave the second core, or the vectorised batch, idle);
    - with a budget of a few hundred candidates in 10 dimensions, differential
      evolution with even a small population (5n = 50) gets only a handful of
      generations; the pattern search uses the default gains as a good starting
      point (they are already stable) and converges locally;
    - bounds are natural (clip), and the per-coordinate steps adapt to the very
      different sensitivities (the feed-forward weight matters 10x more than the
      null-space gain).

Evaluation in parallel, two ways (``--backend``; ``bench/tune.py`` measures both)
    process:  each scenario is one :func:`hil.sim.run_sim` in a
              ``concurrent.futures.ProcessPoolExecutor`` (``--workers``, default 2).
    vector:   :func:`batch_run`, the same closed loop (sensors, velocity estimator,
              law, rig integrator) written over numpy arrays with one element per
              (candidate, scenario), split over the same worker processes. Every
              element of a batch must share the manipulator, rate and duration; the
              gains, sea state and seed may differ. It reproduces ``run_sim`` to the
              last bits of floating point (tested: the summaries agree closely),
              and its cost per cycle is nearly flat in the batch size, so it wins
              when a batch is large (an iteration is (2n + 2) x scenarios runs).
    The held-out evaluation at the end always uses ``run_sim`` itself.

After the search
    The tuned gains are rounded to 4 significant digits and evaluated, with the
    starting gains, on held-out seeds (not those tuned on) at each sea state; the
    table gives both errors and the factor, and the gains are written as a TOML
    fragment with a ``[controller]`` table that :func:`hil.params.load_config` (so
    ``hil sim --config`` and ``hil run --config``) reads.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.params import Config, ConfigError, build_config, merge_overrides, raw_defaults

__all__ = [
    "DEFAULT_GAINS",
    "DEFAULT_SEAS",
    "FAILED_COST",
    "GAIN_BOUNDS",
    "Evaluator",
    "Gain",
    "Scenario",
    "TuneResult",
    "add_tune_arguments",
    "batch_run",
    "evaluate_gains",
    "gain_space",
    "main_tune",
    "pattern_search",
    "scenario_cost",
    "scenarios_for",
    "write_fragment",
]

FAILED_COST = 10.0
"""Cost of a scenario whose run failed (non-finite figures, or the model raised)."""


# --------------------------------------------------------------------------- the gain space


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


# --------------------------------------------------------------------------- scenarios and cost


@dataclass(frozen=True)
class Scenario:
    """One closed-loop run: a sea state (``[sea]`` overrides), a seed, a duration."""

    sea: tuple[tuple[str, Any], ...]
    seed: int
    duration_s: float

    @property
    def label(self) -> str:
        return sea_label(dict(self.sea))


DEFAULT_SEAS: tuple[dict[str, Any], ...] = (
    {"significant_height_m": 2.0, "mean_period_s": 7.0, "spectrum": "pm"},
    {"significant_height_m": 2.5, "mean_period_s": 8.0, "spectrum": "pm"},
    {"significant_height_m": 3.0, "mean_period_s": 9.0, "spectrum": "jonswap"},
)
"""Default sea states: the DESIGN's H = 2-3 m, T = 7-9 s, the shipped one in the middle."""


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


def scenarios_for(seas: Sequence[dict[str, Any]], seeds: Sequence[int], duration_s: float) -> list[Scenario]:
    """Every (sea state, seed) pair, sea-state-major."""
    return [Scenario(tuple(sorted(sea.items())), int(seed), float(duration_s)) for sea in seas for seed in seeds]


def scenario_raw(raw: dict[str, Any], sc: Scenario) -> dict[str, Any]:
    return merge_overrides(raw, {"sea": dict(sc.sea), "sim": {"seed": sc.seed, "duration_s": sc.duration_s}})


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


# --------------------------------------------------------------------------- the vectorised closed loop


def batch_run(cfgs: Sequence[Config]) -> list[dict]:
    """:func:`hil.sim.run_sim` for many configurations at once, vectorised with numpy.

    Every configuration must share the manipulator, the controller rate, the rig
    step, the duration and q0; gains, sea state and seed may differ. Returns one
    summary per configuration with the keys of :func:`hil.sim.summarize` (no
    time series). Same models, same order of operations, same sensor noise stream
    as ``run_sim``; only the floating point of numpy's transcendental functions and
    a few reassociated sums differ. A diverging element gives non-finite figures,
    never an exception.
    """
    import numpy as np

    from hil.redundancy import joint_limit_gradient_coefficients, velocity_weights_inverse
    from hil.reference import tool_point_earth
    from hil.kinematics import forward_kinematics
    from simulated_bus.platform import PlatformMotion
    from simulated_bus.rig import GRAVITY_M_S2, RigModel
    from simulated_bus.sensors import INT16_FULL_SCALE

    if not cfgs:
        return []
    c0 = cfgs[0]
    m, s0 = c0.manipulator, c0.sim
    for c in cfgs[1:]:
        if (c.manipulator != m or c.controller.rate_hz != c0.controller.rate_hz or c.sim.rig_step_s != s0.rig_step_s
                or c.sim.duration_s != s0.duration_s or c.sim.q0 != s0.q0):
            raise ValueError("batch_run: every configuration must share manipulator, rate, rig step, duration, q0")
    wall0 = time.perf_counter()
    n = len(cfgs)
    rate = c0.controller.rate_hz
    dt_c = 1.0 / rate
    dt = s0.rig_step_s
    n_sub = round(dt_c / dt)
    n_cycles = max(1, round(s0.duration_s * rate))
    e = m.base_offset_m
    l1, l2 = m.link1_m, m.link2_m
    rig = RigModel(m, dt)
    x0 = rig.equilibrium_state(s0.q0)

    # --- per unique scenario: platform motion, compensation reference, sensor noise
    t = np.arange(n_cycles) * dt_c
    scen_keys: dict[Any, int] = {}
    seed_keys: dict[int, int] = {}
    scen_idx = np.empty(n, dtype=np.intp)
    noise_idx = np.empty(n, dtype=np.intp)
    for j, c in enumerate(cfgs):
        scen_idx[j] = scen_keys.setdefault((c.sea, c.sim.seed), len(scen_keys))
        noise_idx[j] = seed_keys.setdefault(c.sim.seed, len(seed_keys))
    nu = len(scen_keys)
    plat = np.empty((11, n_cycles, nu))  # h hd ph phd phdd ax ay xr1 xr2 xdr1 xdr2
    target = np.empty((2, nu))
    heave_rms = np.empty(nu)
    fx0, fy0 = forward_kinematics(x0[0], x0[1], x0[2], l1, l2)
    for (sea, seed), u in scen_keys.items():
        pm = PlatformMotion(sea, e, seed)
        p0 = pm.sample(np.array([0.0]))
        tx, ty = tool_point_earth(fx0, fy0, float(p0.heave_m[0]), float(p0.pitch_rad[0]), e)
        target[:, u] = (tx, ty)
        ps = pm.sample(t)
        h, hd, ph, phd = ps.heave_m, ps.heave_rate_m_s, ps.pitch_rad, ps.pitch_rate_rad_s
        cph, sph = np.cos(ph), np.sin(ph)
        px = tx + e * cph
        py = ty - h + e * sph
        pxd = -e * sph * phd
        pyd = -(hd - e * cph * phd)
        plat[0:7, :, u] = (h, hd, ph, phd, ps.pitch_acc_rad_s2, ps.base_acc_x_m_s2, ps.base_acc_y_m_s2)
        plat[7, :, u] = cph * px + sph * py
        plat[8, :, u] = -sph * px + cph * py
        plat[9, :, u] = phd * (-sph * px + cph * py) + cph * pxd + sph * pyd
        plat[10, :, u] = phd * (-cph * px - sph * py) - sph * pxd + cph * pyd
        heave_rms[u] = float(np.sqrt(np.mean(h**2)))
    per_meas = 8  # SensorModel.raw draws pot, then pA1 pB1 pA2 pB2 pA3 pB3 p_supply
    need = (n_cycles + 1) * per_meas
    noise = np.empty((len(seed_keys), n_cycles + 1, per_meas))
    for seed, u in seed_keys.items():
        rng = np.random.default_rng(seed + 1_000_003)  # as run_sim's SensorModel
        blocks = []
        got = 0
        while got < need:
            blocks.append(rng.standard_normal(4096))
            got += 4096
        noise[u] = np.concatenate(blocks)[:need].reshape(n_cycles + 1, per_meas)

    # --- constants (columns broadcast over the batch)
    col = lambda v: np.asarray(v, dtype=float).reshape(-1, 1)  # noqa: E731
    lev = [(lv.radius_m, lv.pivot_distance_m, lv.psi0_rad) for lv in m.levers]
    r_l = col([lv[0] for lv in lev])
    d_l = col([lv[1] for lv in lev])
    psi0 = col([lv[2] for lv in lev])
    rr_dd = r_l * r_l + d_l * d_l
    two_rd = 2.0 * r_l * d_l
    rd = r_l * d_l
    lmin = col(rig.derived.l_min)
    qmin = col(m.q_min)
    qmax = col(m.q_max)
    stroke = col(rig.derived.stroke)
    aa = col([cy.area_a_m2 for cy in m.cylinders])
    ab = col([cy.area_b_m2 for cy in m.cylinders])
    kv = col([m.valve_gain(i) for i in range(3)])
    gl = col(m.valve_null_leakage_m3_s_pa)
    v0a = col([cy.dead_volume_a_m3 for cy in m.cylinders])
    v0b = col([cy.dead_volume_b_m3 for cy in m.cylinders])
    visc = col(m.viscous_n_s_m)
    coul = col(m.coulomb_n)
    kst = col(m.stop_stiffness_n_m)
    cst = col(m.stop_damping_n_s_m)
    veps = m.tanh_velocity_m_s
    ps_, pt_, dptr = m.supply_pa, m.tank_pa, m.laminar_dp_pa
    sqrt_dptr = math.sqrt(dptr)
    beta = m.bulk_modulus_pa
    pcav = m.cavitation_pa
    sp_e = np.array(rig._spool)  # (3, 6): e00 e01 e02 e10 e11 e12
    e00, e01, e02, e10, e11, e12 = (col(sp_e[:, i]) for i in range(6))
    (_, _, m1, lc1, i1, m2, lc2, i2, m3, lc3, i3, mp) = rig._k
    iz = i2 + i3
    k0 = m2 + m3 + mp
    d0 = m3 + mp
    m33 = d0
    g_ = GRAVITY_M_S2
    rpc = 2.0 * math.pi / m.encoder_counts_per_rev
    m_lsb = m.pot_range_m / INT16_FULL_SCALE
    pa_lsb = m.pressure_range_pa / INT16_FULL_SCALE
    lo_raw, hi_raw = -INT16_FULL_SCALE - 1, INT16_FULL_SCALE
    ff_num = aa * aa * aa + ab * ab * ab
    ff_fallback = 0.5 * (ps_ - pt_) * (aa + ab)

    # --- per-element controller gains
    def per(fn):
        return np.array([fn(c.controller) for c in cfgs], dtype=float)

    kp = per(lambda c: c.kp_task_1_s)
    kd = per(lambda c: c.kd_task)
    wff = per(lambda c: c.ff_weight)
    pkp = np.array([c.controller.pi_kp_1_m_s for c in cfgs], dtype=float).T.copy()
    pki = np.array([c.controller.pi_ki_1_m for c in cfgs], dtype=float).T.copy()
    winv = np.array([velocity_weights_inverse(c.controller.qd_min, c.controller.qd_max) for c in cfgs]).T.copy()
    centre, coef = joint_limit_gradient_coefficients(m.q_min, m.q_max)
    centre_c = col(centre)
    kh = per(lambda c: c.null_space_gain if c.null_space else 0.0)
    ncoef = -kh * winv * col(coef)
    dpmin = per(lambda c: c.dp_min_frac) * ps_
    ff_floor = dpmin * (aa + ab)
    alpha = per(lambda c: dt_c / (1.0 / (2.0 * math.pi * c.velocity_filter_hz) + dt_c))
    inv_dtc = 1.0 / dt_c

    # --- state (true rig), law and estimator state
    q = np.tile(col(x0[0:3]), (1, n))
    qd = np.tile(col(x0[3:6]), (1, n))
    pa = np.tile(col(x0[6:12:2]), (1, n))
    pb = np.tile(col(x0[7:12:2]), (1, n))
    xs = np.tile(col(x0[12:15]), (1, n))
    vs = np.tile(col(x0[15:18]), (1, n))
    integ = np.zeros((3, n))
    qd_est = np.zeros((3, n))
    levm = np.ones((3, n))
    levr = np.ones((3, n))
    xc = np.empty((3, n))
    xn = np.empty((3, n))
    tx = target[0][scen_idx]
    ty = target[1][scen_idx]
    # statistics
    sum_ex2 = np.zeros(n)
    sum_ey2 = np.zeros(n)
    max_e = np.zeros(n)
    max_ex = np.zeros(n)
    max_ey = np.zeros(n)
    min_marg = np.full((3, n), np.inf)
    tail_marg = np.full((3, n), np.inf)
    tail_from = n_cycles - max(1, n_cycles // 10)
    sat_any = np.zeros(n)
    sat_valve = np.zeros((3, n))
    sum_ph2 = np.zeros(n)

    def measure(k_meas: int):
        nz = noise[noise_idx, k_meas, :].T  # (8, n)
        qm = np.empty((3, n))
        qm[0:2] = np.rint(q[0:2] / rpc) * rpc
        qm[2] = np.clip(np.rint((q[2] + m.pot_noise_m * nz[0]) / m_lsb), lo_raw, hi_raw) * m_lsb
        pam = np.clip(np.rint((pa + m.pressure_noise_pa * nz[1:7:2]) / pa_lsb), lo_raw, hi_raw) * pa_lsb
        pbm = np.clip(np.rint((pb + m.pressure_noise_pa * nz[2:7:2]) / pa_lsb), lo_raw, hi_raw) * pa_lsb
        return qm, pam, pbm

    with np.errstate(all="ignore"):
        q_prev, _, _ = measure(0)
        chunk = max(1, int(rate))
        k = 0
        while k < n_cycles:
            kn = min(n_cycles, k + chunk)
            blk = plat[:, k:kn][:, :, scen_idx]  # (11, C, n)
            for j in range(kn - k):
                kk = k + j
                h, hd, ph, phd, phdd, aax, aay, xr1, xr2, xdr1, xdr2 = blk[:, j]
                # sensors and velocity estimate
                qm, pam, pbm = measure(kk + 1)
                qd_est += alpha * ((qm - q_prev) * inv_dtc - qd_est)
                q_prev = qm
                # law: kinematics (1)-(5)
                q1, q2, q3 = qm
                r = l2 + q3
                a_ = q1 - q2
                ca_, sa_ = np.cos(a_), np.sin(a_)
                c1 = l1 * np.cos(q1)
                s1 = l1 * np.sin(q1)
                rs, rc = r * sa_, r * ca_
                x1 = c1 + rc
                x2 = s1 + rs
                j11, j12, j13, j21, j22, j23 = -s1 - rs, rs, ca_, x1, -rc, sa_
                qd1, qd2, qd3 = qd_est
                xd1 = j11 * qd1 + j12 * qd2 + j13 * qd3
                xd2 = j21 * qd1 + j22 * qd2 + j23 * qd3
                xc1 = xdr1 + kp * (xr1 - x1) + kd * (xdr1 - xd1)
                xc2 = xdr2 + kp * (xr2 - x2) + kd * (xdr2 - xd2)
                # (11)-(16): weighted rates with the null-space term
                o1, o2, o3 = ncoef * (qm - centre_c)
                e1 = xc1 - (j11 * o1 + j12 * o2 + j13 * o3)
                e2 = xc2 - (j21 * o1 + j22 * o2 + j23 * o3)
                w1, w2, w3 = winv
                a1, b1 = w1 * j11, w1 * j21
                a2, b2 = w2 * j12, w2 * j22
                a3, b3 = w3 * j13, w3 * j23
                s11 = j11 * a1 + j12 * a2 + j13 * a3
                s12 = j11 * b1 + j12 * b2 + j13 * b3
                s22 = j21 * b1 + j22 * b2 + j23 * b3
                det = s11 * s22 - s12 * s12
                y1 = (s22 * e1 - s12 * e2) / det
                y2 = (s11 * e2 - s12 * e1) / det
                psi = qm[0:2] + psi0
                levm[0:2] = rd * np.sin(psi) / np.sqrt(rr_dd - two_rd * np.cos(psi))
                vr = np.empty((3, n))
                vr[0] = levm[0] * (a1 * y1 + b1 * y2 + o1)
                vr[1] = levm[1] * (a2 * y1 + b2 * y2 + o2)
                vr[2] = a3 * y1 + b3 * y2 + o3
                # (19)-(23) feed-forward, two-chamber, with its guards
                pos = vr >= 0.0
                den = np.where(pos, aa * (ps_ - pam) + ab * (pbm - pt_), aa * (pam - pt_) + ab * (ps_ - pbm))
                den = np.where(np.isfinite(den), den, ff_fallback)
                den = np.where(den >= ff_floor, den, ff_floor)
                uff = np.clip(vr / kv * np.sqrt(ff_num / den), -1.0, 1.0)
                uff = wff * np.where(np.isnan(uff), 0.0, uff)
                # Fig. 5 PI with conditional integration
                err = vr - levm * qd_est
                u_raw = uff + pkp * err + pki * integ
                frozen = ((u_raw >= 1.0) & (err > 0.0)) | ((u_raw <= -1.0) & (err < 0.0))
                integ = np.where(frozen, integ, integ + err * dt_c)
                u = np.clip(uff + pkp * err + pki * integ, -1.0, 1.0)
                u = np.where(np.isnan(u), 0.0, u)
                # statistics on the true state at the start of the cycle
                cph, sph = np.cos(ph), np.sin(ph)
                qa_, qb_, qc_ = q
                aq = qa_ - qb_
                rq = l2 + qc_
                fx = l1 * np.cos(qa_) + rq * np.cos(aq)
                fy = l1 * np.sin(qa_) + rq * np.sin(aq)
                ex = -e * cph + cph * fx - sph * fy - tx
                ey = h - e * sph + sph * fx + cph * fy - ty
                sum_ex2 += ex * ex
                sum_ey2 += ey * ey
                np.maximum(max_e, np.hypot(ex, ey), out=max_e)
                np.maximum(max_ex, np.abs(ex), out=max_ex)
                np.maximum(max_ey, np.abs(ey), out=max_ey)
                sum_ph2 += ph * ph
                marg = np.minimum(q - qmin, qmax - q)
                np.minimum(min_marg, marg, out=min_marg)
                if kk >= tail_from:
                    np.minimum(tail_marg, marg, out=tail_marg)
                sat = np.abs(u) >= 1.0 - 1e-9
                sat_valve += sat
                sat_any += sat.any(axis=0)
                # rig: n_sub fixed steps with the commands and the base motion held
                gay = aay + g_
                gx = cph * aax + sph * gay
                gy = -sph * aax + cph * gay
                for _ in range(n_sub):
                    # 1. spools, exact ZOH
                    xs, vs = e00 * xs + e01 * vs + e02 * u, e10 * xs + e11 * vs + e12 * u
                    # 2. mechanics (RigModel._core)
                    q1, q2, q3 = q
                    w1_, w2r, w3_ = qd
                    c1, s1 = np.cos(q1), np.sin(q1)
                    a_ = q1 - q2
                    c12, s12 = np.cos(a_), np.sin(a_)
                    cq2, sq2 = np.cos(q2), np.sin(q2)
                    s3 = lc3 + q3
                    s4 = l2 + q3
                    k1 = m2 * lc2 + m3 * s3 + mp * s4
                    k2 = m2 * lc2 * lc2 + m3 * s3 * s3 + mp * s4 * s4
                    d1 = m3 * s3 + mp * s4
                    wa1 = w1_ + phd
                    wa2 = w1_ - w2r + phd
                    gn1 = -s1 * gx + c1 * gy
                    n10 = gn1 + phdd * l1
                    wa1s = wa1 * wa1
                    wa2s = wa2 * wa2
                    n0 = -l1 * wa1s * sq2 + phdd * l1 * cq2 - s12 * gx + c12 * gy
                    u0 = -l1 * wa1s * cq2 - phdd * l1 * sq2 + c12 * gx + s12 * gy
                    cor = 2.0 * w3_ * wa2
                    t2 = k1 * n0 + k2 * phdd + d1 * cor
                    f1 = (-m1 * lc1 * (gn1 + phdd * lc1) - (i1 + iz) * phdd
                          - l1 * (k0 * n10 + k1 * (wa2s * sq2 + phdd * cq2) + d0 * cor * cq2) - t2)
                    f2 = t2 + iz * phdd
                    f3 = -d0 * u0 + d1 * wa2s
                    l1cq2k1 = l1 * cq2 * k1
                    m11 = i1 + m1 * lc1 * lc1 + iz + k0 * l1 * l1 + k2 + 2.0 * l1cq2k1
                    m12 = -iz - k2 - l1cq2k1
                    m13 = -l1 * sq2 * d0
                    m22 = iz + k2
                    psi = q[0:2] + psi0
                    lcyl = np.sqrt(rr_dd - two_rd * np.cos(psi))
                    levr[0:2] = rd * np.sin(psi) / lcyl
                    xc[0:2] = lcyl - lmin
                    xc[2] = q3 - qmin[2]
                    vel = levr * qd
                    th = np.tanh(vel / veps)
                    fc = -visc * vel - coul * th
                    slope = visc + coul / veps * (1.0 - th * th)
                    pen_lo = qmin - q
                    pen_hi = q - qmax
                    lo_hit = pen_lo > 0.0
                    hi_hit = pen_hi > 0.0
                    fc = fc + np.where(lo_hit, kst * levr * pen_lo - cst * vel, 0.0) \
                        - np.where(hi_hit, kst * levr * pen_hi + cst * vel, 0.0)
                    slope = slope + np.where(lo_hit | hi_hit, cst, 0.0)
                    dsl = levr * levr * slope
                    opening = np.clip(xs, -1.0, 1.0)
                    tau = levr * fc
                    tau[0] += f1
                    tau[1] += f2
                    tau[2] += f3
                    tau += levr * (pa * aa - pb * ab)
                    b0, b1_, b2_ = dt * tau
                    a11 = m11 + dt * dsl[0]
                    a22 = m22 + dt * dsl[1]
                    a33 = m33 + dt * dsl[2]
                    y1 = (b0 - m12 * b1_ / a22 - m13 * b2_ / a33) / (a11 - m12 * m12 / a22 - m13 * m13 / a33)
                    qd = qd + np.stack((y1, (b1_ - m12 * y1) / a22, (b2_ - m13 * y1) / a33))
                    # 3. positions
                    q = q + dt * qd
                    # 4. pressures, linearly implicit
                    psi = q[0:2] + psi0
                    xn[0:2] = np.sqrt(rr_dd - two_rd * np.cos(psi)) - lmin
                    xn[2] = q[2] - qmin[2]
                    velc = (xn - xc) * (1.0 / dt)
                    xi = np.clip(0.5 * (xn + xc), 0.0, stroke)
                    # valve flows per metering edge (simulated_bus.hydraulics)
                    posv = opening >= 0.0
                    kk_ = kv * np.abs(opening)
                    dpa = np.where(posv, ps_ - pa, pa - pt_)
                    dpb = np.where(posv, pb - pt_, ps_ - pb)
                    adpa, adpb = np.abs(dpa), np.abs(dpb)
                    turba, turbb = adpa >= dptr, adpb >= dptr
                    ra = np.sqrt(np.where(turba, adpa, dptr))
                    rb = np.sqrt(np.where(turbb, adpb, dptr))
                    qoa = np.where(turba, np.copysign(kk_ * ra, dpa), kk_ / sqrt_dptr * dpa)
                    qob = np.where(turbb, np.copysign(kk_ * rb, dpb), kk_ / sqrt_dptr * dpb)
                    soa = np.where(turba, 0.5 * kk_ / ra, kk_ / sqrt_dptr)
                    sob = np.where(turbb, 0.5 * kk_ / rb, kk_ / sqrt_dptr)
                    qa = np.where(posv, qoa, -qoa) + gl * (ps_ + pt_ - 2.0 * pa) - aa * velc
                    qb = np.where(posv, -qob, qob) + gl * (ps_ + pt_ - 2.0 * pb) + ab * velc
                    sa = -soa - 2.0 * gl
                    sb = -sob - 2.0 * gl
                    cva = (dt * beta) / (v0a + aa * xi)
                    cvb = (dt * beta) / (v0b + ab * (stroke - xi))
                    pa = np.maximum(pcav, pa + cva * qa / (1.0 - cva * sa))
                    pb = np.maximum(pcav, pb + cvb * qb / (1.0 - cvb * sb))
            k = kn

    wall = time.perf_counter() - wall0
    out = []
    for j in range(n):
        u = scen_idx[j]
        hr = heave_rms[u]
        err_rms = math.sqrt((sum_ex2[j] + sum_ey2[j]) / n_cycles)
        s = {
            "duration_s": float(n_cycles * dt_c),
            "error_rms_mm": 1e3 * err_rms,
            "error_peak_mm": 1e3 * float(max_e[j]),
            "error_x_rms_mm": 1e3 * math.sqrt(sum_ex2[j] / n_cycles),
            "error_y_rms_mm": 1e3 * math.sqrt(sum_ey2[j] / n_cycles),
            "error_x_peak_mm": 1e3 * float(max_ex[j]),
            "error_y_peak_mm": 1e3 * float(max_ey[j]),
            "heave_rms_mm": 1e3 * hr,
            "pitch_rms_deg": math.degrees(math.sqrt(sum_ph2[j] / n_cycles)),
            "error_ratio": err_rms / hr if hr > 0 else math.inf,
            "min_limit_margin": [float(v) for v in min_marg[:, j]],
            "final_limit_margin": [float(v) for v in tail_marg[:, j]],
            "spool_saturated_frac": float(sat_any[j] / n_cycles),
            "spool_saturated_frac_per_valve": [float(v) / n_cycles for v in sat_valve[:, j]],
            "realtime_factor": n * s0.duration_s / wall if wall > 0 else math.inf,
            "wall_s": wall,
            "seed": cfgs[j].sim.seed,
            "null_space": cfgs[j].controller.null_space,
        }
        if not math.isfinite(err_rms):
            s["error_ratio"] = math.nan
        out.append(s)
    return out
