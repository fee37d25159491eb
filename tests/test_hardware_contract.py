"""The contract between the loop and its hardware (issue 12, item 4): the fault record
(hil.core.faults), the Hardware protocol naming every call the loop makes, the signal
vocabulary spelled once (hil.core.signals) and the valve's signals found by object.
"""

from __future__ import annotations

import ast
import dataclasses
from pathlib import Path

import pytest

from devices.config import VALVE_SPOOL_ACTUAL, VALVE_STATUS_WORD, default_rig_config
from devices.valve import ValveDriver
from hil.core.faults import DEVICE_KINDS, Fault, FaultKind
from hil.core.signals import INPUTS, JOINTS, REQUIRED_INPUTS, SENSOR_READINGS, SPOOL_COMMANDS
from hil.gateway.loop import Hardware
from tests.helpers import Harness

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("fault, text", [
    (Fault("pot3", FaultKind.HEARTBEAT_LOST, "heartbeat silent for more than 300 ms", 1.0),
     "devices.pot3: heartbeat silent for more than 300 ms"),
    (Fault("valve1", FaultKind.NMT_STATE, "reset (boot-up message) mid-run", 1.0),
     "devices.valve1: reset (boot-up message) mid-run"),
    (Fault("valve2", FaultKind.EMCY, "EMCY 0x5000 (device hardware)", 1.0), "devices.valve2: EMCY 0x5000 (device hardware)"),
    (Fault("valve3", FaultKind.VALVE_FAULT, "valve in FAULT_HOLD (setpoint timeout)", 1.0),
     "devices.valve3: valve in FAULT_HOLD (setpoint timeout)"),
    (Fault("vcan0", FaultKind.BUS_LOST, "connection lost (send: down)", 1.0), "bus vcan0: connection lost (send: down)"),
    (Fault("0x080", FaultKind.FOREIGN_MASTER, "SYNC 0x080 from someone else", 1.0),
     "another master on the bus: SYNC 0x080 from someone else"),
    (Fault("encoder1 TPDO1", FaultKind.INPUT_SILENT, "silent for 10 ms (>= 5 cycles)", 1.0),
     "encoder1 TPDO1: silent for 10 ms (>= 5 cycles)"),
    (Fault("q2_rad", FaultKind.INPUT_NONFINITE, "not finite for 10 ms (>= 5 cycles)", 1.0),
     "q2_rad: not finite for 10 ms (>= 5 cycles)"),
    (Fault("q3_m", FaultKind.JOINT_LIMIT, "q = 0.1900 within 0.01 of its limits [0.0, 0.2]", 1.0),
     "joint 3: q = 0.1900 within 0.01 of its limits [0.0, 0.2]"),
    (Fault("mru", FaultKind.MRU_STALE, "feed stale (60 ms > 50 ms)", 1.0), "mru: feed stale (60 ms > 50 ms)"),
])
def test_a_fault_reads_as_the_text_published_before_it_was_a_record(fault: Fault, text: str) -> None:
    assert fault.text == str(fault) == text
    assert fault.as_dict() == {"kind": fault.kind.value, "source": fault.source, "detail": fault.detail, "t_s": 1.0,
                               "text": text}
    assert fault.event_fields() == {"fault": text, "fault_kind": fault.kind.value, "fault_source": fault.source}


def test_fault_kinds_are_json_strings_and_records_are_immutable() -> None:
    assert all(isinstance(k.value, str) and k == k.value for k in FaultKind)
    assert DEVICE_KINDS <= set(FaultKind)
    f = Fault("mru", FaultKind.MRU_STALE, "feed stale", 0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        f.kind = FaultKind.EMCY  # type: ignore[misc]


class _Recorder:
    """Hardware that records every attribute the loop takes from it (getattr with a
    default included), delegating to the simulated rig."""

    def __init__(self, inner) -> None:
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "taken", set())

    def __getattribute__(self, name: str):
        if name in ("_inner", "taken") or name.startswith("__"):
            return object.__getattribute__(self, name)
        object.__getattribute__(self, "taken").add(name)
        return getattr(object.__getattribute__(self, "_inner"), name)


def test_the_hardware_protocol_names_every_call_the_loop_makes() -> None:
    declared = {n for n, v in vars(Hardware).items() if callable(v) and not n.startswith("_")}
    assert declared == {"start_cycle", "wait_inputs", "read", "write", "reset_faults"}
    h = Harness()
    rec = _Recorder(h.hw)
    h.loop.hw = rec
    h.run(0.1)
    h.loop.command("mode", {"mode": "hold"})
    h.run(0.1)
    h.hw.faults = (Fault("valve2", FaultKind.EMCY, "EMCY 0x5000 (device hardware)", 0.0),)
    h.loop.cycle()
    assert h.loop.safe
    h.loop.command("reset", {})
    h.hw.faults = ()
    h.loop.cycle()
    assert not h.loop.safe
    assert rec.taken == declared          # every call the loop makes is declared, and each is made
    assert next(e for e in h.health if e["event"] == "reset_requested")["devices"] == "no device reset"


def test_the_valve_signals_are_found_by_their_object_not_their_place() -> None:
    rig = default_rig_config()
    for d in rig.devices:
        if d.profile != "cia408":
            continue
        drv = ValveDriver(d)
        assert drv.status_signal == d.signal_at(VALVE_STATUS_WORD).name
        assert drv.spool_signal == d.signal_at(VALVE_SPOOL_ACTUAL).name
    v1 = rig.device("valve1")
    renamed = dataclasses.replace(v1, tpdos=(dataclasses.replace(v1.tpdos[0], signals=tuple(
        dataclasses.replace(s, name=f"v1_{s.name}") for s in v1.tpdos[0].signals)),))
    drv = ValveDriver(renamed)
    assert (drv.status_signal, drv.spool_signal) == ("v1_status1", "v1_spool1")
    with pytest.raises(KeyError, match=r"devices.encoder1: no PDO maps 0x6041:0"):
        rig.device("encoder1").signal_at(VALVE_STATUS_WORD)


def test_the_vocabulary_is_one_and_the_shipped_rig_maps_it() -> None:
    assert set(INPUTS) == set(SENSOR_READINGS) == {*REQUIRED_INPUTS, "ps_pa"} and len(INPUTS) == 10
    assert INPUTS[:3] == JOINTS
    rig = default_rig_config()
    tpdo = {s.name for d in rig.devices for p in d.tpdos for s in p.signals}
    rpdo = {s.name for d in rig.devices for p in d.rpdos for s in p.signals}
    assert set(INPUTS) <= tpdo and set(SPOOL_COMMANDS) <= rpdo


def _spelled(path: Path, names: frozenset[str]) -> list[str]:
    """Lines of ``path`` where a string literal is one of ``names`` (dict keys, i.e. JSON
    field names such as the state sample's ``ps_pa``, left out)."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    keys = {id(k) for node in ast.walk(tree) if isinstance(node, ast.Dict) for k in node.keys if k is not None}
    return [f"{path.relative_to(ROOT)}:{node.lineno} {node.value!r}" for node in ast.walk(tree)
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and node.value in names
            and id(node) not in keys]


def test_the_signal_names_are_spelled_only_in_hil_core_signals() -> None:
    names = frozenset((*INPUTS, *SPOOL_COMMANDS))
    files = [p for pkg in ("devices", "simulated_bus", "hil/gateway", "hil/control", "hil/link", "hil/core")
             for p in sorted((ROOT / pkg).rglob("*.py")) if p != ROOT / "hil/core/signals.py"]
    found = [line for p in files for line in _spelled(p, names)]
    assert found == [], found
