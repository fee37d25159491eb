"""The vectorised closed loop of ``hil tune`` and ``hil operability``: :func:`batch_run`, many
configurations of :func:`hil.tools.sim.run_sim` at once, built from the batched rig
(:class:`simulated_bus.batch_rig.BatchRig`, spool integrated, and its sensors) and the
batched law (:class:`hil.control.batch_law.BatchToolPointLaw`); and the task functions the
worker pools and :class:`hil.tools.executor.DaskExecutor` run (:func:`run_batch`,
:func:`run_each`)."""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from hil.control.batch_law import BatchToolPointLaw, compensation_references, tool_points_earth
from hil.core.kinematics import forward_kinematics
from hil.core.params import Config
from simulated_bus.batch_rig import BatchRig, BatchSensors
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import RigModel
from simulated_bus.sensors import NOISE_DRAWS_PER_READING, SENSOR_SEED_OFFSET

__all__ = ["batch_run", "run_batch", "run_each", "run_one", "trim_summary"]

log = logging.getLogger(__name__)

"""run_sim's sensor noise generator is seeded with sim.seed + this (hil.tools.sim)."""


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
    x0 = RigModel(m, dt).equilibrium_state(s0.q0)
    rig = BatchRig(m, dt)
    sensors = BatchSensors(m)
    law = BatchToolPointLaw(m, [c.controller for c in cfgs])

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
        target[:, u] = tool_points_earth(fx0, fy0, float(p0.heave_m[0]), float(p0.pitch_rad[0]), e)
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
            h = ps.heave_m
            out[0:7, :, u] = (h, ps.heave_rate_m_s, ps.pitch_rad, ps.pitch_rate_rad_s, ps.pitch_acc_rad_s2,
                              ps.base_acc_x_m_s2, ps.base_acc_y_m_s2)
            out[7:11, :, u] = compensation_references(target[0, u], target[1, u], h, ps.heave_rate_m_s,
                                                      ps.pitch_rad, ps.pitch_rate_rad_s, e)
            sum_h2[u] += float(h @ h)
        return out
    per_meas = NOISE_DRAWS_PER_READING
    need = (n_cycles + 1) * per_meas
    noise = np.empty((len(seed_keys), n_cycles + 1, per_meas))
    for seed, u in seed_keys.items():
        rng = np.random.default_rng(seed + SENSOR_SEED_OFFSET)  # as run_sim's SensorModel
        blocks = []
        got = 0
        while got < need:
            blocks.append(rng.standard_normal(4096))
            got += 4096
        noise[u] = np.concatenate(blocks)[:need].reshape(n_cycles + 1, per_meas)

    col = lambda v: np.asarray(v, dtype=float).reshape(-1, 1)  # noqa: E731
    qmin = col(m.q_min)
    qmax = col(m.q_max)
    alpha = np.array([dt_c / (1.0 / (2.0 * math.pi * c.controller.velocity_filter_hz) + dt_c) for c in cfgs])
    inv_dtc = 1.0 / dt_c

    # --- state (true rig), estimator state
    q = np.tile(col(x0[0:3]), (1, n))
    qd = np.tile(col(x0[3:6]), (1, n))
    pa = np.tile(col(x0[6:12:2]), (1, n))
    pb = np.tile(col(x0[7:12:2]), (1, n))
    xs = np.tile(col(x0[12:15]), (1, n))
    vs = np.tile(col(x0[15:18]), (1, n))
    qd_est = np.zeros((3, n))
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
        return sensors.measure(q, pa, pb, noise[noise_idx, k_meas, :].T)

    with np.errstate(all="ignore"):
        q_prev = None                    # the estimator has no estimate before its second reading
        chunk = max(1, int(rate))
        k = 0
        while k < n_cycles:
            kn = min(n_cycles, k + chunk)
            blk = plat_block(k, kn)[:, :, scen_idx]  # (11, C, n)
            for j in range(kn - k):
                kk = k + j
                h, hd, ph, phd, phdd, aax, aay, xr1, xr2, xdr1, xdr2 = blk[:, j]
                # sensors and velocity estimate
                qm, pam, pbm = measure(kk)
                if q_prev is not None:
                    qd_est += alpha * ((qm - q_prev) * inv_dtc - qd_est)
                q_prev = qm
                u = law.step(qm, qd_est, pam, pbm, xr1, xr2, xdr1, xdr2)
                # statistics on the true state at the start of the cycle
                fx, fy = _tool_points(q, l1, l2)
                ex, ey = tool_points_earth(fx, fy, h, ph, e)
                ex -= tx
                ey -= ty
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
                field = rig.acceleration_field((ph, phd, phdd, aax, aay))
                for _ in range(n_sub):
                    opening = rig.spool_step(xs, vs, u)
                    rig.step(q, qd, pa, pb, opening, None, field=field)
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


def _tool_points(q: np.ndarray, l1: float, l2: float) -> tuple[np.ndarray, np.ndarray]:
    """:func:`hil.core.kinematics.forward_kinematics` on the columns of q (3, n): base-frame (x, y) (m)."""
    a = q[0] - q[1]
    r = l2 + q[2]
    return l1 * np.cos(q[0]) + r * np.cos(a), l1 * np.sin(q[0]) + r * np.sin(a)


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


# --------------------------------------------------------------------------- the task functions


_SUMMARY_KEYS = ("duration_s", "error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "min_limit_margin",
                 "final_limit_margin", "spool_saturated_frac", "spool_saturated_frac_per_valve", "realtime_factor",
                 "wall_s", "seed")


def trim_summary(s: dict) -> dict:
    """The figures of a run's summary that tune and operability use (what a worker sends back)."""
    return {k: s[k] for k in _SUMMARY_KEYS if k in s}


def run_one(cfg: Config, progress: Callable[[float], None] | None = None) -> dict | None:
    """One :func:`hil.tools.sim.run_sim`, its trimmed summary, or None if the model raised (an
    unstable candidate is bad, not fatal). ``progress`` gets the fraction done."""
    from hil.tools.sim import run_sim

    try:
        return trim_summary(run_sim(cfg, progress=progress).summary)
    except (ArithmeticError, ValueError, OverflowError):
        return None


def run_each(cfgs: Sequence[Config], progress: Callable[[float], None] | None = None) -> list[dict | None]:
    """:func:`run_one` for each configuration in turn; ``progress`` gets the fraction of their
    simulated time done."""
    total = sum(c.sim.duration_s for c in cfgs) or 1.0
    out = []
    done = 0.0
    for c in cfgs:
        d = c.sim.duration_s
        sub = None if progress is None else (lambda f, _done=done, _d=d: progress((_done + f * _d) / total))
        out.append(run_one(c, sub))
        done += d
    return out


def run_batch(cfgs: Sequence[Config], progress: Callable[[float], None] | None = None) -> list[dict | None]:
    """:func:`batch_run` of ``cfgs``, trimmed summaries in order; if the batch itself raises,
    :func:`run_each` instead (``progress`` then starts again from 0)."""
    cfgs = list(cfgs)
    try:
        return [trim_summary(s) for s in batch_run(cfgs, progress)]
    except (ArithmeticError, ValueError, OverflowError) as exc:
        log.info("batch_run of %d runs raised (%s): one run_sim each", len(cfgs), exc)
        if progress is not None:
            progress(0.0)
        return run_each(cfgs, progress)
