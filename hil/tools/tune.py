"""``hil tune``: tune the controller's gains on the rig model, over several sea states and seeds.

What it does
    Minimises, over a configurable set of gains (default: task-space Kp and Kd,
    the actuator PI's proportional and integral gain per joint, the null-space
    gain and the feed-forward weighting), the objective

        J = mean over the tuning runs s of c_s  +  w_rob x mean over the gain-margin runs r of c_r
        c  = min(error_rms / heave_rms, 1)                                the earth-frame
                                                                          tool-point error
           + w_sat * max(0, spool_saturated_frac - max_saturation)        spool saturation bound
           + w_lim * sum_i max(0, m_i - min_limit_margin_i) / m_i         margin to the limits

    A tuning run is (sea state, seed, duration) in closed loop on the model
    (:func:`hil.tools.sim.run_sim`); m_i is the required margin to joint i's limits
    (default ``loop.limit_margin``, where the live loop faults); a run that fails
    (non-finite figures, or an exception from the model) costs :data:`FAILED_COST`.
    The penalties are large against the error term (a good run has c of a few
    1e-3), so they act as constraints. An unstable candidate (the lightly damped
    oil-column modes go unstable at high Kp, Kd or PI gains) shows as a large
    error ratio, saturation or a limit hit: a bad point, never an exception.

    Gain margin (``--gain-margin``, default 1.5; ``w_rob`` = ``--robust-weight``, 0.5):
    the gain-margin runs repeat one seed per sea state with every feedback gain
    (Kp, Kd, PI) of the candidate multiplied by the margin. Without them the
    search walks up to the stability boundary of the operating points the short
    tuning runs visit, and a longer run elsewhere in the workspace (where the
    valve's flow gain, which goes with sqrt(dp), is higher) breaks into a 7 Hz
    oscillation: measured, the first default search without this term tuned Kp
    to 9.6, twice as good on the tuning runs, no better on held-out 60 s runs
    (one sea state 2x worse), and unstable with its gains x1.5. The shipped gains
    are stable at x1.5 and marginal at x2.

    The same seeds are used for every candidate (common random numbers), so J is
    deterministic, but rough: quantised sensors, noise and stability cliffs make
    it non-smooth.

Method: parallel coordinate pattern search in normalised gain space
    Each gain is mapped to [0, 1] between its bounds, in log space for the positive
    gains (they act multiplicatively and span decades), linearly for Kd and the
    feed-forward weight (which include or sit near 0 and 1). Each iteration polls
    the 2n points x +- h_i e_i, plus the Hooke-Jeeves pattern point x + (x - x_prev)
    after a successful move and the sum of the last poll's other improving steps,
    all evaluated at once; it moves to the best point if it lowers J by more than
    a relative tolerance (0.2 %), and halves h_i of every coordinate whose two polls
    did not improve. Bounds are honoured by clipping; evaluated points are cached.
    It stops when every h_i is below 1/128 (from 1/8), after ``--iterations``, or
    before an iteration would end past ``--max-time``. The default search (10
    gains, 9 runs of 20 s per candidate) converged in 12 iterations, about 230
    candidates, in about 4 minutes here.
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
    process:  each scenario is one :func:`hil.tools.sim.run_sim` in a
              ``concurrent.futures.ProcessPoolExecutor`` (``--workers``, default 2).
    vector:   :func:`batch_run`, the same closed loop (sensors, velocity estimator,
              law, rig integrator) written over numpy arrays with one element per
              (candidate, scenario), split over the same worker processes. Every
              element of a batch must share the manipulator, rate and duration; the
              gains, sea state and seed may differ. Same equations, same order, same
              sensor noise stream as ``run_sim``; only the rounding of numpy's
              transcendental functions and a few reassociated sums differ, so the
              summaries agree to about 6 digits (tested to 1e-4, unstable runs
              too). Its cost per cycle is nearly flat in the batch size, so it
              wins when a batch is large (an iteration is about (2n + 2) x runs
              per candidate).
    dask:     the vector batches (and the held-out ``run_sim`` runs) as tasks on Dask
              (:class:`hil.tools.executor.DaskExecutor`, the executor of ``hil operability``): a
              LocalCluster of ``--workers`` processes on 127.0.0.1, or ``--scheduler
              tcp://HOST:PORT``; the same figures as vector, on as many machines as the
              cluster has.
    The held-out evaluation at the end always uses ``run_sim`` itself.

After the search
    The tuned gains are rounded to 4 significant digits and evaluated, with the
    starting gains, on held-out seeds (not those tuned on) at each sea state; the
    table gives both errors and the factor, and the gains are written as a TOML
    fragment with a ``[controller]`` table that :func:`hil.model.params.load_config` (so
    ``hil sim --config`` and ``hil run --config``) reads.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hil.model.params import Config, ConfigError, build_config, merge_overrides, raw_defaults

__all__ = [
    "DEFAULT_GAINS",
    "DEFAULT_SEAS",
    "FAILED_COST",
    "GAIN_BOUNDS",
    "Evaluator",
    "Gain",
    "Scenario",
    "TuneResult",
    "FEEDBACK_KEYS",
    "add_tune_arguments",
    "batch_run",
    "controller_overrides",
    "evaluate_gains",
    "gain_space",
    "gains_from_raw",
    "main_tune",
    "make_objective",
    "pattern_search",
    "scenario_cost",
    "scenario_raw",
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


# --------------------------------------------------------------------------- the vectorised closed loop


def batch_run(cfgs: Sequence[Config], progress: Callable[[float], None] | None = None) -> list[dict]:
    """:func:`hil.tools.sim.run_sim` for many configurations at once, vectorised with numpy.

    Every configuration must share the manipulator, the controller rate, the rig
    step, the duration and q0; gains, sea state and seed may differ. Returns one
    summary per configuration with the keys of :func:`hil.tools.sim.summarize` (no
    time series); ``progress`` gets the fraction done once per simulated second. Same
    models, same order of operations, same sensor noise stream
    as ``run_sim``; only the floating point of numpy's transcendental functions and
    a few reassociated sums differ. A diverging element gives non-finite figures,
    never an exception.
    """
    import numpy as np

    from hil.control.redundancy import joint_limit_gradient_coefficients, velocity_weights_inverse, weighted_rates
    from hil.control.reference import tool_point_earth
    from hil.model.kinematics import forward_kinematics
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
    target = np.empty((2, nu))
    sum_h2 = np.zeros(nu)
    fx0, fy0 = forward_kinematics(x0[0], x0[1], x0[2], l1, l2)
    motions = []
    phases: dict[Any, dict] = {}
    for (sea, seed), u in scen_keys.items():
        pm = PlatformMotion(sea, e, seed)
        p0 = pm.sample(np.array([0.0]))
        target[:, u] = tool_point_earth(fx0, fy0, float(p0.heave_m[0]), float(p0.pitch_rad[0]), e)
        # the series of one seed share their frequencies and phases (only the amplitudes follow the
        # spectrum): cos and sin of (w t + eps), most of the platform's cost, once per chunk for all of them
        grp = phases.setdefault((seed, sea.components, sea.omega_min_rad_s, sea.omega_max_rad_s), {})
        pm.series = _SharedPhaseSeries(pm.series, grp)
        motions.append(pm)

    def plat_block(k0: int, k1: int) -> np.ndarray:
        # platform motion and reference of cycles k0..k1-1, sampled per chunk as run_sim does (a whole
        # long run at once costs ~6x more time and 11 x n_cycles x 8 bytes per scenario):
        # (11, C, nu) = h hd ph phd phdd ax ay xr1 xr2 xdr1 xdr2
        out = np.empty((11, k1 - k0, nu))
        for u, pm in enumerate(motions):
            ps = pm.sample(t[k0:k1])
            tx, ty = target[:, u]
            h, hd, ph, phd = ps.heave_m, ps.heave_rate_m_s, ps.pitch_rad, ps.pitch_rate_rad_s
            cph, sph = np.cos(ph), np.sin(ph)
            px = tx + e * cph
            py = ty - h + e * sph
            pxd = -e * sph * phd
            pyd = -(hd - e * cph * phd)
            out[0:7, :, u] = (h, hd, ph, phd, ps.pitch_acc_rad_s2, ps.base_acc_x_m_s2, ps.base_acc_y_m_s2)
            out[7, :, u] = cph * px + sph * py
            out[8, :, u] = -sph * px + cph * py
            out[9, :, u] = phd * (-sph * px + cph * py) + cph * pxd + sph * pyd
            out[10, :, u] = phd * (-cph * px - sph * py) - sph * pxd + cph * pyd
            sum_h2[u] += float(h @ h)
        return out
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

    mini, maxi = np.minimum, np.maximum  # ufuncs: np.clip costs ~10x more on small arrays

    def measure(k_meas: int):
        nz = noise[noise_idx, k_meas, :].T  # (8, n)
        qm = np.empty((3, n))
        qm[0:2] = np.rint(q[0:2] / rpc) * rpc
        qm[2] = mini(maxi(np.rint((q[2] + m.pot_noise_m * nz[0]) / m_lsb), lo_raw), hi_raw) * m_lsb
        pam = mini(maxi(np.rint((pa + m.pressure_noise_pa * nz[1:7:2]) / pa_lsb), lo_raw), hi_raw) * pa_lsb
        pbm = mini(maxi(np.rint((pb + m.pressure_noise_pa * nz[2:7:2]) / pa_lsb), lo_raw), hi_raw) * pa_lsb
        return qm, pam, pbm

    with np.errstate(all="ignore"):
        q_prev, _, _ = measure(0)
        chunk = max(1, int(rate))
        k = 0
        while k < n_cycles:
            kn = min(n_cycles, k + chunk)
            blk = plat_block(k, kn)[:, :, scen_idx]  # (11, C, n)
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
                # weighted_rates is plain arithmetic: it broadcasts over the batch's arrays
                r1, r2, r3 = weighted_rates((j11, j12, j13, j21, j22, j23), winv, xc1, xc2,
                                            tuple(ncoef * (qm - centre_c)))
                psi = qm[0:2] + psi0
                levm[0:2] = rd * np.sin(psi) / np.sqrt(rr_dd - two_rd * np.cos(psi))
                vr = np.empty((3, n))
                vr[0] = levm[0] * r1
                vr[1] = levm[1] * r2
                vr[2] = r3
                # (19)-(23) feed-forward, two-chamber, with its guards
                pos = vr >= 0.0
                den = np.where(pos, aa * (ps_ - pam) + ab * (pbm - pt_), aa * (pam - pt_) + ab * (ps_ - pbm))
                den = np.where(np.isfinite(den), den, ff_fallback)
                den = np.where(den >= ff_floor, den, ff_floor)
                uff = mini(maxi(vr / kv * np.sqrt(ff_num / den), -1.0), 1.0)
                uff = wff * np.where(np.isnan(uff), 0.0, uff)
                # Fig. 5 PI with conditional integration
                err = vr - levm * qd_est
                u_raw = uff + pkp * err + pki * integ
                frozen = ((u_raw >= 1.0) & (err > 0.0)) | ((u_raw <= -1.0) & (err < 0.0))
                integ = np.where(frozen, integ, integ + err * dt_c)
                u = mini(maxi(uff + pkp * err + pki * integ, -1.0), 1.0)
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
                    opening = mini(maxi(xs, -1.0), 1.0)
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
                    qd = qd.copy()
                    qd[0] += y1
                    qd[1] += (b1_ - m12 * y1) / a22
                    qd[2] += (b2_ - m13 * y1) / a33
                    # 3. positions
                    q = q + dt * qd
                    # 4. pressures, linearly implicit
                    psi = q[0:2] + psi0
                    xn[0:2] = np.sqrt(rr_dd - two_rd * np.cos(psi)) - lmin
                    xn[2] = q[2] - qmin[2]
                    velc = (xn - xc) * (1.0 / dt)
                    xi = mini(maxi(0.5 * (xn + xc), 0.0), stroke)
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
            if progress is not None:
                progress(k / n_cycles)

    wall = time.perf_counter() - wall0
    out = []
    for j in range(n):
        u = scen_idx[j]
        hr = math.sqrt(float(sum_h2[u]) / n_cycles)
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


class _SharedPhaseSeries:
    """A :class:`simulated_bus.waves.WaveSeries` whose ``derivatives`` reuse cos / sin of (w t + eps)
    from ``cache`` when another series of the same seed has just computed them for the same times.
    Same arithmetic as ``WaveSeries.derivatives`` (so the same figures, bit for bit)."""

    def __init__(self, series, cache: dict) -> None:
        self.series = series
        self.amplitude_m = series.amplitude_m
        self.omega_rad_s = series.omega_rad_s
        self.phase_rad = series.phase_rad
        self.cache = cache

    def derivatives(self, t_s, order: int = 3):
        import numpy as np

        t = np.atleast_1d(np.asarray(t_s, dtype=float))
        c = self.cache
        if (c.get("t") is None or c["t"].shape != t.shape or not np.array_equal(c["t"], t)
                or not np.array_equal(c["omega"], self.omega_rad_s) or not np.array_equal(c["phase"], self.phase_rad)):
            arg = np.outer(t, self.omega_rad_s) + self.phase_rad
            cs, sn = np.cos(arg), np.sin(arg)
            c.update(t=t.copy(), omega=self.omega_rad_s, phase=self.phase_rad, basis=(cs, -sn, -cs, sn))
        basis = c["basis"]
        out = np.empty((order + 1, t.size))
        wk = self.amplitude_m.copy()
        for k in range(order + 1):
            out[k] = basis[k % 4] @ wk
            wk = wk * self.omega_rad_s
        return out


# --------------------------------------------------------------------------- parallel evaluation

_SHARED_DONE = None  # per worker process: multiprocessing.Value counting simulated seconds done


def _worker_init(done) -> None:
    global _SHARED_DONE
    _SHARED_DONE = done


def _count(seconds: float) -> None:
    if _SHARED_DONE is not None:
        with _SHARED_DONE.get_lock():
            _SHARED_DONE.value += seconds


def _trim(s: dict) -> dict:
    keep = ("duration_s", "error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "min_limit_margin",
            "final_limit_margin", "spool_saturated_frac", "spool_saturated_frac_per_valve", "realtime_factor",
            "wall_s", "seed")
    return {k: s[k] for k in keep if k in s}


def _run_one(cfg: Config) -> dict | None:
    """One run_sim, its summary, or None if the model raised (an unstable candidate is bad, not fatal)."""
    from hil.tools.sim import run_sim

    d = cfg.sim.duration_s
    last = [0.0]

    def prog(frac: float) -> None:
        _count((frac - last[0]) * d)
        last[0] = frac

    try:
        return _trim(run_sim(cfg, progress=prog).summary)
    except (ArithmeticError, ValueError, OverflowError):
        return None


def _run_batch(cfgs: list[Config]) -> list[dict | None]:
    """batch_run, falling back to one run_sim each if the batch itself raises."""
    total = sum(c.sim.duration_s for c in cfgs)
    last = [0.0]

    def prog(frac: float) -> None:
        _count((frac - last[0]) * total)
        last[0] = frac

    try:
        return [_trim(s) for s in batch_run(cfgs, prog)]
    except (ArithmeticError, ValueError, OverflowError):
        _count(-last[0] * total)
        return [_run_one(c) for c in cfgs]


class Evaluator:
    """Runs many closed-loop configurations, in parallel.

    ``backend="process"``: one :func:`hil.tools.sim.run_sim` per configuration in a process
    pool; ``"vector"``: :func:`batch_run` over the configurations, split into
    ``workers`` batches run in the pool. ``workers=1`` runs in this process.
    Worker processes are spawned once (single-threaded BLAS) and reused. ``"dask"``: the
    vector batches (and ``"process"`` runs, one ``run_sim`` each) as tasks on
    :class:`hil.tools.executor.DaskExecutor` (a LocalCluster of ``workers`` processes, or
    ``scheduler``). Use as a context manager, or call :meth:`close`.
    """

    def __init__(self, backend: str = "vector", workers: int = 2, scheduler: str | None = None) -> None:
        if backend not in ("process", "vector", "dask"):
            raise ConfigError(f"tune.backend: {backend!r} must be 'process', 'vector' or 'dask'")
        if workers < 1:
            raise ConfigError(f"tune.workers: {workers} must be >= 1")
        self.backend = backend
        self.workers = workers
        self._dask = None
        if backend == "dask":
            from hil.tools.executor import DaskExecutor

            self._dask = DaskExecutor(scheduler, workers)
        self._pool = None
        self._done = None
        self.runs = 0
        self.sim_s = 0.0

    def __enter__(self) -> Evaluator:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True, cancel_futures=True)
            self._pool = None
        if self._dask is not None:
            self._dask.close()

    def start(self) -> None:
        """Start the worker processes now (otherwise at the first parallel run)."""
        if self._dask is not None:
            self._dask.start()
        elif self.workers > 1:
            self._ensure_pool()

    def _ensure_pool(self):
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            ctx = mp.get_context("spawn")
            self._done = ctx.Value("d", 0.0)
            # one thread per worker: numpy's BLAS would otherwise start its own per core
            saved = {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")}
            for k in saved:
                os.environ[k] = "1"
            try:
                self._pool = ProcessPoolExecutor(self.workers, mp_context=ctx, initializer=_worker_init,
                                                 initargs=(self._done,))
                # start the workers now, while the environment says one thread
                list(self._pool.map(_noop, range(self.workers)))
            finally:
                for k, v in saved.items():
                    if v is None:
                        os.environ.pop(k, None)
                    else:
                        os.environ[k] = v
        return self._pool

    def _done_s(self) -> float:
        global _SHARED_DONE
        if self._done is not None:
            return self._done.value
        return _SHARED_DONE.value if _SHARED_DONE is not None else 0.0

    def run(self, cfgs: Sequence[Config], progress: Callable[[float], None] | None = None,
            backend: str | None = None) -> list[dict | None]:
        """One summary per configuration (None: the run failed), in order; ``backend`` overrides this once."""
        backend = backend or self.backend
        cfgs = list(cfgs)
        if not cfgs:
            return []
        total = sum(c.sim.duration_s for c in cfgs)
        self.runs += len(cfgs)
        self.sim_s += total
        if self._dask is not None:
            prog = None if progress is None else (lambda done, n: progress(done / n))
            return self._dask.run(cfgs, prog, scalar=backend == "process")
        if backend == "vector":
            groups: dict[Any, list[int]] = {}
            for i, c in enumerate(cfgs):
                key = (c.manipulator, c.controller.rate_hz, c.sim.rig_step_s, c.sim.duration_s, c.sim.q0)
                groups.setdefault(key, []).append(i)
            jobs = []
            for idx in groups.values():
                parts = min(self.workers, len(idx))
                for p in range(parts):
                    part = idx[p::parts]
                    jobs.append((part, [cfgs[i] for i in part]))
            fn, items = _run_batch, [j[1] for j in jobs]
        else:
            jobs = [([i], c) for i, c in enumerate(cfgs)]
            fn, items = _run_one, [j[1] for j in jobs]
        results: list[Any] = [None] * len(jobs)
        if self.workers == 1:
            global _SHARED_DONE
            if _SHARED_DONE is None:
                _SHARED_DONE = _Counter()
            start = _SHARED_DONE.value
            for k, item in enumerate(items):
                results[k] = fn(item)
                if progress is not None:
                    progress(min(1.0, (_SHARED_DONE.value - start) / total))
        else:
            from concurrent.futures import FIRST_COMPLETED, wait

            pool = self._ensure_pool()
            start = self._done_s()
            futs = {pool.submit(fn, item): k for k, item in enumerate(items)}
            pending = set(futs)
            while pending:
                done, pending = wait(pending, timeout=0.2, return_when=FIRST_COMPLETED)
                for f in done:
                    results[futs[f]] = f.result()
                if progress is not None:
                    progress(min(1.0, (self._done_s() - start) / total))
        out: list[dict | None] = [None] * len(cfgs)
        for (idx, _), res in zip(jobs, results):
            if backend == "vector":
                for i, s in zip(idx, res):
                    out[i] = s
            else:
                out[idx[0]] = res
        return out


def _noop(_: int) -> int:
    return 0


class _Counter:
    """In-process stand-in for a multiprocessing.Value (workers=1)."""

    def __init__(self) -> None:
        self.value = 0.0

    def get_lock(self):
        import contextlib

        return contextlib.nullcontext()


def evaluate_gains(raw: dict[str, Any], space: Sequence[Gain], candidates: Sequence[Sequence[float]],
                   scenarios: Sequence[Scenario], evaluator: Evaluator,
                   progress: Callable[[float], None] | None = None,
                   backend: str | None = None) -> list[list[dict | None]]:
    """Summaries for every (candidate, scenario): ``out[c][s]``.

    A candidate whose gains fail the configuration's own validation gets None everywhere.
    """
    cfgs: list[Config] = []
    where: list[tuple[int, int]] = []
    out: list[list[dict | None]] = [[None] * len(scenarios) for _ in candidates]
    for ci, values in enumerate(candidates):
        try:
            base = merge_overrides(raw, controller_overrides(raw, space, values))
        except ConfigError:
            continue
        for si, sc in enumerate(scenarios):
            try:
                cfgs.append(build_config(scenario_raw(base, sc)))
            except ConfigError:
                continue
            where.append((ci, si))
    for (ci, si), s in zip(where, evaluator.run(cfgs, progress, backend)):
        out[ci][si] = s
    return out


# --------------------------------------------------------------------------- the search


@dataclass
class TuneResult:
    """What :func:`pattern_search` found."""

    space: list[Gain]
    start: list[float]
    values: list[float]
    start_cost: float
    cost: float
    iterations: int
    candidates: int
    history: list[tuple[int, float, int]]  # (iteration, best cost, candidates so far)
    stopped: str
    wall_s: float

    def gains(self) -> dict[str, float]:
        return {g.name: v for g, v in zip(self.space, self.values)}


def pattern_search(objective: Callable[[list[list[float]], Callable[[float], None] | None], list[float]],
                   space: Sequence[Gain], start: Sequence[float], *, iterations: int = 20,
                   step0: float = 0.125, step_min: float = 1.0 / 128.0, rel_tol: float = 2e-3,
                   max_time_s: float | None = None, progress: Callable[[float], None] | None = None,
                   on_iteration: Callable[[int, float], None] | None = None) -> TuneResult:
    """Parallel coordinate pattern search (module docstring) of ``objective`` over ``space``.

    ``objective(candidates, progress)`` maps a list of gain vectors (physical units)
    to their costs; it is called once per iteration with the whole poll.
    """
    space = list(space)
    n = len(space)
    t0 = time.perf_counter()
    u = [g.to_unit(v) for g, v in zip(space, start)]
    start_values = [g.from_unit(x) for g, x in zip(space, u)]
    h = [step0] * n
    cache: dict[tuple[float, ...], float] = {}
    key = lambda y: tuple(round(v, 12) for v in y)  # noqa: E731
    fx = math.inf
    prev_move: list[float] | None = None
    combo: list[float] | None = None
    history: list[tuple[int, float, int]] = []
    stopped = f"{iterations} iterations"
    it_wall: list[float] = []
    start_cost = math.inf
    it = 0
    for it in range(iterations):
        ti = time.perf_counter()
        polls: list[tuple[list[float], Any]] = []
        if it == 0:
            polls.append((list(u), ("start",)))
        for i in range(n):
            for sgn in (1.0, -1.0):
                y = list(u)
                y[i] = min(1.0, max(0.0, u[i] + sgn * h[i]))
                if y[i] != u[i]:
                    polls.append((y, ("poll", i, sgn)))
        for extra, tag in ((prev_move, "pattern"), (combo, "combo")):
            if extra is not None:
                y = [min(1.0, max(0.0, a + b)) for a, b in zip(u, extra)]
                if y != u:
                    polls.append((y, (tag,)))
        uniq: dict[tuple[float, ...], list[float]] = {}
        for y, _ in polls:
            kk = key(y)
            if kk not in cache:
                uniq.setdefault(kk, y)
        todo = list(uniq.items())
        if todo:
            def sub(frac: float, _it=it) -> None:
                if progress is not None:
                    progress((_it + frac) / iterations)
            costs = objective([[g.from_unit(x) for g, x in zip(space, y)] for _, y in todo], sub)
            for (kk, _), c in zip(todo, costs):
                cache[kk] = c if math.isfinite(c) else FAILED_COST
        if it == 0:
            fx = start_cost = cache[key(u)]
        results = [(cache[key(y)], y, tag) for y, tag in polls if tag[0] != "start"]
        thresh = fx - rel_tol * abs(fx)
        improved = [False] * n
        best_step: dict[int, tuple[float, float]] = {}
        for c, y, tag in results:
            if tag[0] == "poll" and c < thresh:
                i = tag[1]
                improved[i] = True
                if i not in best_step or c < best_step[i][0]:
                    best_step[i] = (c, y[i] - u[i])
        best = min(results, key=lambda r: r[0]) if results else None
        if best is not None and best[0] < thresh:
            move = [a - b for a, b in zip(best[1], u)]
            rest = {i: d for i, (_, d) in best_step.items() if move[i] == 0.0}
            combo = [rest.get(i, 0.0) for i in range(n)] if rest else None
            prev_move = move
            u = best[1]
            fx = best[0]
        else:
            prev_move = combo = None
        for i in range(n):
            if not improved[i]:
                h[i] *= 0.5
        history.append((it + 1, fx, len(cache)))
        it_wall.append(time.perf_counter() - ti)
        if on_iteration is not None:
            on_iteration(it + 1, fx)
        if progress is not None:
            progress((it + 1) / iterations)
        if max(h) < step_min:
            stopped = f"every step below {step_min:g} after {it + 1} iterations"
            break
        elapsed = time.perf_counter() - t0
        if max_time_s is not None and it + 1 < iterations and elapsed + max(it_wall[-3:]) > max_time_s:
            stopped = f"time budget {max_time_s:g} s after {it + 1} iterations"
            break
    return TuneResult(space, start_values, [g.from_unit(x) for g, x in zip(space, u)], start_cost, fx,
                      len(history), len(cache), history, stopped, time.perf_counter() - t0)


def make_objective(raw: dict[str, Any], space: Sequence[Gain], scenarios: Sequence[Scenario],
                   evaluator: Evaluator, margin_m: Sequence[float], max_saturation: float,
                   robust: Sequence[Scenario] = (), robust_weight: float = 0.5):
    """objective(candidates, progress) -> J per candidate (module docstring).

    J = mean of the scenario costs over ``scenarios`` + ``robust_weight`` x the mean over
    ``robust`` (the gain-margin runs), all run in one batch.
    """
    nom, rob = list(scenarios), list(robust)

    def objective(cands: list[list[float]], progress=None) -> list[float]:
        summ = evaluate_gains(raw, space, cands, nom + rob, evaluator, progress)
        out = []
        for row in summ:
            c = [scenario_cost(s, margin_m, max_saturation) for s in row]
            j = sum(c[:len(nom)]) / len(nom)
            if rob:
                j += robust_weight * sum(c[len(nom):]) / len(rob)
            out.append(j)
        return out

    return objective


# --------------------------------------------------------------------------- output


def write_fragment(path: str | Path, raw: dict[str, Any], space: Sequence[Gain], values: Sequence[float],
                   comment: Sequence[str] = ()) -> Path:
    """Write the tuned gains as a TOML fragment with a ``[controller]`` table (per-joint keys whole)."""
    ov = controller_overrides(raw, space, values)["controller"]
    lines = [f"# {c}" if c else "#" for c in comment]
    lines.append("[controller]")
    for k, v in ov.items():
        if isinstance(v, list):
            lines.append(f"{k} = [{', '.join(repr(float(x)) for x in v)}]")
        else:
            lines.append(f"{k} = {float(v)!r}")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def _held_out_table(seas, seeds, before, after) -> tuple[list[str], dict]:
    """Per sea state: mean error RMS (mm) and ratio over the held-out seeds, before and after."""
    rows = []
    data = {"sea_states": []}
    k = 0
    all_b, all_a = [], []
    for sea in seas:
        b = before[k:k + len(seeds)]
        a = after[k:k + len(seeds)]
        k += len(seeds)
        ok = all(s is not None for s in b + a)
        entry: dict[str, Any] = {"sea": sea, "label": sea_label(sea), "seeds": list(seeds)}
        if ok:
            mb = sum(s["error_rms_mm"] for s in b) / len(b)
            ma = sum(s["error_rms_mm"] for s in a) / len(a)
            rb = sum(s["error_ratio"] for s in b) / len(b)
            ra = sum(s["error_ratio"] for s in a) / len(a)
            all_b += [s["error_ratio"] for s in b]
            all_a += [s["error_ratio"] for s in a]
            sat = max(s["spool_saturated_frac"] for s in a)
            marg = [min(s["min_limit_margin"][i] for s in a) for i in range(3)]
            pkb = max(s["error_peak_mm"] for s in b)
            pka = max(s["error_peak_mm"] for s in a)
            entry.update(before_error_rms_mm=mb, after_error_rms_mm=ma, before_error_ratio=rb,
                         before_error_peak_mm=pkb, after_error_peak_mm=pka,
                         after_error_ratio=ra, factor=mb / ma if ma > 0 else math.inf,
                         after_spool_saturated_frac=sat, after_min_limit_margin=marg,
                         per_seed_factor=[x["error_rms_mm"] / y["error_rms_mm"] for x, y in zip(b, a)])
            rows.append(f"  {sea_label(sea):22s} {mb:9.4f} ({100 * rb:6.3f} %)  {ma:9.4f} ({100 * ra:6.3f} %)"
                        f"  {mb / ma:5.2f}x  {pkb:8.3f} -> {pka:6.3f}    {100 * sat:5.2f} %   "
                        + "/".join(f"{v:.3f}" for v in marg))
        else:
            entry["failed"] = True
            rows.append(f"  {sea_label(sea):22s} a held-out run failed")
        data["sea_states"].append(entry)
    if all_b and all_a and len(all_b) == len(seas) * len(seeds):
        fb, fa = sum(all_b) / len(all_b), sum(all_a) / len(all_a)
        data["before_error_ratio"] = fb
        data["after_error_ratio"] = fa
        data["factor"] = fb / fa if fa > 0 else math.inf
        per = [x / y for x, y in zip(all_b, all_a)]
        data["per_run_factor_min"] = min(per)
        data["per_run_factor_max"] = max(per)
    return rows, data


# --------------------------------------------------------------------------- the command


def add_tune_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``hil tune`` (no heavy imports: the CLI builds every parser)."""
    p.add_argument("--config", metavar="FILE", help="the model and starting gains (TOML over the defaults, e.g. "
                                                   "a calibrated model)")
    p.add_argument("--out", metavar="FILE", default="tuned_gains.toml",
                   help="where to write the tuned [controller] fragment (default tuned_gains.toml)")
    p.add_argument("--gains", default=",".join(DEFAULT_GAINS), metavar="LIST",
                   help="comma-separated [controller] keys to tune; pi_kp_1_m_s / pi_ki_1_m tune all three "
                        "joints, pi_ki_1_m[1] one (default: %(default)s; also velocity_filter_hz)")
    p.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                   help="search bounds of a key (repeatable), e.g. kp_task_1_s=1:20")
    p.add_argument("--seas", default=",".join(f"{s['significant_height_m']:g}:{s['mean_period_s']:g}:"
                                              f"{s['spectrum']}" for s in DEFAULT_SEAS),
                   metavar="H:T[:SPEC],...", help="sea states (m, s, pm|jonswap; default %(default)s)")
    p.add_argument("--seeds", default="0,1", metavar="LIST", help="seeds tuned on (default 0,1)")
    p.add_argument("--holdout-seeds", default="100,101,102", metavar="LIST",
                   help="seeds for the before/after comparison, never tuned on (default 100,101,102)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S",
                   help="simulated time of each tuning run (default 20 s)")
    p.add_argument("--eval-duration", type=float, default=60.0, metavar="S",
                   help="simulated time of each held-out run (default 60 s)")
    p.add_argument("--iterations", type=int, default=16, metavar="N", help="pattern-search iterations (default 16)")
    p.add_argument("--step", type=float, default=0.125, metavar="U",
                   help="initial step, a fraction of each gain's (log) range (default 0.125)")
    p.add_argument("--max-time", type=float, default=420.0, metavar="S",
                   help="stop the search before an iteration would end past this (default 420 s)")
    p.add_argument("--gain-margin", type=float, default=1.5, metavar="X",
                   help="gain-margin runs: every feedback gain x X, one seed per sea state; 1 turns them off "
                        "(default 1.5)")
    p.add_argument("--robust-weight", type=float, default=0.5, metavar="W",
                   help="weight of the gain-margin runs in the objective (default 0.5)")
    p.add_argument("--max-saturation", type=float, default=0.01, metavar="FRAC",
                   help="share of cycles with a saturated spool allowed before the penalty (default 0.01)")
    p.add_argument("--min-margin", type=float, nargs=3, metavar=("RAD", "RAD", "M"),
                   help="required margin to the joint limits (default: loop.limit_margin)")
    p.add_argument("--backend", default="vector", choices=("vector", "process", "dask"),
                   help="vector: numpy over (candidate, scenario) in each worker; process: one run_sim per "
                        "worker task; dask: the vector batches as Dask tasks (a LocalCluster of --workers, or "
                        "--scheduler) (default vector: faster here, see bench/tune.py)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="with --backend dask: an existing Dask scheduler (default: a LocalCluster on 127.0.0.1)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="worker processes (default 2)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--no-progress", action="store_true")


def _load_raw(path: str | None) -> dict[str, Any]:
    import tomllib

    raw = raw_defaults()
    if path is None:
        return raw
    p = Path(path)
    try:
        user = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    raw = merge_overrides(raw, user)
    build_config(raw)  # validate now, naming the field
    return raw


def _parse_bounds(items: Sequence[str]) -> dict[str, tuple[float, float]]:
    out = {}
    for it in items:
        key, _, rng = it.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            out[key.strip()] = (float(lo), float(hi))
        except ValueError:
            raise ConfigError(f"tune.bounds: {it!r} must be KEY=LO:HI") from None
        if key.strip() not in GAIN_BOUNDS:
            raise ConfigError(f"tune.bounds: {key!r} is not tunable (known: {', '.join(GAIN_BOUNDS)})")
    return out


def main_tune(a: argparse.Namespace) -> int:
    """``hil tune``: search, held-out comparison, fragment. Exit 0 if the tuned gains are better on the
    held-out seeds, 1 if not (the fragment is still written, and says so)."""
    from hil.tools.progress import ProgressBar

    wall0 = time.perf_counter()
    raw = _load_raw(a.config)
    space = gain_space(a.gains.split(","), _parse_bounds(a.bounds))
    seas = parse_seas(a.seas)
    seeds = parse_ints(a.seeds, "seeds")
    holdout = parse_ints(a.holdout_seeds, "holdout_seeds")
    if set(seeds) & set(holdout):
        raise ConfigError(f"tune.holdout_seeds: {sorted(set(seeds) & set(holdout))} also tuned on")
    for name, v in (("duration", a.duration), ("eval_duration", a.eval_duration)):
        if not v > 0.0:
            raise ConfigError(f"tune.{name}: {v} must be > 0")
    if a.iterations < 1:
        raise ConfigError(f"tune.iterations: {a.iterations} must be >= 1")
    if not 0.0 < a.step <= 0.5:
        raise ConfigError(f"tune.step: {a.step} must be in (0, 0.5]")
    base_cfg = build_config(raw)
    margin = tuple(a.min_margin) if a.min_margin is not None else base_cfg.loop.limit_margin
    if not a.gain_margin >= 1.0:
        raise ConfigError(f"tune.gain_margin: {a.gain_margin} must be >= 1")
    if not a.robust_weight >= 0.0:
        raise ConfigError(f"tune.robust_weight: {a.robust_weight} must be >= 0")
    scen = scenarios_for(seas, seeds, a.duration)
    robust = (scenarios_for(seas, seeds[:1], a.duration, a.gain_margin)
              if a.gain_margin > 1.0 and a.robust_weight > 0.0 else [])
    start = gains_from_raw(raw, space)
    say = (lambda *x: None) if a.json else (lambda *x: print(*x, flush=True))
    say(f"hil tune: {len(space)} gains, {len(seas)} sea states x seeds {','.join(map(str, seeds))} x "
        f"{a.duration:g} s + {len(robust)} runs with the feedback gains x{a.gain_margin:g} "
        f"({len(scen) + len(robust)} runs per candidate), backend {a.backend} x {a.workers} workers")
    if getattr(a, "scheduler", None) and a.backend != "dask":
        raise ConfigError("tune.scheduler: needs --backend dask")
    with Evaluator(a.backend, a.workers, getattr(a, "scheduler", None)) as ev:
        bar = ProgressBar("hil tune: search", enabled=not a.no_progress)

        def on_it(i: int, fx: float) -> None:
            bar.label = f"hil tune: search it {i}/{a.iterations} J {fx:.4g}"

        try:
            res = pattern_search(make_objective(raw, space, scen, ev, margin, a.max_saturation, robust,
                                                a.robust_weight), space, start,
                                 iterations=a.iterations, step0=a.step, max_time_s=a.max_time, progress=bar,
                                 on_iteration=on_it)
        finally:
            bar.close()
        tuned = [round_sig(v) for v in res.values]
        # held-out: the reference model (run_sim), start and tuned gains, seeds never tuned on
        hold = scenarios_for(seas, holdout, a.eval_duration)
        t_hold = time.perf_counter()
        bar = ProgressBar("hil tune: held-out", enabled=not a.no_progress)
        try:
            both = evaluate_gains(raw, space, [res.start, tuned], hold, ev, bar, backend="process")
        finally:
            bar.close()
        hold_wall = time.perf_counter() - t_hold
    rows, table = _held_out_table(seas, holdout, both[0], both[1])
    factor = table.get("factor", math.nan)
    better = math.isfinite(factor) and factor > 1.0
    wall = time.perf_counter() - wall0
    src = f"the model of {a.config}" if a.config else "the shipped model"
    comment = [
        f"Controller gains tuned by `hil tune` on {src} ({time.strftime('%Y-%m-%d %H:%M')}).",
        "Read by hil sim --config FILE and hil run --config FILE (any subset of control.toml)."
        + (f" Tuned on {a.config}: use with its parameters." if a.config else ""),
        f"Objective: mean over {len(scen)} runs ({'; '.join(sea_label(s) for s in seas)}; seeds "
        f"{','.join(map(str, seeds))}; {a.duration:g} s) of error_rms / heave_rms,",
        f"  spool saturation <= {100 * a.max_saturation:g} %, limit margin >= {list(margin)}, "
        f"+ {a.robust_weight:g} x the same at feedback gains x{a.gain_margin:g}. J {res.start_cost:.5g} -> {res.cost:.5g}.",
        f"Held-out seeds {','.join(map(str, holdout))} x {a.eval_duration:g} s: error / heave "
        f"{100 * table.get('before_error_ratio', math.nan):.4g} % -> {100 * table.get('after_error_ratio', math.nan):.4g} %"
        f" (factor {factor:.3g})" + ("" if better else ": NOT AN IMPROVEMENT"),
    ]
    for e in table["sea_states"]:
        if "factor" in e:
            comment.append(f"  {e['label']}: {e['before_error_rms_mm']:.4g} mm -> {e['after_error_rms_mm']:.4g} mm "
                           f"({e['factor']:.3g}x)")
    out = write_fragment(a.out, raw, space, tuned, comment)
    result = {
        "gains": {g.name: v for g, v in zip(space, tuned)},
        "start_gains": {g.name: v for g, v in zip(space, res.start)},
        "objective_start": res.start_cost, "objective_tuned": res.cost,
        "iterations": res.iterations, "candidates": res.candidates, "stopped": res.stopped,
        "history": res.history, "held_out": table, "factor": factor, "improved": better,
        "search_wall_s": res.wall_s, "held_out_wall_s": hold_wall, "wall_s": wall,
        "backend": a.backend, "workers": a.workers, "out": str(out),
    }
    if a.json:
        print(json.dumps(result))
        return 0 if better else 1
    say(f"search: {res.iterations} iterations, {res.candidates} candidates x {len(scen) + len(robust)} runs, "
        f"J {res.start_cost:.5g} -> {res.cost:.5g} ({res.stopped}), {res.wall_s:.0f} s")
    say("tuned gains (start -> tuned):")
    for g, s0, v in zip(space, res.start, tuned):
        say(f"  {g.name:22s} {_fmt(s0):>10s} -> {_fmt(v)}")
    say(f"held-out seeds {','.join(map(str, holdout))}, {a.eval_duration:g} s each (hil.tools.sim.run_sim), "
        "mean over seeds:")
    say(f"  {'sea state':22s} {'start RMS mm (ratio)':>20s}  {'tuned RMS mm (ratio)':>20s}  factor  "
        "peak mm start -> tuned  tuned sat  tuned min margin (rad/rad/m)")
    for r in rows:
        say(r)
    if math.isfinite(factor):
        say(f"  {'all (mean ratio)':22s} {'':9s} ({100 * table['before_error_ratio']:6.3f} %)  {'':9s} "
            f"({100 * table['after_error_ratio']:6.3f} %)  {factor:5.2f}x  (per run {table['per_run_factor_min']:.2f}x"
            f" .. {table['per_run_factor_max']:.2f}x)")
    if better:
        say(f"the tuned gains lower the error RMS of the start gains by {factor:.2f}x on held-out seeds")
    else:
        say(f"the tuned gains do NOT lower the error on held-out seeds (factor {factor:.3g}); keep the start gains")
    say(f"wrote {out}  (hil sim --config {out}; hil run --config {out})")
    say(f"wall time {wall:.0f} s (search {res.wall_s:.0f} s, held-out {hold_wall:.0f} s)")
    return 0 if better else 1
