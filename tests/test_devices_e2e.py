"""Drivers (DeviceSet) against the simulated CANopen nodes (RigRunner) on a python-can
`virtual` bus in one process: start-up, SYNC cycles, valve watchdogs, bad frames,
recording. Waits are bounded polls on conditions, not timing assertions. The
``rig_and_gateway`` fixture is in tests/conftest.py.
"""

from __future__ import annotations

import dataclasses
import math
import time

import can
import pytest

from devices.deviceset import DeviceSet, FrameRecorder
from devices.node import DeviceError
from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD, STATE_HOLD
from hil.core.faults import FaultKind
from hil.core.params import default_config
from simulated_bus.rig_runner import RigRunner
from simulated_bus.system import wait_for
from tests.helpers import cycle, new_channel, virtual_rig


def test_start_up_and_a_full_sync_cycle(rig_and_gateway):
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    assert all(n.operational for n in runner.nodes)
    for _ in range(5):
        inp = cycle(ds)
    assert inp.missing == {} and inp.faults == ()
    m = default_config().manipulator
    x = runner.x
    v = inp.values
    rad_per_count = 2 * math.pi / m.encoder_counts_per_rev
    assert v["q1_rad"] == pytest.approx(x[0], abs=2 * rad_per_count)
    assert v["q2_rad"] == pytest.approx(x[1], abs=2 * rad_per_count)
    assert v["q3_m"] == pytest.approx(x[2], abs=8 * m.pot_noise_m + 1e-5)
    for i, name in enumerate(("pa1_pa", "pb1_pa", "pa2_pa", "pb2_pa", "pa3_pa", "pb3_pa")):
        assert v[name] == pytest.approx(x[6 + i], abs=8 * m.pressure_noise_pa + 2e3)
    assert v["ps_pa"] == pytest.approx(m.supply_pa, abs=8 * m.pressure_noise_pa + 2e3)
    assert ds.valve_states() == {"valve1": STATE_HOLD, "valve2": STATE_HOLD, "valve3": STATE_HOLD}
    assert ds.stats.bad_frames == 0 and ds.stats.unknown_ids == 0


def test_active_valve_follows_its_setpoint_and_holds_neutral_otherwise(rig_and_gateway):
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    for _ in range(3):
        cycle(ds, (0.25, -0.5, 0.0), STATE_ACTIVE)
    assert wait_for(lambda: runner.valve_nodes[1].state == STATE_ACTIVE)
    assert runner.valve_nodes[0].command == pytest.approx(0.25, abs=1 / 16384)
    assert runner.valve_nodes[1].command == pytest.approx(-0.5, abs=1 / 16384)
    cycle(ds, (0.25, -0.5, 0.0), STATE_HOLD)
    assert wait_for(lambda: runner.valve_nodes[0].state == STATE_HOLD)
    assert runner.valve_nodes[0].command == 0.0


def test_wrong_identity_is_refused_naming_the_device():
    ch = new_channel("e2e")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    enc = rig.device("encoder2")
    wrong = dataclasses.replace(enc, identity=dataclasses.replace(enc.identity, vendor_id=0xBAD))
    gw_rig = dataclasses.replace(rig, devices=tuple(wrong if d.name == "encoder2" else d for d in rig.devices))
    ds = DeviceSet(gw_rig, bus=can.Bus(interface="virtual", channel=ch))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        with pytest.raises(DeviceError, match=r"devices\.encoder2\.identity\.vendor_id: node 12 reports "
                                              r"0x000004D2, configured 0x00000BAD"):
            ds.start_up()
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()


def test_valve_goes_neutral_when_the_master_heartbeat_stops(rig_and_gateway):
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    for _ in range(3):
        cycle(ds, (0.3, 0.3, 0.3), STATE_ACTIVE)
    assert wait_for(lambda: all(v.command == pytest.approx(0.3, abs=1e-3) for v in runner.valve_nodes))
    ds._hb_task.stop()                       # the master's heartbeat stops, RPDOs go on
    end = time.monotonic() + 3.0
    while time.monotonic() < end and not all(v.state == STATE_FAULT_HOLD for v in runner.valve_nodes):
        cycle(ds, (0.3, 0.3, 0.3), STATE_ACTIVE)
        time.sleep(0.002)
    assert all(v.state == STATE_FAULT_HOLD for v in runner.valve_nodes)
    assert all(v.command == 0.0 for v in runner.valve_nodes)
    assert all(v.emcy_sent == [0x8130] for v in runner.valve_nodes)
    assert wait_for(lambda: ds.stats.emcy >= 3)
    faults = cycle(ds).faults
    emcy = [f for f in faults if (f.kind, f.source) == (FaultKind.EMCY, "valve1")]
    assert emcy and emcy[0].text.startswith("devices.valve1: EMCY 0x8130 (life guard or heartbeat error)"), faults
    state = [f for f in faults if (f.kind, f.source) == (FaultKind.VALVE_FAULT, "valve1")]
    assert state and state[0].detail == "valve in FAULT_HOLD (master heartbeat lost)", faults


def test_valve_goes_neutral_when_setpoints_stop(rig_and_gateway):
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    for _ in range(3):
        cycle(ds, (0.2, 0.0, 0.0), STATE_ACTIVE)
    assert wait_for(lambda: runner.valve_nodes[0].state == STATE_ACTIVE)
    # SYNCs go on, RPDOs stop: the heartbeat is fine, the setpoint watchdog trips
    assert wait_for(lambda: runner.valve_nodes[0].state == STATE_FAULT_HOLD, 3.0)
    assert runner.valve_nodes[0].emcy_sent == [0x8250]
    assert runner.valve_nodes[0].command == 0.0


def test_bad_frames_are_counted_and_the_cycle_goes_on(rig_and_gateway):
    rig, runner, ds, ch = rig_and_gateway
    ds.start_up()
    cycle(ds)
    inj = can.Bus(interface="virtual", channel=ch)
    try:
        before = dataclasses.replace(ds.stats)
        inj.send(can.Message(arbitration_id=0x18B, data=b"\x01\x02", is_extended_id=False))    # wrong DLC
        inj.send(can.Message(arbitration_id=0x123, data=b"\x00" * 8, is_extended_id=False))    # unknown id
        inj.send(can.Message(arbitration_id=0x1ABCDE, data=b"", is_extended_id=True))          # unknown, extended
        inj.send(can.Message(arbitration_id=0x70B, data=b"\x42", is_extended_id=False))        # bad NMT state
        inj.send(can.Message(arbitration_id=0x08B, data=b"\x00\x81", is_extended_id=False))    # EMCY, wrong DLC
        assert wait_for(lambda: ds.stats.bad_frames - before.bad_frames >= 3)
        assert wait_for(lambda: ds.stats.unknown_ids - before.unknown_ids >= 2)
        assert ds.stats.bad_frames - before.bad_frames == 3
        assert ds.stats.unknown_ids - before.unknown_ids == 2
        inp = cycle(ds)
        assert inp.missing == {}
        assert math.isfinite(inp.values["q1_rad"])
    finally:
        inj.shutdown()


def test_boot_up_mid_run_is_a_fault(rig_and_gateway):
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    cycle(ds)
    runner.valve_nodes[2].node.nmt.send_command(0x81)    # the valve resets: boot-up message
    assert wait_for(lambda: any((f.kind, f.source, f.detail) == (FaultKind.NMT_STATE, "valve3",
                                                                 "reset (boot-up message) mid-run")
                                for f in ds.read().faults))


@pytest.mark.parametrize("suffix", [".asc", ".blf", ".log"])
def test_recording_keeps_every_frame(tmp_path, suffix):
    ch = new_channel("e2e")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    path = tmp_path / f"rec{suffix}"
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch), recorder=FrameRecorder(path))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        ds.start_up()
        for _ in range(20):
            cycle(ds, (0.1, 0.0, 0.0), STATE_ACTIVE)
    finally:
        ds.close()          # stops the recorder: everything queued is written
        runner.stop()
        for b in buses:
            b.shutdown()
    recorded = list(can.LogReader(str(path)))
    ids = [m.arbitration_id for m in recorded]
    assert ids.count(0x080) == 21                      # every SYNC: start-up's priming one + 20 cycles
    assert ids.count(0x215) == 21                      # every RPDO to valve 1 (start-up writes neutral once)
    assert ids.count(0x18E) >= 20 and ids.count(0x197) >= 20    # TPDOs received
    assert len(recorded) == ds.recorder.count
