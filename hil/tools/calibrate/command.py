"""``hil calibrate RECORDING``: the command line of the calibration (hil.tools.calibrate.fit).

``DESCRIPTION`` (the ``--help`` text), ``add_arguments(parser)`` and ``run(args) -> int``; a
:class:`~hil.tools.calibrate.specs.CalibrationError` or config error propagates to the CLI
(one line, exit 2). Progress lines go to stderr (not with ``--quiet`` or ``--json``), the
report and the written files to stdout, or with ``--json`` the result as one JSON object.
The fit (numpy, scipy) is imported only when the command runs.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hil.tools.calibrate.specs import DEFAULT_PARAMS, PARAM_GROUPS

__all__ = ["DESCRIPTION", "add_arguments", "main_calibrate", "run"]

DESCRIPTION = (
    "Fits the uncertain parameters of the rig model (valve nominal flows, effective bulk modulus, "
    "viscous and Coulomb friction per cylinder, payload; --fit chooses) to a recording by replaying its "
    "spool commands and base motion into the model on short segments (multiple shooting) and minimising "
    "the joint-position and chamber-pressure errors, scaled by the sensor noise. Writes "
    "manipulator_calibrated.toml (readable by --config), fig9_pressures_fit.png, fig10_joints_fit.png and "
    "calibration.json, and prints the residual RMS per signal. Refuses (exit 2) a recording that cannot "
    "identify a parameter, naming it.")


def add_arguments(p: argparse.ArgumentParser) -> None:
    """The ``hil calibrate`` options."""
    p.add_argument("recording", metavar="RECORDING",
                   help="timeseries.csv of `hil sim --out DIR` (or DIR), or a CSV with its columns")
    p.add_argument("--config", metavar="FILE", help="start values and sensors (TOML, as for hil sim; default: shipped)")
    p.add_argument("--fit", default=",".join(DEFAULT_PARAMS), metavar="LIST",
                   help="comma-separated parameters: " + ", ".join(PARAM_GROUPS)
                        + "; one valve/cylinder as e.g. viscous[1] (default: all)")
    p.add_argument("--out", metavar="DIR", help="output directory (default: calibration/ next to the recording)")
    p.add_argument("--segment", type=float, default=1.0, metavar="S", help="shooting segment length (default 1 s)")
    p.add_argument("--max-rel-sigma", type=float, default=0.02, metavar="X",
                   help="refuse a parameter whose 1-sigma exceeds this fraction of its value (default 0.02)")
    p.add_argument("--max-nfev", type=int, default=30, metavar="N", help="evaluation budget of the outer fit (default 30)")
    p.add_argument("--no-plots", action="store_true", help="do not write the PNG plots")
    p.add_argument("--json", action="store_true", help="print the result as one JSON object")
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def _stderr(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


def run(a: argparse.Namespace) -> int:
    """``hil calibrate``: returns the exit code (a CalibrationError/ConfigError propagates to the CLI)."""
    from hil.tools.calibrate.fit import run_calibrate
    from hil.tools.calibrate.output import format_result

    rec = Path(a.recording)
    out = Path(a.out) if a.out else (rec if rec.is_dir() else rec.parent) / "calibration"
    res = run_calibrate(rec, out, a.fit, a.config, segment_s=a.segment, max_rel_sigma=a.max_rel_sigma,
                        max_nfev=a.max_nfev, plots=not a.no_plots, verbose=not (a.quiet or a.json), log=_stderr)
    if a.json:
        print(json.dumps(res.as_dict()))
    else:
        print(format_result(res))
        for p in res.files.values():
            print(f"wrote {p}")
    return 0


main_calibrate = run
"""The name ``hil.tools.cli`` and the tests have called it by."""
