"""The gateway's reaction to losing its CAN bus, and its recovery, with the control
loop in this process (hil.gateway.loop + hil.gateway.process.DeviceSetHardware, normal priority)
and the virtual bus and simulated rig as processes.

The bus process is SIGKILLed mid-run: the loop must keep cycling, enter its safe
state naming the bus, and announce the loss; when a bus and a rig are back on the
same port, a new device set is brought up (identities checked) and swapped in,
while the safe state stays latched until an operator reset. Every process is
stopped by its pid, also on failure; every wait is a bounded poll.
"""

from __future__ import annotations

import contextlib
import dataclasses
import signal
import threading
import time
from pathlib import Path

from devices.config import load_rig_config
from devices.deviceset import DeviceSet
from hil.core.faults import FaultKind
from hil.core.params import load_config
from hil.gateway.loop import ControlLoop
from hil.gateway.mru import MruFilter
from hil.gateway.process import DeviceSetHardware, live_config
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.system import wait_for
from simulated_bus.vbus_client import run_server_process
from tests.helpers import RIG_READY, rig_file


def _started(rig) -> DeviceSet:
    ds = DeviceSet(rig)
    try:
        ds.open()
        ds.start_up()
    except BaseException:
        ds.close()
        raise
    return ds


def test_a_killed_bus_is_a_fault_the_loop_survives_and_a_returned_bus_is_reopened(tmp_path: Path):
    cfg0 = load_config(None)
    # the bus is the fault here: the late-share check is off (a loaded machine makes the rig's answers late)
    cfg = dataclasses.replace(cfg0, loop=dataclasses.replace(cfg0.loop, rt_priority=0, missing_cycles_fault=500,
                                                             late_share_fault=1.0))
    events: list[dict] = []
    health: list[dict] = []
    with contextlib.ExitStack() as stack:
        bus = stack.enter_context(run_server_process(channels=("vcan0",)))
        port = bus.port
        path = rig_file(tmp_path, port)
        rig = load_rig_config(path)
        rig_proc = stack.enter_context(run_process(python_cmd("-m", "hil", "rig", "--rig", str(path)), RIG_READY))
        hw = DeviceSetHardware(_started(rig), reopen=lambda: _started(rig), retry_s=0.2, on_event=events.append)
        stack.callback(lambda: hw.ds.close())
        loop = ControlLoop(live_config(cfg, rig), hw, MruFilter(cfg.mru), publish_health=health.append)
        hw.ds.receive_inline()
        runner = threading.Thread(target=loop.run, name="loop", daemon=True)
        runner.start()

        def stop_loop():
            loop.stop()
            runner.join(5.0)
        stack.callback(stop_loop)

        assert wait_for(lambda: loop.stats.n > 200, 30.0)
        assert not loop.safe, loop.faults

        bus.child.stop(5.0, sig=signal.SIGKILL)
        assert wait_for(lambda: loop.safe and any(h["event"] == "safe_state" for h in health)
                        and any(e["event"] == "bus_lost" for e in events), 30.0), \
            "no safe state after the bus died"                   # the flag is set before the events are told
        assert (loop.faults[0].kind, loop.faults[0].source) == (FaultKind.BUS_LOST, "vcan0"), loop.faults
        assert any(e["event"] == "bus_lost" and e["fault_kind"] == "bus_lost" for e in events), events
        safe = [h for h in health if h["event"] == "safe_state"]
        assert safe and (safe[0]["fault_kind"], safe[0]["fault_source"]) == ("bus_lost", "vcan0"), health
        assert safe[0]["fault"].startswith("bus vcan0: connection lost ("), safe     # the published text
        n_lost = loop.stats.n
        assert wait_for(lambda: loop.stats.n > n_lost + 100, 30.0), "the loop stopped cycling without its bus"
        assert runner.is_alive()
        assert wait_for(lambda: any(e["event"] == "bus_reopen_failed" for e in events), 30.0), events

        rig_proc.stop(5.0)                       # the old rig lost its bus too; a new one comes with the new bus
        bus2 = stack.enter_context(run_server_process(port=port, channels=("vcan0",)))
        assert bus2.port == port
        stack.enter_context(run_process(python_cmd("-m", "hil", "rig", "--rig", str(path)), RIG_READY))
        assert wait_for(lambda: hw.reopened == 1, 60.0), events[-3:]
        assert any(e["event"] == "bus_back" for e in events)
        assert hw.ds.lost is None
        n_back = loop.stats.n
        assert wait_for(lambda: loop.stats.n > n_back + 100, 30.0)
        assert loop.safe, "the safe state must stay latched until reset"
        assert loop.command("mode", {"mode": "hold"})["accepted"] is False

        assert loop.command("reset", {})["accepted"] is True
        assert wait_for(lambda: not loop.safe, 30.0), loop.faults
        assert loop.command("mode", {"mode": "hold"})["accepted"] is True
        assert wait_for(lambda: loop.mode == "hold", 30.0)
        time.sleep(0.2)
        assert not loop.safe, loop.faults
