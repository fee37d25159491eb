"""The gateway's state sample: what one cycle of the control loop publishes on hil/<rig>/state.

Field names carry their units; a value that is not available or not finite is null (JSON has
no NaN). The sample is built from the loop's public state after its cycle, outside the cycle's
timing-critical part (the loop hands it to the publisher at the next cycle's start, while the
TPDOs are on the wire: hil.gateway.loop_stats.STAGES).
"""

from __future__ import annotations

import math
from typing import Any

from hil.control.law import COMPENSATE
from hil.core.kinematics import tool_point_earth
from hil.core.signals import INPUTS
from hil.core.values import json_safe

__all__ = ["state_sample"]


def state_sample(loop: Any, now: float, mru4, mru_age_s: float | None = None) -> dict:
    """The state sample of the last cycle of ``loop`` (a :class:`hil.gateway.loop.ControlLoop`),
    at its clock time ``now`` (s), with the MRU prediction it used (h m, h_dot m/s, phi rad,
    phi_dot rad/s); ``mru_age_s``: the MRU sample's age at ``now`` (s; None: its age now)."""
    m, law, stats = loop.last_m, loop.law, loop.stats
    e = loop.cfg.manipulator.base_offset_m
    x = law.tool_point(loop.q_used) if m is not None else (math.nan, math.nan)
    xe = tool_point_earth(x[0], x[1], mru4[0], mru4[2], e)
    err = (xe[0] - law.target[0], xe[1] - law.target[1]) if loop.mode == COMPENSATE else (math.nan, math.nan)
    recent = loop.faults[-5:]
    deg, mru_deg = loop.degraded_run, loop.mru_degraded
    return json_safe({
        "t_s": now, "mode": loop.mode, "safe": loop.safe, "stopped": loop.stopped,
        "faults": [f.text for f in recent], "fault_records": [f.as_dict() for f in recent],
        "q": list(m.q) if m else None, "qd": list(loop.est.qd),
        "pa_pa": list(m.pa) if m else None, "pb_pa": list(m.pb) if m else None,
        "ps_pa": m.ps_pa if m else None,
        "u_cmd": list(loop.last_u), "spool_actual": list(m.spool) if m else None,
        "tool_base_m": list(x), "tool_earth_m": list(xe), "target_earth_m": list(law.target),
        "x_ref_base_m": list(law.x_ref), "error_earth_m": list(err),
        "mru": {"heave_m": mru4[0], "heave_rate_m_s": mru4[1], "pitch_rad": mru4[2],
                "pitch_rate_rad_s": mru4[3]},
        "mru_age_s": loop.mru.age(now, loop.clock.monotonic()) if mru_age_s is None else mru_age_s,
        "loop": {"cycles": stats.n, "overruns": stats.overruns, "skipped": stats.skipped,
                 "incomplete": stats.incomplete, "nonfinite": stats.nonfinite, "degraded": stats.degraded,
                 "stages_us": loop.stages_recent()},
        "nonfinite_inputs": dict(zip(INPUTS, loop.nonfinite_inputs)),
        "degraded": {"active": any(deg) or mru_deg > 0,
                     "inputs": {**{INPUTS[j]: n for j, n in enumerate(deg) if n},
                                **({"mru": mru_deg} if mru_deg else {})},
                     "policy": loop.degraded_policy},
        "mru_filter": loop.mru.counters(),
        **(loop.extra_telemetry() if loop.extra_telemetry is not None else {}),
    })
