"""``hil operability``: the command that runs the sea-state envelope of the rig and gains over
Hs x T on Dask (:mod:`hil.tools.operability`) and writes its outputs
(:mod:`hil.tools.operability_output`)."""

from __future__ import annotations

import argparse
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

from hil.core.errors import ConfigError

if TYPE_CHECKING:
    from hil.tools.operability import Criteria

DESCRIPTION = ("Runs the closed loop of hil sim (vectorised batches as Dask tasks: a "
               "LocalCluster on 127.0.0.1, or --scheduler) over a grid of sea states and "
               "seeds; per cell error RMS/peak, error/heave, margins to the joint limits, "
               "spool saturation and whether it is operable. Writes operability.csv, "
               ".json and a heatmap .png. Exit: 0 done, 2 configuration error.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The options of ``hil operability`` (no heavy imports: the CLI builds every parser)."""
    p.add_argument("--config", metavar="FILE", help="the rig model and gains (TOML over the defaults, as hil sim)")
    p.add_argument("--hs", default="0.5:3.0:0.25", metavar="START:STOP:STEP|A,B",
                   help="significant wave heights, full scale, m (default %(default)s)")
    p.add_argument("--period", default="5:13:1", metavar="START:STOP:STEP|A,B",
                   help="mean wave periods T-bar, full scale, s (default %(default)s)")
    p.add_argument("--spectrum", default="pm", choices=("pm", "jonswap"), help="wave spectrum (default pm)")
    p.add_argument("--gamma", type=float, metavar="X", help="JONSWAP peak enhancement (default: sea.jonswap_gamma)")
    p.add_argument("--seeds", type=int, default=3, metavar="N", help="seeds per cell: 0..N-1 (default 3)")
    p.add_argument("--first-seed", type=int, default=0, metavar="S", help="first seed (default 0)")
    p.add_argument("--duration", type=float, default=600.0, metavar="S", help="simulated time per run (default 600)")
    p.add_argument("--max-error-ratio", type=float, default=0.05, metavar="FRAC",
                   help="operable: mean error/heave at most this (default 0.05)")
    p.add_argument("--min-margin", type=float, nargs=3, metavar=("RAD", "RAD", "M"),
                   help="operable: margin to every joint limit at least this (default loop.limit_margin, where the "
                        "live gateway faults; 0 0 0: the end stops themselves)")
    p.add_argument("--max-saturation", type=float, default=0.01, metavar="FRAC",
                   help="operable: share of cycles with a saturated spool at most this (default 0.01)")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="an existing Dask scheduler (default: a LocalCluster on 127.0.0.1, one process per core)")
    p.add_argument("--workers", type=int, metavar="N", help="LocalCluster worker processes (default: the cores)")
    p.add_argument("--batch", type=int, metavar="N",
                   help="at most N runs per task (default: the runs split evenly over the worker threads)")
    p.add_argument("--out", metavar="DIR", default="operability",
                   help="where to write operability.csv/.json/.png (default ./operability)")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--no-progress", action="store_true")


def _criteria(a: argparse.Namespace, raw: dict[str, Any]) -> Criteria:
    from hil.core.params import build_config
    from hil.tools.operability import Criteria

    if not 0.0 < a.max_error_ratio:
        raise ConfigError(f"operability.max_error_ratio: {a.max_error_ratio} must be > 0")
    if not 0.0 <= a.max_saturation <= 1.0:
        raise ConfigError(f"operability.max_saturation: {a.max_saturation} must be in [0, 1]")
    margin = tuple(float(v) for v in a.min_margin) if a.min_margin is not None else build_config(raw).loop.limit_margin
    return Criteria(float(a.max_error_ratio), margin, float(a.max_saturation))


def run(a: argparse.Namespace, executor=None, on_event: Callable[[dict], None] | None = None) -> int:
    """``hil operability``: grid, runs on Dask, cell table, CSV/JSON/PNG. Exit 0 (a diverged run is a
    non-operable cell, not an error), 2 a configuration error (ConfigError).

    ``executor``: an open :class:`hil.tools.executor.DaskExecutor` to use (default: one is started here,
    from ``--scheduler`` / ``--workers``, and closed at the end).
    """
    import sys

    from hil.core.values import json_safe
    from hil.tools.executor import DaskExecutor
    from hil.tools.operability import cell_rows, finite_run, grid_configs, parse_grid, run_grid
    from hil.tools.operability_output import format_table, write_outputs
    from hil.tools.progress import ProgressBar
    from hil.tools.tune.command import load_raw

    wall0 = time.perf_counter()
    raw = load_raw(a.config)
    hs = parse_grid(a.hs, "operability.hs", 0.0)
    periods = parse_grid(a.period, "operability.period", 0.0, open_min=True)
    if a.seeds < 1:
        raise ConfigError(f"operability.seeds: {a.seeds} must be >= 1")
    if a.first_seed < 0:
        raise ConfigError(f"operability.first_seed: {a.first_seed} must be >= 0")
    if not (math.isfinite(a.duration) and a.duration > 0.0):
        raise ConfigError(f"operability.duration: {a.duration} must be > 0")
    if a.gamma is not None and not a.gamma >= 1.0:
        raise ConfigError(f"operability.gamma: {a.gamma} must be >= 1")
    if a.batch is not None and a.batch < 1:
        raise ConfigError(f"operability.batch: {a.batch} must be >= 1")
    crit = _criteria(a, raw)
    seeds = list(range(a.first_seed, a.first_seed + a.seeds))
    cells, cfgs = grid_configs(raw, hs, periods, a.spectrum, a.gamma, seeds, a.duration)
    gamma = a.gamma if a.gamma is not None else cfgs[0].sea.jonswap_gamma
    say = (lambda *x: None) if a.json else (lambda *x: print(*x, flush=True))
    sim_s = len(cfgs) * a.duration
    own = executor is None
    ex = DaskExecutor(a.scheduler, a.workers) if own else executor
    try:
        ex.start()
        where = a.scheduler or f"a LocalCluster of {ex.nthreads} processes on 127.0.0.1"
        say(f"hil operability: {len(hs)} Hs x {len(periods)} T = {len(cells)} cells x {len(seeds)} seeds x "
            f"{a.duration:g} s ({sim_s:,.0f} s simulated) on {where}")
        tty = sys.stderr.isatty()
        bar = ProgressBar("hil operability: cells", enabled=not a.no_progress and tty)
        ns = len(seeds)

        def prog(runs_done: float, runs_total: int) -> None:
            bar.label = f"hil operability: {runs_done / ns:5.1f}/{len(cells)} cells"
            bar(runs_done / runs_total)

        t_run = time.perf_counter()
        try:
            summaries = run_grid(cfgs, ex, prog, a.batch, on_event)
        finally:
            bar.close()
        run_wall = time.perf_counter() - t_run
        n_threads = ex.nthreads
    finally:
        if own:
            ex.close()
    rows = cell_rows(hs, periods, a.spectrum, seeds, summaries, crit)
    result: dict[str, Any] = {
        "grid": {"hs_m": hs, "period_s": periods, "spectrum": a.spectrum, "jonswap_gamma": gamma,
                 "seeds": seeds, "duration_s": float(a.duration)},
        "criteria": asdict(crit), "criteria_text": crit.describe(),
        "model": (f"model and gains of {a.config}" if a.config else "the shipped rig and gains")
                 + f", heave_scale {cfgs[0].sea.heave_scale:g}, pitch_scale {cfgs[0].sea.pitch_scale_rad_s_m:g} rad s/m",
        "cells": rows,
        "runs": len(cfgs), "simulated_s": sim_s, "run_wall_s": run_wall,
        "aggregate_realtime_factor": sim_s / run_wall if run_wall > 0 else math.inf,
        "worker_threads": n_threads, "scheduler": a.scheduler,
    }
    paths = write_outputs(Path(a.out), result)
    result["wall_s"] = time.perf_counter() - wall0
    failed = sum(1 for s in summaries if not finite_run(s))
    if a.json:
        print(json.dumps(json_safe(result)))
        return 0
    say(format_table(result))
    say(f"{sum(1 for r in rows if r['operable'])}/{len(rows)} cells operable; {len(cfgs)} runs in {run_wall:.1f} s "
        f"({result['aggregate_realtime_factor']:.0f}x real time on {n_threads} worker threads)"
        + (f"; {failed} runs diverged" if failed else ""))
    for p in paths:
        say(f"wrote {p}")
    return 0
