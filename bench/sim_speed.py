"""Real-time factor of `hil sim` and `hil sim --can` on one core, against a baseline, interleaved in one run.

Three runs, --repeats times each, alternating, in this process, so that a change in the machine's
speed touches all alike:
- the baseline: `hil sim` as it was before it ran the product's control loop (its own loop of
  sensors -> estimator -> law -> rig, `run_sim` at git revision --baseline-rev, read with
  `git show` and run on today's rig model and law);
- `hil sim`: the product's ControlLoop on the mock hardware (target: >= 0.8x the baseline);
- `hil sim --can`: the whole product on one simulated clock (control loop, CANopen master,
  simulated devices, the wire, the MRU feed; target: >= 5x real time at 500 Hz on one core).
Every factor is virtual seconds per second of this process's CPU time (on a shared machine the
wall clock also counts other processes' turns). Prints the median and spread of each, the
ratios, and the CPU time per control cycle.

    python bench/sim_speed.py [--duration 20] [--repeats 3] [--baseline-rev 075ddab]
"""

from __future__ import annotations

import argparse
import importlib.util
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from hil.core.params import load_config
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


#: modules moved since the baseline revision: (old dotted prefix, new)
_MOVED = (("hil.model.", "hil.core."), ("hil.link.faults", "hil.core.faults"), ("hil.link.rt", "hil.core.rt"))


def _baseline(rev: str):
    """The ``run_sim`` of revision ``rev`` (hil/tools/sim.py read with git), or None without git."""
    root = Path(__file__).resolve().parents[1]
    try:
        text = subprocess.run(["git", "show", f"{rev}:hil/tools/sim.py"], cwd=root, capture_output=True,
                              text=True, check=True, timeout=30).stdout
    except (OSError, subprocess.SubprocessError) as e:
        print(f"baseline: git show {rev}:hil/tools/sim.py failed ({e}); no baseline", file=sys.stderr)
        return None
    for old, new in _MOVED:                   # the modules it imports, where they are now
        text = text.replace(old, new)
    path = Path(tempfile.mkdtemp(prefix="hil-sim-baseline-")) / "sim_baseline.py"
    path.write_text(text, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("sim_baseline", path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules["sim_baseline"] = mod
    spec.loader.exec_module(mod)
    return mod.run_sim


def _rtf(fn, cfg, duration_s: float) -> float:
    c0 = time.process_time()
    fn(cfg)
    return duration_s / (time.process_time() - c0)


def _line(name: str, v: list[float], period_us: float) -> str:
    m = statistics.median(v)
    return (f"{name}: real-time factor median {m:.2f}x (min {min(v):.2f}, max {max(v):.2f}) of CPU time; "
            f"{period_us / m:.0f} us per control cycle")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=20.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-rev", default="075ddab", help="the revision whose hil sim is the baseline")
    a = ap.parse_args()
    cfg = load_config(overrides={"sim": {"duration_s": a.duration}})
    base_fn = _baseline(a.baseline_rev)
    base, plain, can = [], [], []
    for _ in range(a.repeats):
        if base_fn is not None:
            base.append(_rtf(base_fn, cfg, a.duration))
        plain.append(_rtf(run_sim, cfg, a.duration))
        can.append(_can_rtf(cfg, a.duration))
    period_us = 1e6 / cfg.controller.rate_hz
    tag = f"{a.duration:g} s x {a.repeats}"
    if base:
        print(_line(f"baseline (hil sim at {a.baseline_rev}), {tag}", base, period_us))
    print(_line(f"hil sim, {tag}", plain, period_us))
    print(_line(f"hil sim --can, {tag}", can, period_us))
    mp, mc = statistics.median(plain), statistics.median(can)
    if base:
        r = mp / statistics.median(base)
        print(f"ratio hil sim / baseline, same run: {r:.3f} (target >= 0.8: {'PASS' if r >= 0.8 else 'FAIL'})")
    print(f"ratio --can / hil sim, same run: {mc / mp:.3f}")
    print(f"hil sim --can >= 5x real time: {'PASS' if mc >= 5 else 'FAIL'} ({mc:.2f}x)")


if __name__ == "__main__":
    main()
