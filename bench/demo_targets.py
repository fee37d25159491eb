"""The live demo against the gateway issue's targets, with the machine's own jitter
as the baseline measured in the same run.

Runs `hil demo` --repeats times for --duration s and prints, per run and as
medians (min..max): loop lateness p99 (target <= 300 us), overruns (<= 0.5 % of
cycles), compute p99 (<= 200 us), earth-frame error / heave (<= 5 %), gateway CPU
(<= 40 % of one core), MRU age at use p99 (<= 20 ms at 100 Hz).
Baseline: a bare Python loop sleeping to 1 ms deadlines for --baseline-s, alone on
the machine, before the demos: its p99 lateness and its count of gaps over 10 ms
say how much of the above is the VM rather than the gateway.

    python bench/demo_targets.py [--duration 30] [--repeats 3] [--baseline-s 10]
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from hil.demo import run_demo

TARGETS = [  # key, label, scale, unit, limit (<=)
    ("loop_lateness_p99_us", "loop lateness p99", 1.0, "us", 300.0),
    ("overrun_frac", "overruns", 100.0, "%", 0.5),
    ("compute_p99_us", "compute p99", 1.0, "us", 200.0),
    ("error_ratio", "error / heave", 100.0, "%", 5.0),
    ("cpu_frac", "gateway CPU", 100.0, "% core", 40.0),
    ("mru_age_p99_ms", "MRU age p99", 1.0, "ms", 20.0),
]


def baseline(seconds: float) -> tuple[float, int, float]:
    """(p99 lateness us, gaps > 10 ms, max lateness ms) of a bare 1 kHz sleep-to-deadline loop."""
    late = []
    period = 0.001
    t = time.monotonic() + period
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        while True:
            rem = t - time.monotonic()
            if rem <= 0:
                break
            if rem > 0.0003:
                time.sleep(rem - 0.0003)
        late.append(time.monotonic() - t)
        t += period
        if time.monotonic() > t:
            t = time.monotonic() + period
    a = np.array(late)
    return float(np.percentile(a, 99) * 1e6), int((a > 0.01).sum()), float(a.max() * 1e3)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-s", type=float, default=10.0)
    a = ap.parse_args()
    p99, gaps, mx = baseline(a.baseline_s)
    print(f"baseline, bare 1 kHz sleep loop alone for {a.baseline_s:g} s: lateness p99 {p99:.0f} us, "
          f"{gaps} gaps > 10 ms, max {mx:.1f} ms")
    runs = []
    for i in range(a.repeats):
        s = run_demo(a.duration, None, progress=False)
        runs.append(s)
        vals = "  ".join(f"{lab} {s.get(k, float('nan')) * sc:.2f} {u}" for k, lab, sc, u, _ in TARGETS
                         if s.get(k) is not None)
        print(f"run {i + 1}: {vals}  faults {s.get('faults')}")
    print()
    for k, lab, sc, u, lim in TARGETS:
        v = [r[k] * sc for r in runs if r.get(k) is not None]
        if not v:
            print(f"{lab:18}: no value")
            continue
        med = statistics.median(v)
        print(f"{lab:18}: median {med:8.2f} {u:6} (min {min(v):.2f}, max {max(v):.2f}); target <= {lim:g}: "
              f"{'PASS' if med <= lim else 'FAIL'}")


if __name__ == "__main__":
    main()
