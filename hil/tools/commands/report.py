"""``hil report``: the summary and plots (Fig. 7, 9, 10, 11) from a recording."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from hil.core.errors import ConfigError

DESCRIPTION = None


def add_arguments(rp: argparse.ArgumentParser) -> None:
    rp.add_argument("file", metavar="FILE",
                    help="a recording of hil record or hil demo (telemetry.jsonl or telemetry.mcap)")
    rp.add_argument("--out", metavar="DIR", help="where to write the plots (default: next to FILE)")
    rp.add_argument("--config", metavar="FILE", help="parameters over the defaults (joint limits, ramp)")
    rp.add_argument("--json", action="store_true")


def run(a: argparse.Namespace) -> int:
    from hil.core.params import load_config
    from hil.tools.recording import TIMESERIES_COLUMNS, load_recording, summarize, to_timeseries
    from hil.tools.report import write_csv, write_plots

    cfg = load_config(a.config)
    try:
        rec = load_recording(a.file)
    except OSError as exc:
        raise ConfigError(f"{a.file}: cannot read ({exc.strerror})") from None
    except ValueError as exc:                      # a damaged MCAP file
        raise ConfigError(str(exc)) from None
    m = cfg.manipulator
    s = summarize(rec, m.q_min, m.q_max, cfg.loop.ramp_s)
    out = Path(a.out) if a.out else Path(a.file).with_suffix("")
    data = to_timeseries(rec)
    if len(data):
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "timeseries.csv", data, TIMESERIES_COLUMNS)
        s["plots"] = [str(p) for p in write_plots(out, data, TIMESERIES_COLUMNS, m.q_min, m.q_max)]
    print(json.dumps(s) if a.json else json.dumps(s, indent=2))
    return 0 if "error" not in s else 1
