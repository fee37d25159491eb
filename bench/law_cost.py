"""Cost of one law step: measured q, q_dot, pressures and an MRU sample in, three spool
commands out (ToolPointLaw.step, closed-form floats), against the numpy oracle
(hil.control.oracle.OracleLaw, 2x3 matrices) measured in the same run.

Targets (issue 2): <= 5 us per step, and >= 5x faster than the oracle.

    python bench/law_cost.py [--steps 20000] [--repeats 7]

Prints per-step medians over the repeats with the spread (min..max).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from hil.control.law import ToolPointLaw
from hil.control.oracle import OracleLaw
from hil.core.params import default_config


def inputs(n: int, seed: int = 0):
    cfg = default_config()
    m = cfg.manipulator
    rng = np.random.default_rng(seed)
    mid = 0.5 * (np.array(m.q_min) + m.q_max)
    span = np.array(m.q_max) - m.q_min
    out = []
    for _ in range(n):
        q = tuple((mid + rng.uniform(-0.3, 0.3, 3) * span).tolist())
        qd = tuple(rng.normal(0.0, 0.05, 3).tolist())
        pa = tuple(rng.uniform(2e6, 8e6, 3).tolist())
        pb = tuple(rng.uniform(2e6, 8e6, 3).tolist())
        mru = tuple((rng.uniform(-1, 1, 4) * [0.1, 0.1, 0.03, 0.03]).tolist())
        out.append((q, qd, pa, pb, mru))
    return cfg, out


def time_law(law, samples, repeats: int) -> list[float]:
    per_step = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for q, qd, pa, pb, mru in samples:
            law.step(q, qd, pa, pb, mru)
        per_step.append((time.perf_counter() - t0) / len(samples))
    return per_step


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--steps", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    cfg, samples = inputs(a.steps)
    law = ToolPointLaw(cfg.manipulator, cfg.controller)
    oracle = OracleLaw(cfg.manipulator, cfg.controller)
    law.capture_target(samples[0][0], samples[0][4])
    oracle.capture_target(samples[0][0], samples[0][4])
    fast = time_law(law, samples, a.repeats)
    slow = time_law(oracle, samples[: max(1000, a.steps // 10)], a.repeats)
    f_med, s_med = statistics.median(fast), statistics.median(slow)
    print(f"law step (closed-form floats): median {1e6 * f_med:.2f} us  "
          f"(min {1e6 * min(fast):.2f}, max {1e6 * max(fast):.2f}; {a.repeats} x {a.steps} steps)")
    print(f"numpy oracle step:             median {1e6 * s_med:.2f} us  "
          f"(min {1e6 * min(slow):.2f}, max {1e6 * max(slow):.2f})")
    ratio = s_med / f_med
    print(f"speed-up {ratio:.1f}x (target >= 5x): {'PASS' if ratio >= 5 else 'FAIL'}")
    print(f"law step {1e6 * f_med:.2f} us (target <= 5 us): {'PASS' if f_med <= 5e-6 else 'FAIL'}")


if __name__ == "__main__":
    main()
