"""Compensation over seeds, with and without the null-space term (issue 2 targets).

Runs `hil sim`'s closed loop (hil.tools.sim.run_sim) for the default sea state, for
--duration seconds and seeds 0..N-1, once with the null-space term on and once
off, in --jobs worker processes. Prints per run and the medians:
  - error RMS / heave RMS   (target <= 3 %), and whether any joint hit a limit
  - minimum margin to each joint's limits over the run, and over its last 10 %
    ("null space pays": the runs without it end closer to the limits)
  - the real-time factor of each run (each worker runs on one core)

    python bench/compensation.py [--duration 600] [--seeds 10] [--jobs 2]
"""

from __future__ import annotations

import argparse
import statistics
from concurrent.futures import ProcessPoolExecutor

from hil.core.params import load_config
from hil.tools.sim import run_sim


def one(args: tuple[int, bool, float]) -> dict:
    seed, null_space, duration = args
    cfg = load_config(overrides={"sim": {"seed": seed, "duration_s": duration},
                                 "controller": {"null_space": null_space}})
    s = run_sim(cfg).summary
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds per run")
    ap.add_argument("--seeds", type=int, default=10, help="seeds 0..N-1")
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    a = ap.parse_args()
    jobs = [(seed, ns, a.duration) for ns in (True, False) for seed in range(a.seeds)]
    with ProcessPoolExecutor(max_workers=a.jobs) as pool:
        results = list(pool.map(one, jobs))
    by = {True: [], False: []}
    print(f"{'null':>5} {'seed':>4} {'err RMS mm':>10} {'peak mm':>8} {'heave mm':>8} {'ratio %':>7} "
          f"{'min margin q1,q2 rad; q3 m':>28} {'last-10% margin':>26} {'sat %':>6} {'RTF':>5}")
    for (seed, ns, _), s in zip(jobs, results):
        by[ns].append(s)
        mm = ", ".join(f"{v:+.3f}" for v in s["min_limit_margin"])
        fm = ", ".join(f"{v:+.3f}" for v in s["final_limit_margin"])
        print(f"{'on' if ns else 'off':>5} {seed:4d} {s['error_rms_mm']:10.3f} {s['error_peak_mm']:8.3f} "
              f"{s['heave_rms_mm']:8.1f} {100 * s['error_ratio']:7.3f} {mm:>28} {fm:>26} "
              f"{100 * s['spool_saturated_frac']:6.2f} {s['realtime_factor']:5.1f}")
    print()
    for ns in (True, False):
        rs = by[ns]
        ratio = [r["error_ratio"] for r in rs]
        hit = sum(1 for r in rs if min(r["min_limit_margin"]) <= 0.0)
        med_min = [statistics.median(r["min_limit_margin"][i] for r in rs) for i in range(3)]
        med_fin = [statistics.median(r["final_limit_margin"][i] for r in rs) for i in range(3)]
        rtf = [r["realtime_factor"] for r in rs]
        print(f"null space {'on ' if ns else 'off'}: error/heave median {100 * statistics.median(ratio):.3f} % "
              f"(min {100 * min(ratio):.3f}, max {100 * max(ratio):.3f}); runs at a limit: {hit}/{len(rs)}; "
              f"median min margin {', '.join(f'{v:.3f}' for v in med_min)}; "
              f"median last-10% margin {', '.join(f'{v:.3f}' for v in med_fin)}; "
              f"RTF median {statistics.median(rtf):.1f} (min {min(rtf):.1f})")
    on, off = by[True], by[False]
    ok_err = statistics.median(r["error_ratio"] for r in on) <= 0.03
    ok_lim = all(min(r["min_limit_margin"]) > 0.0 for r in on)
    closer = sum(1 for a_, b_ in zip(on, off) if min(b_["final_limit_margin"]) < min(a_["final_limit_margin"]))
    print(f"\ntarget error/heave <= 3 % (median, null space on): {'PASS' if ok_err else 'FAIL'}")
    print(f"target no joint at a limit (null space on, all runs): {'PASS' if ok_lim else 'FAIL'}")
    print(f"null space pays: without it, {closer}/{len(on)} runs end closer to a limit "
          f"(smallest last-10% margin over the joints)")


if __name__ == "__main__":
    main()
