"""The laser tracker of the paper's rig: the true earth-frame tool point of the simulated
rig, published on ``hil/<rig>/tracker`` at 50 Hz.

Each sample is a JSON object: ``t_s`` (Unix time, s), ``tool_earth_m`` (the tool point in
the earth frame, m), ``heave_m`` and ``pitch_rad`` (the platform's motion then), ``q`` (the
joint positions, rad, rad, m) and ``spool`` (the three spool positions, -1..1). hil record
and hil report take the compensation error from it when present.

The earth-frame point is computed here from the simulator's own state (the tracker is
an instrument of the rig, independent of the gateway's estimate); it is the transform
x^(0) = x_A + A(phi)^T x of the paper (hil.core.kinematics.tool_point_earth, the function the
law uses).
"""

from __future__ import annotations

import threading
import time

import numpy as np

from hil.core.kinematics import forward_kinematics, tool_point_earth
from hil.link import zenoh_link as zl

__all__ = ["Tracker", "tracker_sample"]



def tracker_sample(runner, now_s: float) -> dict:
    """The tracker's sample at Unix time ``now_s`` (s) from the present state of ``runner``
    (its ``params``, state ``x``, ``platform``, ``epoch_s`` and ``sim_time_s``)."""
    m = runner.params.manipulator
    x = runner.x
    q = (x[0], x[1], x[2])
    h = ph = 0.0
    if runner.platform is not None:
        t = now_s - runner.epoch_s if runner.epoch_s is not None else runner.sim_time_s
        p = runner.platform.sample(np.array([t]))
        h, ph = float(p.heave_m[0]), float(p.pitch_rad[0])
    xe = tool_point_earth(*forward_kinematics(*q, m.link1_m, m.link2_m), h, ph, m.base_offset_m)
    return {"t_s": now_s, "tool_earth_m": list(xe), "heave_m": h, "pitch_rad": ph, "q": list(q),
            "spool": [x[12], x[13], x[14]]}


class Tracker:
    """Publishes the true tool point of ``runner`` (a :class:`simulated_bus.rig_runner.RigRunner`)
    on ``keys.prefix + "/tracker"`` every ``period_s`` from a thread of its own, until :meth:`close`.

    ``session`` is an open Zenoh session (the caller closes it after :meth:`close`); the
    platform time of a sample is Unix time minus ``runner.epoch_s`` (the time ``hil platform``
    shares), or the rig's simulated time when there is no epoch.
    """

    def __init__(self, session, keys: zl.Keys, runner, period_s: float = 0.02) -> None:
        self.runner = runner
        self.period_s = period_s
        self.pub = zl.Publisher(session, f"{keys.prefix}/tracker")
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="tracker", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            self.pub.put(tracker_sample(self.runner, time.time()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.pub.close()
