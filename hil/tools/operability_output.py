"""The sea-state envelope's outputs: the CSV, the JSON, the heatmap (a workability table as a
PNG) and the text table, from the result :mod:`hil.tools.commands.operability` assembles.

Output (``--out DIR``)
    ``operability.csv``  one row per cell (units in the column names), the seeds' spread;
    ``operability.json`` the grid, the criterion, per cell the same figures plus every seed's
                         run, and the boundary's segments ((T, Hs), (T, Hs)) as drawn;
    ``operability.png``  error / heave (mean over seeds, %) over Hs x T, each cell labelled,
                         the envelope's boundary drawn between operable and non-operable
                         cells (an offshore workability table).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.core.values import json_safe
from hil.tools.operability import CSV_COLUMNS, Criteria, boundary_segments, cell_edges, operable_grid

__all__ = ["format_table", "plot_heatmap", "write_outputs"]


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
    xe, ye = cell_edges(period_s), cell_edges(hs_m)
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
    p_json.write_text(json.dumps(json_safe(result), indent=1), encoding="utf-8")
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


