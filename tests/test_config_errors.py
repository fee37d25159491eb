"""Configuration error sweep: every bad configuration gives one line naming its field, exit code 2.

The bad variants are generated from the shipped files (hil/data/control.toml,
manipulator.toml, devices/data/rig.toml): for every key of every table it is dropped, misspelt
and given values of the wrong type, and every number is made NaN, infinite,
negative, zero and huge. Most go through the Python loaders (hil.core.params.load_config,
devices.config.parse_rig_config, the CLI's pre-flight hil.tools.commands.common.preflight) and must
raise ConfigError naming the field; a representative subset goes through the real
command line (``python3 -m hil ...`` in subprocesses, a few at a time) and must exit
with code 2 and print exactly one line on stderr naming the field, no traceback.

Which fields may be zero or negative is written out by hand below (the spec), not
read from the code under test.
"""

from __future__ import annotations

import argparse
import copy
import math
import subprocess
import sys
import tomllib
from concurrent.futures import ThreadPoolExecutor
from importlib import resources
from pathlib import Path
from typing import Any

import pytest

from devices.config import parse_rig_config
from hil.core.params import ConfigError, check_live, default_config, load_config
from hil.core.toml_tables import read_toml
from hil.tools import cli
from hil.tools.commands import common

DATA = resources.files("hil").joinpath("data")
RIG_DATA = resources.files("devices").joinpath("data")       # rig.toml


def _shipped(name: str) -> dict[str, Any]:
    return tomllib.loads((RIG_DATA if name == "rig.toml" else DATA).joinpath(name).read_text(encoding="utf-8"))


Path_ = tuple  # a path into a parsed TOML document: keys (str) and list indices (int)


def _leaves(tree: Any, path: Path_ = ()) -> list[tuple[Path_, Any]]:
    """Every key of every table (recursing into tables and arrays of tables) with its value."""
    out: list[tuple[Path_, Any]] = []
    if isinstance(tree, dict):
        for k, v in tree.items():
            out.append(((*path, k), v))
            if isinstance(v, dict) or (isinstance(v, list) and v and all(isinstance(e, dict) for e in v)):
                out += _leaves(v, (*path, k))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _leaves(v, (*path, i))
    return out


def _dotted(path: Path_) -> str:
    text = ""
    for p in path:
        text += f"[{p}]" if isinstance(p, int) else (f".{p}" if text else p)
    return text


def _with(tree: dict, path: Path_, value: Any = None, *, drop: bool = False, rename: str | None = None) -> dict:
    out = copy.deepcopy(tree)
    node = out
    for p in path[:-1]:
        node = node[p]
    if drop:
        del node[path[-1]]
    elif rename is not None:
        node[rename] = node.pop(path[-1])
    else:
        node[path[-1]] = value
    return out


def _subset(tree: dict, path: Path_, value: Any) -> dict:
    """A user file holding only ``path = value`` (hil/params files are subsets of the defaults)."""
    out: dict = {}
    node = out
    for p in path[:-1]:
        node = node.setdefault(p, {})
    node[path[-1]] = value
    return out


def _misspellings(key: str) -> list[str]:
    """Capitalised, and one letter dropped from the middle."""
    mid = len(key) // 2
    dropped = key[:mid] + key[mid + 1:] if len(key) > 3 else key + key[-1]
    return [key[0].upper() + key[1:], dropped]


def _is_num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _wrong_types(v: Any) -> list[Any]:
    if isinstance(v, bool):
        return [1, "yes"]
    if isinstance(v, int):
        return [1.5, "3", True, [v]]
    if isinstance(v, float):
        return ["fast", True, [v], {"x": v}]
    if isinstance(v, str):
        return [3, True, [v]]
    if isinstance(v, list) and v and all(_is_num(e) for e in v):
        return [v + v[:1], v[:-1], v[0], ["a"] * len(v), [True] * len(v)]
    if isinstance(v, dict):
        return [5, "x"]
    if isinstance(v, list):                    # an array of tables
        return [5, "x"]
    raise AssertionError(f"no wrong types for {v!r}")


def _error(fn, *args) -> str:
    with pytest.raises(ConfigError) as exc:
        fn(*args)
    msg = str(exc.value)
    assert "\n" not in msg
    return msg


# =========================================================================== hil/params: control + manipulator

PARAM_FILES = {**_shipped("manipulator.toml"), **_shipped("control.toml")}
PARAM_LEAVES = [(p, v) for p, v in _leaves(PARAM_FILES) if not isinstance(v, dict)]
PARAM_TABLES = [p for p, v in _leaves(PARAM_FILES) if isinstance(v, dict)]

# fields that may be zero (spec: a gain that can be off, a noise, a friction, an offset...)
ZERO_OK = {
    "geometry.base_offset_m", "lever.joint1.psi0_rad", "lever.joint2.psi0_rad",
    "valve.null_leakage_m3_s_pa", "supply.tank_pressure_pa", "oil.cavitation_pa",
    "mass.link1_com_m", "mass.link1_inertia_kg_m2", "mass.link2_com_m", "mass.link2_inertia_kg_m2",
    "mass.telescope_com_from_tip_m", "mass.telescope_inertia_kg_m2", "mass.payload_kg",
    "friction.viscous_n_s_m", "friction.coulomb_n", "end_stop.damping_n_s_m",
    "sensors.pot_noise_m", "sensors.pressure_noise_pa",
    "controller.kp_task_1_s", "controller.kd_task", "controller.qd_min", "controller.qd_max",
    "controller.null_space_gain", "controller.pi_kp_1_m_s", "controller.pi_ki_1_m", "controller.ff_weight",
    "sea.significant_height_m", "sea.heave_scale", "sea.pitch_scale_rad_s_m", "sea.ramp_s",
    "sim.seed", "loop.spin_s", "loop.limit_margin", "loop.ramp_s", "loop.rt_priority",
}
# fields that may be negative (angles, signed offsets, the lower velocity limits, vacuum)
NEGATIVE_OK = {"geometry.base_offset_m", "lever.joint1.psi0_rad", "lever.joint2.psi0_rad",
               "controller.qd_min", "sea.pitch_scale_rad_s_m", "oil.cavitation_pa"}
# integers that may be as large as TOML allows
HUGE_OK = {"sim.seed"}
# [mru_bridge]: the lever arm is a signed offset, zero where the MRU reports at the base frame itself
_MRU_LEVER = {"mru_bridge.lever_forward_m", "mru_bridge.lever_starboard_m", "mru_bridge.lever_down_m"}
ZERO_OK |= _MRU_LEVER
NEGATIVE_OK |= _MRU_LEVER
# [mru.conditioning]: a feed without latency or noise (a perfect one) is the default
ZERO_OK |= {"mru.conditioning.latency_s", "mru.conditioning.heave_noise_m", "mru.conditioning.heave_rate_noise_m_s",
            "mru.conditioning.pitch_noise_rad", "mru.conditioning.pitch_rate_noise_rad_s",
            "mru.conditioning.heave_filter_corner_rad_s"}


def _param_error(user: dict) -> str:
    return _error(load_config, None, user)


def _numeric(path: Path_, v: Any, bad: float) -> Any:
    """``bad`` in place of the number (the first element of a list)."""
    return [bad, *v[1:]] if isinstance(v, list) else bad


def _first(path: Path_, v: Any) -> str:
    return _dotted(path) + ("[0]" if isinstance(v, list) else "")


def test_the_shipped_files_cover_every_table():
    assert len(PARAM_LEAVES) > 80 and {p[0] for p in PARAM_TABLES} >= {"geometry", "controller", "loop", "mru"}


@pytest.mark.parametrize("path", [p for p, _ in PARAM_LEAVES], ids=_dotted)
def test_params_dropped_key_falls_back_to_the_default(path):
    """A user file is a subset: the whole shipped pair minus one key loads as the defaults."""
    assert load_config(overrides=_with(PARAM_FILES, path, drop=True)) == default_config()


@pytest.mark.parametrize("path", [p for p, _ in PARAM_LEAVES] + PARAM_TABLES, ids=_dotted)
def test_params_misspelt_key_is_named_with_the_near_name(path):
    for bad in _misspellings(path[-1]):
        msg = _param_error(_subset(PARAM_FILES, (*path[:-1], bad), 1.0))
        assert msg.startswith(f"{_dotted((*path[:-1], bad))}: unknown key"), msg
        assert repr(path[-1]) in msg.partition("did you mean")[2], msg


def test_params_key_in_the_wrong_table_points_to_the_right_one():
    msg = _param_error({"controller": {"telemetry_hz": 50.0}})
    assert msg.startswith("controller.telemetry_hz: unknown key") and "'loop.telemetry_hz'" in msg


@pytest.mark.parametrize("path,value", PARAM_LEAVES, ids=[_dotted(p) for p, _ in PARAM_LEAVES])
def test_params_wrong_type_is_named(path, value):
    for bad in _wrong_types(value):
        msg = _param_error(_subset(PARAM_FILES, path, bad))
        assert msg.startswith(_dotted(path)), (bad, msg)


@pytest.mark.parametrize("path", PARAM_TABLES, ids=_dotted)
def test_params_scalar_for_a_table_is_named(path):
    assert _param_error(_subset(PARAM_FILES, path, 5)).startswith(f"{_dotted(path)}: must be a table")


NUMERIC_PARAMS = [(p, v) for p, v in PARAM_LEAVES
                  if _is_num(v) or (isinstance(v, list) and all(_is_num(e) for e in v))]


@pytest.mark.parametrize("path,value", NUMERIC_PARAMS, ids=[_dotted(p) for p, _ in NUMERIC_PARAMS])
def test_params_out_of_range_is_named(path, value):
    first = value[0] if isinstance(value, list) else value
    name, field = _dotted(path), _first(path, value)
    bads = [math.nan, math.inf, -math.inf] if isinstance(first, float) else [2**40] if name not in HUGE_OK else []
    if name not in NEGATIVE_OK:
        bads.append(-abs(first) - 1 if isinstance(first, int) else -abs(first) - 1.0)
    for bad in bads:
        msg = _param_error(_subset(PARAM_FILES, path, _numeric(path, value, bad)))
        assert field in msg, (bad, msg)
    zero = _numeric(path, value, 0 if isinstance(first, int) else 0.0)
    if name in ZERO_OK:
        load_config(overrides=_subset(PARAM_FILES, path, zero))
    else:
        assert field in _param_error(_subset(PARAM_FILES, path, zero))


CONTRADICTIONS = [
    ({"geometry": {"q_min": [1.1, 2.2, 0.0]}}, "geometry.q_max[1]"),           # q_min = q_max
    ({"geometry": {"q_max": [2.7, 2.2, 0.0]}}, "geometry.q_max[2]"),
    ({"controller": {"qd_min": [0.0, -1.2, -0.25], "qd_max": [0.0, 1.2, 0.25]}}, "controller.qd_max[0]"),
    ({"sea": {"omega_min_rad_s": 3.0}}, "sea.omega_max_rad_s"),
    ({"supply": {"tank_pressure_pa": 1.4e7}}, "supply.tank_pressure_pa"),
    ({"cylinder": {"joint3": {"rod_m": 0.032}}}, "cylinder.joint3.rod_m"),
    ({"oil": {"cavitation_pa": 1.0}}, "oil.cavitation_pa"),
    ({"loop": {"limit_margin": [0.02, 0.02, 0.1]}}, "loop.limit_margin[2]"),   # 2 x 0.1 m of 0.2 m
    ({"loop": {"limit_margin": [0.8, 0.02, 0.005]}}, "loop.limit_margin[0]"),
    ({"loop": {"collect_frac": 0.0}}, "loop.collect_frac"),
    ({"loop": {"spin_s": 0.02}}, "loop.spin_s"),
    ({"sim": {"rig_step_s": 0.0003}}, "sim.rig_step_s"),                      # does not divide 2 ms
    ({"sim": {"q0": [1.45, 1.30, 0.2]}}, "sim.q0[2]"),                        # on the limit
    ({"lever": {"joint2": {"psi0_rad": 2.5}}}, "lever.joint2.psi0_rad"),      # over the dead centre
    ({"mru": {"resync_s": 0.05}}, "mru.resync_s"),                           # = stale_s
    ({"mru": {"stale_s": 2.0}}, "mru.resync_s"),
]


@pytest.mark.parametrize("user,field", CONTRADICTIONS, ids=[f for _, f in CONTRADICTIONS])
def test_params_contradictions_are_named(user, field):
    assert field in _param_error(user)


@pytest.mark.parametrize("user,rate_hz,field", [
    ({"loop": {"telemetry_hz": 600.0}}, 500.0, "loop.telemetry_hz"),
    ({"loop": {"telemetry_hz": 200.0}}, 100.0, "loop.telemetry_hz"),
    ({"loop": {"spin_s": 0.001}}, 500.0, "loop.spin_s"),                       # 0.25 x 2 ms left: 0.5 ms
    ({"loop": {"collect_frac": 0.9, "spin_s": 0.0003}}, 500.0, "loop.spin_s"),  # 0.2 ms left < 0.3 ms spin
    ({"loop": {"spin_s": 0.0003}}, 2000.0, "loop.spin_s"),                     # 0.25 ms left < 0.3 ms
])
def test_live_loop_settings_against_the_loop_rate(user, rate_hz, field):
    cfg = load_config(overrides=user)
    msg = _error(check_live, cfg, rate_hz, "gateway.rate_hz")
    assert msg.startswith(field) and "gateway.rate_hz" in msg


@pytest.mark.parametrize("user,rate_hz", [({}, 500.0), ({}, 1000.0), ({"loop": {"spin_s": 0.0004}}, 500.0),
                                          ({"loop": {"telemetry_hz": 500.0}}, 500.0)])
def test_live_loop_settings_that_fit(user, rate_hz):
    check_live(load_config(overrides=user), rate_hz)      # raises if refused


# =========================================================================== files

@pytest.mark.parametrize("content,needle", [
    (None, "cannot read"),                                   # no such file
    ("dir", "cannot read"),                                  # a directory
    ("[controller\nrate_hz = 5\n", "not valid TOML"),
    ("rate_hz = = 5\n", "not valid TOML"),
    (b"\xff\xfe[sim]\n", "not valid TOML"),                 # not UTF-8
])
def test_unreadable_or_invalid_files_name_the_file(tmp_path, content, needle):
    from devices.config import load_rig_config

    p = tmp_path / "c.toml"
    if content == "dir":
        p.mkdir()
    elif isinstance(content, bytes):
        p.write_bytes(content)
    elif content is not None:
        p.write_text(content)
    for loader in (read_toml, load_config, load_rig_config):
        msg = _error(loader, p)
        assert msg.startswith(str(p)) and needle in msg, msg


def test_an_empty_params_file_is_the_defaults_and_an_empty_rig_file_is_refused(tmp_path):
    from devices.config import load_rig_config

    p = tmp_path / "empty.toml"
    p.write_text("")
    assert load_config(p) == default_config()
    assert _error(load_rig_config, p) == "rig.bus: missing"


# =========================================================================== devices/config: rig.toml

RIG = _shipped("rig.toml")
RIG_LEAVES = _leaves(RIG)
# keys the rig file may leave out (spec: devices/config.py defaults them)
RIG_OPTIONAL = {"bus.max_load_frac", "bus.options", "bus.options.host", "bus.options.port", "bus.options.tcp_tune",
                "gateway.sync_cob_id", "gateway.sdo_timeout_s", "gateway.listen_before_start_s", "offset",
                "setpoint_timeout_ms", "tpdo.rpdo", "min", "max"}
RIG_NEGATIVE_OK = {"scale", "offset", "min"}
RIG_ZERO_OK = {"heartbeat_ms", "vendor_id", "product_code", "revision", "offset", "setpoint_timeout_ms", "min", "max"}


def _generic(path: Path_) -> str:
    """'devices.valve1.tpdo[0].signals[1].offset' -> 'offset'; 'bus.options.port' stays."""
    name = _dotted(path)
    return name if path[0] in ("bus", "gateway") else str(path[-1])


def _rig_error(raw: dict) -> str:
    return _error(parse_rig_config, raw)


def test_the_rig_sweep_reaches_every_level():
    names = {_dotted(p) for p, _ in RIG_LEAVES}
    assert {"bus.options.port", "gateway.rate_hz", "devices.valve3.identity.revision",
            "devices.pressure.tpdo[1].signals[2].scale"} <= names and len(RIG_LEAVES) > 150


@pytest.mark.parametrize("path", [p for p, _ in RIG_LEAVES if isinstance(p[-1], str)], ids=_dotted)
def test_rig_dropped_key(path):
    raw = _with(RIG, path, drop=True)
    name = _dotted(path)
    if _generic(path) in RIG_OPTIONAL:
        parse_rig_config(raw)
    elif path[-1] == "consumer_heartbeat_ms":                 # optional for sensors, required for a valve
        assert _rig_error(raw).startswith(name)
    elif path[-1] in ("tpdo", "rpdo") or (len(path) == 2 and path[0] == "devices"):
        assert "devices" in _rig_error(raw)                    # a layout without the loop's signals
    else:
        msg = _rig_error(raw)
        assert msg.startswith(name) or msg.startswith(f"rig.{name}"), msg


@pytest.mark.parametrize("path", [p for p, _ in RIG_LEAVES if isinstance(p[-1], str) and len(p) > 1
                                  and p[:2] != ("bus", "options") and not (p[0] == "devices" and len(p) == 2)],
                         ids=_dotted)
def test_rig_misspelt_key_is_named_with_the_near_name(path):
    for bad in _misspellings(path[-1]):
        msg = _rig_error(_with(RIG, path, rename=bad))
        assert msg.startswith(f"{_dotted((*path[:-1], bad))}: unknown key"), msg
        assert repr(path[-1]) in msg.partition("did you mean")[2], msg


RIG_TYPED = [(p, v) for p, v in RIG_LEAVES if isinstance(p[-1], str) and not (p[0] == "devices" and len(p) == 2)]


@pytest.mark.parametrize("path,value", RIG_TYPED, ids=[_dotted(p) for p, _ in RIG_TYPED])
def test_rig_wrong_type_is_named(path, value):
    for bad in _wrong_types(value):
        msg = _rig_error(_with(RIG, path, bad))
        assert msg.startswith(_dotted(path)), (bad, msg)


NUMERIC_RIG = [(p, v) for p, v in RIG_LEAVES if _is_num(v)]


@pytest.mark.parametrize("path,value", NUMERIC_RIG, ids=[_dotted(p) for p, _ in NUMERIC_RIG])
def test_rig_out_of_range_is_named(path, value):
    name, generic = _dotted(path), str(path[-1])
    bads: list[Any] = [2**40] if isinstance(value, int) else [math.nan, math.inf, -math.inf]
    if generic not in RIG_NEGATIVE_OK:
        bads.append(-abs(value) - 1)
    if generic not in RIG_ZERO_OK:
        bads.append(0 if isinstance(value, int) else 0.0)
    for bad in bads:
        if isinstance(value, float) and bad == 2**40:
            continue
        msg = _rig_error(_with(RIG, path, bad))
        assert name in msg, (bad, msg)


@pytest.mark.parametrize("path,value,field", [
    ("devices.encoder2.node_id", 11, "devices.encoder2.node_id"),
    ("devices.encoder1.node_id", 1, "devices.encoder1.node_id"),                   # the gateway's
    ("devices.encoder2.tpdo.0.cob_id", 0x18B, "devices.encoder2.tpdo[0].cob_id"),
    ("devices.valve1.rpdo.0.cob_id", 0x18E, "devices.valve1.rpdo[0].cob_id"),
    ("devices.pot3.tpdo.0.cob_id", 0x70B, "devices.pot3.tpdo[0].cob_id"),           # encoder1's heartbeat
    ("gateway.sync_cob_id", 0x58B, "gateway.sync_cob_id"),
    ("devices.pressure.tpdo.1.number", 1, "devices.pressure.tpdo"),
    ("devices.pressure.tpdo.1.signals.0.name", "pa1_pa", "devices.pressure.tpdo[1]"),
    ("devices.valve2.consumer_heartbeat_ms", 30, "devices.valve2.consumer_heartbeat_ms"),   # < 2 x 20 ms
    ("devices.valve2.setpoint_timeout_ms", 3, "devices.valve2.setpoint_timeout_ms"),        # < 2 x 2 ms
    ("bus.max_load_frac", 1.5, "bus.max_load_frac"),
])
def test_rig_contradictions_are_named(path, value, field):
    keys = tuple(int(k) if k.isdigit() else k for k in path.split("."))
    assert _rig_error(_with(RIG, keys, value)).startswith(field)


def test_rig_tpdo_over_64_bits_is_named():
    sigs = RIG["devices"]["pressure"]["tpdo"][0]["signals"]
    extra = {"object": "0x7130:8", "type": "i16", "name": "extra_pa", "scale": 1.0}
    msg = _rig_error(_with(RIG, ("devices", "pressure", "tpdo", 0, "signals"), [*sigs, extra]))
    assert msg.startswith("devices.pressure.tpdo[0].signals") and "64" in msg


def test_rig_tpdo_as_a_single_table_says_array_of_tables():
    msg = _rig_error(_with(RIG, ("devices", "encoder1", "tpdo"), RIG["devices"]["encoder1"]["tpdo"][0]))
    assert msg.startswith("devices.encoder1.tpdo") and "[[devices.encoder1.tpdo]]" in msg


# =========================================================================== the CLI's pre-flight, in process

def _ns(argv: list[str]) -> argparse.Namespace:
    return cli.parser().parse_args(argv)


def _write(tmp_path: Path, name: str, text: str) -> str:
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _rig_text(old: str, new: str) -> str:
    text = RIG_DATA.joinpath("rig.toml").read_text(encoding="utf-8")
    assert old in text
    return text.replace(old, new, 1)


@pytest.mark.parametrize("argv,field", [
    (["sim", "--duration", "-1"], "--duration"),
    (["sim", "--duration", "nan"], "--duration"),
    (["sim", "--kd", "1.5"], "--kd"),
    (["sim", "--pi-kp", "0.1,-0.1,0.1"], "--pi-kp"),
    (["platform", "--rate", "0"], "--rate"),
    (["platform", "--latency-ms", "-3"], "--latency-ms"),
    (["platform", "--noise", "0", "0", "-1", "0"], "--noise"),
    (["platform", "--epoch", "inf"], "--epoch"),
    (["run", "--zenoh-port", "0"], "--zenoh-port"),
    (["monitor", "--interval", "0"], "--interval"),
    (["busload", "--rate", "-500"], "--rate"),
    (["bus", "--port", "70000"], "--port"),
    (["bus", "--queue-frames", "0"], "--queue-frames"),
    (["tune", "--workers", "0"], "--workers"),
    (["tune", "--min-margin", "0.01", "-0.01", "0.0"], "--min-margin"),
    (["demo", "--duration", "0"], "--duration"),
    (["calibrate", "rec.jsonl", "--max-nfev", "0"], "--max-nfev"),
])
def test_preflight_numeric_options(argv, field):
    assert _error(common.preflight, _ns(argv)).startswith(field + ":")


@pytest.mark.parametrize("argv", [["sim"], ["busload"], ["run"], ["rig"], ["platform"], ["demo"], ["monitor"],
                                  ["router"], ["bus"], ["tune"], ["record", "--out", "x.jsonl"],
                                  ["calibrate", "rec.jsonl"]], ids=lambda a: a[0])
def test_preflight_every_command_with_good_options_passes(argv):
    assert common.preflight(_ns(argv)) is None         # raises ConfigError naming the field otherwise


@pytest.mark.parametrize("command", ["sim", "run", "rig", "platform", "demo", "tune", "report"])
def test_preflight_params_file_error_names_file_and_field(tmp_path, command):
    path = _write(tmp_path, "c.toml", "[controller]\nkp = 5.0\n")
    argv = [command, "--config", path] + (["rec.jsonl"] if command == "report" else [])
    msg = _error(common.preflight, _ns(argv))
    assert msg.startswith(f"{path}: controller.kp: unknown key") and "'kp_task_1_s'" in msg


@pytest.mark.parametrize("command", ["run", "rig", "busload"])
def test_preflight_rig_file_error_names_file_and_field(tmp_path, command):
    path = _write(tmp_path, "r.toml", _rig_text("node_id = 12", "node_id = 11"))
    assert _error(common.preflight, _ns([command, "--rig", path])).startswith(f"{path}: devices.encoder2.node_id")


def test_preflight_run_refuses_a_bus_over_budget(tmp_path):
    path = _write(tmp_path, "r.toml", _rig_text("rate_hz = 500.0", "rate_hz = 1000.0"))
    msg = _error(common.preflight, _ns(["run", "--rig", path]))
    assert msg.startswith(f"{path}: bus.max_load_frac") and "114 %" in msg
    common.preflight(_ns(["rig", "--rig", path]))        # the simulated rig does not budget
    common.preflight(_ns(["busload", "--rig", path]))    # busload reports it (exit 1), see test_devices_config


def test_preflight_run_checks_the_loop_against_the_rig_rate(tmp_path):
    rig = _write(tmp_path, "r.toml", _rig_text("rate_hz = 500.0", "rate_hz = 250.0"))
    cfg = _write(tmp_path, "c.toml", "[loop]\ntelemetry_hz = 300.0\n")
    msg = _error(common.preflight, _ns(["run", "--rig", rig, "--config", cfg]))
    assert msg.startswith("loop.telemetry_hz") and "gateway.rate_hz = 250" in msg
    common.preflight(_ns(["sim", "--config", cfg]))      # hil sim runs no live loop


def test_preflight_demo_validates_the_user_file_over_demo_toml(tmp_path):
    cfg = _write(tmp_path, "c.toml", "[loop]\ncollect_frac = 0.95\nspin_s = 0.0003\n")
    assert _error(common.preflight, _ns(["demo", "--config", cfg])).startswith("loop.spin_s")
    missing = str(tmp_path / "nope.toml")
    assert _error(common.preflight, _ns(["demo", "--config", missing])).startswith(f"{missing}: cannot read")


@pytest.mark.parametrize("text,needle", [
    ('{ mode: "client", \n', "not a valid Zenoh config"),
    ('{ mode: "clent" }', "clent"),
    ('{ mode: "router", listen: { endpoints: ["tcp/0.0.0.0:7447"] }, '
     'scouting: { multicast: { enabled: false } } }', "listen"),
    (None, "cannot read"),
])
def test_preflight_zenoh_config_errors_are_one_line(tmp_path, text, needle):
    path = tmp_path / "z.json5"
    if text is not None:
        path.write_text(text)
    msg = _error(common.preflight, _ns(["platform", "--zenoh-config", str(path)]))
    assert msg.startswith("zenoh: ") and needle in msg and ".rs:" not in msg


def test_one_line_collapses_and_drops_source_locations():
    assert common.one_line(" --> 2:1\n  |\n2 | \n  = expected x at /a/b/lib.rs:1486.") == "--> 2:1 | 2 | = expected x"


# =========================================================================== the real command line

def _cli_cases(tmp: Path) -> list[tuple[list[str], str]]:
    def w(name: str, text: str) -> str:
        return _write(tmp, name, text)

    rig_dup = w("rig_dup.toml", _rig_text("node_id = 12", "node_id = 11"))
    rig_fast = w("rig_fast.toml", _rig_text("rate_hz = 500.0", "rate_hz = 1000.0"))
    rig_typo = w("rig_typo.toml", _rig_text("bitrate = 1000000", "bitrat = 1000000"))
    pb2 = ('{ object = "0x7130:4", type = "i16", name = "pb2_pa", scale = 762.9627369609058, offset = 0.0, '
           'min = -5.0e5, max = 2.45e7 },')
    rig_65 = w("rig_65.toml", _rig_text(pb2, pb2 + '\n  { object = "0x7130:8", type = "u8", name = "x_pa", scale = 1.0 },'))
    return [
        (["sim", "--config", str(tmp / "missing.toml")], "missing.toml: cannot read"),
        (["sim", "--config", w("bad.toml", "[sim\n")], "not valid TOML"),
        (["sim", "--config", w("kp.toml", "[controller]\nkp = 5.0\n")], "'kp_task_1_s'"),
        (["sim", "--config", w("type.toml", "[controller]\nrate_hz = 'fast'\n")], "controller.rate_hz"),
        (["sim", "--duration", "-1"], "--duration"),
        (["sim", "--seed", "1.5"], "--seed"),
        (["demo", "--config", w("tel.toml", "[loop]\ntelemetry_hz = 1000.0\n")], "loop.telemetry_hz"),
        (["demo", "--config", str(tmp / "nope.toml")], "nope.toml: cannot read"),
        (["run", "--rig", rig_dup, "--duration", "1"], "devices.encoder2.node_id"),
        (["run", "--rig", rig_fast, "--duration", "1"], "bus.max_load_frac"),
        (["run", "--config", w("spin.toml", "[loop]\nspin_s = 0.005\n"), "--duration", "1"], "loop.spin_s"),
        (["run", "--config", w("marg.toml", "[loop]\nlimit_margin = [0.02, 0.02, 0.1]\n"), "--duration", "1"],
         "loop.limit_margin[2]"),
        (["run", "--zenoh-port", "0", "--duration", "1"], "--zenoh-port"),
        (["rig", "--rig", rig_65, "--duration", "1"], "devices.pressure.tpdo[0].signals"),
        (["rig", "--config", w("q.toml", "[geometry]\nq_min = [2.7, 0.98, 0.0]\n"), "--duration", "1"],
         "geometry.q_max[0]"),
        (["busload", "--rig", rig_typo], "did you mean 'bitrate'"),
        (["platform", "--config", w("t.toml", "[sea]\nmean_period_s = 0.0\n"), "--duration", "1"],
         "sea.mean_period_s"),
        (["platform", "--zenoh-config", w("z.json5", '{ mode: "client", \n'), "--duration", "1"], "z.json5"),
        (["tune", "--config", w("pi.toml", "[controller]\npi_kp_1_m_s = [0.1, 0.1]\n")], "controller.pi_kp_1_m_s"),
        (["calibrate", str(tmp / "rec.jsonl"), "--config", w("nan.toml", "[mass]\npayload_kg = nan\n")],
         "mass.payload_kg"),
    ]


def _run_cli(argv: list[str]) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *argv], capture_output=True, text=True, timeout=60)


def test_cli_config_errors_one_line_exit_2(tmp_path):
    cases = _cli_cases(tmp_path)
    with ThreadPoolExecutor(max_workers=4) as pool:
        results = list(pool.map(_run_cli, [argv for argv, _ in cases]))
    failures = []
    for (argv, needle), proc in zip(cases, results):
        lines = proc.stderr.strip().splitlines()
        ok = (proc.returncode == 2 and len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr)
        if not ok:
            failures.append((argv, proc.returncode, proc.stderr[-600:]))
    assert not failures, failures
