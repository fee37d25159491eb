"""Real-time factor of `hil sim` and `hil sim --can` on one core, interleaved in one run.

`hil sim` (the law on the rig model, no frames; target >= 20x since issue 2) and `hil sim --can`
(the whole product on one simulated clock: control loop, CANopen master, simulated devices,
the wire, the MRU feed; issue 22's target: >= 5x real time at 500 Hz on one core) are run
--repeats times each, alternating, in this process, so that a change in the machine's speed
touches both alike. Both factors are virtual seconds per second of this process's CPU time (on
a shared machine the wall clock also counts other processes' turns). Prints the median and
spread of each, their ratio, and the CPU time per 2 ms control cycle.

    python bench/sim_speed.py [--duration 20] [--repeats 3]
"""

from __future__ import annotations

import argparse
import statistics
import time

from hil.model.params import load_config
from hil.tools.sim import run_sim
from hil.tools.sim_system import SimSystem


def _can_rtf(cfg, duration_s: float) -> float:
    """Virtual seconds per CPU second of the --can system's run (start-up not counted)."""
    s = SimSystem(cfg, keep_samples=False)
    s.start()
    c0 = time.process_time()
    s.loop.run(duration_s)
    cpu = time.process_time() - c0
    s.stop()
    return duration_s / cpu


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    a = ap.parse_args()
    cfg = load_config(overrides={"sim": {"duration_s": a.duration}})
    plain, can = [], []
    for _ in range(a.repeats):
        c0 = time.process_time()
        run_sim(cfg)
        plain.append(a.duration / (time.process_time() - c0))
        can.append(_can_rtf(cfg, a.duration))
    mp, mc = statistics.median(plain), statistics.median(can)
    period_us = 1e6 / cfg.controller.rate_hz
    print(f"hil sim, {a.duration:g} s x {a.repeats}: real-time factor median {mp:.1f}x "
          f"(min {min(plain):.1f}, max {max(plain):.1f}); {period_us / mp:.0f} us per control cycle")
    print(f"hil sim --can, {a.duration:g} s x {a.repeats}: real-time factor median {mc:.2f}x "
          f"(min {min(can):.2f}, max {max(can):.2f}) of CPU time; {period_us / mc:.0f} us per control cycle")
    print(f"ratio --can / plain, same run: {mc / mp:.3f}")
    print(f"target hil sim >= 20x: {'PASS' if mp >= 20 else 'FAIL'}; "
          f"target hil sim --can >= 5x: {'PASS' if mc >= 5 else 'FAIL'}")


if __name__ == "__main__":
    main()
