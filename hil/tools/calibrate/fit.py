"""The multiple-shooting fit: :class:`ShootingProblem` and :func:`run_calibrate`.

The recording is cut into segments, each replayed from its own initial state (solved
inside each evaluation by Gauss-Newton: variable projection) by one
:class:`simulated_bus.batch_rig.BatchRig` run over all segments and all forward-difference
perturbations; ``scipy.optimize.least_squares`` sees the parameters only. See
:mod:`hil.tools.calibrate` for the method and the outputs.
"""

from __future__ import annotations

import json
import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.params import ConfigError, Manipulator, build_config
from hil.core.toml_tables import merge_overrides, raw_defaults, read_toml
from hil.tools.calibrate.identifiability import covariance, excitation_problems, refusal, sigma_problems
from hil.tools.calibrate.output import CalibrationResult, write_calibrated_toml, write_plots
from hil.tools.calibrate.recording import Recording, base_motion, derivative, load_recording, sensor_sigma
from hil.tools.calibrate.specs import DEFAULT_PARAMS, SIGNALS, CalibrationError, ParamSpec, parse_params, with_values
from simulated_bus.batch_rig import BatchRig, spool_openings

__all__ = ["ShootingProblem", "run_calibrate"]

logger = logging.getLogger(__name__)


def log_info(line: str) -> None:
    """One progress line to this module's logger (INFO)."""
    logger.info("%s", line)

_H_THETA = 1e-6       # finite-difference step of the parameter ratios
_H_STATE = 1e-3       # ... and of the initial states, in units of their scale
_V_SCALE = 3e-3       # scale and prior 1-sigma of the initial velocities (rad/s, rad/s, m/s)
_PREFIT_FACTOR = 5.0  # before the fit, refuse a parameter whose predicted 1-sigma exceeds this x the limit
_Z_ITER = 5           # at most this many replays to solve the initial states per evaluation
_Z_TOL = 1e-2         # the initial states are solved when their Gauss-Newton step is below this (scaled)


class ShootingProblem:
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
    Every replay is one :class:`simulated_bus.batch_rig.BatchRig` run of all segments and all forward-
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
        qd = np.stack([derivative(rec.y[:, i], rec.dt_s) for i in range(3)], axis=1)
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
    """Fit ``params_to_fit`` to the recording, starting from ``start``; see :mod:`hil.tools.calibrate`.

    ``start``: None (shipped defaults), the path of a TOML file like ``hil sim --config``
    takes, or a dict of the same shape; its ``[sensors]`` give the residual scaling.
    ``out_dir`` (None: write nothing) receives ``manipulator_calibrated.toml``, the two
    plots and ``calibration.json``. Raises :class:`CalibrationError` for a recording that
    cannot identify a parameter (naming it), :class:`hil.core.params.ConfigError` for bad
    arguments. Reports its progress when ``verbose``: through ``log`` if given (``hil
    calibrate`` passes one that writes stderr), else this module's logger at INFO; prints
    nothing (the report is :func:`hil.tools.calibrate.output.format_result` of the result).
    """
    from scipy.optimize import least_squares

    wall0 = time.perf_counter()
    say = log if log is not None else log_info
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

    problems = excitation_problems(rec, specs, m, used)
    if problems:
        raise refusal(problems, specs, rec)

    prob = ShootingProblem(m, specs, rec, rig_dt, L, S, ftol)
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
    problems = sigma_problems(specs, start_vals, covariance(info0), prob.scale, info0,
                              _PREFIT_FACTOR * max_rel_sigma, "predicted at the start values and the sensor noise")
    if problems:
        raise refusal(problems, specs, rec)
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
    cov = covariance(info) * s2
    values = x * prob.scale
    problems = sigma_problems(specs, values, cov, prob.scale, info, max_rel_sigma,
                              "at the fitted values and the actual residuals")
    if problems:
        raise refusal(problems, specs, rec)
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
        manipulator=with_values(m, specs, values),
        n_segments=S, segment_s=L * rec.dt_s, rows_used=S * L, rows_total=n_rows,
        nfev=int(sol.nfev), njev=int(sol.njev or 0), model_replays=prob.n_replays,
        status=sol.message, at_bound=at_bound,
    )
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        toml_path = out / "manipulator_calibrated.toml"
        header = [
            "Calibrated rig parameters: written by `hil calibrate` (hil.tools.calibrate).",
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
            for p in write_plots(out, t, meas.reshape(-1, 9), y_fit.reshape(-1, 9), y_start.reshape(-1, 9),
                                 seg_t, m):
                res.files[p.stem] = str(p)
        res.wall_s = time.perf_counter() - wall0
        js = out / "calibration.json"
        res.files["json"] = str(js)
        js.write_text(json.dumps(res.as_dict(), indent=2) + "\n", encoding="utf-8")
    res.wall_s = time.perf_counter() - wall0
    return res
