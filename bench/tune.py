"""`hil tune`: the default search once, and process-parallel vs vectorised evaluation (issue 6).

1. Evaluation speed. The same batch, one pattern-search iteration of the default
   search ((2n + 2) = 22 candidates x 9 runs: 6 tuning runs and 3 gain-margin runs),
   shortened to --compare-duration simulated seconds per run, evaluated:
     process x W   one hil.tools.sim.run_sim per task in a ProcessPoolExecutor of W workers
     vector  x W   hil.tools.tune.batch_run (numpy over the runs) split into W worker batches
   plus a small batch (1 candidate x 9 runs) where vectorising gains least.
   Prints wall time and simulated seconds per wall second; the faster one is
   hil tune's default backend.
2. The default search, once (`hil tune` with its defaults): tuned gains, error
   before / after per sea state on held-out seeds (not tuned on), the factor, and
   the wall time. Targets: factor > 1 across the held-out seeds; wall time < 600 s.

    python bench/tune.py [--compare-duration 5] [--workers 2] [--skip-search] [--out FILE]

Uses --workers processes (default 2), never more.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from hil.core.params import build_config
from hil.core.toml_tables import merge_overrides, raw_defaults
from hil.tools import tune


def _batch(n_cand: int, duration_s: float) -> list:
    """n_cand distinct candidates (small steps around the defaults, as a poll makes) x the default runs
    per candidate (3 sea states x seeds 0, 1, and seed 0 with the feedback gains x1.5)."""
    raw = raw_defaults()
    space = tune.gain_space(tune.DEFAULT_GAINS)
    x0 = [g.to_unit(v) for g, v in zip(space, tune.gains_from_raw(raw, space))]
    scen = (tune.scenarios_for(tune.DEFAULT_SEAS, [0, 1], duration_s)
            + tune.scenarios_for(tune.DEFAULT_SEAS, [0], duration_s, 1.5))
    cfgs = []
    for c in range(n_cand):
        u = list(x0)
        i, sgn = divmod(c, 2)
        u[i % len(u)] = min(1.0, max(0.0, u[i % len(u)] + (0.0625 if sgn else -0.0625)))
        vals = [g.from_unit(x) for g, x in zip(space, u)]
        r = merge_overrides(raw, tune.controller_overrides(raw, space, vals))
        cfgs += [build_config(tune.scenario_raw(r, s)) for s in scen]
    return cfgs


def compare(duration_s: float, workers: int) -> dict:
    rows = []
    for n_cand in (22, 1):
        cfgs = _batch(n_cand, duration_s)
        sim_s = sum(c.sim.duration_s for c in cfgs)
        variants = [("process", workers), ("vector", workers), ("vector", 1)]
        if workers > 1:
            variants.append(("process", 1))
        for backend, w in variants:
            if n_cand == 22 and backend == "process" and w == 1:
                continue  # 1 process: half the 2-process rate, and long
            with tune.Evaluator(backend, w) as ev:
                ev.start()  # process start-up and first imports are not part of the evaluation
                ev.run(_batch(1, 0.02))
                t0 = time.perf_counter()
                out = ev.run(cfgs)
                wall = time.perf_counter() - t0
            ok = sum(s is not None for s in out)
            rows.append({"candidates": n_cand, "runs": len(cfgs), "backend": backend, "workers": w,
                         "wall_s": wall, "sim_s_per_s": sim_s / wall, "ok": ok,
                         "error_rms_mm_first": out[0]["error_rms_mm"] if out[0] else None})
            print(f"  {n_cand:3d} candidates x 9 = {len(cfgs):4d} runs x {duration_s:g} s  {backend:7s} x {w}:"
                  f"  {wall:7.2f} s wall  {sim_s / wall:7.1f} sim-s/s", flush=True)
    for n_cand in (22, 1):
        sub = [r for r in rows if r["candidates"] == n_cand]
        proc = next(r for r in sub if r["backend"] == "process" and r["workers"] == workers)
        vec = next(r for r in sub if r["backend"] == "vector" and r["workers"] == workers)
        r = proc["wall_s"] / vec["wall_s"]
        print(f"  {n_cand} candidate(s) x 9 runs: vector x {workers} is "
              + (f"{r:.2f}x faster" if r >= 1.0 else f"{1.0 / r:.2f}x slower") + f" than process x {workers}")
    return {"rows": rows}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--compare-duration", type=float, default=5.0, metavar="S")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--skip-search", action="store_true")
    ap.add_argument("--skip-compare", action="store_true")
    ap.add_argument("--out", metavar="FILE", help="the tuned fragment (default: a temporary file)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON here")
    a = ap.parse_args()
    figures: dict = {}
    if not a.skip_compare:
        print(f"1. evaluation speed, {a.workers} workers (one default iteration's batch, and a 1-candidate batch):",
              flush=True)
        figures["compare"] = compare(a.compare_duration, a.workers)
    if not a.skip_search:
        print("\n2. the default search (hil tune with its defaults):", flush=True)
        p = argparse.ArgumentParser()
        tune.add_tune_arguments(p)
        out = a.out or str(Path(tempfile.mkdtemp(prefix="hil_tune_")) / "tuned_gains.toml")
        t0 = time.perf_counter()
        code = tune.main_tune(p.parse_args(["--out", out, "--workers", str(a.workers)]))
        wall = time.perf_counter() - t0
        text = Path(out).read_text()
        print(f"\nfragment {out}:\n{text}")
        factor = None
        for line in text.splitlines():
            if "(factor " in line:
                factor = float(line.split("(factor ")[1].split(")")[0])
        figures["search"] = {"exit": code, "wall_s": wall, "factor": factor, "fragment": text}
        print(f"target: factor > 1 on held-out seeds: {'PASS' if code == 0 else 'FAIL'} (factor {factor}); "
              f"wall time < 600 s: {'PASS' if wall < 600 else 'FAIL'} ({wall:.0f} s)")
    if a.json:
        Path(a.json).write_text(json.dumps(figures, indent=2))


if __name__ == "__main__":
    sys.exit(main())
