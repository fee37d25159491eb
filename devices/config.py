"""Rig configuration: the CAN bus, the CANopen devices and their PDO layouts.

TOML in (``devices/data/rig.toml`` is the shipped default for the simulated rig),
validated frozen dataclasses out. Errors name the field, e.g.
``devices.valve2.node_id: 130 is outside 1..127``; the CLI exits 2 on them.
Node ids, COB-ids, scalings and PDO mappings live here, never in code.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from devices.cia301 import service_cob_ids
from hil.core.errors import ConfigError, short_repr, unknown_key_message
from hil.core.signals import REQUIRED_INPUTS, SPOOL_COMMANDS
from hil.core.values import is_int, is_number

__all__ = [
    "PROFILES",
    "REQUIRED_INPUTS",
    "REQUIRED_OUTPUTS",
    "TYPES",
    "VALVE_CONTROL_WORD",
    "VALVE_SETPOINT",
    "VALVE_SPOOL_ACTUAL",
    "VALVE_STATUS_WORD",
    "BusConfig",
    "ConfigError",
    "Device",
    "GatewayConfig",
    "Identity",
    "Pdo",
    "RigConfig",
    "Signal",
    "default_rig_config",
    "load_rig_config",
]

PROFILES = ("cia406", "cia404", "cia408")

TYPES: dict[str, tuple[str, int, int]] = {
    # name: (struct code, bits, CANopen data type index)
    "u8": ("B", 8, 0x0005), "i8": ("b", 8, 0x0002),
    "u16": ("H", 16, 0x0006), "i16": ("h", 16, 0x0003),
    "u32": ("I", 32, 0x0007), "i32": ("i", 32, 0x0004),
}

# signals the control loop reads (TPDOs) and writes (RPDOs): hil.core.signals
REQUIRED_OUTPUTS = SPOOL_COMMANDS

# a CiA 408 valve's objects, (index, subindex): its TPDO maps the status word then the actual
# spool, its RPDO the control word then the spool setpoint (checked below); code finds the
# valve's signals by these (Device.signal_at), never by their place in the PDO
VALVE_STATUS_WORD = (0x6041, 0)
VALVE_SPOOL_ACTUAL = (0x6301, 1)
VALVE_CONTROL_WORD = (0x6040, 0)
VALVE_SETPOINT = (0x6300, 1)


@dataclass(frozen=True, slots=True)
class Signal:
    """One mapped object: SI = offset + scale * raw. A received value outside
    [min, max] (SI; optional, default unbounded) is implausible: its frame is dropped
    and counted, as if it had not come."""

    index: int
    subindex: int
    type: str
    name: str
    scale: float
    offset: float
    min: float = -math.inf
    max: float = math.inf

    @property
    def bits(self) -> int:
        return TYPES[self.type][1]

    @property
    def code(self) -> str:
        return TYPES[self.type][0]

    @property
    def raw_range(self) -> tuple[int, int]:
        bits = self.bits
        if self.type.startswith("u"):
            return 0, (1 << bits) - 1
        return -(1 << (bits - 1)), (1 << (bits - 1)) - 1

    @property
    def mapping_entry(self) -> int:
        """The 32-bit PDO mapping entry (index << 16 | subindex << 8 | bits), CiA 301."""
        return (self.index << 16) | (self.subindex << 8) | self.bits


@dataclass(frozen=True, slots=True)
class Pdo:
    """A TPDO or RPDO: its number (1..4), COB-id and mapped signals."""

    number: int
    cob_id: int
    signals: tuple[Signal, ...]

    @property
    def dlc(self) -> int:
        return sum(s.bits for s in self.signals) // 8

    @property
    def struct_format(self) -> str:
        return "<" + "".join(s.code for s in self.signals)


@dataclass(frozen=True, slots=True)
class Identity:
    """Object 0x1018: vendor-ID, product code, revision; serial checked only if given."""

    vendor_id: int
    product_code: int
    revision: int
    serial: int | None = None


@dataclass(frozen=True, slots=True)
class Device:
    name: str
    profile: str
    node_id: int
    heartbeat_ms: int
    identity: Identity
    tpdos: tuple[Pdo, ...]
    rpdos: tuple[Pdo, ...]
    consumer_heartbeat_ms: int = 0
    setpoint_timeout_ms: int = 0

    def signal_at(self, obj: tuple[int, int]) -> Signal:
        """The signal mapping object ``(index, subindex)`` in one of the device's PDOs
        (KeyError naming the device if none does)."""
        for p in (*self.tpdos, *self.rpdos):
            for s in p.signals:
                if (s.index, s.subindex) == obj:
                    return s
        raise KeyError(f"devices.{self.name}: no PDO maps 0x{obj[0]:04X}:{obj[1]}")


@dataclass(frozen=True, slots=True)
class BusConfig:
    interface: str
    channel: str
    bitrate: int
    max_load_frac: float
    options: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, slots=True)
class GatewayConfig:
    node_id: int
    heartbeat_ms: int
    rate_hz: float
    sync_cob_id: int
    sdo_timeout_s: float
    listen_before_start_s: float = 0.3   # s the bus is listened to before the first frame (another master?)


@dataclass(frozen=True, slots=True)
class RigConfig:
    bus: BusConfig
    gateway: GatewayConfig
    devices: tuple[Device, ...]

    def device(self, name: str) -> Device:
        for d in self.devices:
            if d.name == name:
                return d
        raise KeyError(name)


# --------------------------------------------------------------------------- parsing

def _req(t: dict, key: str, where: str) -> Any:
    if key not in t:
        raise ConfigError(f"{where}.{key}: missing")
    return t[key]


def _int(t: dict, key: str, where: str, lo: int, hi: int, default: int | None = None) -> int:
    v = t.get(key, default) if default is not None else _req(t, key, where)
    if not is_int(v):
        raise ConfigError(f"{where}.{key}: {short_repr(v)} must be an integer")
    if not lo <= v <= hi:
        raise ConfigError(f"{where}.{key}: {v} is outside {lo}..{hi}")
    return v


def _num(t: dict, key: str, where: str, positive: bool = False, default: float | None = None) -> float:
    v = t.get(key, default) if default is not None else _req(t, key, where)
    if not is_number(v, finite=True):
        raise ConfigError(f"{where}.{key}: {short_repr(v)} must be a finite number")
    if positive and not v > 0:
        raise ConfigError(f"{where}.{key}: {v!r} must be > 0")
    return float(v)


def _check_keys(t: dict, allowed: set[str], where: str) -> None:
    for k in t:
        if k not in allowed:
            raise ConfigError(unknown_key_message(f"{where}.{k}", k, allowed))


def _table(v: Any, where: str) -> dict:
    if not isinstance(v, dict):
        raise ConfigError(f"{where}: must be a table (got {short_repr(v)})")
    return v



def _str(t: dict, key: str, where: str) -> str:
    v = _req(t, key, where)
    if not isinstance(v, str) or not v:
        raise ConfigError(f"{where}.{key}: {short_repr(v)} must be a non-empty string")
    return v


def _array(t: dict, key: str, where: str, required: bool = False) -> list:
    v = _req(t, key, where) if required else t.get(key, [])
    if not isinstance(v, list):
        hint = f" ([[{where}.{key}]] sections)" if isinstance(v, dict) else ""
        raise ConfigError(f"{where}.{key}: {short_repr(v)} must be an array of tables{hint}")
    return v


def _options(options: Any) -> dict[str, Any]:
    """bus.options go to can.Bus(...) as they are; the ones this project's interfaces know are checked."""
    options = _table(options, "bus.options")
    if "host" in options and (not isinstance(options["host"], str) or not options["host"]):
        raise ConfigError(f"bus.options.host: {short_repr(options['host'])} must be a non-empty string")
    if "port" in options:
        _int(options, "port", "bus.options", 1, 65535)
    if "tcp_tune" in options and not isinstance(options["tcp_tune"], bool):
        raise ConfigError(f"bus.options.tcp_tune: {short_repr(options['tcp_tune'])} must be true or false")
    return dict(options)


def _signal(s: Any, where: str) -> Signal:
    if not isinstance(s, dict):
        raise ConfigError(f"{where}: must be a table")
    _check_keys(s, {"object", "type", "name", "scale", "offset", "min", "max"}, where)
    obj = _req(s, "object", where)
    if not isinstance(obj, str):
        raise ConfigError(f"{where}.object: {short_repr(obj)} must be 'INDEX:SUBINDEX' (a string), e.g. '0x6004:0'")
    try:
        idx_s, sub_s = str(obj).split(":")
        index, sub = int(idx_s, 0), int(sub_s, 0)
    except ValueError:
        raise ConfigError(f"{where}.object: {obj!r} must be 'INDEX:SUBINDEX', e.g. '0x6004:0'") from None
    if not 0x1000 <= index <= 0xFFFF or not 0 <= sub <= 0xFF:
        raise ConfigError(f"{where}.object: {obj!r} is outside 0x1000..0xFFFF:0..255")
    typ = _req(s, "type", where)
    if not isinstance(typ, str) or typ not in TYPES:
        raise ConfigError(f"{where}.type: {typ!r} must be one of {', '.join(TYPES)}")
    name = _req(s, "name", where)
    if not isinstance(name, str) or not name.isidentifier():
        raise ConfigError(f"{where}.name: {name!r} must be an identifier")
    scale = _num(s, "scale", where)
    if scale == 0.0:
        raise ConfigError(f"{where}.scale: must not be 0")
    lo = _num(s, "min", where) if "min" in s else -math.inf
    hi = _num(s, "max", where) if "max" in s else math.inf
    if not lo < hi:
        raise ConfigError(f"{where}.min: {lo:g} must be below {where}.max = {hi:g}")
    return Signal(index, sub, typ, name, scale, _num(s, "offset", where, default=0.0), lo, hi)


def _pdos(d: dict, key: str, where: str) -> tuple[Pdo, ...]:
    out = []
    for i, p in enumerate(_array(d, key, where)):
        w = f"{where}.{key}[{i}]"
        if not isinstance(p, dict):
            raise ConfigError(f"{w}: must be a table")
        _check_keys(p, {"number", "cob_id", "signals"}, w)
        sigs = tuple(_signal(s, f"{w}.signals[{j}]") for j, s in enumerate(_array(p, "signals", w, required=True)))
        if not sigs:
            raise ConfigError(f"{w}.signals: must map at least one object")
        cob = _int(p, "cob_id", w, 0, 0x7FF)
        if cob <= 0x080:
            raise ConfigError(f"{w}.cob_id: 0x{cob:03X} is NMT/SYNC space (PDOs use 0x081..0x7FF)")
        pdo = Pdo(_int(p, "number", w, 1, 4), cob, sigs)
        if sum(s.bits for s in sigs) > 64:
            raise ConfigError(f"{w}.signals: {sum(s.bits for s in sigs)} bits exceed the 64 of one CAN frame")
        out.append(pdo)
    nums = [p.number for p in out]
    if len(set(nums)) != len(nums):
        raise ConfigError(f"{where}.{key}: PDO numbers repeat ({nums})")
    return tuple(out)


def _device(name: str, d: Any) -> Device:
    where = f"devices.{name}"
    if not isinstance(d, dict):
        raise ConfigError(f"{where}: must be a table")
    _check_keys(d, {"profile", "node_id", "heartbeat_ms", "identity", "tpdo", "rpdo",
                    "consumer_heartbeat_ms", "setpoint_timeout_ms"}, where)
    profile = _req(d, "profile", where)
    if not isinstance(profile, str) or profile not in PROFILES:
        raise ConfigError(f"{where}.profile: {profile!r} must be one of {', '.join(PROFILES)}")
    ident = _req(d, "identity", where)
    if not isinstance(ident, dict):
        raise ConfigError(f"{where}.identity: must be a table")
    _check_keys(ident, {"vendor_id", "product_code", "revision", "serial"}, f"{where}.identity")
    iw = f"{where}.identity"
    identity = Identity(_int(ident, "vendor_id", iw, 0, 0xFFFFFFFF), _int(ident, "product_code", iw, 0, 0xFFFFFFFF),
                        _int(ident, "revision", iw, 0, 0xFFFFFFFF),
                        _int(ident, "serial", iw, 0, 0xFFFFFFFF) if "serial" in ident else None)
    dev = Device(
        name=name, profile=profile, node_id=_int(d, "node_id", where, 1, 127),
        heartbeat_ms=_int(d, "heartbeat_ms", where, 0, 65535), identity=identity,
        tpdos=_pdos(d, "tpdo", where), rpdos=_pdos(d, "rpdo", where),
        consumer_heartbeat_ms=_int(d, "consumer_heartbeat_ms", where, 0, 65535, default=0),
        setpoint_timeout_ms=_int(d, "setpoint_timeout_ms", where, 0, 65535, default=0),
    )
    if profile == "cia408":
        if len(dev.rpdos) != 1 or len(dev.tpdos) != 1:
            raise ConfigError(f"{where}: a cia408 valve needs exactly one tpdo and one rpdo")
        objs = [(s.index, s.subindex) for s in dev.rpdos[0].signals]
        if objs != [VALVE_CONTROL_WORD, VALVE_SETPOINT]:
            raise ConfigError(f"{where}.rpdo[0].signals: must map 0x6040:0 (control word) then 0x6300:1 (setpoint)")
        objs = [(s.index, s.subindex) for s in dev.tpdos[0].signals]
        if objs != [VALVE_STATUS_WORD, VALVE_SPOOL_ACTUAL]:
            raise ConfigError(f"{where}.tpdo[0].signals: must map 0x6041:0 (status word) then 0x6301:1 (actual)")
        if dev.consumer_heartbeat_ms == 0:
            raise ConfigError(f"{where}.consumer_heartbeat_ms: a valve must watch the master's heartbeat (> 0)")
    elif dev.rpdos:
        raise ConfigError(f"{where}.rpdo: a {profile} sensor takes no RPDO")
    if profile == "cia406":
        if [(s.index, s.subindex) for p in dev.tpdos for s in p.signals][:1] != [(0x6004, 0)]:
            raise ConfigError(f"{where}.tpdo[0].signals[0]: an encoder maps 0x6004:0 (position value) first")
    if profile == "cia404":
        for p in dev.tpdos:
            for s in p.signals:
                if s.index not in (0x7130, 0x9130):
                    raise ConfigError(f"{where}.tpdo: {s.name} maps 0x{s.index:04X}; a cia404 input maps "
                                      "0x7130 (INT16) or 0x9130 (INT32)")
    return dev


def parse_rig_config(raw: dict[str, Any]) -> RigConfig:
    """Validate a parsed TOML document into a :class:`RigConfig`."""
    _check_keys(raw, {"bus", "gateway", "devices"}, "rig")
    b = _table(_req(raw, "bus", "rig"), "bus")
    _check_keys(b, {"interface", "channel", "bitrate", "max_load_frac", "options"}, "bus")
    interface = _req(b, "interface", "bus")
    if not isinstance(interface, str) or not interface:
        raise ConfigError(f"bus.interface: {interface!r} must be a python-can interface name")
    load = _num(b, "max_load_frac", "bus", positive=True, default=0.8)
    if load > 1.0:
        raise ConfigError(f"bus.max_load_frac: {load} must be <= 1")
    options = _options(b.get("options", {}))
    bus = BusConfig(interface, _str(b, "channel", "bus"), _int(b, "bitrate", "bus", 10_000, 8_000_000),
                    load, options)
    g = _table(_req(raw, "gateway", "rig"), "gateway")
    _check_keys(g, {"node_id", "heartbeat_ms", "rate_hz", "sync_cob_id", "sdo_timeout_s", "listen_before_start_s"},
                "gateway")
    hb_ms, rate = _int(g, "heartbeat_ms", "gateway", 1, 65535), _num(g, "rate_hz", "gateway", positive=True)
    # default: 0.3 s, and never under 3 master heartbeat periods (another gateway like this one beats as often)
    listen = _num(g, "listen_before_start_s", "gateway", positive=True, default=max(0.3, 3e-3 * hb_ms))
    gw = GatewayConfig(_int(g, "node_id", "gateway", 1, 127), hb_ms, rate,
                       _int(g, "sync_cob_id", "gateway", 1, 0x7FF, 0x80),
                       _num(g, "sdo_timeout_s", "gateway", positive=True, default=0.5), listen)
    if gw.sdo_timeout_s > 60.0:
        raise ConfigError(f"gateway.sdo_timeout_s: {gw.sdo_timeout_s:g} must be <= 60 s")
    if listen > 10.0:
        raise ConfigError(f"gateway.listen_before_start_s: {listen:g} must be <= 10 s")
    if listen < 2e-3 * hb_ms or listen < 3.0 / rate:
        raise ConfigError(f"gateway.listen_before_start_s: {listen:g} s is shorter than two heartbeat periods "
                          f"(gateway.heartbeat_ms = {hb_ms}) or three SYNC periods (gateway.rate_hz = {rate:g}): "
                          "another master could go unheard")
    devs_raw = _req(raw, "devices", "rig")
    if not isinstance(devs_raw, dict) or not devs_raw:
        raise ConfigError("devices: must name at least one device")
    devices = tuple(_device(n, d) for n, d in devs_raw.items())
    # cross-checks
    ids: dict[int, str] = {gw.node_id: "gateway"}
    for d in devices:
        if d.node_id in ids:
            raise ConfigError(f"devices.{d.name}.node_id: {d.node_id} is already used by {ids[d.node_id]}")
        ids[d.node_id] = f"devices.{d.name}"
    for other in ids:
        if gw.sync_cob_id in service_cob_ids(other):
            raise ConfigError(f"gateway.sync_cob_id: 0x{gw.sync_cob_id:03X} collides with the EMCY/SDO/heartbeat "
                              f"COB-ids of node {other}")
    cobs: dict[int, str] = {gw.sync_cob_id: "gateway.sync_cob_id"}
    names: dict[str, str] = {}
    for d in devices:
        for kind, pdos in (("tpdo", d.tpdos), ("rpdo", d.rpdos)):
            for i, p in enumerate(pdos):
                w = f"devices.{d.name}.{kind}[{i}].cob_id"
                if p.cob_id in cobs:
                    raise ConfigError(f"{w}: 0x{p.cob_id:03X} is already used by {cobs[p.cob_id]}")
                for other in ids:
                    if p.cob_id in service_cob_ids(other):
                        raise ConfigError(f"{w}: 0x{p.cob_id:03X} collides with the EMCY/SDO/heartbeat "
                                          f"COB-ids of node {other}")
                cobs[p.cob_id] = w
                for s in p.signals:
                    if s.name in names:
                        raise ConfigError(f"devices.{d.name}.{kind}[{i}]: signal {s.name!r} is also mapped by "
                                          f"{names[s.name]}")
                    names[s.name] = f"devices.{d.name}"
    for d in devices:
        if d.profile == "cia408" and d.consumer_heartbeat_ms < 2 * gw.heartbeat_ms:
            raise ConfigError(f"devices.{d.name}.consumer_heartbeat_ms: {d.consumer_heartbeat_ms} must be at least "
                              f"twice gateway.heartbeat_ms = {gw.heartbeat_ms}, or the valve faults on one late beat")
        if d.profile == "cia408" and d.setpoint_timeout_ms and d.setpoint_timeout_ms < 2000.0 / gw.rate_hz:
            raise ConfigError(f"devices.{d.name}.setpoint_timeout_ms: {d.setpoint_timeout_ms} is shorter than two "
                              f"control periods at gateway.rate_hz = {gw.rate_hz:g}")
    tpdo_names = {s.name for d in devices for p in d.tpdos for s in p.signals}
    rpdo_names = {s.name for d in devices for p in d.rpdos for s in p.signals}
    for n in REQUIRED_INPUTS:
        if n not in tpdo_names:
            raise ConfigError(f"devices: no TPDO maps the signal {n!r} the control loop reads")
    for n in REQUIRED_OUTPUTS:
        if n not in rpdo_names:
            raise ConfigError(f"devices: no RPDO maps the signal {n!r} the control loop writes")
    return RigConfig(bus, gw, devices)


def load_rig_config(path: str | Path | None = None) -> RigConfig:
    """The rig configuration from ``path``, or the shipped default (simulated rig)."""
    if path is None:
        text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
        where = "devices/data/rig.toml"
    else:
        where = str(path)
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise ConfigError(f"{where}: cannot read ({exc.strerror})") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"{where}: not valid TOML (not UTF-8 text: byte {exc.start})") from None
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    return parse_rig_config(raw)


def default_rig_config() -> RigConfig:
    return load_rig_config(None)

