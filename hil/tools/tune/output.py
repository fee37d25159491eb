"""What ``hil tune`` writes: the ``[controller]`` TOML fragment and the held-out table."""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hil.tools.tune.scenarios import sea_label
from hil.tools.tune.space import Gain, controller_overrides

__all__ = ["held_out_table", "write_fragment"]

def write_fragment(path: str | Path, raw: dict[str, Any], space: Sequence[Gain], values: Sequence[float],
                   comment: Sequence[str] = ()) -> Path:
    """Write the tuned gains as a TOML fragment with a ``[controller]`` table (per-joint keys whole)."""
    ov = controller_overrides(raw, space, values)["controller"]
    lines = [f"# {c}" if c else "#" for c in comment]
    lines.append("[controller]")
    for k, v in ov.items():
        if isinstance(v, list):
            lines.append(f"{k} = [{', '.join(repr(float(x)) for x in v)}]")
        else:
            lines.append(f"{k} = {float(v)!r}")
    p = Path(path)
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def held_out_table(seas, seeds, before, after) -> tuple[list[str], dict]:
    """Per sea state: mean error RMS (mm) and ratio over the held-out seeds, before and after."""
    rows = []
    data = {"sea_states": []}
    k = 0
    all_b, all_a = [], []
    for sea in seas:
        b = before[k:k + len(seeds)]
        a = after[k:k + len(seeds)]
        k += len(seeds)
        ok = all(s is not None for s in b + a)
        entry: dict[str, Any] = {"sea": sea, "label": sea_label(sea), "seeds": list(seeds)}
        if ok:
            mb = sum(s["error_rms_mm"] for s in b) / len(b)
            ma = sum(s["error_rms_mm"] for s in a) / len(a)
            rb = sum(s["error_ratio"] for s in b) / len(b)
            ra = sum(s["error_ratio"] for s in a) / len(a)
            all_b += [s["error_ratio"] for s in b]
            all_a += [s["error_ratio"] for s in a]
            sat = max(s["spool_saturated_frac"] for s in a)
            marg = [min(s["min_limit_margin"][i] for s in a) for i in range(3)]
            pkb = max(s["error_peak_mm"] for s in b)
            pka = max(s["error_peak_mm"] for s in a)
            entry.update(before_error_rms_mm=mb, after_error_rms_mm=ma, before_error_ratio=rb,
                         before_error_peak_mm=pkb, after_error_peak_mm=pka,
                         after_error_ratio=ra, factor=mb / ma if ma > 0 else math.inf,
                         after_spool_saturated_frac=sat, after_min_limit_margin=marg,
                         per_seed_factor=[x["error_rms_mm"] / y["error_rms_mm"] for x, y in zip(b, a)])
            rows.append(f"  {sea_label(sea):22s} {mb:9.4f} ({100 * rb:6.3f} %)  {ma:9.4f} ({100 * ra:6.3f} %)"
                        f"  {mb / ma:5.2f}x  {pkb:8.3f} -> {pka:6.3f}    {100 * sat:5.2f} %   "
                        + "/".join(f"{v:.3f}" for v in marg))
        else:
            entry["failed"] = True
            rows.append(f"  {sea_label(sea):22s} a held-out run failed")
        data["sea_states"].append(entry)
    if all_b and all_a and len(all_b) == len(seas) * len(seeds):
        fb, fa = sum(all_b) / len(all_b), sum(all_a) / len(all_a)
        data["before_error_ratio"] = fb
        data["after_error_ratio"] = fa
        data["factor"] = fb / fa if fa > 0 else math.inf
        per = [x / y for x, y in zip(all_b, all_a)]
        data["per_run_factor_min"] = min(per)
        data["per_run_factor_max"] = max(per)
    return rows, data
