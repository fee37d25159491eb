"""The outcome of a calibration: the result record, the printed report, the TOML and the plots.

:class:`CalibrationResult` (values in SI units of each parameter; ``calibration.json`` is
its :meth:`~CalibrationResult.as_dict`); :func:`format_result` the report ``hil calibrate``
prints; :func:`write_calibrated_toml` ``manipulator_calibrated.toml`` (the shipped
``hil/data/manipulator.toml`` line by line, the fitted values replaced, with their 1-sigma
and start values as comments); :func:`write_plots` Fig. 9 (pressures) and Fig. 10 (joints)
style plots of the recording against the model.
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from hil.core.params import Manipulator
from hil.tools.calibrate.recording import sensor_sigma
from hil.tools.calibrate.specs import SIGNALS, ParamSpec

__all__ = ["CalibrationResult", "format_result", "write_calibrated_toml", "write_plots"]


@dataclass
class CalibrationResult:
    """The outcome of :func:`run_calibrate` (values in SI units of each parameter)."""

    recording: str
    params: list[str]
    paths: dict[str, str]                  # name -> TOML path
    units: dict[str, str]
    start: dict[str, float]
    fitted: dict[str, float]
    sigma: dict[str, float]                # 1-sigma (same unit as the value)
    correlation: list[list[float]]
    residual_rms: dict[str, float]         # per signal, fitted (SI)
    residual_rms_start: dict[str, float]   # per signal, start values (SI)
    sensor_sigma: dict[str, float]
    pressure_rms_pa: float                 # over all six chambers, fitted
    pressure_rms_start_pa: float
    manipulator: Manipulator = field(repr=False)
    n_segments: int = 0
    segment_s: float = 0.0
    rows_used: int = 0
    rows_total: int = 0
    nfev: int = 0
    njev: int = 0
    model_replays: int = 0
    wall_s: float = 0.0
    status: str = ""
    at_bound: list[str] = field(default_factory=list)
    files: dict[str, str] = field(default_factory=dict)

    def as_dict(self) -> dict:
        d = dataclasses.asdict(self)
        d.pop("manipulator")
        return d


def format_result(r: CalibrationResult) -> str:
    """The printed report: parameters with start, fitted, 1-sigma; residual RMS per signal."""
    lines = [f"hil calibrate: {r.recording}: {r.rows_used} of {r.rows_total} rows in {r.n_segments} segments of "
             f"{r.segment_s:g} s (multiple shooting, initial states fitted)",
             f"{'parameter':<15} {'TOML key':<30} {'start':>12} {'fitted':>12} {'1-sigma':>10} {'':>8}  unit"]
    for n in r.params:
        v, sd = r.fitted[n], r.sigma[n]
        rel = f"{100 * sd / abs(v):.2f} %" if v else ""
        flag = "  (at bound)" if n in r.at_bound else ""
        lines.append(f"{n:<15} {r.paths[n]:<30} {r.start[n]:>12.5g} {v:>12.5g} {sd:>10.3g} {rel:>8}  {r.units[n]}{flag}")
    lines.append(f"{'residual RMS':<15} {'start':>12} {'fitted':>12} {'sensor 1-sigma':>15} {'fitted/sensor':>14}")
    for s in SIGNALS:
        lines.append(f"{s:<15} {r.residual_rms_start[s]:>12.4g} {r.residual_rms[s]:>12.4g} "
                     f"{r.sensor_sigma[s]:>15.4g} {r.residual_rms[s] / r.sensor_sigma[s]:>14.2f}")
    ps = r.sensor_sigma["pa1_pa"]
    lines.append(f"{'pressures (Pa)':<15} {r.pressure_rms_start_pa:>12.4g} {r.pressure_rms_pa:>12.4g} "
                 f"{ps:>15.4g} {r.pressure_rms_pa / ps:>14.2f}")
    lines.append(f"{r.nfev} evaluations, {r.njev} Jacobians, {r.model_replays} batched replays, "
                 f"{r.wall_s:.1f} s; {r.status}")
    return "\n".join(lines)


def _fmt(v: Any) -> str:
    """A TOML value (numbers, booleans, strings, lists of those)."""
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, int):
        return str(v)
    return json.dumps(v)


def _round(v: float, sd: float) -> float:
    """v to two significant digits of its 1-sigma (at least 6 of its own)."""
    if v == 0.0 or not math.isfinite(v):
        return v
    digits = max(6, int(math.ceil(math.log10(abs(v)) - math.log10(sd))) + 2) if sd > 0 and math.isfinite(sd) else 9
    return float(f"{v:.{min(digits, 15)}g}")


def write_calibrated_toml(path: Path, raw: dict[str, Any], res: CalibrationResult, specs: list[ParamSpec],
                          header: Sequence[str]) -> None:
    """hil/data/manipulator.toml, line by line, with the values of ``raw`` (the start
    configuration) and the fitted ones replaced: same tables, keys and comments, so the
    file reads like the shipped one and loads wherever a ``--config`` file does."""
    text = resources.files("hil").joinpath("data", "manipulator.toml").read_text(encoding="utf-8")
    shipped = tomllib.loads(text)
    fitted: dict[tuple[str, str], list[ParamSpec]] = {}
    for s in specs:
        fitted.setdefault((s.table, s.key), []).append(s)
    out = [f"# {h}" if h else "#" for h in header]
    table: list[str] = []
    line_re = re.compile(r"^(\s*)([A-Za-z_][A-Za-z_0-9]*)(\s*=\s*)([^#]*?)(\s*)(#.*)?$")
    for line in text.splitlines():
        head = re.match(r"^\s*\[([^\]]+)\]", line)
        if head:
            table = head.group(1).strip().split(".")
            out.append(line)
            continue
        mt = line_re.match(line)
        if not mt or not table:
            out.append(line)
            continue
        indent, key, eq, value_text, gap, comment = mt.groups()
        tname = ".".join(table)
        sv, rv = shipped, raw
        for t in table:
            sv, rv = sv[t], rv[t]
        new = rv[key]
        fs = fitted.get((tname, key))
        notes = []
        if fs:
            new = list(new) if isinstance(new, list) else new
            for s in fs:
                fv, sd, st = res.fitted[s.name], res.sigma[s.name], res.start[s.name]
                if s.index is None:
                    new = _round(fv, sd)
                else:
                    new[s.index] = _round(fv, sd)
                where = "" if s.index is None else f"[{s.index}] "
                rel = f" ({100 * sd / abs(fv):.2g} %)" if fv else ""
                notes.append(f"{where}1-sigma {sd:.2g}{rel}, start {st:.6g}")
        vtext = value_text if new == sv[key] and not fs else _fmt(new)
        if fs:
            was = (comment or "").lstrip("#").strip()
            comment = "# fitted by hil calibrate: " + "; ".join(notes) + (f" | shipped: {was}" if was else "")
            gap = "   "
        elif new != sv[key] and comment:
            comment = comment + " (value from the start configuration)"
        out.append(f"{indent}{key}{eq}{vtext}{gap if comment else ''}{comment or ''}")
    path.write_text("\n".join(out) + "\n", encoding="utf-8")


def write_plots(out: Path, t: np.ndarray, meas: np.ndarray, fit: np.ndarray, start: np.ndarray,
                seg_t: np.ndarray, m: Manipulator) -> list[Path]:
    """Fig. 9 (pressures) and Fig. 10 (joints) style: recording against the model."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []

    def save(fig, name: str) -> None:
        fig.tight_layout()
        p = out / name
        fig.savefig(p, dpi=110)
        plt.close(fig)
        paths.append(p)

    def bounds(a) -> None:
        for tb in seg_t[1:]:
            a.axvline(tb, color="0.85", linewidth=0.5, zorder=0)

    sig = sensor_sigma(m)

    def residual_panel(a, ks, labels) -> None:
        bounds(a)
        for k, lab in zip(ks, labels):
            a.plot(t, (meas[:, k] - fit[:, k]) / sig[k], linewidth=0.5, label=lab)
        a.axhline(0.0, color="k", linewidth=0.5)
        a.set_ylabel("recorded - model\n(sensor sigmas)")
        a.legend(loc="upper right", fontsize=7, ncol=len(ks))

    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(9, 9), gridspec_kw={"height_ratios": [3, 3, 3, 2]})
    for i in range(3):
        a = ax[i]
        bounds(a)
        for j, (lab, colr) in enumerate((("p_A", "tab:blue"), ("p_B", "tab:red"))):
            k = 3 + 2 * i + j
            a.plot(t, 1e-5 * meas[:, k], color=colr, linewidth=0.8, alpha=0.55, label=f"{lab} recorded")
            a.plot(t, 1e-5 * start[:, k], color=colr, linewidth=0.6, linestyle=":", label=f"{lab} model, start")
            a.plot(t, 1e-5 * fit[:, k], color="k" if j == 0 else "0.35", linewidth=0.8, linestyle="--",
                   label=f"{lab} model, calibrated")
        a.set_ylabel(f"cylinder {i + 1} (bar)")
    ax[0].legend(loc="upper right", fontsize=7, ncol=2)
    residual_panel(ax[3], range(3, 9), [n[:3] for n in SIGNALS[3:]])
    ax[3].set_xlabel("time (s)")
    ax[0].set_title("Chamber pressures: recording vs model (cf. Fig. 9); grey lines: segment starts")
    save(fig, "fig9_pressures_fit.png")

    fig, ax = plt.subplots(4, 1, sharex=True, figsize=(9, 9), gridspec_kw={"height_ratios": [3, 3, 3, 2]})
    names = ("q1 (rad)", "q2 (rad)", "q3 (m)")
    for i in range(3):
        a = ax[i]
        bounds(a)
        a.plot(t, meas[:, i], color="tab:blue", linewidth=0.9, alpha=0.6, label="recorded")
        a.plot(t, start[:, i], color="tab:orange", linewidth=0.7, linestyle=":", label="model, start")
        a.plot(t, fit[:, i], color="k", linewidth=0.8, linestyle="--", label="model, calibrated")
        a.axhline(m.q_min[i], linestyle=":", color="k", linewidth=0.6)
        a.axhline(m.q_max[i], linestyle=":", color="k", linewidth=0.6)
        lo = min(meas[:, i].min(), fit[:, i].min())
        hi = max(meas[:, i].max(), fit[:, i].max())
        pad = 0.15 * (hi - lo) + 1e-6
        a.set_ylim(lo - pad, hi + pad)
        a.set_ylabel(names[i])
    ax[0].legend(loc="upper right", fontsize=7)
    residual_panel(ax[3], range(3), ["q1", "q2", "q3"])
    ax[3].set_xlabel("time (s)")
    ax[0].set_title("Joint positions: recording vs model (cf. Fig. 10); grey lines: segment starts")
    save(fig, "fig10_joints_fit.png")
    return paths
