"""Rig configuration (devices/config.py) and the CAN bus budget (devices/busload.py).

The default file must load into the layout of the design (7 devices, CiA 301
pre-defined COB-ids); every rejected variant must name its field with the dotted
path. Variants are built from the shipped devices/data/rig.toml parsed with tomllib,
one field changed, then validated with devices.config.parse_rig_config. The
expected values below are written out by hand, not computed by the code under test.
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from importlib import resources

import pytest

from devices.busload import cycle_budget, frame_bits
from devices.config import (
    ConfigError,
    default_rig_config,
    load_rig_config,
    parse_rig_config,
)

RIG_TOML = resources.files("devices").joinpath("data", "rig.toml")


def _raw() -> dict:
    return tomllib.loads(RIG_TOML.read_text(encoding="utf-8"))


@pytest.fixture
def raw() -> dict:
    return _raw()


_TOKEN = re.compile(r"([^.\[\]]+)|\[(\d+)\]")


def _keys(path: str) -> list:
    """'devices.pressure.tpdo[0].signals[1].name' -> ['devices', 'pressure', 'tpdo', 0, 'signals', 1, 'name']."""
    return [int(i) if i else k for k, i in _TOKEN.findall(path)]


def _parent(raw: dict, path: str):
    keys = _keys(path)
    node = raw
    for k in keys[:-1]:
        node = node[k]
    return node, keys[-1]


def _set(raw: dict, path: str, value) -> dict:
    node, last = _parent(raw, path)
    node[last] = value
    return raw


def _del(raw: dict, path: str) -> dict:
    node, last = _parent(raw, path)
    del node[last]
    return raw


def _error(raw: dict) -> str:
    with pytest.raises(ConfigError) as exc:
        parse_rig_config(raw)
    return str(exc.value)


# =========================================================================== the default file

DEFAULT_LAYOUT = [
    # name, profile, node id, product code, [(tpdo number, cob-id, dlc, signal names)], [(rpdo ...)]
    ("encoder1", "cia406", 11, 0x406, [(1, 0x18B, 4, ("q1_rad",))], []),
    ("encoder2", "cia406", 12, 0x406, [(1, 0x18C, 4, ("q2_rad",))], []),
    ("pot3", "cia404", 13, 0x404, [(1, 0x18D, 2, ("q3_m",))], []),
    ("pressure", "cia404", 14, 0x1404, [(1, 0x18E, 8, ("pa1_pa", "pb1_pa", "pa2_pa", "pb2_pa")),
                                         (2, 0x28E, 6, ("pa3_pa", "pb3_pa", "ps_pa"))], []),
    ("valve1", "cia408", 21, 0x408, [(1, 0x195, 4, ("status1", "spool1"))], [(1, 0x215, 4, ("control1", "u1"))]),
    ("valve2", "cia408", 22, 0x408, [(1, 0x196, 4, ("status2", "spool2"))], [(1, 0x216, 4, ("control2", "u2"))]),
    ("valve3", "cia408", 23, 0x408, [(1, 0x197, 4, ("status3", "spool3"))], [(1, 0x217, 4, ("control3", "u3"))]),
]


def test_default_loads_seven_devices_with_their_node_ids_and_cob_ids():
    rig = default_rig_config()
    assert len(rig.devices) == 7
    got = [(d.name, d.profile, d.node_id, d.identity.product_code,
            [(p.number, p.cob_id, p.dlc, tuple(s.name for s in p.signals)) for p in d.tpdos],
            [(p.number, p.cob_id, p.dlc, tuple(s.name for s in p.signals)) for p in d.rpdos]) for d in rig.devices]
    assert got == DEFAULT_LAYOUT
    for d in rig.devices:
        assert d.identity.vendor_id == 0x4D2
        assert d.identity.serial is None
        # CiA 301 pre-defined connection set: TPDO1 0x180 + id, TPDO2 0x280 + id, RPDO1 0x200 + id
        for p in d.tpdos:
            assert p.cob_id == {1: 0x180, 2: 0x280}[p.number] + d.node_id
        for p in d.rpdos:
            assert p.cob_id == 0x200 + d.node_id
        if d.profile == "cia408":
            assert d.consumer_heartbeat_ms > 0
        else:
            assert d.consumer_heartbeat_ms == 0 and d.setpoint_timeout_ms == 0
    assert rig.device("pressure").node_id == 14
    with pytest.raises(KeyError):
        rig.device("valve4")


def test_default_gateway_and_bus():
    rig = default_rig_config()
    assert rig.gateway.node_id == 1
    assert rig.gateway.sync_cob_id == 0x080
    assert rig.gateway.rate_hz == 500.0
    assert rig.bus.bitrate == 1_000_000
    assert rig.bus.max_load_frac == 0.8
    assert rig.bus.interface == "socketcand" and rig.bus.channel == "vcan0"
    assert rig.bus.options == {"host": "127.0.0.1", "port": 29536, "tcp_tune": True}


def test_default_signals_mapping_entries_and_formats():
    rig = default_rig_config()
    q1 = rig.device("encoder1").tpdos[0].signals[0]
    assert (q1.index, q1.subindex, q1.type, q1.bits) == (0x6004, 0, "u32", 32)
    assert q1.mapping_entry == 0x60040020
    assert q1.scale == pytest.approx(2 * math.pi / 65536, rel=1e-15) and q1.offset == 0.0
    p = rig.device("pressure").tpdos[0]
    assert [s.mapping_entry for s in p.signals] == [0x71300110, 0x71300210, 0x71300310, 0x71300410]
    assert p.struct_format == "<hhhh"
    assert p.signals[0].scale == pytest.approx(25e6 / 32767, rel=1e-9)   # 250 bar over 32767 counts
    assert [s.mapping_entry for s in rig.device("pressure").tpdos[1].signals] == [0x71300510, 0x71300610, 0x71300710]
    v = rig.device("valve2")
    assert [s.mapping_entry for s in v.tpdos[0].signals] == [0x60410010, 0x63010110]
    assert [s.mapping_entry for s in v.rpdos[0].signals] == [0x60400010, 0x63000110]
    assert v.rpdos[0].struct_format == "<Hh"
    assert v.rpdos[0].signals[1].scale == 1 / 16384
    assert rig.device("pot3").tpdos[0].signals[0].raw_range == (-32768, 32767)
    assert q1.raw_range == (0, 4294967295)


def test_default_file_parse_and_load_agree(raw, tmp_path):
    path = tmp_path / "rig.toml"
    path.write_text(RIG_TOML.read_text(encoding="utf-8"), encoding="utf-8")
    assert load_rig_config(path) == load_rig_config() == default_rig_config() == parse_rig_config(raw)


def test_load_missing_file_and_bad_toml_name_the_file(tmp_path):
    missing = tmp_path / "nope.toml"
    with pytest.raises(ConfigError) as exc:
        load_rig_config(missing)
    assert str(exc.value).startswith(f"{missing}: cannot read")
    bad = tmp_path / "bad.toml"
    bad.write_text("[bus\ninterface = 'virtual'\n", encoding="utf-8")
    with pytest.raises(ConfigError) as exc:
        load_rig_config(bad)
    assert str(exc.value).startswith(f"{bad}: not valid TOML")


def test_optional_fields_default(raw):
    for path in ("devices.pot3.tpdo[0].signals[0].offset", "gateway.sdo_timeout_s", "gateway.sync_cob_id",
                 "bus.max_load_frac", "bus.options"):
        _del(raw, path)
    rig = parse_rig_config(raw)
    assert rig.device("pot3").tpdos[0].signals[0].offset == 0.0
    assert rig.gateway.sdo_timeout_s == 0.5
    assert rig.gateway.sync_cob_id == 0x080
    assert rig.bus.max_load_frac == 0.8
    assert rig.bus.options == {}


def test_serial_is_checked_only_when_given(raw):
    _set(raw, "devices.encoder1.identity.serial", 0x12345678)
    rig = parse_rig_config(raw)
    assert rig.device("encoder1").identity.serial == 0x12345678
    assert rig.device("encoder2").identity.serial is None


def test_a_pdo_of_exactly_64_bits_is_accepted(raw):
    sigs = raw["devices"]["encoder1"]["tpdo"][0]["signals"]
    sigs.append({"object": "0x6030:1", "type": "i32", "name": "w1_raw", "scale": 1.0})
    rig = parse_rig_config(raw)
    assert rig.device("encoder1").tpdos[0].dlc == 8


def test_cia404_may_map_int32_inputs(raw):
    _set(raw, "devices.pot3.tpdo[0].signals[0].object", "0x9130:1")
    _set(raw, "devices.pot3.tpdo[0].signals[0].type", "i32")
    assert parse_rig_config(raw).device("pot3").tpdos[0].signals[0].mapping_entry == 0x91300120


# =========================================================================== field errors

FIELD_ERRORS = [
    # (path, value, message start)
    ("devices.valve2.node_id", 130, "devices.valve2.node_id: 130 is outside 1..127"),
    ("devices.encoder1.node_id", 0, "devices.encoder1.node_id: 0 is outside 1..127"),
    ("devices.encoder1.node_id", "11", "devices.encoder1.node_id: '11' must be an integer"),
    ("devices.encoder1.node_id", 11.0, "devices.encoder1.node_id: 11.0 must be an integer"),
    ("devices.encoder1.node_id", True, "devices.encoder1.node_id: True must be an integer"),
    ("devices.encoder1.heartbeat_ms", 70000, "devices.encoder1.heartbeat_ms: 70000 is outside 0..65535"),
    ("devices.valve1.setpoint_timeout_ms", -1, "devices.valve1.setpoint_timeout_ms: -1 is outside 0..65535"),
    ("devices.encoder1.identity.vendor_id", -1, "devices.encoder1.identity.vendor_id: -1 is outside 0..4294967295"),
    ("devices.encoder1.identity.serial", 2**32, "devices.encoder1.identity.serial: 4294967296 is outside 0..4294967295"),
    ("devices.encoder1.identity", 5, "devices.encoder1.identity: must be a table"),
    ("devices.encoder1", 5, "devices.encoder1: must be a table"),
    ("devices.encoder1.tpdo[0]", 5, "devices.encoder1.tpdo[0]: must be a table"),
    ("devices.encoder1.tpdo[0].signals[0]", "q1", "devices.encoder1.tpdo[0].signals[0]: must be a table"),
    ("devices.pressure.tpdo[1].number", 5, "devices.pressure.tpdo[1].number: 5 is outside 1..4"),
    ("devices.pressure.tpdo[1].number", 1, "devices.pressure.tpdo: PDO numbers repeat ([1, 1])"),
    ("devices.encoder1.tpdo[0].signals", [], "devices.encoder1.tpdo[0].signals: must map at least one object"),
    ("gateway.node_id", 128, "gateway.node_id: 128 is outside 1..127"),
    ("gateway.heartbeat_ms", 0, "gateway.heartbeat_ms: 0 is outside 1..65535"),
    ("gateway.rate_hz", -5.0, "gateway.rate_hz: -5.0 must be > 0"),
    ("gateway.rate_hz", float("inf"), "gateway.rate_hz: inf must be a finite number"),
    ("gateway.rate_hz", "500", "gateway.rate_hz: '500' must be a finite number"),
    ("gateway.sdo_timeout_s", 0, "gateway.sdo_timeout_s: 0 must be > 0"),
    ("gateway.sync_cob_id", 0, "gateway.sync_cob_id: 0 is outside 1..2047"),
    ("bus.bitrate", 0, "bus.bitrate: 0 is outside 10000..8000000"),
    ("bus.max_load_frac", 1.5, "bus.max_load_frac: 1.5 must be <= 1"),
    ("bus.max_load_frac", 0.0, "bus.max_load_frac: 0.0 must be > 0"),
    ("bus.interface", "", "bus.interface: '' must be a python-can interface name"),
    ("bus.options", 5, "bus.options: must be a table"),
    # unknown profile / type, zero or non-finite scale, bad names
    ("devices.encoder1.profile", "cia999", "devices.encoder1.profile: 'cia999' must be one of cia406, cia404, cia408"),
    ("devices.pot3.tpdo[0].signals[0].type", "f32",
     "devices.pot3.tpdo[0].signals[0].type: 'f32' must be one of u8, i8, u16, i16, u32, i32"),
    ("devices.pot3.tpdo[0].signals[0].scale", 0.0, "devices.pot3.tpdo[0].signals[0].scale: must not be 0"),
    ("devices.pot3.tpdo[0].signals[0].scale", 0, "devices.pot3.tpdo[0].signals[0].scale: must not be 0"),
    ("devices.pot3.tpdo[0].signals[0].scale", float("nan"),
     "devices.pot3.tpdo[0].signals[0].scale: nan must be a finite number"),
    ("devices.pot3.tpdo[0].signals[0].scale", "1.0",
     "devices.pot3.tpdo[0].signals[0].scale: '1.0' must be a finite number"),
    ("devices.pot3.tpdo[0].signals[0].offset", float("-inf"),
     "devices.pot3.tpdo[0].signals[0].offset: -inf must be a finite number"),
    ("devices.pot3.tpdo[0].signals[0].name", "q 3", "devices.pot3.tpdo[0].signals[0].name: 'q 3' must be an identifier"),
    # bad object strings
    ("devices.encoder1.tpdo[0].signals[0].object", "0x6004",
     "devices.encoder1.tpdo[0].signals[0].object: '0x6004' must be 'INDEX:SUBINDEX', e.g. '0x6004:0'"),
    ("devices.encoder1.tpdo[0].signals[0].object", "0x6004:0:0",
     "devices.encoder1.tpdo[0].signals[0].object: '0x6004:0:0' must be 'INDEX:SUBINDEX'"),
    ("devices.encoder1.tpdo[0].signals[0].object", "six:0",
     "devices.encoder1.tpdo[0].signals[0].object: 'six:0' must be 'INDEX:SUBINDEX'"),
    ("devices.encoder1.tpdo[0].signals[0].object", "",
     "devices.encoder1.tpdo[0].signals[0].object: '' must be 'INDEX:SUBINDEX'"),
    ("devices.encoder1.tpdo[0].signals[0].object", 0x6004,
     "devices.encoder1.tpdo[0].signals[0].object: 24580 must be 'INDEX:SUBINDEX'"),
    ("devices.encoder1.tpdo[0].signals[0].object", "0x0FFF:0",
     "devices.encoder1.tpdo[0].signals[0].object: '0x0FFF:0' is outside 0x1000..0xFFFF:0..255"),
    ("devices.encoder1.tpdo[0].signals[0].object", "0x10000:0",
     "devices.encoder1.tpdo[0].signals[0].object: '0x10000:0' is outside 0x1000..0xFFFF:0..255"),
    ("devices.encoder1.tpdo[0].signals[0].object", "0x6004:256",
     "devices.encoder1.tpdo[0].signals[0].object: '0x6004:256' is outside 0x1000..0xFFFF:0..255"),
    ("devices.encoder1.tpdo[0].signals[0].object", "0x6004:-1",
     "devices.encoder1.tpdo[0].signals[0].object: '0x6004:-1' is outside 0x1000..0xFFFF:0..255"),
    # unknown keys, at every level
    ("bus.bitrat", 1, "bus.bitrat: unknown key (known here: bitrate, channel, interface, max_load_frac, options)"),
    ("gateway.rate", 1, "gateway.rate: unknown key (known here: heartbeat_ms, listen_before_start_s, node_id, "
                        "rate_hz, sdo_timeout_s, sync_cob_id)"),
    ("devices.encoder1.heartbeat", 100, "devices.encoder1.heartbeat: unknown key"),
    ("devices.encoder1.identity.vendor", 1,
     "devices.encoder1.identity.vendor: unknown key (known here: product_code, revision, serial, vendor_id)"),
    ("devices.pressure.tpdo[1].cobid", 0x28E, "devices.pressure.tpdo[1].cobid: unknown key"),
    ("devices.pressure.tpdo[0].signals[2].unit", "Pa",
     "devices.pressure.tpdo[0].signals[2].unit: unknown key (known here: max, min, name, object, offset, scale, type)"),
    # cia408 valves
    ("devices.valve1.rpdo[0].signals[1].object", "0x6300:2",
     "devices.valve1.rpdo[0].signals: must map 0x6040:0 (control word) then 0x6300:1 (setpoint)"),
    ("devices.valve1.tpdo[0].signals[1].object", "0x6300:1",
     "devices.valve1.tpdo[0].signals: must map 0x6041:0 (status word) then 0x6301:1 (actual)"),
    ("devices.valve3.tpdo[0].signals[0].object", "0x6040:0",
     "devices.valve3.tpdo[0].signals: must map 0x6041:0 (status word) then 0x6301:1 (actual)"),
    ("devices.valve2.consumer_heartbeat_ms", 0,
     "devices.valve2.consumer_heartbeat_ms: a valve must watch the master's heartbeat (> 0)"),
    # profiles of sensors
    ("devices.encoder1.tpdo[0].signals[0].object", "0x6030:1",
     "devices.encoder1.tpdo[0].signals[0]: an encoder maps 0x6004:0 (position value) first"),
    ("devices.pot3.tpdo[0].signals[0].object", "0x6401:1",
     "devices.pot3.tpdo: q3_m maps 0x6401; a cia404 input maps 0x7130 (INT16) or 0x9130 (INT32)"),
]


@pytest.mark.parametrize("path,value,message", FIELD_ERRORS, ids=[f"{p}={v!r}" for p, v, _ in FIELD_ERRORS])
def test_field_error_names_the_field(raw, path, value, message):
    assert _error(_set(raw, path, value)).startswith(message)


MISSING = ["devices.pot3.profile", "devices.pot3.node_id", "devices.valve1.identity.revision",
           "devices.pot3.tpdo[0].signals[0].scale", "devices.pot3.tpdo[0].signals[0].object",
           "devices.pot3.tpdo[0].number", "gateway.rate_hz", "bus.channel"]


@pytest.mark.parametrize("path", MISSING)
def test_missing_field_is_named(raw, path):
    assert _error(_del(raw, path)) == f"{path}: missing"


def test_missing_top_level_tables(raw):
    for key in ("bus", "gateway", "devices"):
        r = _raw()
        del r[key]
        assert re.match(rf"(rig\.)?{key}: missing$", _error(r))
    assert _error(_set(raw, "devices", {})) == "devices: must name at least one device"


def test_unknown_top_level_key(raw):
    raw["sensors"] = {}
    assert re.match(r"(rig\.)?sensors: unknown key \(known here: bus, devices, gateway\)", _error(raw))


def test_pdo_over_64_bits(raw):
    raw["devices"]["pressure"]["tpdo"][0]["signals"].append(
        {"object": "0x7130:8", "type": "i16", "name": "px_pa", "scale": 1.0})
    assert _error(raw).startswith("devices.pressure.tpdo[0].signals: 80 bits exceed the 64 of one CAN frame")
    r = _raw()
    r["devices"]["encoder2"]["tpdo"][0]["signals"] += [
        {"object": "0x6030:1", "type": "u32", "name": "w2a", "scale": 1.0},
        {"object": "0x6030:1", "type": "u8", "name": "w2b", "scale": 1.0}]
    assert _error(r).startswith("devices.encoder2.tpdo[0].signals: 72 bits exceed the 64 of one CAN frame")


# --------------------------------------------------------------------------- cross-checks

def test_duplicate_node_ids(raw):
    assert _error(_set(raw, "devices.valve3.node_id", 22)).startswith(
        "devices.valve3.node_id: 22 is already used by devices.valve2")
    assert _error(_set(_raw(), "devices.encoder1.node_id", 1)).startswith(
        "devices.encoder1.node_id: 1 is already used by gateway")


@pytest.mark.parametrize("path,value,message", [
    ("devices.encoder2.tpdo[0].cob_id", 0x18B,
     "devices.encoder2.tpdo[0].cob_id: 0x18B is already used by devices.encoder1.tpdo[0].cob_id"),
    ("devices.valve1.rpdo[0].cob_id", 0x195,
     "devices.valve1.rpdo[0].cob_id: 0x195 is already used by devices.valve1.tpdo[0].cob_id"),
    ("devices.valve3.rpdo[0].cob_id", 0x28E,
     "devices.valve3.rpdo[0].cob_id: 0x28E is already used by devices.pressure.tpdo[1].cob_id"),
    ("gateway.sync_cob_id", 0x28E, "devices.pressure.tpdo[1].cob_id: 0x28E is already used by gateway.sync_cob_id"),
])
def test_duplicate_cob_ids(raw, path, value, message):
    assert _error(_set(raw, path, value)).startswith(message)


@pytest.mark.parametrize("cob", [0x000, 0x080, 0x08B, 0x58B, 0x595, 0x60B, 0x615, 0x70B, 0x701],
                         ids=lambda c: f"0x{c:03X}")
def test_pdo_cob_id_in_a_node_service_range_is_refused(raw, cob):
    """EMCY 0x80+id, SDO 0x580+id / 0x600+id, heartbeat 0x700+id of any node (here 11, 21, the gateway 1)."""
    msg = _error(_set(raw, "devices.encoder1.tpdo[0].cob_id", cob))
    assert msg.startswith("devices.encoder1.tpdo[0].cob_id: ")
    assert "NMT/SYNC space" in msg or "collides with the EMCY/SDO/heartbeat" in msg


@pytest.mark.parametrize("cob", [0x08B, 0x70B, 0x595, 0x701])
def test_sync_cob_id_in_a_node_service_range_is_refused(raw, cob):
    assert _error(_set(raw, "gateway.sync_cob_id", cob)).startswith("gateway.sync_cob_id: ")


@pytest.mark.parametrize("path,value,message", [
    ("devices.pressure.tpdo[1].signals[0].name", "pa1_pa",
     "devices.pressure.tpdo[1]: signal 'pa1_pa' is also mapped by devices.pressure"),
    ("devices.pot3.tpdo[0].signals[0].name", "q1_rad", "devices.pot3.tpdo[0]: signal 'q1_rad' is also mapped by "
                                                       "devices.encoder1"),
    ("devices.valve2.rpdo[0].signals[0].name", "control1",
     "devices.valve2.rpdo[0]: signal 'control1' is also mapped by devices.valve1"),
    ("devices.valve1.rpdo[0].signals[0].name", "status1",
     "devices.valve1.rpdo[0]: signal 'status1' is also mapped by devices.valve1"),
])
def test_duplicate_signal_names(raw, path, value, message):
    assert _error(_set(raw, path, value)).startswith(message)


LOOP_INPUTS = {"q1_rad": "devices.encoder1.tpdo[0].signals[0].name",
               "q2_rad": "devices.encoder2.tpdo[0].signals[0].name",
               "q3_m": "devices.pot3.tpdo[0].signals[0].name",
               "pa1_pa": "devices.pressure.tpdo[0].signals[0].name",
               "pb1_pa": "devices.pressure.tpdo[0].signals[1].name",
               "pa2_pa": "devices.pressure.tpdo[0].signals[2].name",
               "pb2_pa": "devices.pressure.tpdo[0].signals[3].name",
               "pa3_pa": "devices.pressure.tpdo[1].signals[0].name",
               "pb3_pa": "devices.pressure.tpdo[1].signals[1].name"}
LOOP_OUTPUTS = {"u1": "devices.valve1.rpdo[0].signals[1].name",
                "u2": "devices.valve2.rpdo[0].signals[1].name",
                "u3": "devices.valve3.rpdo[0].signals[1].name"}


@pytest.mark.parametrize("name", list(LOOP_INPUTS))
def test_missing_loop_input(raw, name):
    assert _error(_set(raw, LOOP_INPUTS[name], name + "_spare")) == \
        f"devices: no TPDO maps the signal {name!r} the control loop reads"


@pytest.mark.parametrize("name", list(LOOP_OUTPUTS))
def test_missing_loop_output(raw, name):
    assert _error(_set(raw, LOOP_OUTPUTS[name], name + "_spare")) == \
        f"devices: no RPDO maps the signal {name!r} the control loop writes"


def test_supply_pressure_is_not_a_loop_signal(raw):
    _set(raw, "devices.pressure.tpdo[1].signals[2].name", "p_supply_pa")
    assert parse_rig_config(raw).device("pressure").tpdos[1].signals[2].name == "p_supply_pa"


def test_valve_needs_one_tpdo_and_one_rpdo(raw):
    want = "devices.valve1: a cia408 valve needs exactly one tpdo and one rpdo"
    assert _error(_del(raw, "devices.valve1.rpdo")) == want
    r = _raw()
    r["devices"]["valve1"]["rpdo"].append(dict(r["devices"]["valve1"]["rpdo"][0], number=2, cob_id=0x315))
    assert _error(r) == want
    r = _raw()
    del r["devices"]["valve1"]["tpdo"]
    assert _error(r) == want


def test_valve_rpdo_in_wrong_order(raw):
    sigs = raw["devices"]["valve2"]["rpdo"][0]["signals"]
    sigs.reverse()
    assert _error(raw) == "devices.valve2.rpdo[0].signals: must map 0x6040:0 (control word) then 0x6300:1 (setpoint)"


def test_valve_tpdo_missing_actual_value(raw):
    raw["devices"]["valve3"]["tpdo"][0]["signals"].pop()
    assert _error(raw) == "devices.valve3.tpdo[0].signals: must map 0x6041:0 (status word) then 0x6301:1 (actual)"


def test_valve_without_consumer_heartbeat(raw):
    assert _error(_del(raw, "devices.valve1.consumer_heartbeat_ms")) == \
        "devices.valve1.consumer_heartbeat_ms: a valve must watch the master's heartbeat (> 0)"


@pytest.mark.parametrize("name,profile", [("pot3", "cia404"), ("encoder1", "cia406")])
def test_sensor_takes_no_rpdo(raw, name, profile):
    raw["devices"][name]["rpdo"] = [{"number": 1, "cob_id": 0x300 + 13,
                                     "signals": [{"object": "0x6200:0", "type": "u16", "name": "t", "scale": 1.0}]}]
    assert _error(raw) == f"devices.{name}.rpdo: a {profile} sensor takes no RPDO"


# =========================================================================== bus load

@pytest.mark.parametrize("dlc,standard,extended", [
    # hand-computed: 47 + 8n + floor((33 + 8n) / 4) and 67 + 8n + floor((53 + 8n) / 4)
    (0, 55, 80), (1, 65, 90), (2, 75, 100), (3, 85, 110), (4, 95, 120),
    (5, 105, 130), (6, 115, 140), (7, 125, 150), (8, 135, 160),
])
def test_frame_bits_worst_case(dlc, standard, extended):
    assert frame_bits(dlc) == standard
    assert frame_bits(dlc, extended=False) == standard
    assert frame_bits(dlc, extended=True) == extended


def test_frame_bits_agree_with_the_virtual_bus_accounting():
    from simulated_bus.vbus import frame_bits as vbus_frame_bits
    for n in range(9):
        assert frame_bits(n) == vbus_frame_bits(n) and frame_bits(n, True) == vbus_frame_bits(n, True)


DEFAULT_FRAMES = [
    ("SYNC", 0x080, 0, 55),
    ("encoder1 TPDO1", 0x18B, 4, 95), ("encoder2 TPDO1", 0x18C, 4, 95), ("pot3 TPDO1", 0x18D, 2, 75),
    ("pressure TPDO1", 0x18E, 8, 135), ("pressure TPDO2", 0x28E, 6, 115),
    ("valve1 TPDO1", 0x195, 4, 95), ("valve2 TPDO1", 0x196, 4, 95), ("valve3 TPDO1", 0x197, 4, 95),
    ("valve1 RPDO1", 0x215, 4, 95), ("valve2 RPDO1", 0x216, 4, 95), ("valve3 RPDO1", 0x217, 4, 95),
]


def test_default_cycle_budget_at_500_hz():
    b = cycle_budget(default_rig_config())
    assert [(f.name, f.cob_id, f.dlc, f.bits) for f in b.frames] == DEFAULT_FRAMES
    assert b.frames_per_cycle == 12
    assert b.bits_per_cycle == 1140
    assert b.rate_hz == 500.0 and b.bitrate == 1_000_000
    assert b.load_frac == pytest.approx(0.57, abs=1e-12)
    assert b.cycle_time_s == pytest.approx(1.14e-3, abs=1e-15)
    assert b.ok is True
    text = b.format()
    assert "57.0 %" in text and "OVER BUDGET" not in text and "1140" in text


@pytest.mark.parametrize("rate,load,ok", [(250.0, 0.285, True), (500.0, 0.57, True), (701.0, 0.79914, True),
                                          (702.0, 0.80028, False), (1000.0, 1.14, False)])
def test_cycle_budget_at_other_rates(rate, load, ok):
    b = cycle_budget(default_rig_config(), rate_hz=rate)
    assert b.bits_per_cycle == 1140
    assert b.load_frac == pytest.approx(load, abs=1e-9)
    assert b.ok is ok


def test_over_budget_at_1_khz():
    b = cycle_budget(default_rig_config(), 1000.0)
    assert b.ok is False
    assert "OVER BUDGET" in b.format() and "114.0 %" in b.format()


def test_budget_as_dict():
    d = cycle_budget(default_rig_config()).as_dict()
    assert {"frames_per_cycle", "bits_per_cycle", "load_frac"} <= set(d)
    assert d["frames_per_cycle"] == 12
    assert d["bits_per_cycle"] == 1140
    assert d["load_frac"] == pytest.approx(0.57, abs=1e-12)
    assert d["ok"] is True and d["max_load_frac"] == 0.8 and d["rate_hz"] == 500.0 and d["bitrate"] == 1_000_000
    assert [tuple(f.values()) for f in d["frames"]] == DEFAULT_FRAMES
    assert json.loads(json.dumps(d)) == d


def test_budget_follows_the_configuration(raw):
    _set(raw, "bus.bitrate", 500_000)
    _set(raw, "gateway.rate_hz", 250.0)
    raw["devices"]["pressure"]["tpdo"].pop()          # drop TPDO2 (pa3, pb3, ps) and carry pa3, pb3
    raw["devices"]["pot3"]["tpdo"][0]["signals"] += [
        {"object": "0x7130:2", "type": "i16", "name": "pa3_pa", "scale": 1.0},
        {"object": "0x7130:3", "type": "i16", "name": "pb3_pa", "scale": 1.0}]
    b = cycle_budget(parse_rig_config(raw))
    assert b.frames_per_cycle == 11
    assert b.bits_per_cycle == 1140 - 115 - 75 + 115
    assert b.load_frac == pytest.approx(1065 * 250 / 500_000, abs=1e-12)


def test_device_set_refuses_an_overloaded_layout(raw):
    from devices.deviceset import DeviceSet

    _set(raw, "gateway.rate_hz", 1000.0)
    _set(raw, "bus.interface", "virtual")       # never reached: the budget is checked before the bus opens
    _set(raw, "bus.options", {})
    ds = DeviceSet(parse_rig_config(raw))
    with pytest.raises(ConfigError) as exc:
        ds.open()
    msg = str(exc.value)
    assert msg.startswith("bus.max_load_frac: ")
    assert "12 frames" in msg and "1140 bits" in msg and "114 %" in msg and "80 %" in msg
    assert ds.network.bus is None
