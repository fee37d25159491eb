"""Real-time factor of `hil sim` on one core (issue 2 target: >= 20x).

Runs the default closed loop --repeats times for --duration simulated seconds in
this process (one core) and prints the median and spread of the real-time
factor, and of the per-cycle cost.

    python bench/sim_speed.py [--duration 60] [--repeats 5]
"""

from __future__ import annotations

import argparse
import statistics

from hil.model.params import load_config
from hil.tools.sim import run_sim


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--repeats", type=int, default=5)
    a = ap.parse_args()
    cfg = load_config(overrides={"sim": {"duration_s": a.duration}})
    rtf = []
    for _ in range(a.repeats):
        rtf.append(run_sim(cfg).summary["realtime_factor"])
    med = statistics.median(rtf)
    cycle_us = 1e6 / cfg.controller.rate_hz / med
    print(f"hil sim, {a.duration:g} s x {a.repeats}: real-time factor median {med:.1f}x "
          f"(min {min(rtf):.1f}, max {max(rtf):.1f}); {cycle_us:.0f} us per {1e3 / cfg.controller.rate_hz:g} ms "
          f"control cycle incl. {round(1 / cfg.controller.rate_hz / cfg.sim.rig_step_s)} rig steps")
    print(f"target >= 20x: {'PASS' if med >= 20 else 'FAIL'}")


if __name__ == "__main__":
    main()
