"""The gateway's reaction to each CAN-side fault, judged in virtual time (issue 22, item 5).

The whole product runs on one simulated clock (hil.tools.sim_system): the real ControlLoop,
DeviceSet (SDO start-up, NMT, SYNC, heartbeats, EMCY, PDOs), the simulated CANopen devices, the
rig, the wire at 1 Mbit/s and the MRU feed. Nothing here depends on the machine's speed, so the
expectations are exact: the cycle at which the fault is detected (counted from the cycle in
which it starts), the wire time from which every valve RPDO carries neutral, and the fault
record. Excursions (the true tool point's largest distance from its target between the fault
and the safe state) are held to issue 17's bounds (docs/faults.md). Seed 11, fault at t = 2.5 s
(compensating since 0.1 s, the loop's ramp over by 1.1 s, the platform's ramp-in by 1 s:
sim_faults_support.CFG).
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from sim_faults_support import CFG, run_fault

from devices.config import default_rig_config
from hil.core.errors import ConfigError
from hil.core.params import load_config
from hil.tools.fault_schedule import Event, parse_schedule
from hil.tools.sim_system import SimSystem

N = CFG.loop.missing_cycles_fault          # 50 cycles: a silent input is a fault
ONSET, RUN = 2.5, 3.5
ENC2, POT3, PRESS2 = 0x18C, 0x18D, 0x28E


def _took(r) -> int:
    """Cycles from the onset's cycle to the safe state's. The onset falls at some phase of its
    cycle: before that cycle's TPDO is on the wire the cycle already misses it (one fewer)."""
    return r.safe_cycle - r.onset_cycle


def _rx_to_neutral_s(r) -> float:
    """From the safe state's cycle to the last valve's first neutral RPDO on the wire (s)."""
    return r.neutral_wire_s - r.safe_s


@pytest.fixture(scope="module")
def silent():
    return run_fault([Event(ONSET, "rig", {"op": "silent", "device": "encoder2"})], ONSET, RUN)


def test_a_silent_encoder_is_a_fault_after_exactly_missing_cycles_fault_cycles(silent):
    r = silent
    assert (r.fault_kind, r.fault_source) == ("input_silent", "encoder2 TPDO1")
    assert _took(r) in (N - 1, N)
    # the valves' RPDOs of the safe state's own cycle carry neutral, on the wire within the cycle
    assert 0.0 < _rx_to_neutral_s(r) < 1.0 / 500
    assert [e["event"] for e in r.events] == ["safe_state", "safe_state_confirmed"]
    assert r.excursion_mm <= 1.0 and r.bad_commands == 0      # issue 17: sensor_silent <= 1 mm


def test_all_tpdos_of_one_id_dropped_is_the_same_fault_one_cycle_sooner():
    """The drop starts before cycle 0's TPDO is on the wire: that cycle already misses it."""
    r = run_fault([Event(ONSET, "bus", {"op": "drop", "cob_id": ENC2, "share": 1.0})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("input_silent", "encoder2 TPDO1")
    assert _took(r) in (N - 1, N)
    assert r.excursion_mm <= 3.0                              # issue 17: tpdo_drop_all <= 3 mm
    assert r.system.channel.dropped_by_rule > 0


def test_a_wrong_dlc_is_a_bad_frame_so_the_input_is_silent():
    r = run_fault([Event(ONSET, "bus", {"op": "dlc", "cob_id": ENC2, "dlc": 2})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("input_silent", "encoder2 TPDO1")
    assert _took(r) in (N - 1, N)
    assert r.system.ds.stats.bad_frames >= N - 1 and "DLC 2" in r.system.ds.stats.last_bad
    assert r.excursion_mm <= 2.0                              # issue 17: wrong_dlc <= 2 mm


def test_tpdos_held_past_their_cycle_are_late_and_the_input_goes_silent():
    """Held until 0.15 ms before the next SYNC: each misses its own read and is there before the
    next SYNC, so it is never this cycle's input (counted late), and after N cycles that is a fault."""
    r = run_fault([Event(ONSET, "bus", {"op": "delay", "cob_id": POT3, "before_sync_ms": 0.15})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("input_silent", "pot3 TPDO1")
    assert _took(r) in (N, N + 1)
    st = r.system.ds.stats
    assert st.late_tpdos >= N and st.missing_tpdos >= N


def test_a_share_of_dropped_tpdos_is_held_not_a_fault():
    r = run_fault([Event(ONSET, "bus", {"op": "drop", "cob_id": PRESS2, "share": 0.3, "seed": 1})], ONSET, RUN)
    assert r.safe_cycle is None and r.system.loop.mode == "compensate"
    rule = r.system.channel.faults.rules[("vcan0", PRESS2)]
    cycles = r.system.loop._k - r.onset_cycle
    assert cycles <= rule.matched <= cycles + 4      # + the onset cycle's own and the stop's three neutral cycles
    assert 0.2 * cycles < rule.dropped < 0.4 * cycles
    assert r.system.loop.stats.degraded >= rule.dropped // 2
    normal = run_fault([], ONSET, RUN)                          # the same seed, no fault: the same window
    assert r.excursion_mm <= 2 * normal.excursion_mm            # issue 17: <= 2x the normal error


def test_garbage_of_the_wrong_length_on_a_known_id_is_counted_not_used():
    r = run_fault([Event(ONSET, "bus", {"op": "garbage", "cob_id": PRESS2, "count": 50, "rate_hz": 500,
                                        "dlc": 3, "seed": 3})], ONSET, RUN)
    assert r.safe_cycle is None
    st = r.system.ds.stats
    assert st.bad_frames == 50 and st.last_bad == "PDO 0x28E: DLC 3 != 6"


def test_a_valve_emcy_is_the_safe_state_in_the_same_cycle():
    r = run_fault([Event(ONSET, "rig", {"op": "emcy", "device": "valve2", "code": 0x5000})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("emcy", "valve2")
    assert _took(r) in (0, 1)
    assert 0.0 < _rx_to_neutral_s(r) < 1.0 / 500


def test_a_valve_reset_mid_run_is_the_safe_state_at_the_next_cycle():
    r = run_fault([Event(ONSET, "rig", {"op": "reset", "device": "valve2"})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("nmt_state", "valve2")
    assert _took(r) in (0, 1)


def test_reset_then_compensate_recovers_after_the_fault_ends():
    sched = [Event(ONSET, "rig", {"op": "silent", "device": "encoder2"}),
             Event(ONSET + 0.5, "rig", {"op": "resume", "device": "encoder2"}),
             Event(ONSET + 0.6, "operator", {"command": "reset"}),
             Event(ONSET + 0.7, "operator", {"command": "mode", "mode": "compensate"})]
    r = run_fault(sched, ONSET, ONSET + 5.0)
    s = r.system
    assert [e["event"] for e in r.events] == ["safe_state", "safe_state_confirmed", "reset_requested", "reset"]
    assert s.loop.mode == "compensate" and not s.loop.safe
    assert all(a["answer"].get("ok", a["answer"].get("accepted")) for a in s.applied)


def test_a_flood_of_unknown_ids_at_capacity_is_counted_not_a_fault():
    r = run_fault([Event(ONSET, "bus", {"op": "flood", "rate_hz": "capacity", "duration_s": 0.5, "seed": 2})],
                  ONSET, RUN)
    s = r.system
    assert r.safe_cycle is None and s.loop.mode == "compensate"
    assert s.ds.stats.unknown_ids == s.channel.injected > 0 and s.loop.stats.incomplete == 0


def test_a_sync_from_another_master_is_a_named_fault():
    r = run_fault([Event(ONSET, "bus", {"op": "garbage", "cob_id": 0x080, "count": 1, "rate_hz": 500, "dlc": 0,
                                        "seed": 3})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("foreign_master", "0x080")
    assert _took(r) in (0, 1)
    assert [e["event"] for e in r.events] == ["foreign_frames", "safe_state", "safe_state_confirmed"]


def test_the_gateway_bus_lost_is_the_safe_state_at_once_and_the_devices_come_back():
    r = run_fault([Event(ONSET, "bus", {"op": "down"})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("bus_lost", "vcan0")
    assert _took(r) in (0, 1)
    assert [e["event"] for e in r.events] == ["bus_lost", "safe_state", "bus_back", "safe_state_confirmed"]
    assert r.system.hw.reopened == 1 and r.system.loop.safe      # latched until the operator's reset


def test_a_silent_valve_is_the_safe_state_never_confirmed():
    """Its status TPDO is an input too: silent after N cycles; nothing says it is neutral."""
    r = run_fault([Event(ONSET, "rig", {"op": "silent", "device": "valve1", "what": "all"})], ONSET, RUN)
    assert (r.fault_kind, r.fault_source) == ("input_silent", "valve1 TPDO1")
    assert _took(r) in (N - 1, N)
    assert [e["event"] for e in r.events] == ["safe_state"] and not r.system.loop.safe_confirmed


# --------------------------------------------------------------------------- determinism
def _trace(seed: int, schedule=()) -> str:
    """The trace of 1.5 s with the shipped configuration (as ``hil sim --can`` runs it)."""
    return SimSystem(load_config(), seed=seed, schedule=schedule, keep_samples=False).run(1.5)["trace_sha256"]


def test_the_same_seed_gives_a_bit_identical_trace_and_another_seed_another():
    sched = [Event(0.5, "bus", {"op": "drop", "cob_id": PRESS2, "share": 0.5, "seed": 4}),
             Event(1.0, "rig", {"op": "emcy", "device": "valve1", "code": 0x5000})]
    a, b = _trace(5, sched), _trace(5, sched)
    assert a == b
    assert _trace(6, sched) != a
    out = subprocess.run([sys.executable, "-m", "hil", "sim", "--can", "--duration", "1.5", "--seed", "5",
                          "--json"], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["trace_sha256"] == _trace(5)


# --------------------------------------------------------------------------- the schedule file
RIG = default_rig_config()


@pytest.mark.parametrize("doc, field", [
    ({"event": [{"t_s": 1.0, "bus": {"op": "drop", "cob_id": 0x900}}]}, "event[0].bus: cob_id"),
    ({"event": [{"t_s": -1.0, "bus": {"op": "clear"}}]}, "event[0].t_s"),
    ({"event": [{"t_s": 1.0}]}, "event[0]: needs exactly one"),
    ({"event": [{"t_s": 1.0, "rig": {"op": "silent", "device": "encoder9"}}]}, "event[0].rig: device"),
    ({"event": [{"t_s": 1.0, "operator": {"command": "mode", "mode": "fly"}}]}, "event[0].operator: mode"),
    ({"event": [{"t_s": 1.0, "mru": {"mode": "explode"}}]}, "event[0].mru"),
    ({"event": [{"t_s": 1.0, "bus": {"op": "clear"}, "rig": {"op": "resume", "device": "pot3"}}]},
     "event[0]: needs exactly one"),
    ({"events": []}, "events: unknown table"),
])
def test_a_bad_schedule_entry_is_one_line_naming_it(doc, field):
    with pytest.raises(ConfigError) as e:
        parse_schedule(doc, RIG, "f.toml")
    assert str(e.value).startswith(f"f.toml: {field}") and "\n" not in str(e.value)


def test_hil_sim_faults_bad_file_exits_2_with_one_line(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('[[event]]\nt_s = 1.0\nbus = { op = "drop", cob_id = 4096 }\n')
    out = subprocess.run([sys.executable, "-m", "hil", "sim", "--can", "--faults", str(p)], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and out.stderr.strip().count("\n") == 0 and "event[0].bus: cob_id" in out.stderr
