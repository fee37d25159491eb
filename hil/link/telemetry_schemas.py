"""JSON schemas of the telemetry channels, shared by the Foxglove WebSocket bridge
(hil.tools.foxglove_bridge) and MCAP recordings (hil.tools.mcap_io), so that a live view and a
recording of the same run carry the same channels with the same schemas.

Channels (topic = the Zenoh key):

    hil/<rig>/state    the gateway's telemetry (hil.gateway.loop.ControlLoop.telemetry), 100 Hz
    hil/<rig>/mru      MRU samples (heave, pitch and their rates), 50-200 Hz
    hil/<rig>/health   health events and faults (sparse)
    hil/<rig>/tracker  the simulated rig's true tool point (the paper's laser tracker), 50 Hz

Every message is one JSON object; field names carry their units (SI). A value that
is not available is null. The schemas describe the fields the tools plot and leave
``additionalProperties`` open, so a gateway that publishes more stays valid.
"""

from __future__ import annotations

from typing import Any

__all__ = ["CHANNEL_KINDS", "SCHEMA_NAMES", "SCHEMAS", "schema_for", "topic"]

_NUM = {"type": ["number", "null"]}


def _num(desc: str) -> dict[str, Any]:
    return {**_NUM, "description": desc}


def _vec(n: int, desc: str) -> dict[str, Any]:
    return {"type": ["array", "null"], "items": _NUM, "minItems": n, "maxItems": n, "description": desc}


_MRU_PROPS = {
    "t_s": _num("sample time, UNIX s"),
    "seq": {"type": ["integer", "null"], "description": "sequence number"},
    "heave_m": _num("base heave h_b, m (up positive)"),
    "heave_rate_m_s": _num("heave rate, m/s"),
    "pitch_rad": _num("base pitch phi_b, rad"),
    "pitch_rate_rad_s": _num("pitch rate, rad/s"),
    "source": {"type": ["string", "null"], "description": "name of the MRU publisher"},
}

STATE_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hil.State",
    "description": "The gateway's telemetry sample (one per 5 control cycles at 500 Hz).",
    "type": "object",
    "properties": {
        "t_s": _num("cycle time, UNIX s"),
        "mode": {"type": "string", "enum": ["idle", "hold", "compensate"]},
        "safe": {"type": "boolean", "description": "in the latched safe state"},
        "stopped": {"type": "boolean", "description": "operator stop latched"},
        "faults": {"type": "array", "items": {"type": "string"}, "description": "last faults, newest last"},
        "fault_records": {"type": "array", "description": "the same faults as records (hil.core.faults.Fault)",
                          "items": {"type": "object", "properties": {
                              "kind": {"type": "string"}, "source": {"type": "string"},
                              "detail": {"type": "string"}, "t_s": _NUM, "text": {"type": "string"}}}},
        "q": _vec(3, "joint positions q1 rad, q2 rad, q3 m"),
        "qd": _vec(3, "joint velocities rad/s, rad/s, m/s"),
        "pa_pa": _vec(3, "cylinder A-chamber pressures, Pa (gauge)"),
        "pb_pa": _vec(3, "cylinder B-chamber pressures, Pa (gauge)"),
        "ps_pa": _num("supply pressure, Pa (gauge)"),
        "u_cmd": _vec(3, "spool commands, fraction of stroke [-1, 1]"),
        "spool_actual": _vec(3, "spool positions reported by the valves, fraction of stroke"),
        "tool_base_m": _vec(2, "tool point in the base frame, m"),
        "tool_earth_m": _vec(2, "tool point in the earth frame, m (gateway's estimate)"),
        "target_earth_m": _vec(2, "compensation target in the earth frame, m"),
        "x_ref_base_m": _vec(2, "reference in the base frame, m"),
        "error_earth_m": _vec(2, "earth-frame tool-point error X, Y, m (null outside compensate)"),
        "mru": {"type": "object", "properties": {k: v for k, v in _MRU_PROPS.items() if k not in ("seq", "source", "t_s")}},
        "mru_age_s": _num("age of the MRU sample used, s"),
        "loop": {"type": "object", "description": "loop counters", "properties": {
            k: {"type": ["integer", "null"]} for k in ("cycles", "overruns", "skipped", "incomplete", "nonfinite")}},
        "bus": {"type": "object", "description": "receive-path counters of the CAN bus", "properties": {
            k: {"type": ["integer", "null"]} for k in ("frames", "bad_frames", "unknown_ids", "late_tpdos",
                                                        "missing_tpdos", "emcy", "implausible")}},
    },
    "required": ["t_s", "mode"],
}

MRU_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hil.Mru",
    "description": "One MRU sample (motion reference unit of the platform).",
    "type": "object",
    "properties": _MRU_PROPS,
    "required": ["t_s", "heave_m", "pitch_rad"],
}

HEALTH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hil.Health",
    "description": "A health event of the gateway (started, safe_state, safe_state_confirmed, reset, ...).",
    "type": "object",
    "properties": {
        "t_s": _num("event time, UNIX s"),
        "event": {"type": "string"},
        "fault": {"type": ["string", "null"]},
        "fault_kind": {"type": ["string", "null"], "description": "the fault's kind (hil.core.faults.FaultKind)"},
        "fault_source": {"type": ["string", "null"], "description": "the device, input or feed it is about"},
        "detail": {"type": ["string", "null"]},
        "devices": {"type": ["array", "null"], "items": {"type": "string"}},
    },
    "required": ["t_s", "event"],
}

TRACKER_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "hil.Tracker",
    "description": "The simulated rig's true tool point (the paper's laser tracker), 50 Hz.",
    "type": "object",
    "properties": {
        "t_s": _num("time, UNIX s"),
        "tool_earth_m": _vec(2, "true tool point in the earth frame, m"),
        "heave_m": _num("platform heave, m"),
        "pitch_rad": _num("platform pitch, rad"),
        "q": _vec(3, "true joint positions q1 rad, q2 rad, q3 m"),
        "spool": _vec(3, "true spool positions, fraction of stroke"),
    },
    "required": ["t_s", "tool_earth_m"],
}

#: key suffix -> JSON schema
SCHEMAS: dict[str, dict[str, Any]] = {"state": STATE_SCHEMA, "mru": MRU_SCHEMA, "health": HEALTH_SCHEMA,
                                       "tracker": TRACKER_SCHEMA}
SCHEMA_NAMES: dict[str, str] = {k: v["title"] for k, v in SCHEMAS.items()}
CHANNEL_KINDS: tuple[str, ...] = ("state", "mru", "health", "tracker")


def topic(prefix: str, kind: str) -> str:
    """The channel's topic: the Zenoh key, e.g. ``topic("hil/rig1", "state") == "hil/rig1/state"``."""
    return f"{prefix}/{kind}"


def schema_for(kind: str) -> dict[str, Any]:
    """The JSON schema of channel ``kind`` (ValueError naming it if unknown)."""
    try:
        return SCHEMAS[kind]
    except KeyError:
        raise ValueError(f"channel {kind!r}: not one of {', '.join(CHANNEL_KINDS)}") from None
