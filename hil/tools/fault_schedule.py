"""Fault schedules for the simulated system: a TOML file of ``[[event]]`` tables, validated.

    [[event]]
    t_s = 5.0                                          # simulated seconds from the start
    bus = { op = "drop", cob_id = 0x18C, share = 1.0 }

    [[event]]
    t_s = 8.0
    rig = { op = "silent", device = "encoder2" }

    [[event]]
    t_s = 9.0
    operator = { command = "reset" }

Each event has ``t_s`` and exactly one of:

- ``bus``: a command of the virtual bus's fault channel (simulated_bus.faults: ``drop``,
  ``delay``, ``dlc``, ``garbage``, ``flood``, ``clear``), or ``{ op = "down" }`` /
  ``{ op = "up" }``: the gateway's bus connection lost and back;
- ``rig``: a command of the simulated rig's fault channel (``silent``, ``resume``,
  ``reset``, ``emcy``);
- ``mru``: an MRU feed fault (simulated_bus.mru_faults: ``{ mode = "stop" }``, ...);
- ``operator``: an operator command, ``{ command = "reset" }``, ``{ command = "stop" }`` or
  ``{ command = "mode", mode = "compensate" }``.

Everything is checked before anything runs, with the fault channels' own validators: a bad
entry raises :class:`hil.core.errors.ConfigError` naming it (``event[2].bus: cob_id: ...``),
which a command turns into one line and exit 2.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from devices.config import RigConfig
from hil.core.errors import ConfigError
from hil.core.values import is_number
from hil.gateway.loop import MODES
from simulated_bus.faults import BusFaults
from simulated_bus.mru_faults import parse_fault

__all__ = ["KINDS", "Event", "check_event", "load_schedule", "parse_schedule"]

KINDS = ("bus", "rig", "mru", "operator")
_RIG_OPS = {"silent": {"device", "what"}, "resume": {"device"}, "reset": {"device"},
            "emcy": {"device", "code", "fault", "register"}}
_OPERATOR = {"reset": set(), "stop": set(), "mode": {"mode"}}
MAX_T_S = 7 * 24 * 3600.0


@dataclass(frozen=True)
class Event:
    """One scheduled event: at ``t_s`` (simulated s from the start), ``kind`` with ``body``."""

    t_s: float
    kind: str
    body: dict[str, Any] = field(default_factory=dict)

    def as_toml(self) -> str:
        """The event as a TOML ``[[event]]`` table (what ``hil explore`` prints for a replay)."""
        def val(v: Any) -> str:
            if isinstance(v, bool):
                return "true" if v else "false"
            if isinstance(v, str):
                return '"' + v.replace('"', '\\"') + '"'
            return repr(v)
        inner = ", ".join(f"{k} = {val(v)}" for k, v in self.body.items())
        return f"[[event]]\nt_s = {self.t_s!r}\n{self.kind} = {{ {inner} }}\n"


def check_event(where: str, ev: Event, rig: RigConfig) -> None:
    """Raise ConfigError naming ``where`` and the field if ``ev`` would be refused."""
    body = ev.body
    if ev.kind == "bus":
        if body.get("op") in ("down", "up"):
            extra = sorted(set(body) - {"op"})
            if extra:
                raise ConfigError(f"{where}.bus: {extra[0]}: unknown field for op {body['op']!r}")
            return
        ans = BusFaults().command(dict(body), (rig.bus.channel,), 0.0, {}, rig.bus.bitrate)
        if not ans["ok"]:
            raise ConfigError(f"{where}.bus: {ans['error']}")
    elif ev.kind == "rig":
        op = body.get("op")
        if op not in _RIG_OPS:
            raise ConfigError(f"{where}.rig: op: {op!r} is not one of {', '.join(_RIG_OPS)}")
        extra = sorted(set(body) - _RIG_OPS[op] - {"op"})
        if extra:
            raise ConfigError(f"{where}.rig: {extra[0]}: unknown field for op {op!r}")
        names = [d.name for d in rig.devices]
        if body.get("device") not in names:
            raise ConfigError(f"{where}.rig: device: {body.get('device')!r} is not one of {', '.join(names)}")
        if op == "silent" and body.get("what", "all") not in ("all", "pdo"):
            raise ConfigError(f"{where}.rig: what: {body.get('what')!r} is not 'all' or 'pdo'")
    elif ev.kind == "mru":
        try:
            parse_fault(dict(body))
        except ValueError as exc:
            raise ConfigError(f"{where}.mru: {exc}") from None
    else:
        cmd = body.get("command")
        if cmd not in _OPERATOR:
            raise ConfigError(f"{where}.operator: command: {cmd!r} is not one of {', '.join(_OPERATOR)}")
        extra = sorted(set(body) - _OPERATOR[cmd] - {"command"})
        if extra:
            raise ConfigError(f"{where}.operator: {extra[0]}: unknown field for command {cmd!r}")
        if cmd == "mode" and body.get("mode") not in MODES:
            raise ConfigError(f"{where}.operator: mode: {body.get('mode')!r} is not one of {', '.join(MODES)}")


def parse_schedule(doc: dict[str, Any], rig: RigConfig, source: str = "schedule") -> list[Event]:
    """The events of a parsed TOML document, checked, in time order."""
    extra = sorted(set(doc) - {"event"})
    if extra:
        raise ConfigError(f"{source}: {extra[0]}: unknown table (only [[event]])")
    raw = doc.get("event", [])
    if not isinstance(raw, list):
        raise ConfigError(f"{source}: event: must be an array of tables ([[event]])")
    out = []
    for i, e in enumerate(raw):
        where = f"{source}: event[{i}]"
        if not isinstance(e, dict):
            raise ConfigError(f"{where}: must be a table")
        t = e.get("t_s")
        if not is_number(t) or not 0.0 <= t <= MAX_T_S:
            raise ConfigError(f"{where}.t_s: {t!r} must be a number of seconds in [0, {MAX_T_S:g}]")
        kinds = [k for k in KINDS if k in e]
        unknown = sorted(set(e) - set(KINDS) - {"t_s"})
        if unknown:
            raise ConfigError(f"{where}: {unknown[0]}: unknown key (t_s and one of {', '.join(KINDS)})")
        if len(kinds) != 1:
            raise ConfigError(f"{where}: needs exactly one of {', '.join(KINDS)} (has {len(kinds)})")
        body = e[kinds[0]]
        if not isinstance(body, dict):
            raise ConfigError(f"{where}.{kinds[0]}: must be an inline table")
        ev = Event(float(t), kinds[0], dict(body))
        check_event(where, ev, rig)
        out.append(ev)
    return sorted(out, key=lambda ev: ev.t_s)


def load_schedule(path: str | Path, rig: RigConfig) -> list[Event]:
    """Read and check a schedule file (ConfigError, one line, for any problem)."""
    p = Path(path)
    try:
        doc = tomllib.loads(p.read_text())
    except OSError as exc:
        raise ConfigError(f"--faults {p}: cannot read ({exc.strerror or exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"--faults {p}: not valid TOML ({exc})") from None
    return parse_schedule(doc, rig, str(p))
