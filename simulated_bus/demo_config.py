"""The simulated rig's files for ``hil demo``, its by-hand recipe, the test harness
(:mod:`simulated_bus.system`) and the benches: the shipped ``devices/data/rig.toml`` moved onto a
virtual bus's port (or another python-can interface), with the watchdogs of a shared machine, and
``hil/data/demo.toml``'s tolerant overrides as tables and as TOML text.
"""

from __future__ import annotations

import json
import re
import tomllib
from importlib import resources

__all__ = ["DEMO_DEVICE_HEARTBEAT", "DEMO_RIG_REPLACEMENTS", "demo_overrides", "demo_rig_file", "demo_rig_text",
           "to_toml"]


#: the valves' watchdogs raised to match demo.toml's tolerance of a shared machine's stalls, and
#: the SDO answer timeout of the start-up (a loaded machine can hold the simulated nodes up for
#: longer than the product's 0.5 s): rig.toml text replacements
DEMO_RIG_REPLACEMENTS = {"setpoint_timeout_ms = 100": "setpoint_timeout_ms = 400",
                         "consumer_heartbeat_ms = 200": "consumer_heartbeat_ms = 600",
                         "sdo_timeout_s = 0.5": "sdo_timeout_s = 2.0"}

#: ``hil demo`` and its by-hand recipe also slow the devices' heartbeats from 100 to 200 ms: the
#: gateway calls a device silent after 3 periods, and a loaded shared machine can stall a process
#: for longer than 3 x 100 ms
DEMO_DEVICE_HEARTBEAT = (r"(?m)^heartbeat_ms = 100\b", "heartbeat_ms = 200")


def demo_overrides() -> dict:
    """hil/data/demo.toml as override tables (the demo's tolerance of a shared machine's stalls)."""
    return tomllib.loads(resources.files("hil").joinpath("data", "demo.toml").read_text(encoding="utf-8"))


def demo_rig_text(bus_port: int, tolerant: bool = True, interface: str = "socketcand", channel: str = "vcan0",
                  rate_hz: float | None = None) -> str:
    """The shipped rig.toml on the virtual bus at ``bus_port``; with ``tolerant`` the valve
    watchdogs of :data:`DEMO_RIG_REPLACEMENTS`. Another python-can ``interface`` (e.g.
    ``socketcan`` on kernel ``vcan0``) replaces the bus section's interface and channel and
    drops its socketcand options (``bus_port`` is then unused); ``rate_hz`` replaces
    ``gateway.rate_hz`` (the SYNC rate, Hz)."""
    text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    text = text.replace("port = 29536", f"port = {bus_port}")
    if tolerant:
        for a, b in DEMO_RIG_REPLACEMENTS.items():
            text = text.replace(a, b)
    if interface != "socketcand" or channel != "vcan0":
        text = _replace_once(text, r'(?m)^interface = "socketcand"', f'interface = "{interface}"')
        text = _replace_once(text, r'(?m)^channel = "vcan0"', f'channel = "{channel}"')
    if interface != "socketcand":          # the [bus.options] table holds socketcand's host, port, tcp_tune
        text = _replace_once(text, r"(?ms)^\[bus\.options\][^\[]*", "")
    if rate_hz is not None:
        text = _replace_once(text, r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {float(rate_hz)!r}")
    return text


def demo_rig_file(bus_port: int, interface: str, channel: str, rate_hz: float | None) -> str:
    """The rig file of ``hil demo`` and of its by-hand recipe: tolerant, device heartbeats at 200 ms."""
    text = demo_rig_text(bus_port, True, interface, channel, rate_hz)
    return re.sub(*DEMO_DEVICE_HEARTBEAT, text)


def _replace_once(text: str, pattern: str, repl: str) -> str:
    out, n = re.subn(pattern, repl, text, count=1)
    if n != 1:      # the shipped rig.toml changed shape: say so rather than run another bus
        raise ValueError(f"devices/data/rig.toml: no line matches {pattern!r}")
    return out


def to_toml(d: dict, prefix: str = "") -> str:
    """Enough TOML for override tables of scalars and lists of numbers."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = ""
    if lines:
        out += (f"[{prefix}]\n" if prefix else "") + "\n".join(lines) + "\n"
    for k, v in tables:
        out += to_toml(v, f"{prefix}.{k}" if prefix else k)
    return out
