"""`hil calibrate` against its issue-6 target: on a recording made from the simulated rig
with known parameters and sensor noise, calibration started from values 30 % off
recovers each identifiable parameter within 5 % and the pressure RMS residual within
2x the sensor noise.

Per seed: `make_recording` runs the shipped closed loop (sea state, gains, q0) for
--duration seconds with the shipped (true) parameters and writes the CSV with
sensor noise and quantisation on q and the pressures; `run_calibrate` fits the
default set (3 valve flows, bulk modulus, 3 viscous, 3 Coulomb, payload) from
start values --off away from the truth (alternately above and below). Prints per
parameter: true, start, fitted, error %, fitted 1-sigma %, PASS/FAIL (|error| <= 5 %);
the residual RMS per signal (SI) against the sensor 1-sigma; the wall time; then
the median and spread over the seeds.

    python bench/calibrate.py [--duration 30] [--seeds 0,1,2] [--segment 1.0] [--off 0.3] [--out DIR]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from hil.core.params import load_config
from hil.tools.calibrate import DEFAULT_PARAMS, SIGNALS, CalibrationError, parse_params, run_calibrate
from hil.tools.calibrate.synthetic import make_recording

PARAM_TOL = 0.05      # issue 6: each identifiable parameter within 5 %
PRESSURE_TOL = 2.0    # ... and the pressure RMS residual within 2x the sensor noise


def start_overrides(m, off: float) -> dict:
    """Start values `off` away from the truth: valves up/down/up, beta down, viscous
    up/down/up, Coulomb down/up/down, payload up."""
    up, dn = 1.0 + off, 1.0 - off
    return {
        "valve": {"nominal_flow_m3_s": [v * f for v, f in zip(m.valve_nominal_flow_m3_s, (up, dn, up))]},
        "oil": {"bulk_modulus_pa": m.bulk_modulus_pa * dn},
        "friction": {"viscous_n_s_m": [v * f for v, f in zip(m.viscous_n_s_m, (up, dn, up))],
                     "coulomb_n": [v * f for v, f in zip(m.coulomb_n, (dn, up, dn))]},
        "mass": {"payload_kg": m.payload_kg * up},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=30.0, help="recording length (s), default 30")
    ap.add_argument("--seeds", default="0,1,2", help="comma-separated seeds (sea state and sensor noise)")
    ap.add_argument("--segment", type=float, default=1.0, help="shooting segment (s), default 1")
    ap.add_argument("--off", type=float, default=0.3, help="start values this fraction off, default 0.3")
    ap.add_argument("--out", help="directory for recordings and results (default: a temp dir)")
    a = ap.parse_args()
    seeds = [int(s) for s in a.seeds.split(",") if s.strip()]
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="bench-calibrate-"))
    cfg = load_config()
    truth = cfg.manipulator
    specs = parse_params(DEFAULT_PARAMS)
    start = start_overrides(truth, a.off)
    print(f"calibrate bench: {a.duration:g} s recordings (closed loop, shipped parameters, sensor noise), "
          f"seeds {seeds}, start {100 * a.off:g} % off, segments {a.segment:g} s; output in {out}")
    errors: dict[str, list[float]] = {s.name: [] for s in specs}
    p_ratio, walls, rec_walls, ok_all = [], [], [], True
    for seed in seeds:
        t0 = time.perf_counter()
        csv = make_recording(cfg, a.duration, seed, out / f"seed{seed}" / "timeseries.csv")
        rec_walls.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        try:
            res = run_calibrate(csv, out / f"seed{seed}" / "calibration", DEFAULT_PARAMS, start=start,
                                segment_s=a.segment, verbose=False)
        except CalibrationError as exc:
            print(f"\nseed {seed}: REFUSED: {exc}\nFAIL")
            ok_all = False
            continue
        wall = time.perf_counter() - t0
        walls.append(wall)
        print(f"\nseed {seed}: {res.n_segments} segments, {res.nfev} evaluations, {res.njev} Jacobians, "
              f"{res.model_replays} batched replays, fit {wall:.1f} s (recording {rec_walls[-1]:.1f} s); {res.status}")
        print(f"  {'parameter':<15} {'true':>11} {'start':>11} {'fitted':>11} {'error':>9} {'1-sigma':>8}")
        for s in specs:
            tv = s.get(truth)
            err = res.fitted[s.name] / tv - 1.0
            errors[s.name].append(err)
            ok = abs(err) <= PARAM_TOL
            ok_all &= ok
            print(f"  {s.name:<15} {tv:>11.5g} {res.start[s.name]:>11.5g} {res.fitted[s.name]:>11.5g} "
                  f"{100 * err:>+8.2f}% {100 * res.sigma[s.name] / tv:>7.2f}%  {'PASS' if ok else 'FAIL'}")
        print(f"  {'residual RMS':<15} {'start':>11} {'fitted':>11} {'sensor':>11} {'ratio':>9}")
        for n in SIGNALS:
            print(f"  {n:<15} {res.residual_rms_start[n]:>11.4g} {res.residual_rms[n]:>11.4g} "
                  f"{res.sensor_sigma[n]:>11.4g} {res.residual_rms[n] / res.sensor_sigma[n]:>9.3f}")
        ratio = res.pressure_rms_pa / res.sensor_sigma["pa1_pa"]
        p_ratio.append(ratio)
        ok = ratio <= PRESSURE_TOL
        ok_all &= ok
        print(f"  {'pressures (Pa)':<15} {res.pressure_rms_start_pa:>11.4g} {res.pressure_rms_pa:>11.4g} "
              f"{res.sensor_sigma['pa1_pa']:>11.4g} {ratio:>9.3f}  target <= {PRESSURE_TOL:g}: {'PASS' if ok else 'FAIL'}")
    if walls:
        print(f"\nover {len(walls)} seed(s): |error| per parameter, median / max (target <= {100 * PARAM_TOL:g} %)")
        for s in specs:
            e = [abs(v) for v in errors[s.name]]
            print(f"  {s.name:<15} {100 * statistics.median(e):6.2f} % / {100 * max(e):6.2f} %")
        print(f"  pressure RMS / sensor noise: median {statistics.median(p_ratio):.3f}, max {max(p_ratio):.3f} "
              f"(target <= {PRESSURE_TOL:g})")
        print(f"  fit wall time: median {statistics.median(walls):.1f} s, min {min(walls):.1f} s, max {max(walls):.1f} s "
              f"(recording {statistics.median(rec_walls):.1f} s each)")
    print("PASS" if ok_all else "FAIL")
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
