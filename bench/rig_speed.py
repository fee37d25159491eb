"""Rig model speed and accuracy: the fixed-step integrator against scipy's solve_ivp.

Scenario: the default rig from rest at sim.q0, open loop, spools driven by
smooth sinusoids (|u| <= 0.15), the platform moving under the default sea state,
for --duration seconds. Reference: solve_ivp(Radau) at rtol 1e-9 on the same
f(t, x, u, base) (RigModel.rhs). Accuracy: RMS over time of the tool-point
deviation (mm) and of the chamber pressures (bar) from the reference.
For each fixed step it prints the accuracy and the real-time factor (median of
--repeats runs); then, for solve_ivp methods at a ladder of tolerances, the
cheapest run at least as accurate as the default 0.5 ms step, and the time ratio.
Last, the batched model (simulated_bus.batch_rig.BatchRig with its spools, what hil tune's
closed loop steps): CPU time per step over batches of 1 to 1000 trajectories, per
trajectory-step, and against the scalar RigModel.step (why the scalar stays the reference
for one run). --batch-only skips everything else.

    python bench/rig_speed.py [--duration 5] [--repeats 5] [--batch-only]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np
from scipy.integrate import solve_ivp

from hil.core.kinematics import forward_kinematics
from hil.core.params import default_config
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import RigModel


def spool_input(t: float) -> tuple[float, float, float]:
    return (0.12 * math.sin(2 * math.pi * 0.4 * t), 0.10 * math.sin(2 * math.pi * 0.7 * t + 1.0),
            0.15 * math.sin(2 * math.pi * 0.3 * t + 2.0))


def base_at(platform: PlatformMotion, t: float):
    p = platform.sample(np.array([t]))
    return (float(p.pitch_rad[0]), float(p.pitch_rate_rad_s[0]), float(p.pitch_acc_rad_s2[0]),
            float(p.base_acc_x_m_s2[0]), float(p.base_acc_y_m_s2[0]))


def run_fixed(cfg, platform, dt: float, duration: float, t_out: np.ndarray) -> tuple[np.ndarray, float]:
    rig = RigModel(cfg.manipulator, dt)
    x = rig.equilibrium_state(cfg.sim.q0)
    n = round(duration / dt)
    ts = np.arange(n) * dt
    ps = platform.sample(ts)
    base = list(zip(ps.pitch_rad.tolist(), ps.pitch_rate_rad_s.tolist(), ps.pitch_acc_rad_s2.tolist(),
                    ps.base_acc_x_m_s2.tolist(), ps.base_acc_y_m_s2.tolist()))
    us = [spool_input(t) for t in ts.tolist()]
    out_idx = set(np.round(t_out / dt).astype(int).tolist())
    rows = []
    t0 = time.perf_counter()
    for k in range(n):
        if k in out_idx:
            rows.append(list(x))
        rig.step(x, us[k], base[k])
    wall = time.perf_counter() - t0
    return np.array(rows), wall


def run_ivp(cfg, platform, method: str, rtol: float, duration: float, t_out: np.ndarray):
    rig = RigModel(cfg.manipulator)
    x0 = rig.equilibrium_state(cfg.sim.q0)
    atol = np.array([1e-9] * 6 + [1.0] * 6 + [1e-9] * 6) * (rtol / 1e-9)

    def f(t, x):
        return rig.rhs(t, x, spool_input(t), base_at(platform, t))

    t0 = time.perf_counter()
    sol = solve_ivp(f, (0.0, t_out[-1]), x0, method=method, t_eval=t_out, rtol=rtol, atol=atol)
    wall = time.perf_counter() - t0
    if not sol.success:
        return None, wall, sol.nfev
    return sol.y.T, wall, sol.nfev


def oil_column_modes(cfg) -> list[tuple[float, float]]:
    """(frequency Hz, damping ratio) of the rig linearised at rest at sim.q0, Coulomb friction
    left out (it only damps near zero velocity), spool modes excluded."""
    import dataclasses

    m = dataclasses.replace(cfg.manipulator, coulomb_n=(0.0, 0.0, 0.0))
    rig = RigModel(m)
    x0 = np.array(rig.equilibrium_state(cfg.sim.q0))
    a = np.zeros((18, 18))
    for i in range(18):
        h = 1e-6 * max(1.0, abs(x0[i]))
        xp, xm = x0.copy(), x0.copy()
        xp[i] += h
        xm[i] -= h
        a[:, i] = (np.array(rig.rhs(0.0, xp, (0, 0, 0))) - np.array(rig.rhs(0.0, xm, (0, 0, 0)))) / (2 * h)
    spool_hz = set(round(f, 3) for f in m.valve_bandwidth_hz)
    out = []
    for ev in np.linalg.eigvals(a):
        if ev.imag > 1e-6:
            f = abs(ev) / (2 * np.pi)
            if round(f, 3) not in spool_hz:
                out.append((f, -ev.real / abs(ev)))
    return sorted(out)


def deviation(cfg, a: np.ndarray, b: np.ndarray) -> tuple[float, float]:
    m = cfg.manipulator
    pa = np.array([forward_kinematics(*r[:3], m.link1_m, m.link2_m) for r in a])
    pb = np.array([forward_kinematics(*r[:3], m.link1_m, m.link2_m) for r in b])
    pos_mm = 1e3 * float(np.sqrt(np.mean(np.sum((pa - pb) ** 2, axis=1))))
    p_bar = 1e-5 * float(np.sqrt(np.mean((a[:, 6:12] - b[:, 6:12]) ** 2)))
    return pos_mm, p_bar


def batched_speed(cfg, repeats: int, steps: int = 2000) -> None:
    """CPU microseconds per BatchRig step (spools integrated, base motion held) at several batch
    sizes, median and range of ``repeats``, against the scalar RigModel.step per trajectory."""
    from simulated_bus.batch_rig import BatchRig

    m = cfg.manipulator
    rig = RigModel(m)
    x0 = rig.equilibrium_state(cfg.sim.q0)
    base = (0.01, 0.02, 0.05, 0.1, 0.3)
    u = (0.05, -0.04, 0.03)
    scalar = []
    for _ in range(repeats):
        x = list(x0)
        t0 = time.process_time()
        for _ in range(steps):
            rig.step(x, u, base)
        scalar.append((time.process_time() - t0) / steps * 1e6)
    s_med = statistics.median(scalar)
    print(f"\nbatched rig (BatchRig.step + spool_step), CPU time, median of {repeats} x {steps} steps:")
    print(f"  scalar RigModel.step: {s_med:.1f} us per step ({min(scalar):.1f}..{max(scalar):.1f})")
    print(f"  {'batch':>6} {'us/step':>9} {'min..max':>15} {'us per run-step':>16} {'vs scalar':>10}")
    for n in (1, 10, 100, 200, 1000):
        br = BatchRig(m, rig.dt_s)
        X = np.tile(np.array(x0).reshape(-1, 1), (1, n))
        un = np.tile(np.array(u).reshape(-1, 1), (1, n))
        field = br.acceleration_field([np.full(n, v) for v in base])
        walls = []
        for _ in range(repeats):
            q, w, pa, pb = X[0:3].copy(), X[3:6].copy(), X[6:12:2].copy(), X[7:12:2].copy()
            xs, vs = X[12:15].copy(), X[15:18].copy()
            k = max(200, steps // max(1, n // 50))
            t0 = time.process_time()
            for _ in range(k):
                br.step(q, w, pa, pb, br.spool_step(xs, vs, un), None, field=field)
            walls.append((time.process_time() - t0) / k * 1e6)
        med = statistics.median(walls)
        print(f"  {n:6d} {med:9.1f} {min(walls):7.1f}..{max(walls):<7.1f} {med / n:16.2f} {med / n / s_med:9.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds (default 5)")
    ap.add_argument("--repeats", type=int, default=5, help="timing repeats of the fixed-step runs")
    ap.add_argument("--batch-only", action="store_true", help="only the batched model's timing")
    args = ap.parse_args()
    cfg = default_config()
    if args.batch_only:
        batched_speed(cfg, args.repeats)
        return
    platform = PlatformMotion(cfg.sea, cfg.manipulator.base_offset_m, seed=0)
    dur = args.duration
    t_out = np.arange(0.0, dur - 1e-9, 0.01)
    print(f"reference: solve_ivp Radau rtol 1e-9 over {dur} s ...", flush=True)
    ref, ref_wall, ref_nfev = run_ivp(cfg, platform, "Radau", 1e-9, dur, t_out)
    print(f"  {ref_wall:.1f} s wall, {ref_nfev} evaluations")
    print("\nfixed-step integrator (RigModel.step):")
    print(f"  {'dt ms':>6} {'pos RMS mm':>11} {'p RMS bar':>10} {'RTF median':>11} {'RTF min..max':>14}")
    fixed = {}
    for dt in (1e-3, 5e-4, 2.5e-4):
        walls = []
        for _ in range(args.repeats):
            rows, wall = run_fixed(cfg, platform, dt, dur, t_out)
            walls.append(wall)
        pos, pres = deviation(cfg, rows, ref)
        rtf = [dur / w for w in walls]
        fixed[dt] = (pos, pres, statistics.median(walls))
        print(f"  {dt * 1e3:6.2f} {pos:11.4f} {pres:10.4f} {statistics.median(rtf):11.1f} "
              f"{min(rtf):6.1f}..{max(rtf):<6.1f}")
    pos0, pres0, wall0 = fixed[5e-4]
    print(f"\nsolve_ivp at matching accuracy (pos <= {pos0:.4f} mm and p <= {pres0:.4f} bar):")
    for method in ("Radau", "BDF", "LSODA"):
        found = None
        for rtol in (1e-3, 3e-4, 1e-4, 3e-5, 1e-5, 3e-6, 1e-6, 3e-7, 1e-7):
            y, wall, nfev = run_ivp(cfg, platform, method, rtol, dur, t_out)
            if y is None:
                continue
            pos, pres = deviation(cfg, y, ref)
            if pos <= pos0 and pres <= pres0:
                found = (rtol, wall, nfev, pos, pres)
                break
        if found is None:
            print(f"  {method:6}: no tolerance down to 1e-7 matched")
            continue
        rtol, wall, nfev, pos, pres = found
        print(f"  {method:6}: rtol {rtol:g}: {wall:.2f} s wall ({nfev} evaluations), pos {pos:.4f} mm, "
              f"p {pres:.4f} bar -> fixed step is {wall / wall0:.1f}x faster")
    print("\nnote: in closed loop the spool command changes every control cycle,")
    print("so an adaptive solver restarts every 2 ms; the open-loop ratio above is its best case.")
    print(f"\ndefault step 0.5 ms: rig model alone runs {dur / wall0:.1f}x real time (target >= 5x)")
    print("\noil-column modes, linearised at rest at sim.q0 (Coulomb friction off):")
    for f, z in oil_column_modes(cfg):
        print(f"  {f:7.2f} Hz  damping ratio {z:.3f}   w dt at 0.5 ms = {2 * np.pi * f * 5e-4:.2f}")
    batched_speed(cfg, args.repeats)


if __name__ == "__main__":
    main()
