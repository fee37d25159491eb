"""The simulated rig's model thread keeps real time on any clock reading: a machine up for days
has a monotonic clock of 1e5-1e7 s, where a step's time carries a rounding error larger than
a nanosecond. The model must still advance step by step and run the valves' watchdogs.
Judged by the model's step count and a watchdog's state, each within a generous bound."""

from __future__ import annotations

import can
import pytest

from devices.valve import STATE_ACTIVE, STATE_FAULT_HOLD
from hil.core.clock import WallClock
from hil.core.params import default_config
from simulated_bus.rig_runner import RigRunner
from simulated_bus.system import wait_for
from tests.helpers import cycle, new_channel, virtual_rig


class _UpForDays(WallClock):
    """The machine's clock read as on a machine that booted ``offset_s`` ago."""

    def __init__(self, offset_s: float) -> None:
        self.offset_s = offset_s

    def monotonic(self) -> float:
        return super().monotonic() + self.offset_s


@pytest.mark.parametrize("offset_s", [10379.059946133, 8.64e5 + 0.123456789, 1.0e7 + 0.987654321])
def test_the_model_advances_and_the_watchdogs_run_whatever_the_uptime(offset_s):
    from devices.deviceset import DeviceSet

    ch = new_channel("uptime")
    rig = virtual_rig(ch)
    clock = _UpForDays(offset_s)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch), clock=clock)
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        ds.start_up()
        # 0.5 s of model time: 1000 steps of 0.5 ms, each one of them taken
        assert wait_for(lambda: runner.steps >= 1000, 20.0), f"model stuck at step {runner.steps}"
        for _ in range(3):
            cycle(ds, (0.2, 0.0, 0.0), STATE_ACTIVE)
        assert wait_for(lambda: runner.valve_nodes[0].state == STATE_ACTIVE)
        # no RPDO any more: the setpoint watchdog (in the model thread) trips
        assert wait_for(lambda: runner.valve_nodes[0].state == STATE_FAULT_HOLD, 10.0), runner.fault_status()
        assert runner.valve_nodes[0].emcy_sent == [0x8250]
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()
