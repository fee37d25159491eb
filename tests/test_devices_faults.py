"""The device set's reactions to faults, in one process on a python-can `virtual`
bus with the simulated nodes: implausible values dropped and counted, the frame
recorder still recording once the cycle's thread owns the bus, the valves' fault
reset, a valve that reset mid-run counted as neutral."""

from __future__ import annotations

import dataclasses
import struct
import tomllib

import can
import pytest

from devices.config import ConfigError, default_rig_config, parse_rig_config
from devices.deviceset import DeviceSet, FrameRecorder
from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD, STATE_HOLD
from hil.core.faults import FaultKind
from hil.core.params import default_config
from hil.gateway.process import DeviceSetHardware
from simulated_bus.rig_runner import RigRunner
from simulated_bus.system import wait_for
from tests.helpers import cycle, new_channel, virtual_rig


def _pressure_slot(ds: DeviceSet):
    return next((cob, s) for cob, s in ds._slots.items() if "pa1_pa" in [ds.signal_names[i] for i in s.indices])


def test_a_value_outside_its_signal_range_drops_the_frame_and_is_counted():
    ds = DeviceSet(default_rig_config())
    cob, slot = _pressure_slot(ds)
    n = len(slot.indices)
    scale = slot.codec.pdo.signals[0].scale
    good = struct.pack("<" + "h" * n, *[round(1.0e7 / scale)] * n)           # 100 bar everywhere
    ds._on_tpdo(cob, bytearray(good), 0.0)
    assert slot.arrived and ds.stats.implausible == 0
    before = list(ds.values)
    slot.arrived, ds._got = False, 0
    bad = struct.pack("<" + "h" * n, *([round(1.0e7 / scale)] * (n - 1) + [-32768]))   # -250 bar on the last
    ds._on_tpdo(cob, bytearray(bad), 0.0)
    assert ds.stats.implausible == 1 and not slot.arrived and ds.values == before
    assert "outside its plausible" in ds.stats.last_bad and slot.label in ds.stats.last_bad


def test_signal_min_must_be_below_max():
    from importlib import resources

    text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    bad = text.replace("min = -5.0e5, max = 2.45e7", "min = 2.45e7, max = -5.0e5", 1)
    assert bad != text
    with pytest.raises(ConfigError, match=r"signals\[0\]\.min: .* must be below"):
        parse_rig_config(tomllib.loads(bad))


@pytest.fixture
def started(rig_and_gateway):
    """(rig, runner, device set): conftest's rig_and_gateway, the device set started up."""
    rig, runner, ds, _ = rig_and_gateway
    ds.start_up()
    return rig, runner, ds


def test_recording_goes_on_after_the_cycle_takes_the_bus(tmp_path):
    ch = new_channel("faults")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    path = tmp_path / "inline.blf"
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch), recorder=FrameRecorder(path))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        ds.start_up()
        ds.receive_inline()
        for _ in range(20):
            cycle(ds, (0.1, 0.0, 0.0), STATE_ACTIVE)
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()
    ids = [m.arbitration_id for m in can.LogReader(str(path))]
    assert ids.count(0x080) == 21                      # the priming SYNC + 20 inline cycles
    assert ids.count(0x701) >= 1                       # the master heartbeat, now sent by the cycle
    assert ids.count(0x18E) >= 20                      # TPDOs received inline
    sdo_requests = [i for i in ids if 0x601 <= i <= 0x67F]
    assert len(sdo_requests) >= len(rig.devices)       # start-up's SDO requests (canopen's client) recorded too


def test_reset_faults_sends_the_fault_reset_to_faulted_valves_only(started):
    rig, runner, ds = started
    node = runner.valve_nodes[0]
    node.internal_fault(0x5000)
    assert wait_for(lambda: cycle(ds) and ds.valve_states()["valve1"] == STATE_FAULT_HOLD)
    assert any((f.kind, f.source) == (FaultKind.EMCY, "valve1") and f.detail.startswith("EMCY 0x5000")
               for f in ds.read().faults)
    assert ds.reset_faults() == ["valve1"]
    assert wait_for(lambda: cycle(ds) and ds.valve_states()["valve1"] == STATE_HOLD)
    inp = cycle(ds)
    assert not inp.faults, inp.faults
    assert ds.reset_faults() == []                     # nothing faulted: nothing sent


def _cyc(ds: DeviceSet, u=(0.0, 0.0, 0.0), state=STATE_HOLD):
    """One cycle that tolerates missing frames (a node that reset sends none)."""
    ds.sync()
    ds.wait(0.05)
    inp = ds.read()
    ds.write(u, state)
    return inp


def test_a_valve_that_reset_mid_run_counts_as_neutral_and_asks_for_reinit(started):
    rig, runner, ds = started
    hw = DeviceSetHardware(ds)
    for _ in range(5):
        _cyc(ds, (0.3, 0.0, 0.0), STATE_ACTIVE)
    assert wait_for(lambda: _cyc(ds, (0.3, 0.0, 0.0), STATE_ACTIVE) and ds.valve_states()["valve1"] == STATE_ACTIVE)
    assert not hw.read().valves_neutral
    runner.valve_nodes[0].reset_node()
    assert wait_for(lambda: (_cyc(ds, (0.3, 0.0, 0.0), STATE_ACTIVE), not ds.node_operational("valve1"))[1])
    m = hw.read()
    assert any((f.kind, f.source) == (FaultKind.NMT_STATE, "valve1") for f in m.faults), m.faults
    # its last status word still says ACTIVE, but a node that is not OPERATIONAL has its outputs off
    assert ds.valve_states()["valve1"] == STATE_ACTIVE
    ds.neutral()
    assert wait_for(lambda: _cyc(ds) and hw.read().valves_neutral)
    assert ds.not_operational() == ["valve1"]
    hw2 = DeviceSetHardware(ds, reopen=lambda: (_ for _ in ()).throw(RuntimeError("not in this test")))
    assert hw2.reset_faults().startswith("re-initialising valve1")
    first = ds.read().faults[0]
    assert ds.lost is not None and (first.kind, first.source) == (FaultKind.BUS_LOST, rig.bus.channel)
    assert "valve1 not OPERATIONAL" in first.detail


def test_rig_with_ranges_round_trips_through_dataclasses():
    rig = default_rig_config()
    sig = next(s for d in rig.devices for p in d.tpdos for s in p.signals if s.name == "ps_pa")
    assert (sig.min, sig.max) == (-5.0e5, 2.45e7)
    assert dataclasses.replace(sig, min=0.0).min == 0.0


def test_a_frame_stamped_before_this_cycles_sync_is_not_this_cycles_input():
    import time

    ds = DeviceSet(default_rig_config())
    cob, slot = _pressure_slot(ds)
    n = len(slot.indices)
    scale = slot.codec.pdo.signals[0].scale
    frame = bytearray(struct.pack("<" + "h" * n, *[round(1.0e7 / scale)] * n))
    ds._sync_wall, ds._reading_done = time.time(), False     # as sync() leaves them
    ds._on_tpdo(cob, frame, ds._sync_wall - 0.0013)       # answered the SYNC before, arrived after its read
    assert not slot.arrived and ds.stats.late_tpdos == 1
    assert ds.values[slot.indices[0]] == pytest.approx(1.0e7, rel=1e-4)   # still the newest reading
    ds._on_tpdo(cob, frame, ds._sync_wall + 0.0004)       # this cycle's answer
    assert slot.arrived and ds.stats.late_tpdos == 1
    slot.arrived, ds._got = False, 0
    ds._on_tpdo(cob, frame, ds._sync_wall - 3600.0)       # a clock an hour off: not judged by it
    assert slot.arrived
