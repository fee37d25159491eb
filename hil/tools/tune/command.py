"""``hil tune``, the command: its options, and the search, the held-out comparison and the
fragment put together (:func:`main_tune`). The CLI imports this module only for ``hil tune``."""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.core.params import ConfigError, build_config
from hil.core.toml_tables import merge_overrides, raw_defaults
from hil.tools.tune.evaluate import Evaluator, evaluate_gains, make_objective
from hil.tools.tune.output import held_out_table, write_fragment
from hil.tools.tune.scenarios import DEFAULT_SEAS, parse_ints, parse_seas, scenarios_for, sea_label
from hil.tools.tune.search import pattern_search
from hil.tools.tune.space import DEFAULT_GAINS, GAIN_BOUNDS, gain_space, gains_from_raw, round_sig

__all__ = ["DESCRIPTION", "add_arguments", "add_tune_arguments", "load_raw", "main_tune", "parse_bounds", "run"]

DESCRIPTION = ("Optimises the gains on the model (parallel pattern search over several sea "
               "states and seeds, with gain-margin runs), compares them with the starting "
               "gains on held-out seeds and writes a [controller] TOML fragment for "
               "hil sim/run --config. Exit: 0 better on the held-out seeds, 1 not better, "
               "2 configuration error.")
"""The text of ``hil tune --help``."""


def _fmt(v: float) -> str:
    return f"{v:.4g}"


def add_tune_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``hil tune`` (no heavy imports: the CLI builds every parser)."""
    p.add_argument("--config", metavar="FILE", help="the model and starting gains (TOML over the defaults, e.g. "
                                                   "a calibrated model)")
    p.add_argument("--out", metavar="FILE", default="tuned_gains.toml",
                   help="where to write the tuned [controller] fragment (default tuned_gains.toml)")
    p.add_argument("--gains", default=",".join(DEFAULT_GAINS), metavar="LIST",
                   help="comma-separated [controller] keys to tune; pi_kp_1_m_s / pi_ki_1_m tune all three "
                        "joints, pi_ki_1_m[1] one (default: %(default)s; also velocity_filter_hz)")
    p.add_argument("--bounds", action="append", default=[], metavar="KEY=LO:HI",
                   help="search bounds of a key (repeatable), e.g. kp_task_1_s=1:20")
    p.add_argument("--seas", default=",".join(f"{s['significant_height_m']:g}:{s['mean_period_s']:g}:"
                                              f"{s['spectrum']}" for s in DEFAULT_SEAS),
                   metavar="H:T[:SPEC],...", help="sea states (m, s, pm|jonswap; default %(default)s)")
    p.add_argument("--seeds", default="0,1", metavar="LIST", help="seeds tuned on (default 0,1)")
    p.add_argument("--holdout-seeds", default="100,101,102", metavar="LIST",
                   help="seeds for the before/after comparison, never tuned on (default 100,101,102)")
    p.add_argument("--duration", type=float, default=20.0, metavar="S",
                   help="simulated time of each tuning run (default 20 s)")
    p.add_argument("--eval-duration", type=float, default=60.0, metavar="S",
                   help="simulated time of each held-out run (default 60 s)")
    p.add_argument("--iterations", type=int, default=16, metavar="N", help="pattern-search iterations (default 16)")
    p.add_argument("--step", type=float, default=0.125, metavar="U",
                   help="initial step, a fraction of each gain's (log) range (default 0.125)")
    p.add_argument("--max-time", type=float, default=420.0, metavar="S",
                   help="stop the search before an iteration would end past this (default 420 s)")
    p.add_argument("--gain-margin", type=float, default=1.5, metavar="X",
                   help="gain-margin runs: every feedback gain x X, one seed per sea state; 1 turns them off "
                        "(default 1.5)")
    p.add_argument("--robust-weight", type=float, default=0.5, metavar="W",
                   help="weight of the gain-margin runs in the objective (default 0.5)")
    p.add_argument("--max-saturation", type=float, default=0.01, metavar="FRAC",
                   help="share of cycles with a saturated spool allowed before the penalty (default 0.01)")
    p.add_argument("--min-margin", type=float, nargs=3, metavar=("RAD", "RAD", "M"),
                   help="required margin to the joint limits (default: loop.limit_margin)")
    p.add_argument("--backend", default="vector", choices=("vector", "process", "dask"),
                   help="vector: numpy over (candidate, scenario) in each worker; process: one run_sim per "
                        "worker task; dask: the vector batches as Dask tasks (a LocalCluster of --workers, or "
                        "--scheduler) (default vector: faster here, see bench/tune.py)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="with --backend dask: an existing Dask scheduler (default: a LocalCluster on 127.0.0.1)")
    p.add_argument("--workers", type=int, default=2, metavar="N", help="worker processes (default 2)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--no-progress", action="store_true")


def load_raw(path: str | None) -> dict[str, Any]:
    """The raw configuration: the defaults, with the TOML file ``path`` over them (validated now,
    naming the field: ConfigError)."""
    import tomllib

    raw = raw_defaults()
    if path is None:
        return raw
    p = Path(path)
    try:
        user = tomllib.loads(p.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{p}: not valid TOML ({exc})") from None
    raw = merge_overrides(raw, user)
    build_config(raw)  # validate now, naming the field
    return raw


def parse_bounds(items: Sequence[str]) -> dict[str, tuple[float, float]]:
    """``--bounds KEY=LO:HI`` items -> {key: (lo, hi)}."""
    out = {}
    for it in items:
        key, _, rng = it.partition("=")
        lo, _, hi = rng.partition(":")
        try:
            out[key.strip()] = (float(lo), float(hi))
        except ValueError:
            raise ConfigError(f"tune.bounds: {it!r} must be KEY=LO:HI") from None
        if key.strip() not in GAIN_BOUNDS:
            raise ConfigError(f"tune.bounds: {key!r} is not tunable (known: {', '.join(GAIN_BOUNDS)})")
    return out


def main_tune(a: argparse.Namespace) -> int:
    """``hil tune``: search, held-out comparison, fragment. Exit 0 if the tuned gains are better on the
    held-out seeds, 1 if not (the fragment is still written, and says so)."""
    from hil.tools.progress import ProgressBar

    wall0 = time.perf_counter()
    raw = load_raw(a.config)
    space = gain_space(a.gains.split(","), parse_bounds(a.bounds))
    seas = parse_seas(a.seas)
    seeds = parse_ints(a.seeds, "seeds")
    holdout = parse_ints(a.holdout_seeds, "holdout_seeds")
    if set(seeds) & set(holdout):
        raise ConfigError(f"tune.holdout_seeds: {sorted(set(seeds) & set(holdout))} also tuned on")
    for name, v in (("duration", a.duration), ("eval_duration", a.eval_duration)):
        if not v > 0.0:
            raise ConfigError(f"tune.{name}: {v} must be > 0")
    if a.iterations < 1:
        raise ConfigError(f"tune.iterations: {a.iterations} must be >= 1")
    if not 0.0 < a.step <= 0.5:
        raise ConfigError(f"tune.step: {a.step} must be in (0, 0.5]")
    base_cfg = build_config(raw)
    margin = tuple(a.min_margin) if a.min_margin is not None else base_cfg.loop.limit_margin
    if not a.gain_margin >= 1.0:
        raise ConfigError(f"tune.gain_margin: {a.gain_margin} must be >= 1")
    if not a.robust_weight >= 0.0:
        raise ConfigError(f"tune.robust_weight: {a.robust_weight} must be >= 0")
    scen = scenarios_for(seas, seeds, a.duration)
    robust = (scenarios_for(seas, seeds[:1], a.duration, a.gain_margin)
              if a.gain_margin > 1.0 and a.robust_weight > 0.0 else [])
    start = gains_from_raw(raw, space)
    say = (lambda *x: None) if a.json else (lambda *x: print(*x, flush=True))
    say(f"hil tune: {len(space)} gains, {len(seas)} sea states x seeds {','.join(map(str, seeds))} x "
        f"{a.duration:g} s + {len(robust)} runs with the feedback gains x{a.gain_margin:g} "
        f"({len(scen) + len(robust)} runs per candidate), backend {a.backend} x {a.workers} workers")
    if getattr(a, "scheduler", None) and a.backend != "dask":
        raise ConfigError("tune.scheduler: needs --backend dask")
    with Evaluator(a.backend, a.workers, getattr(a, "scheduler", None)) as ev:
        bar = ProgressBar("hil tune: search", enabled=not a.no_progress)

        def on_it(i: int, fx: float) -> None:
            bar.label = f"hil tune: search it {i}/{a.iterations} J {fx:.4g}"

        try:
            res = pattern_search(make_objective(raw, space, scen, ev, margin, a.max_saturation, robust,
                                                a.robust_weight), space, start,
                                 iterations=a.iterations, step0=a.step, max_time_s=a.max_time, progress=bar,
                                 on_iteration=on_it)
        finally:
            bar.close()
        tuned = [round_sig(v) for v in res.values]
        # held-out: the reference model (run_sim), start and tuned gains, seeds never tuned on
        hold = scenarios_for(seas, holdout, a.eval_duration)
        t_hold = time.perf_counter()
        bar = ProgressBar("hil tune: held-out", enabled=not a.no_progress)
        try:
            both = evaluate_gains(raw, space, [res.start, tuned], hold, ev, bar, backend="process")
        finally:
            bar.close()
        hold_wall = time.perf_counter() - t_hold
    rows, table = held_out_table(seas, holdout, both[0], both[1])
    factor = table.get("factor", math.nan)
    better = math.isfinite(factor) and factor > 1.0
    wall = time.perf_counter() - wall0
    src = f"the model of {a.config}" if a.config else "the shipped model"
    comment = [
        f"Controller gains tuned by `hil tune` on {src} ({time.strftime('%Y-%m-%d %H:%M')}).",
        "Read by hil sim --config FILE and hil run --config FILE (any subset of control.toml)."
        + (f" Tuned on {a.config}: use with its parameters." if a.config else ""),
        f"Objective: mean over {len(scen)} runs ({'; '.join(sea_label(s) for s in seas)}; seeds "
        f"{','.join(map(str, seeds))}; {a.duration:g} s) of error_rms / heave_rms,",
        f"  spool saturation <= {100 * a.max_saturation:g} %, limit margin >= {list(margin)}, "
        f"+ {a.robust_weight:g} x the same at feedback gains x{a.gain_margin:g}. J {res.start_cost:.5g} -> {res.cost:.5g}.",
        f"Held-out seeds {','.join(map(str, holdout))} x {a.eval_duration:g} s: error / heave "
        f"{100 * table.get('before_error_ratio', math.nan):.4g} % -> {100 * table.get('after_error_ratio', math.nan):.4g} %"
        f" (factor {factor:.3g})" + ("" if better else ": NOT AN IMPROVEMENT"),
    ]
    for e in table["sea_states"]:
        if "factor" in e:
            comment.append(f"  {e['label']}: {e['before_error_rms_mm']:.4g} mm -> {e['after_error_rms_mm']:.4g} mm "
                           f"({e['factor']:.3g}x)")
    out = write_fragment(a.out, raw, space, tuned, comment)
    result = {
        "gains": {g.name: v for g, v in zip(space, tuned)},
        "start_gains": {g.name: v for g, v in zip(space, res.start)},
        "objective_start": res.start_cost, "objective_tuned": res.cost,
        "iterations": res.iterations, "candidates": res.candidates, "stopped": res.stopped,
        "history": res.history, "held_out": table, "factor": factor, "improved": better,
        "search_wall_s": res.wall_s, "held_out_wall_s": hold_wall, "wall_s": wall,
        "backend": a.backend, "workers": a.workers, "out": str(out),
    }
    if a.json:
        print(json.dumps(result))
        return 0 if better else 1
    say(f"search: {res.iterations} iterations, {res.candidates} candidates x {len(scen) + len(robust)} runs, "
        f"J {res.start_cost:.5g} -> {res.cost:.5g} ({res.stopped}), {res.wall_s:.0f} s")
    say("tuned gains (start -> tuned):")
    for g, s0, v in zip(space, res.start, tuned):
        say(f"  {g.name:22s} {_fmt(s0):>10s} -> {_fmt(v)}")
    say(f"held-out seeds {','.join(map(str, holdout))}, {a.eval_duration:g} s each (hil.tools.sim.run_sim), "
        "mean over seeds:")
    say(f"  {'sea state':22s} {'start RMS mm (ratio)':>20s}  {'tuned RMS mm (ratio)':>20s}  factor  "
        "peak mm start -> tuned  tuned sat  tuned min margin (rad/rad/m)")
    for r in rows:
        say(r)
    if math.isfinite(factor):
        say(f"  {'all (mean ratio)':22s} {'':9s} ({100 * table['before_error_ratio']:6.3f} %)  {'':9s} "
            f"({100 * table['after_error_ratio']:6.3f} %)  {factor:5.2f}x  (per run {table['per_run_factor_min']:.2f}x"
            f" .. {table['per_run_factor_max']:.2f}x)")
    if better:
        say(f"the tuned gains lower the error RMS of the start gains by {factor:.2f}x on held-out seeds")
    else:
        say(f"the tuned gains do NOT lower the error on held-out seeds (factor {factor:.3g}); keep the start gains")
    say(f"wrote {out}  (hil sim --config {out}; hil run --config {out})")
    say(f"wall time {wall:.0f} s (search {res.wall_s:.0f} s, held-out {hold_wall:.0f} s)")
    return 0 if better else 1


add_arguments = add_tune_arguments
"""The CLI's name for :func:`add_tune_arguments`."""
run = main_tune
"""The CLI's name for :func:`main_tune`."""
