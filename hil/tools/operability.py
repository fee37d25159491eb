"""``hil operability``: the sea-state envelope of the rig and its gains, in the manner of a workability table.

What it computes
    The closed loop of ``hil sim`` (the same law, rig model, sensors and sea-state mapping)
    over a grid of sea states: significant wave height Hs (m) x mean period T-bar (s) for
    one spectrum (``pm``, eqs. 24-26, or ``jonswap`` with its gamma), several seeds per
    cell, one duration per run. Hs and T are full scale, as ``[sea]`` in ``hil sim``: the
    platform heaves by ``heave_scale`` x zeta(t) and pitches by ``pitch_scale_rad_s_m`` x
    d zeta / dt (section 3.1, :mod:`simulated_bus.platform`). Seed s is ``sim.seed`` = s in
    every cell (the same wave phases and sensor noise as ``hil sim --seed s``), so
    neighbouring cells differ by the sea state alone (common random numbers).

    Per run: the earth-frame tool-point error RMS and peak (mm), the base heave RMS, error /
    heave, the minimum margin to each joint's limits (rad, rad, m; negative: the end stop was
    hit) and the share of control cycles with a saturated spool (|u| >= 1), per valve too.

    Per cell (over its seeds): mean, min and max of each figure; the worst margin per joint;
    and whether the cell is *operable* by the stated criterion (:class:`Criteria`):
        mean error / heave over the seeds        <= max_error_ratio   (default 5 %)
        worst margin to every joint limit        >= min_margin        (default loop.limit_margin:
                                                                       closer, and the live gateway
                                                                       goes to its safe state)
        worst share of saturated cycles          <= max_saturation    (default 1 %)
    The RMS ratio is a statistic of the sea state, estimated by the seeds' mean; a limit or
    saturation is an event, so the worst seed counts. ``limited_by`` names what failed.

How it runs
    Every run is one element of a :func:`hil.tools.tune.closed_loop.batch_run` batch (the vectorised closed
    loop, tested against ``run_sim`` to 1e-4); the batches are Dask tasks on
    :class:`hil.tools.executor.DaskExecutor` (a LocalCluster on 127.0.0.1 by default, or
    ``--scheduler tcp://HOST:PORT``), one per worker thread unless ``--batch`` caps their
    size. A run's figures do not depend on its batch, so the result is the same on 1 or N
    workers.

Output (``--out DIR``)
    ``operability.csv``  one row per cell (units in the column names), the seeds' spread;
    ``operability.json`` the grid, the criterion, per cell the same figures plus every seed's
                         run, and the boundary's segments ((T, Hs), (T, Hs)) as drawn;
    ``operability.png``  error / heave (mean over seeds, %) over Hs x T, each cell labelled,
                         the envelope's boundary drawn between operable and non-operable
                         cells (an offshore workability table).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

from hil.model.params import ConfigError, build_config, merge_overrides

__all__ = [
    "CSV_COLUMNS",
    "Criteria",
    "add_operability_arguments",
    "boundary_segments",
    "cell_rows",
    "grid_configs",
    "main_operability",
    "parse_grid",
    "plot_heatmap",
    "run_grid",
    "write_outputs",
]

JOINTS = ("q1_rad", "q2_rad", "q3_m")


@dataclass(frozen=True)
class Criteria:
    """When a cell is operable (module docstring)."""

    max_error_ratio: float = 0.05
    min_margin: tuple[float, float, float] = (0.02, 0.02, 0.005)   # rad, rad, m
    max_saturation: float = 0.01

    def describe(self) -> str:
        m = self.min_margin
        return (f"error/heave <= {100 * self.max_error_ratio:g} % (mean over seeds), margin to the limits >= "
                f"{m[0]:g} rad, {m[1]:g} rad, {1e3 * m[2]:g} mm, spool saturated <= "
                f"{100 * self.max_saturation:g} % of cycles (worst seed)")


# --------------------------------------------------------------------------- the grid


def parse_grid(text: str, field: str, minimum: float = 0.0, open_min: bool = False) -> list[float]:
    """``START:STOP:STEP`` (STOP included) or ``A,B,C`` -> sorted values; ConfigError naming ``field``."""
    t = str(text).strip()
    try:
        if ":" in t:
            bits = t.split(":")
            if len(bits) != 3:
                raise ConfigError(f"{field}: {text!r} must be START:STOP:STEP or a comma-separated list")
            a, b, step = (float(x) for x in bits)
            if not (math.isfinite(a) and math.isfinite(b) and math.isfinite(step)) or step <= 0.0 or b < a:
                raise ConfigError(f"{field}: {text!r} needs STOP >= START and STEP > 0")
            n = int(math.floor((b - a) / step + 1e-9)) + 1
            if n > 1000:
                raise ConfigError(f"{field}: {text!r} makes {n} values (at most 1000)")
            vals = [round(a + k * step, 12) for k in range(n)]
        else:
            vals = sorted({float(x) for x in t.split(",") if x.strip()})
    except ValueError:
        raise ConfigError(f"{field}: {text!r} must be numbers (START:STOP:STEP or A,B,C)") from None
    if not vals:
        raise ConfigError(f"{field}: {text!r} has no value")
    for v in vals:
        if not math.isfinite(v) or v < minimum or (open_min and v <= minimum):
            raise ConfigError(f"{field}: {v:g} must be {'>' if open_min else '>='} {minimum:g}")
    return vals


def grid_configs(raw: dict[str, Any], hs_m: Sequence[float], period_s: Sequence[float], spectrum: str,
                 gamma: float | None, seeds: Sequence[int], duration_s: float) -> tuple[list[tuple], list]:
    """Cells ``(i_hs, i_period)`` (Hs-major) and one Config per (cell, seed), cell-major then seed.

    Each Config is ``raw`` with ``[sea]`` significant_height_m, mean_period_s, spectrum (and
    jonswap_gamma) and ``[sim]`` seed, duration_s set: what ``hil sim --sea-height H
    --sea-period T --spectrum S --seed s --duration D`` runs.
    """
    cells, cfgs = [], []
    for i, h in enumerate(hs_m):
        for j, t in enumerate(period_s):
            cells.append((i, j))
            sea: dict[str, Any] = {"significant_height_m": float(h), "mean_period_s": float(t), "spectrum": spectrum}
            if gamma is not None:
                sea["jonswap_gamma"] = float(gamma)
            for s in seeds:
                cfgs.append(build_config(merge_overrides(raw, {"sea": sea, "sim": {"seed": int(s),
                                                                                   "duration_s": float(duration_s)}})))
    return cells, cfgs


def run_grid(cfgs: Sequence[Any], executor, progress: Callable[[float, int], None] | None = None,
             max_batch: int | None = None, on_event: Callable[[dict], None] | None = None) -> list[dict | None]:
    """Every configuration's summary, in order, on ``executor`` (:class:`hil.tools.executor.DaskExecutor`)."""
    from hil.tools.tune.closed_loop import run_batch

    return executor.run(cfgs, progress, task=run_batch, max_batch=max_batch, on_event=on_event)


# --------------------------------------------------------------------------- per cell

CSV_COLUMNS = (
    "hs_m", "period_s", "spectrum", "seeds", "heave_rms_mm",
    "error_rms_mm_mean", "error_rms_mm_min", "error_rms_mm_max",
    "error_peak_mm_mean", "error_peak_mm_max",
    "error_ratio_mean", "error_ratio_min", "error_ratio_max",
    "margin_q1_rad_min", "margin_q1_rad_max", "margin_q2_rad_min", "margin_q2_rad_max",
    "margin_q3_m_min", "margin_q3_m_max",
    "saturated_frac_mean", "saturated_frac_max",
    "saturated_frac_valve1_max", "saturated_frac_valve2_max", "saturated_frac_valve3_max",
    "operable", "limited_by",
)
"""Columns of ``operability.csv``: figures over the cell's seeds (mean / min / max); margins per joint."""

_RUN_KEYS = ("seed", "error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "min_limit_margin",
             "final_limit_margin", "spool_saturated_frac", "spool_saturated_frac_per_valve")


def _finite(s: dict | None) -> bool:
    return s is not None and all(math.isfinite(s[k]) for k in ("error_rms_mm", "error_ratio", "spool_saturated_frac"))


def cell_rows(hs_m: Sequence[float], period_s: Sequence[float], spectrum: str, seeds: Sequence[int],
              summaries: Sequence[dict | None], criteria: Criteria) -> list[dict[str, Any]]:
    """One row per cell (Hs-major), :data:`CSV_COLUMNS` plus ``per_seed`` (the runs) and indices."""
    rows = []
    ns = len(seeds)
    k = 0
    nan = math.nan
    for i, h in enumerate(hs_m):
        for j, t in enumerate(period_s):
            runs = list(summaries[k:k + ns])
            k += ns
            row: dict[str, Any] = {"hs_m": float(h), "period_s": float(t), "spectrum": spectrum, "seeds": ns,
                                   "i_hs": i, "i_period": j}
            ok = [s for s in runs if _finite(s)]
            failed = len(ok) < ns
            if ok:
                def col(key, ok=ok):
                    return [float(s[key]) for s in ok]

                er, pk, ra = col("error_rms_mm"), col("error_peak_mm"), col("error_ratio")
                sat = col("spool_saturated_frac")
                marg = [[float(s["min_limit_margin"][q]) for s in ok] for q in range(3)]
                satv = [[float(s["spool_saturated_frac_per_valve"][q]) for s in ok] for q in range(3)]
                row.update(
                    heave_rms_mm=sum(col("heave_rms_mm")) / len(ok),
                    error_rms_mm_mean=sum(er) / len(er), error_rms_mm_min=min(er), error_rms_mm_max=max(er),
                    error_peak_mm_mean=sum(pk) / len(pk), error_peak_mm_max=max(pk),
                    error_ratio_mean=sum(ra) / len(ra), error_ratio_min=min(ra), error_ratio_max=max(ra),
                    saturated_frac_mean=sum(sat) / len(sat), saturated_frac_max=max(sat))
                for q, name in enumerate(JOINTS):
                    row[f"margin_q{q + 1}_{name.split('_')[1]}_min"] = min(marg[q])
                    row[f"margin_q{q + 1}_{name.split('_')[1]}_max"] = max(marg[q])
                    row[f"saturated_frac_valve{q + 1}_max"] = max(satv[q])
            else:
                for c in CSV_COLUMNS[4:-2]:
                    row[c] = nan
            why = []
            if failed:
                why.append("run failed (diverged)")
            if not row["error_ratio_mean"] <= criteria.max_error_ratio:
                why.append("error/heave")
            for q, name in enumerate(JOINTS):
                m = row[f"margin_q{q + 1}_{name.split('_')[1]}_min"]
                if not m >= criteria.min_margin[q]:
                    why.append(f"q{q + 1} limit")
            if not row["saturated_frac_max"] <= criteria.max_saturation:
                worst = max(range(3), key=lambda q: row[f"saturated_frac_valve{q + 1}_max"])
                why.append(f"saturation (valve {worst + 1})")
            row["operable"] = not why
            row["limited_by"] = "; ".join(why)
            row["per_seed"] = [({k2: s[k2] for k2 in _RUN_KEYS if k2 in s} if s is not None else None) for s in runs]
            rows.append(row)
    return rows


def operable_grid(rows: Sequence[dict], n_hs: int, n_period: int) -> list[list[bool]]:
    """``ok[i_hs][i_period]`` from the rows."""
    ok = [[False] * n_period for _ in range(n_hs)]
    for r in rows:
        ok[r["i_hs"]][r["i_period"]] = bool(r["operable"])
    return ok


def _edges(v: Sequence[float]) -> list[float]:
    """Cell edges around centres ``v`` (mid-points; the ends half a spacing out)."""
    v = list(v)
    if len(v) == 1:
        return [v[0] - 0.5, v[0] + 0.5]
    mids = [0.5 * (a + b) for a, b in zip(v, v[1:])]
    return [v[0] - (mids[0] - v[0])] + mids + [v[-1] + (v[-1] - mids[-1])]


def boundary_segments(hs_m: Sequence[float], period_s: Sequence[float],
                      ok: Sequence[Sequence[bool]]) -> list[tuple[tuple[float, float], tuple[float, float]]]:
    """The envelope's boundary: every cell edge between an operable and a non-operable cell,
    as ((T0, Hs0), (T1, Hs1)) in the heatmap's axes (x = period s, y = Hs m)."""
    ye, xe = _edges(hs_m), _edges(period_s)
    segs = []
    for i in range(len(hs_m)):
        for j in range(len(period_s)):
            if i + 1 < len(hs_m) and ok[i][j] != ok[i + 1][j]:
                segs.append(((xe[j], ye[i + 1]), (xe[j + 1], ye[i + 1])))
            if j + 1 < len(period_s) and ok[i][j] != ok[i][j + 1]:
                segs.append(((xe[j + 1], ye[i]), (xe[j + 1], ye[i + 1])))
    return segs


# --------------------------------------------------------------------------- output


def plot_heatmap(path: Path, hs_m: Sequence[float], period_s: Sequence[float], rows: Sequence[dict],
                 criteria: Criteria, title: str) -> list:
    """The workability table as a PNG; returns the boundary segments drawn (from the figure)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    from matplotlib.collections import LineCollection
    from matplotlib.colors import LogNorm

    nh, nt = len(hs_m), len(period_s)
    z = np.full((nh, nt), np.nan)
    for r in rows:
        z[r["i_hs"], r["i_period"]] = 100.0 * r["error_ratio_mean"]
    ok = operable_grid(rows, nh, nt)
    fin = z[np.isfinite(z) & (z > 0)]
    thr = 100.0 * criteria.max_error_ratio
    vmin = min(float(fin.min()) if fin.size else thr / 4, thr / 2)
    vmax = max(float(fin.max()) if fin.size else thr * 4, thr * 2)
    xe, ye = _edges(period_s), _edges(hs_m)
    fig, ax = plt.subplots(figsize=(max(7.5, 2.0 + 0.8 * nt), max(5.0, 2.2 + 0.42 * nh)))
    mesh = ax.pcolormesh(xe, ye, np.ma.masked_invalid(z), cmap="RdYlGn_r", norm=LogNorm(vmin, vmax),
                         edgecolors="white", linewidth=0.5)
    cb = fig.colorbar(mesh, ax=ax, pad=0.02)
    cb.set_label("error / heave (%)")
    ticks = [v for v in (0.1, 0.2, 0.5, 1, 2, 3, 5, 10, 20, 50, 100, 200, 500, 1000) if vmin <= v <= vmax]
    cb.set_ticks(ticks, labels=[f"{v:g}" for v in ticks])
    cb.ax.minorticks_off()
    cb.ax.axhline(thr, color="black", linewidth=1.5)
    for r in rows:
        v = 100.0 * r["error_ratio_mean"]
        txt = "fail" if not math.isfinite(v) else (f"{v:.2f}" if v < 9.995 else f"{v:.1f}" if v < 99.95 else f"{v:.0f}")
        marks = ""
        if "limit" in r["limited_by"]:
            marks += "L"
        if "saturation" in r["limited_by"]:
            marks += "S"
        if marks:
            txt += f"\n{marks}"
        ax.text(r["period_s"], r["hs_m"], txt, ha="center", va="center", fontsize=7.5,
                fontweight="normal" if r["operable"] else "bold", color="black")
    segs = boundary_segments(hs_m, period_s, ok)
    lc = LineCollection(segs, colors="black", linewidths=2.6, gid="envelope")
    ax.add_collection(lc)
    ax.set_xticks(list(period_s))
    ax.set_yticks(list(hs_m))
    ax.set_xlim(xe[0], xe[-1])
    ax.set_ylim(ye[0], ye[-1])
    ax.set_xlabel("mean wave period T (s, full scale)")
    ax.set_ylabel("significant wave height Hs (m, full scale)")
    ax.set_title(title, fontsize=9)
    m = criteria.min_margin
    fig.text(0.01, 0.005, f"Black line: the envelope's boundary. Operable: error/heave <= {thr:g} % (mean of the seeds), "
             f"margins to the joint limits >= {m[0]:g} rad, {m[1]:g} rad, {1e3 * m[2]:g} mm\nand spool saturation "
             f"<= {100 * criteria.max_saturation:g} % of cycles (worst seed). Bold: not operable; L: a joint limit "
             "reached; S: spool saturation; cb line: the threshold.", fontsize=7, va="bottom")
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    fig.savefig(path, dpi=120)
    drawn = [tuple((float(x), float(y)) for x, y in s) for s in lc.get_segments()]
    plt.close(fig)
    return drawn


def _jsonable(x: Any) -> Any:
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    return x


def write_outputs(out: Path, result: dict[str, Any]) -> list[Path]:
    """``operability.csv``, ``operability.json``, ``operability.png`` into ``out`` (created)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    g = result["grid"]
    crit = Criteria(result["criteria"]["max_error_ratio"], tuple(result["criteria"]["min_margin"]),
                    result["criteria"]["max_saturation"])
    rows = result["cells"]
    p_csv = out / "operability.csv"
    with open(p_csv, "w", newline="", encoding="utf-8") as fh:
        w = csv.writer(fh)
        w.writerow(CSV_COLUMNS)
        for r in rows:
            w.writerow([(f"{r[c]:.9g}" if isinstance(r[c], float) else
                         (int(r[c]) if isinstance(r[c], bool) else r[c])) for c in CSV_COLUMNS])
    p_json = out / "operability.json"
    p_png = out / "operability.png"
    spec = g["spectrum"] + (f" gamma {g['jonswap_gamma']:g}" if g["spectrum"] == "jonswap" else "")
    n_ok = sum(1 for r in rows if r["operable"])
    ns = len(g["seeds"])
    title = (f"Operability: {spec}, {ns} seed{'s' if ns != 1 else ''} x {g['duration_s']:g} s per cell, "
             f"{n_ok}/{len(rows)} cells operable\n{result.get('model', 'the shipped rig and gains')}")
    result["boundary"] = plot_heatmap(p_png, g["hs_m"], g["period_s"], rows, crit, title)
    p_json.write_text(json.dumps(_jsonable(result), indent=1), encoding="utf-8")
    return [p_csv, p_json, p_png]


def format_table(result: dict[str, Any]) -> str:
    """The workability table as text: error/heave (%) per Hs (rows) x T (columns); * = not operable."""
    g = result["grid"]
    by = {(r["i_hs"], r["i_period"]): r for r in result["cells"]}
    lines = ["error / heave (%), mean over seeds; * not operable (" + result["criteria_text"] + ")",
             "  Hs m \\ T s " + "".join(f"{t:>7g}" for t in g["period_s"])]
    for i, h in enumerate(g["hs_m"]):
        cells = []
        for j in range(len(g["period_s"])):
            r = by[(i, j)]
            v = 100.0 * r["error_ratio_mean"]
            cells.append((f"{v:6.2f}" if math.isfinite(v) else "  fail") + (" " if r["operable"] else "*"))
        lines.append(f"  {h:9g}  " + "".join(cells))
    lim: dict[str, int] = {}
    for r in result["cells"]:
        for why in filter(None, r["limited_by"].split("; ")):
            lim[why] = lim.get(why, 0) + 1
    if lim:
        lines.append("  not operable because of: " + ", ".join(f"{k} ({v} cells)" for k, v in sorted(lim.items())))
    return "\n".join(lines)


# --------------------------------------------------------------------------- the command


def add_operability_arguments(p: argparse.ArgumentParser) -> None:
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
    if not 0.0 < a.max_error_ratio:
        raise ConfigError(f"operability.max_error_ratio: {a.max_error_ratio} must be > 0")
    if not 0.0 <= a.max_saturation <= 1.0:
        raise ConfigError(f"operability.max_saturation: {a.max_saturation} must be in [0, 1]")
    margin = tuple(float(v) for v in a.min_margin) if a.min_margin is not None else build_config(raw).loop.limit_margin
    return Criteria(float(a.max_error_ratio), margin, float(a.max_saturation))


def main_operability(a: argparse.Namespace, executor=None,
                     on_event: Callable[[dict], None] | None = None) -> int:
    """``hil operability``: grid, runs on Dask, cell table, CSV/JSON/PNG. Exit 0 (a diverged run is a
    non-operable cell, not an error), 2 a configuration error (ConfigError).

    ``executor``: an open :class:`hil.tools.executor.DaskExecutor` to use (default: one is started here,
    from ``--scheduler`` / ``--workers``, and closed at the end).
    """
    import sys

    from hil.tools.executor import DaskExecutor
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
    failed = sum(1 for s in summaries if not _finite(s))
    if a.json:
        print(json.dumps(_jsonable(result)))
        return 0
    say(format_table(result))
    say(f"{sum(1 for r in rows if r['operable'])}/{len(rows)} cells operable; {len(cfgs)} runs in {run_wall:.1f} s "
        f"({result['aggregate_realtime_factor']:.0f}x real time on {n_threads} worker threads)"
        + (f"; {failed} runs diverged" if failed else ""))
    for p in paths:
        say(f"wrote {p}")
    return 0
