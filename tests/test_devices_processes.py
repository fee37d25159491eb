"""The gateway's device set against the simulated rig in another process, through the
virtual CAN bus (`hil bus`, socketcand protocol) in a third: start-up, SYNC cycles,
the rig process dying, the master heartbeat stopping. (can.logger and can.player
on the same bus: tests/test_vbus.py.) Where the kernel has `vcan0` the same cycle
runs over SocketCAN. Every child process is stopped by its pid, also on failure.
"""

from __future__ import annotations

import signal
from pathlib import Path

import pytest

from devices.config import load_rig_config
from devices.deviceset import DeviceSet, FrameRecorder
from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD, STATE_HOLD
from hil.core.faults import FaultKind
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.system import wait_for
from simulated_bus.vbus_client import run_server_process
from tests.helpers import RIG_READY, rig_file


def cycle(ds: DeviceSet, u=(0.0, 0.0, 0.0), state=STATE_HOLD, timeout_s: float = 2.0):
    ds.sync()
    ok = ds.wait(timeout_s)
    inp = ds.read()
    ds.write(u, state)
    return ok, inp


@pytest.fixture
def bus_and_rig(tmp_path):
    with run_server_process(channels=("vcan0",)) as srv:
        path = rig_file(tmp_path, srv.port)
        with run_process(python_cmd("-m", "hil", "rig", "--rig", str(path)), RIG_READY) as rig_proc:
            yield srv, rig_proc, load_rig_config(path)


def test_start_up_and_cycles_across_processes(bus_and_rig, tmp_path):
    srv, rig_proc, rig = bus_and_rig
    ds = DeviceSet(rig, recorder=FrameRecorder(tmp_path / "cycle.asc"))
    try:
        ds.open()
        ds.start_up()
        results = [cycle(ds, (0.05, 0.0, 0.0), STATE_ACTIVE) for _ in range(50)]
        assert all(ok for ok, _ in results)
        inp = results[-1][1]
        assert inp.faults == () and inp.missing == {}
        assert 1.1 < inp.values["q1_rad"] < 2.7 and 0.0 < inp.values["q3_m"] < 0.2
        assert ds.valve_states()["valve1"] == STATE_ACTIVE
        assert ds.stats.bad_frames == 0
    finally:
        ds.neutral()
        ds.close()
    st = srv.stats()
    assert st["channels"]["vcan0"]["frames"] >= 50 * 12


def test_rig_process_killed_is_seen_as_silent_devices(bus_and_rig):
    srv, rig_proc, rig = bus_and_rig
    ds = DeviceSet(rig)
    try:
        ds.open()
        ds.start_up()
        assert cycle(ds)[0]
        rig_proc.stop(sig=signal.SIGKILL)
        ok, inp = cycle(ds, timeout_s=0.05)
        assert not ok and len(inp.missing) == 8
        assert wait_for(lambda: any(f.kind is FaultKind.HEARTBEAT_LOST for f in cycle(ds, timeout_s=0.01)[1].faults), 30.0)
    finally:
        ds.close()


def test_master_heartbeat_stop_puts_the_valves_in_fault_hold(bus_and_rig):
    srv, rig_proc, rig = bus_and_rig
    ds = DeviceSet(rig)
    try:
        ds.open()
        ds.start_up()
        for _ in range(5):
            cycle(ds, (0.2, 0.2, 0.2), STATE_ACTIVE)
        ds._hb_task.stop()

        def all_in_fault_hold() -> bool:
            cycle(ds, (0.2, 0.2, 0.2), STATE_ACTIVE)
            return set(ds.valve_states().values()) == {STATE_FAULT_HOLD}

        assert wait_for(all_in_fault_hold, 30.0)

        def neutral_and_reported() -> bool:       # the spools settle (80 Hz spool), the EMCY arrives
            inp = cycle(ds)[1]
            return (all(abs(inp.values[f"spool{i}"]) < 0.01 for i in (1, 2, 3))
                    and any(f.kind is FaultKind.EMCY and f.detail.startswith("EMCY 0x8130") for f in inp.faults))

        assert wait_for(neutral_and_reported, 30.0)
    finally:
        ds.close()


@pytest.mark.skipif(not Path("/sys/class/net/vcan0").exists(),
                    reason="no vcan0: this kernel has no SocketCAN (the socketcand tests above cover the path)")
def test_start_up_and_cycles_over_socketcan_vcan0(tmp_path):
    path = rig_file(tmp_path, interface="socketcan")
    rig = load_rig_config(path)
    with run_process(python_cmd("-m", "hil", "rig", "--rig", str(path)), RIG_READY):
        ds = DeviceSet(rig)
        try:
            ds.open()
            ds.start_up()
            assert all(cycle(ds)[0] for _ in range(20))
        finally:
            ds.close()
