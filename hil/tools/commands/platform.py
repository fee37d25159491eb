"""``hil platform``: the Stewart platform simulator, MRU samples on Zenoh in real time.

Its line ``hil platform: publishing ...`` on stderr is the readiness line that hil demo
and the tests wait for. ``--format F --udp HOST:PORT`` sends the same motion as a real MRU
does, in format F, to a ``hil mru-bridge`` (simulated_bus.mru_udp), instead of on Zenoh."""

from __future__ import annotations

import argparse
import sys

from hil.core.errors import ConfigError
from hil.core.rt import add_rt_argument
from hil.tools.commands.common import add_zenoh_args, zenoh_config

DESCRIPTION = ("Publishes MRU samples (heave, pitch and their rates) on hil/<rig>/mru from "
               "the wave generator of the sea state, in real time.")


def add_arguments(pf: argparse.ArgumentParser) -> None:
    pf.add_argument("--config", metavar="FILE", help="sea state etc. over the defaults")
    pf.add_argument("--rate", type=float, metavar="HZ", help="MRU rate (default 100 Hz; with --mru the unit's)")
    pf.add_argument("--epoch", type=float, metavar="UNIX_S", help="platform time 0 (default: now)")
    pf.add_argument("--latency-ms", type=float, default=0.0, help="publish each sample this late (default 0)")
    pf.add_argument("--noise", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0],
                    metavar=("H_M", "HD_M_S", "PHI_RAD", "PHID_RAD_S"), help="Gaussian noise std per field")
    pf.add_argument("--duration", type=float, metavar="S")
    from simulated_bus.mru_presets import PRESETS

    pf.add_argument("--mru", choices=list(PRESETS), default="ideal",
                    help="the unit whose outputs are sent: its datasheet's heave filter, noise, pitch bias, latency "
                         "and dropouts (docs/mru.md, 'The MRU model'); ideal (default): the exact motion")
    from hil.link.mru_formats import FORMATS

    pf.add_argument("--format", choices=list(FORMATS),
                    help="send the motion as a real MRU does, in this format, to --udp (not on Zenoh)")
    pf.add_argument("--udp", metavar="HOST:PORT", help="where --format sends its datagrams (hil mru-bridge --udp)")
    pf.add_argument("--allow-non-loopback", action="store_true", help="let --udp be a non-loopback address")
    add_zenoh_args(pf)
    add_rt_argument(pf)


def run(a: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    import zenoh

    from hil.core.params import load_config
    from hil.link import zenoh_link as zl
    from simulated_bus.stewart import StewartSimulator

    params = load_config(a.config)
    mru, rate = _mru_preset(a)
    sink = _udp_sink(a, params)                  # --format F --udp HOST:PORT: a real MRU's datagrams instead
    session = zenoh.open(zenoh_config(a)) if sink is None else None
    try:
        sim = StewartSimulator(session, zl.Keys(a.rig_name), params.sea, params.manipulator.base_offset_m,
                               params.sim.seed, a.epoch if a.epoch is not None else time.time(), rate,
                               a.latency_ms / 1000.0, tuple(a.noise), sink=sink, mru=mru)
        stop = threading.Event()
        th = threading.Thread(target=lambda: (stop.wait(), sim.stop()), daemon=True)
        th.start()
        where = zl.Keys(a.rig_name).mru if sink is None else f"{a.format} to udp {a.udp}"
        print(f"hil platform: publishing {where} at {rate:g} Hz", file=sys.stderr, flush=True)
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        n = sim.run(a.duration)
        print(f"hil platform: {n} samples", file=sys.stderr)
    finally:
        if session is not None:
            session.close()
        if sink is not None:
            sink.close()
    return 0


def _udp_sink(a: argparse.Namespace, params):
    """The MRU format sender of ``--format`` and ``--udp`` (both or neither; ConfigError otherwise)."""
    if a.format is None and a.udp is None:
        return None
    if a.format is None or a.udp is None:
        raise ConfigError("--format and --udp go together (a real MRU's datagrams to hil mru-bridge --udp)")
    from hil.link.mru_formats import format_named
    from hil.link.mru_input import parse_udp_endpoint
    from simulated_bus.mru_udp import MruUdpSender

    host, port = parse_udp_endpoint(a.udp, a.allow_non_loopback)
    return MruUdpSender(format_named(a.format), host, port, params.mru_bridge)


def _mru_preset(a: argparse.Namespace):
    """(the --mru preset or None for ideal, the rate in Hz); ConfigError if --latency-ms or --noise
    would add to a preset's own latency and noise."""
    from simulated_bus.mru_presets import preset

    if a.mru == "ideal":
        return None, a.rate if a.rate is not None else 100.0
    if a.latency_ms != 0.0 or any(a.noise):
        raise ConfigError(f"--mru {a.mru}: the preset has its own latency and noise (leave --latency-ms and --noise "
                          "out)")
    p = preset(a.mru)
    return p, a.rate if a.rate is not None else p.rate_hz
