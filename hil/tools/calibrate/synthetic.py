"""Synthetic recordings for tests and ``bench/calibrate.py``: the simulated rig with known parameters.

:func:`make_recording` runs ``hil sim``'s closed loop and writes its time series as a
recording, the measured columns replaced by sensor readings. It lives here, beside the fit
it feeds, rather than in the simulator because it needs ``hil sim``'s closed loop
(:func:`hil.tools.sim.run_sim`, the law on the rig model) and its CSV writer
(:func:`hil.tools.report.write_csv`), both in hil.tools, which simulated_bus may not import.
``hil calibrate`` itself never imports it.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path

from hil.core.params import Config
from hil.tools.calibrate.specs import SIGNALS

__all__ = ["make_recording"]


def make_recording(cfg: Config, duration_s: float, seed: int, out_csv: str | Path) -> Path:
    """Run the simulated rig under the closed loop (:func:`hil.tools.sim.run_sim`, parameters of
    ``cfg``, sea state and sensor noise seeded by ``seed``) and write its time series as
    a recording: the CSV of ``hil sim --out``, with the measured columns (q1-q3 and the
    six chamber pressures) replaced by sensor readings (:class:`simulated_bus.sensors.SensorModel`:
    encoder counts, potentiometer and pressure ADC steps, seeded Gaussian noise).
    Returns the CSV's path."""
    from hil.tools.report import write_csv
    from hil.tools.sim import COLUMNS, run_sim
    from simulated_bus.sensors import SensorModel

    run = dataclasses.replace(cfg, sim=dataclasses.replace(cfg.sim, duration_s=float(duration_s), seed=int(seed)))
    res = run_sim(run)
    data = res.data.copy()
    ci = [COLUMNS.index(c) for c in SIGNALS]
    sens = SensorModel(cfg.manipulator, seed=int(seed) + 7_654_321)
    x = [0.0] * 12
    for row in data:
        x[0:3] = row[ci[0:3]].tolist()
        x[6:12] = row[ci[3:9]].tolist()
        q, p = sens.measure(x)
        row[ci[0:3]] = q
        row[ci[3:9]] = p[:6]
    out = Path(out_csv)
    out.parent.mkdir(parents=True, exist_ok=True)
    write_csv(out, data, COLUMNS)
    return out
