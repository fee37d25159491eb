"""``hil rig``: the simulated rig (model + CANopen devices) on a CAN bus, in real time.

Its line ``hil rig: N simulated devices on ...`` on stderr is the readiness line that
hil demo and the tests wait for."""

from __future__ import annotations

import argparse
import sys

from hil.core.rt import add_rt_argument
from hil.tools.commands.common import add_zenoh_args, one_line, zenoh_config

DESCRIPTION = ("Runs the rig model in real time behind simulated CANopen devices "
               "(encoders, measuring amplifiers, servo valves) on the bus of the rig "
               "configuration, until Ctrl-C, SIGTERM or --duration.")


def add_arguments(r: argparse.ArgumentParser) -> None:
    r.add_argument("--rig", metavar="FILE", help="rig configuration (default devices/data/rig.toml: socketcand on "
                                                  "127.0.0.1:29536, start `hil bus` first)")
    r.add_argument("--config", metavar="FILE", help="model parameters over the defaults (as for hil sim)")
    r.add_argument("--platform", action="store_true", help="drive the base with the platform motion of the sea state")
    r.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    r.add_argument("--verbose", action="store_true", help="print the joint positions and valve states every second")
    r.add_argument("--epoch", type=float, metavar="UNIX_S", help="platform time 0 (with --platform; shared with "
                                                                "hil platform)")
    r.add_argument("--tracker", action="store_true", help="publish the true tool point on hil/<rig>/tracker (Zenoh), "
                                                          "and serve the fault-injection queryable hil/<rig>/sim/fault "
                                                          "(docs/faults.md)")
    add_zenoh_args(r)
    add_rt_argument(r)


class _TrackerSession:
    """The rig's Zenoh side with --tracker: one session with the laser tracker
    (:class:`simulated_bus.tracker.Tracker`) and the fault-injection queryable
    (:class:`simulated_bus.rig_faults.RigFaultServer`, hil/<rig>/sim/fault)."""

    def __init__(self, runner, a: argparse.Namespace) -> None:
        import zenoh

        from hil.link import zenoh_link as zl
        from simulated_bus.rig_faults import RigFaultServer
        from simulated_bus.tracker import Tracker

        keys = zl.Keys(a.rig_name)
        self.session = zenoh.open(zenoh_config(a))
        self.faults = RigFaultServer(self.session, keys, runner)
        self.tracker = Tracker(self.session, keys, runner)

    def close(self) -> None:
        self.faults.close()
        self.tracker.close()
        self.session.close()


def run(a: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from devices.config import load_rig_config
    from devices.deviceset import BusOpenError
    from hil.core.params import load_config
    from hil.gateway.process import realtime_tuning
    from simulated_bus.platform import PlatformMotion
    from simulated_bus.rig_runner import RigRunner

    rig = load_rig_config(a.rig)
    params = load_config(a.config)
    platform = None
    if a.platform:
        platform = PlatformMotion(params.sea, params.manipulator.base_offset_m, params.sim.seed)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    runner = RigRunner(rig, params, platform=platform, epoch_s=a.epoch)
    try:
        runner.start()
    except BusOpenError as exc:                               # one line: interface, channel, error, what to check
        print(f"hil rig: {one_line(str(exc))}", file=sys.stderr)
        return 2
    realtime_tuning()
    tracker = _TrackerSession(runner, a) if a.tracker else None
    print(f"hil rig: {len(rig.devices)} simulated devices on {rig.bus.interface} {rig.bus.channel}"
          f"{' ' + str(rig.bus.options) if rig.bus.options else ''}; Ctrl-C stops", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    try:
        while not stop.wait(1.0):
            if a.duration is not None and time.monotonic() - t0 >= a.duration:
                break
            if a.verbose:
                q = runner.x[:3]
                states = " ".join(v.state for v in runner.valve_nodes)
                print(f"t {runner.sim_time_s:7.2f} s  q {q[0]:.4f} {q[1]:.4f} {q[2]:.4f}  valves {states}",
                      file=sys.stderr, flush=True)
    finally:
        if tracker is not None:
            tracker.close()
        runner.stop()
    return 0
