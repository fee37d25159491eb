"""The device layer over kernel SocketCAN: the gateway's DeviceSet in this process,
the simulated CANopen devices in a ``hil rig --rig FILE`` process, both on vcan0
through python-can's ``socketcan`` interface (the rig file's bus section says
``interface = "socketcan"``, ``channel = "vcan0"``; no socketcand anywhere).

SDO start-up (identity checked), NMT, heartbeats, EMCY, the CiA 408 valve state
machine, and the PDO bytes on the wire decoded and encoded. One rig process for the
module (tens of seconds to start in the guest); every test starts the devices up
afresh (NMT pre-operational, SDO configuration, NMT start), so none relies on another.
"""

from __future__ import annotations

import dataclasses
import time

import can
import pytest
from vcan_support import CHANNEL, START_TIMEOUT_S, guest_rig_text, ip_link

from devices.config import load_rig_config
from devices.deviceset import DeviceSet
from devices.node import DeviceError
from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD, STATE_HOLD
from hil.core.faults import FaultKind
from simulated_bus.proc import python_cmd, run_process

pytestmark = pytest.mark.vcan


def wait_for(cond, timeout_s: float = 20.0, poll_s: float = 0.01) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())


def _heartbeat_heard(node_id: int, timeout_s: float = 30.0) -> bool:
    with can.Bus(interface="socketcan", channel=CHANNEL,
                 can_filters=[{"can_id": 0x700 + node_id, "can_mask": 0x7FF, "extended": False}]) as bus:
        return bus.recv(timeout_s) is not None


@pytest.fixture(scope="module")
def rig_proc(tmp_path_factory):
    path = tmp_path_factory.mktemp("vcan-rig") / "rig.toml"
    path.write_text(guest_rig_text(), encoding="utf-8")
    with run_process(python_cmd("-m", "hil", "rig", "--rig", str(path)), r"hil rig: \d+ simulated devices on socketcan",
                     start_timeout=START_TIMEOUT_S) as proc:
        yield proc, load_rig_config(path)


@pytest.fixture
def ds(rig_proc):
    proc, rig = rig_proc
    assert proc.alive(), proc.lines[-5:]
    d = DeviceSet(rig)
    try:
        d.open()
        yield d
    finally:
        d.close()


@pytest.fixture
def listener():
    bus = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        yield bus
    finally:
        bus.shutdown()


def cycle(d: DeviceSet, u=(0.0, 0.0, 0.0), state=STATE_HOLD, timeout_s: float = 2.0):
    d.sync()
    ok = d.wait(timeout_s)
    inp = d.read()
    d.write(u, state)
    return ok, inp


def test_sdo_start_up_and_every_tpdo_per_sync(ds):
    ds.start_up()
    results = [cycle(ds) for _ in range(20)]
    assert sum(ok for ok, _ in results) >= 18, [r[1].missing for r in results if not r[0]][:3]
    inp = results[-1][1]
    assert 1.1 < inp.values["q1_rad"] < 2.7 and 0.0 < inp.values["q3_m"] < 0.2
    assert 0.0 < inp.values["ps_pa"] < 2.45e7
    assert ds.valve_states() == {"valve1": STATE_HOLD, "valve2": STATE_HOLD, "valve3": STATE_HOLD}
    assert ds.stats.bad_frames == 0 and ds.stats.unknown_ids == 0 and ds.stats.foreign_frames == 0


def test_a_wrong_identity_is_refused_over_sdo_naming_the_device(rig_proc):
    _, rig = rig_proc
    enc = rig.device("encoder2")
    wrong = dataclasses.replace(enc, identity=dataclasses.replace(enc.identity, product_code=0xBAD))
    d = DeviceSet(dataclasses.replace(rig, devices=tuple(wrong if x.name == "encoder2" else x for x in rig.devices)))
    try:
        d.open()
        with pytest.raises(DeviceError, match=r"devices\.encoder2\.identity\.product_code: node 12 reports"):
            d.start_up()
    finally:
        d.close()


def test_nmt_stop_and_reset_node_are_seen_in_the_heartbeats(ds, listener):
    ds.start_up()
    assert cycle(ds)[0]
    node = ds.rig.device("encoder2").node_id
    listener.send(can.Message(arbitration_id=0x000, data=bytes((0x02, node)), is_extended_id=False))   # NMT stop
    assert wait_for(lambda: any((f.kind, f.source, f.detail) == (FaultKind.NMT_STATE, "encoder2",
                                                                 "left OPERATIONAL: STOPPED")
                                for f in cycle(ds)[1].faults))
    listener.send(can.Message(arbitration_id=0x000, data=bytes((0x81, node)), is_extended_id=False))   # reset node
    assert wait_for(lambda: any((f.kind, f.source, f.detail) == (FaultKind.NMT_STATE, "encoder2",
                                                                 "reset (boot-up message) mid-run")
                                for f in cycle(ds)[1].faults))
    assert wait_for(lambda: "encoder2" in ds.not_operational())
    assert ds.node_operational("encoder1")


def test_valve_state_machine_active_hold_setpoint_timeout_and_fault_reset(ds, listener):
    ds.start_up()
    ds.receive_inline()                                  # as the loop runs it: the cycle's thread owns the socket
    # each valve follows its own setpoint once it is ACTIVE; the two need not get there in the
    # same cycle in the emulated guest (valve2's spool was seen still 0.0 one cycle after valve1's)
    def both_follow() -> bool:
        v = cycle(ds, (0.3, -0.3, 0.0), STATE_ACTIVE)[1].values
        return v["spool1"] > 0.2 and v["spool2"] < -0.2

    assert wait_for(both_follow)
    assert ds.valve_states()["valve1"] == STATE_ACTIVE and ds.valve_states()["valve2"] == STATE_ACTIVE
    assert wait_for(lambda: abs(cycle(ds, (0.3, -0.3, 0.0), STATE_HOLD)[1].values["spool1"]) < 0.01)
    assert ds.valve_states()["valve1"] == STATE_HOLD
    # SYNC and master heartbeat go on, the setpoints stop: the valves' setpoint watchdog trips
    cycle(ds, (0.3, 0.0, 0.0), STATE_ACTIVE)

    def sync_only() -> dict:
        ds.sync()
        ds.wait(0.2)
        return ds.read().values

    assert wait_for(lambda: sync_only() is not None and ds.valve_states()["valve1"] == STATE_FAULT_HOLD)
    assert wait_for(lambda: any(f.kind is FaultKind.EMCY and f.detail.startswith("EMCY 0x8250")
                                for f in cycle(ds)[1].faults))
    assert "valve1" in ds.reset_faults()                 # CiA 408 fault reset (control word bit 3)
    assert wait_for(lambda: cycle(ds)[1] is not None and ds.valve_states()["valve1"] == STATE_HOLD)


def test_master_heartbeat_lost_valves_fault_hold_and_emcy(ds):
    ds.start_up()
    for _ in range(3):
        cycle(ds, (0.2, 0.2, 0.2), STATE_ACTIVE)
    ds._hb_task.stop()                                   # the master's heartbeat stops, RPDOs go on
    assert wait_for(lambda: cycle(ds, (0.2, 0.2, 0.2), STATE_ACTIVE)[0] is not None
                    and set(ds.valve_states().values()) == {STATE_FAULT_HOLD})

    def neutral_and_reported() -> bool:
        inp = cycle(ds)[1]
        return (all(abs(inp.values[f"spool{i}"]) < 0.01 for i in (1, 2, 3))
                and any(f.kind is FaultKind.EMCY and f.detail.startswith("EMCY 0x8130") for f in inp.faults))

    assert wait_for(neutral_and_reported)


def test_pdo_bytes_on_the_wire_decode_and_encode(ds, listener):
    ds.start_up()
    ds.receive_inline()
    for _ in range(5):
        cycle(ds, (0.25, -0.5, 0.0), STATE_ACTIVE)
    end = time.monotonic() + 1.0
    while time.monotonic() < end and listener.recv(0.05) is not None:   # drain (heartbeats never stop)
        pass
    ok, inp = cycle(ds, (0.25, -0.5, 0.0), STATE_ACTIVE)
    assert ok
    frames: dict[int, list[bytes]] = {}
    end = time.monotonic() + 1.0                         # this cycle's frames, and any the guest's rig sent late
    while time.monotonic() < end and (m := listener.recv(0.1)) is not None:
        frames.setdefault(m.arbitration_id, []).append(bytes(m.data))
    for v, u in zip(ds.valves, (0.25, -0.5, 0.0)):       # RPDOs: the bytes our encoder promises
        assert v.encode_command(STATE_ACTIVE, u) in frames[v.dev.rpdos[0].cob_id]
    for slot_cob, slot in ds._slots.items():             # TPDOs: a frame the listener saw decodes to what we read
        def matches(data: bytes, slot=slot) -> bool:
            return all(inp.values[name] == pytest.approx(value, rel=1e-9, abs=1e-12)
                       for name, value in zip(slot.codec.names, slot.codec.decode(data)))
        seen = frames.get(slot_cob, [])
        assert any(matches(d) for d in seen), (hex(slot_cob), [slot.codec.decode(d) for d in seen[:3]],
                                               {n: inp.values[n] for n in slot.codec.names})


def test_send_on_a_downed_interface_marks_the_bus_lost_not_raised(ds, rig_proc):
    ds.start_up()
    ds.receive_inline()
    assert cycle(ds)[0]
    ip_link("down")
    try:
        ds.sync()                                        # can.CanOperationError inside: caught, bus marked lost
        assert ds.lost is not None and ds.lost.startswith("send: ") and "Network is down" in ds.lost, ds.lost
        faults = ds.read().faults
        assert (faults[0].kind, faults[0].source) == (FaultKind.BUS_LOST, CHANNEL), faults
        assert faults[0].text.startswith(f"bus {CHANNEL}: connection lost (send: ")
        ds.write((0.0, 0.0, 0.0), STATE_HOLD)            # no raise either; nothing sent
    finally:
        ip_link("up")
    assert _heartbeat_heard(rig_proc[1].devices[0].node_id), "the rig did not come back after the link came up"
