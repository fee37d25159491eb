"""The sea-state envelope of the rig and its gains computed: the grid of sea states, its runs on an
executor, each cell's statistics and the operability criterion (``hil operability``).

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

The outputs (CSV, JSON, the heatmap, the text table) are :mod:`hil.tools.operability_output`;
the command's options and main are :mod:`hil.tools.commands.operability`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from hil.core.params import ConfigError, build_config
from hil.core.toml_tables import merge_overrides

__all__ = [
    "CSV_COLUMNS",
    "Criteria",
    "boundary_segments",
    "cell_edges",
    "cell_rows",
    "finite_run",
    "grid_configs",
    "operable_grid",
    "parse_grid",
    "run_grid",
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


def finite_run(s: dict | None) -> bool:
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
            ok = [s for s in runs if finite_run(s)]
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


def cell_edges(v: Sequence[float]) -> list[float]:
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
    ye, xe = cell_edges(hs_m), cell_edges(period_s)
    segs = []
    for i in range(len(hs_m)):
        for j in range(len(period_s)):
            if i + 1 < len(hs_m) and ok[i][j] != ok[i + 1][j]:
                segs.append(((xe[j], ye[i + 1]), (xe[j + 1], ye[i + 1])))
            if j + 1 < len(period_s) and ok[i][j] != ok[i][j + 1]:
                segs.append(((xe[j + 1], ye[i]), (xe[j + 1], ye[i + 1])))
    return segs
