"""Writing a run to disk: the time series as CSV, the summary as JSON, and PNG plots
in the manner of the paper's Fig. 7 (wave), 9 (pressures), 10 (joints) and 11
(compensation error). Also the text summary printed by ``hil sim``.

The CSV has one header line of column names (units in the names) and one row per
control cycle: ``pandas.read_csv(path)`` and MATLAB's ``readtable(path)`` open it.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from pathlib import Path

import numpy as np

__all__ = ["format_summary", "read_csv", "write_csv", "write_plots", "write_run"]


def write_csv(path: Path, data: np.ndarray, columns: Sequence[str]) -> None:
    """Write ``data`` (rows x columns) with a header line of ``columns``."""
    np.savetxt(path, data, delimiter=",", header=",".join(columns), comments="", fmt="%.9g")


def read_csv(path: Path) -> tuple[np.ndarray, tuple[str, ...]]:
    """Read back a CSV written by :func:`write_csv`: (data, columns)."""
    with open(path, encoding="utf-8") as fh:
        columns = tuple(fh.readline().strip().split(","))
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return data, columns


def write_plots(out: Path, data: np.ndarray, columns: Sequence[str], q_min, q_max) -> list[Path]:
    """Fig. 7, 9, 10 and 11 style PNGs into ``out``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    c = {name: data[:, i] for i, name in enumerate(columns)}
    t = c["t_s"]
    paths = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax[0].plot(t, c["heave_m"])
    ax[0].set_ylabel("heave h_b (m)")
    ax[1].plot(t, np.degrees(c["pitch_rad"]))
    ax[1].set_ylabel("pitch phi_b (deg)")
    ax[1].set_xlabel("time (s)")
    ax[0].set_title("Platform motion (cf. Fig. 7)")
    save(fig, "fig7_wave.png")

    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    for i in range(3):
        ax[i].plot(t, 1e-5 * c[f"pa{i + 1}_pa"], label="p_A")
        ax[i].plot(t, 1e-5 * c[f"pb{i + 1}_pa"], label="p_B")
        ax[i].set_ylabel(f"cylinder {i + 1} (bar)")
        ax[i].legend(loc="upper right")
    ax[2].set_xlabel("time (s)")
    ax[0].set_title("Chamber pressures (cf. Fig. 9)")
    save(fig, "fig9_pressures.png")

    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    names = (("q1_rad", "q1 (rad)"), ("q2_rad", "q2 (rad)"), ("q3_m", "q3 (m)"))
    for i, (key, label) in enumerate(names):
        ax[i].plot(t, c[key])
        ax[i].axhline(q_min[i], linestyle=":", color="k")
        ax[i].axhline(q_max[i], linestyle=":", color="k")
        ax[i].set_ylabel(label)
    ax[2].set_xlabel("time (s)")
    ax[0].set_title("Joint positions, limits dotted (cf. Fig. 10)")
    save(fig, "fig10_joints.png")

    fig, ax = plt.subplots(2, 1, sharex=True, figsize=(8, 5))
    ax[0].plot(t, 1e3 * c["err_x_m"])
    ax[0].set_ylabel("error X (mm)")
    ax[1].plot(t, 1e3 * c["err_y_m"])
    ax[1].set_ylabel("error Y (mm)")
    ax[1].set_xlabel("time (s)")
    ax[0].set_title("Earth-frame tool-point compensation error (cf. Fig. 11)")
    save(fig, "fig11_error.png")
    return paths


def write_run(out: Path, data: np.ndarray, columns: Sequence[str], summary: dict, q_min, q_max) -> list[Path]:
    """timeseries.csv, summary.json and the four plots into directory ``out`` (created)."""
    out.mkdir(parents=True, exist_ok=True)
    csv = out / "timeseries.csv"
    write_csv(csv, data, columns)
    js = out / "summary.json"
    js.write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return [csv, js, *write_plots(out, data, columns, q_min, q_max)]


def _f(v: float, nd: int = 2) -> str:
    return "inf" if math.isinf(v) else f"{v:.{nd}f}"


def format_summary(s: dict) -> str:
    """The human-readable summary of a run."""
    margin = s["min_limit_margin"]
    units = ("rad", "rad", "m")
    sat = s.get("spool_saturated_frac_per_valve", [])
    lines = [
        f"duration               {s['duration_s']:.1f} s",
        f"tool-point error X     RMS {_f(s['error_x_rms_mm'], 3)} mm   peak {_f(s['error_x_peak_mm'], 3)} mm"
        "   (earth frame)",
        f"tool-point error Y     RMS {_f(s['error_y_rms_mm'], 3)} mm   peak {_f(s['error_y_peak_mm'], 3)} mm",
        f"tool-point error |XY|  RMS {_f(s['error_rms_mm'], 3)} mm   peak {_f(s['error_peak_mm'], 3)} mm",
        f"base heave             RMS {_f(s['heave_rms_mm'], 1)} mm   pitch RMS {s['pitch_rms_deg']:.2f} deg",
        f"error / heave          {100 * s['error_ratio']:.2f} %",
        "min margin to limits   " + "   ".join(f"q{i + 1} {m:+.4f} {u}" for i, (m, u) in enumerate(zip(margin, units))),
    ]
    if "final_limit_margin" in s:
        lines.append("margin, last 10 %     " + "   ".join(
            f"q{i + 1} {m:+.4f} {u}" for i, (m, u) in enumerate(zip(s["final_limit_margin"], units))))
    lines.append(f"spools saturated       {100 * s['spool_saturated_frac']:.2f} % of cycles"
                 + (" (" + ", ".join(f"valve {i + 1} {100 * v:.2f} %" for i, v in enumerate(sat)) + ")" if sat else ""))
    if "realtime_factor" in s:
        lines.append(f"real-time factor       {s['realtime_factor']:.1f}x")
    return "\n".join(lines)
