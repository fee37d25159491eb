"""``hil platform``: the Stewart platform simulator, MRU samples on Zenoh in real time.

Its line ``hil platform: publishing ...`` on stderr is the readiness line that hil demo
and the tests wait for."""

from __future__ import annotations

import argparse
import sys

from hil.link.rt import add_rt_argument
from hil.tools.commands.common import add_zenoh_args, zenoh_config

DESCRIPTION = ("Publishes MRU samples (heave, pitch and their rates) on hil/<rig>/mru from "
               "the wave generator of the sea state, in real time.")


def add_arguments(pf: argparse.ArgumentParser) -> None:
    pf.add_argument("--config", metavar="FILE", help="sea state etc. over the defaults")
    pf.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="MRU rate (default 100 Hz)")
    pf.add_argument("--epoch", type=float, metavar="UNIX_S", help="platform time 0 (default: now)")
    pf.add_argument("--latency-ms", type=float, default=0.0, help="publish each sample this late (default 0)")
    pf.add_argument("--noise", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0],
                    metavar=("H_M", "HD_M_S", "PHI_RAD", "PHID_RAD_S"), help="Gaussian noise std per field")
    pf.add_argument("--duration", type=float, metavar="S")
    add_zenoh_args(pf)
    add_rt_argument(pf)


def run(a: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    import zenoh

    from hil.link import zenoh_link as zl
    from hil.model.params import load_config
    from simulated_bus.stewart import StewartSimulator

    params = load_config(a.config)
    session = zenoh.open(zenoh_config(a))
    try:
        sim = StewartSimulator(session, zl.Keys(a.rig_name), params.sea, params.manipulator.base_offset_m,
                               params.sim.seed, a.epoch if a.epoch is not None else time.time(), a.rate,
                               a.latency_ms / 1000.0, tuple(a.noise))
        stop = threading.Event()
        th = threading.Thread(target=lambda: (stop.wait(), sim.stop()), daemon=True)
        th.start()
        print(f"hil platform: publishing {zl.Keys(a.rig_name).mru} at {a.rate:g} Hz", file=sys.stderr, flush=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        n = sim.run(a.duration)
        print(f"hil platform: {n} samples", file=sys.stderr)
    finally:
        session.close()
    return 0
