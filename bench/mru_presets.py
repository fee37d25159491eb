"""Tool-point error per MRU preset, against the MRU's own error carried to the tool point, with
the gateway's conditioning off and on (issue 25, items 4 and 5).

Each run is hil.tools.mru_sim.run_mru: the gateway's control loop on the simulated rig in
virtual time, fed by the preset's MRU model (simulated_bus.mru_model), compensating from
t = 2 s, the error measured from t = 10 s to --duration. Per preset and seed, with the
conditioning off (the default gateway) and on (hil.tools.mru_sim.conditioning_for the preset):

  err    the tool point's true earth-frame error, RMS (mm)
  floor  the MRU's own error at the tool point: the reference (29)-(33) from its outputs
         against the same from the true motion, RMS (mm)
  own    the loop's own error with a perfect feed (preset ideal, the same seed and settings)
  ratio  err / sqrt(floor^2 + own^2): at most 1.0 when the gateway adds nothing to what the MRU
         does not know beyond its own error with a perfect feed (err / floor alone cannot be
         below 1 where the floor is below the loop's own error: ideal, stewart)
  on/off err with conditioning over err without
  on+H   the conditioning told the preset's heave filter as well, and undoing it (the best case:
         vendors do not publish their filters)

Medians over the seeds, with min..max. Item 5: error / heave with the ideal preset (off and
on) against today's feed (the exact motion at 100 Hz as ``hil platform`` sends it without
--mru), in the same run.

    python3 bench/mru_presets.py [--seeds 3] [--duration 30] [--presets ideal,mru5,...]
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.core.params import load_config  # noqa: E402
from hil.tools.mru_sim import run_mru  # noqa: E402
from simulated_bus.mru_presets import PRESETS  # noqa: E402


def _settings(name: str) -> tuple[str, ...]:
    """off, on, and on+H (the preset's heave filter undone too) where the preset has one."""
    return ("off", "on", "on+H") if PRESETS[name].heave_period_max_s is not None else ("off", "on")


def _med(xs: list[float]) -> str:
    xs = [x for x in xs if math.isfinite(x)]
    if not xs:
        return "-"
    return f"{statistics.median(xs):.3f} ({min(xs):.3f}..{max(xs):.3f})"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3, help="seeds 0..N-1 (default 3)")
    ap.add_argument("--duration", type=float, default=30.0, help="simulated seconds per run (default 30)")
    ap.add_argument("--presets", default=",".join(PRESETS), help="comma-separated (default: all)")
    a = ap.parse_args()
    names = [n for n in a.presets.split(",") if n]
    if "ideal" not in names:
        names.insert(0, "ideal")
    t0 = time.perf_counter()
    runs: dict[tuple[str, str, int], dict] = {}
    today: dict[int, dict] = {}
    for seed in range(a.seeds):
        cfg = load_config(overrides={"sim": {"seed": seed}})
        today[seed] = run_mru(cfg, "ideal", False, duration_s=a.duration, todays_feed=True)
        for name in names:
            for cond in _settings(name):
                r = run_mru(cfg, name, cond != "off", duration_s=a.duration, heave_filter_known=cond == "on+H")
                runs[(name, cond, seed)] = r
                if r["safe_state"] or r["compensate_refused"]:
                    print(f"  {name} cond={cond} seed {seed}: safe state {r['safe_state']!r}, "
                          f"refused {r['compensate_refused']!r}", file=sys.stderr)
    seeds = range(a.seeds)
    print(f"bench/mru_presets.py: {a.seeds} seeds x {a.duration:g} s, error from t = 10 s, medians (min..max); "
          f"{time.perf_counter() - t0:.0f} s wall")
    print(f"{'preset':9s} {'cond':5s} {'err mm':>22s} {'floor mm':>22s} {'ratio':>19s} {'err/floor':>19s} "
          f"{'on/off':>19s}")
    worst = 0.0
    for name in names:
        for cond in _settings(name):
            rs = [runs[(name, cond, s)] for s in seeds]
            own = [runs[("ideal", "off" if cond == "off" else "on", s)]["error_rms_mm"] for s in seeds]
            err = [r["error_rms_mm"] for r in rs]
            floor = [r["floor_rms_mm"] if math.isfinite(r["floor_rms_mm"]) else 0.0 for r in rs]
            ratio = [e / math.hypot(f, o) for e, f, o in zip(err, floor, own)]
            literal = [e / f if f > 0 else math.inf for e, f in zip(err, floor)]
            onoff = [runs[(name, cond, s)]["error_rms_mm"] / runs[(name, "off", s)]["error_rms_mm"] for s in seeds]
            if cond == "on" and name != "ideal":      # ideal's ratio is err / own: 1 by definition
                worst = max(worst, statistics.median(ratio))
            print(f"{name:9s} {cond:5s} {_med(err):>22s} {_med(floor):>22s} {_med(ratio):>19s} "
                  f"{_med(literal):>19s} {_med(onoff) if cond != 'off' else '':>19s}")
    print()
    eh_today = [100.0 * today[s]["error_ratio"] for s in seeds]
    print(f"item 5, error / heave (%): today's feed {_med(eh_today)}")
    for cond in ("off", "on"):
        eh = [100.0 * runs[("ideal", cond, s)]["error_ratio"] for s in seeds]
        inside = min(eh_today) - 1e-9 <= statistics.median(eh) <= max(eh_today) + 1e-9
        print(f"  --mru ideal, conditioning {cond:3s}: {_med(eh)}  "
              f"{'within' if inside else 'outside'} today's spread"
              f"{'' if inside or statistics.median(eh) > max(eh_today) else ' (below it)'}")
    print(f"worst median ratio with conditioning, presets other than ideal: {worst:.3f} "
          f"({'<= 1.0' if worst <= 1.0 else '> 1.0'})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
