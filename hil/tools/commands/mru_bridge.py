"""``hil mru-bridge``: a real MRU's stream in (UDP or a serial port, in one of the formats of
:mod:`hil.link.mru_formats`), the gateway's MRU samples out on ``hil/<rig>/mru`` with this
bridge's source name, and its health events on ``hil/<rig>/health``.

Its line ``hil mru-bridge: reading ...`` on stderr is the readiness line that hil demo and the
tests wait for. A bad configuration (the ``[mru_bridge]`` table of ``--config``, an address, a
port that is taken, a serial port that cannot be opened, pyserial missing) is one line and exit 2.
"""

from __future__ import annotations

import argparse
import sys

from hil.core.errors import ConfigError
from hil.core.rt import add_rt_argument
from hil.tools.commands.common import add_zenoh_args, params, zenoh_config

DESCRIPTION = ("Reads one MRU stream (UDP or serial; psxn23, phtro with phlin, pashr, em3000, kmb or tss1), "
               "turns it into the paper's frame (heave up at the platform's base frame, its pitch phi_b, rates) "
               "over the [mru_bridge] lever arm of --config, and publishes the gateway's MRU samples on "
               "hil/<rig>/mru. Bad input is counted by reason and not published (docs/mru.md).")


def add_arguments(p: argparse.ArgumentParser) -> None:
    from hil.link.mru_formats import FORMATS

    p.add_argument("--format", required=True, choices=list(FORMATS), help="the MRU's output format")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--udp", metavar="HOST:PORT", help="listen for the stream on UDP (loopback unless "
                                                        "--allow-non-loopback)")
    src.add_argument("--serial", metavar="DEVICE", help="read the stream from a serial port (needs pyserial)")
    p.add_argument("--baud", type=int, default=115200, help="serial baud rate (default 115200)")
    p.add_argument("--allow-non-loopback", action="store_true",
                   help="let --udp bind a non-loopback address (an MRU on a lab or vessel network)")
    p.add_argument("--config", metavar="FILE", help="[mru_bridge] (lever arm, x1 direction, rate filter) and "
                                                    "[mru] limits over the defaults")
    p.add_argument("--source", help="the samples' source name (default mru-<format>-<pid>)")
    p.add_argument("--duration", type=float, metavar="S", help="stop after this long (default: until stopped)")
    p.add_argument("--json", action="store_true", help="print the exit summary as one JSON line on stdout")
    add_zenoh_args(p)
    add_rt_argument(p)


def _source(a: argparse.Namespace) -> str:
    import os

    source = a.source if a.source is not None else f"mru-{a.format}-{os.getpid()}"
    if not source or len(source) > 64 or not source.isprintable():
        raise ConfigError(f"--source: {source[:70]!r} must be 1..64 printable characters (the gateway's rule)")
    return source


def run(a: argparse.Namespace) -> int:
    import json
    import signal
    import threading
    import time

    import zenoh

    from hil.link import zenoh_link as zl
    from hil.link.mru_bridge import MruBridge
    from hil.link.mru_formats import format_named
    from hil.link.mru_input import SerialReader, UdpReader, parse_udp_endpoint

    cfg = params(a)
    source = _source(a)
    fmt = format_named(a.format)
    if a.udp is not None:
        host, port = parse_udp_endpoint(a.udp, a.allow_non_loopback)
        reader: UdpReader | SerialReader = UdpReader(host, port)
        where = f"udp {host}:{reader.address[1]}"
    else:
        reader = SerialReader(a.serial, a.baud)
        where = f"serial {a.serial} at {a.baud} baud"
    keys = zl.Keys(a.rig_name)
    stop = threading.Event()
    try:
        session = zenoh.open(zenoh_config(a))
    except BaseException:
        reader.close()
        raise
    pub = health = bridge = None
    try:
        pub = session.declare_publisher(keys.mru, encoding=zenoh.Encoding.APPLICATION_JSON, express=True,
                                        congestion_control=zenoh.CongestionControl.BLOCK)
        health = zl.Publisher(session, keys.health)

        def on_event(ev: dict) -> None:
            health.put(ev)
            print(f"hil mru-bridge: rejecting input: {ev['reason']}: {ev['detail']} (so far {ev['rejected']}, "
                  f"{ev['published']} published)", file=sys.stderr, flush=True)

        bridge = MruBridge(fmt, cfg.mru_bridge, cfg.mru, lambda s: pub.put(zl.encode_json(s)), source=source,
                           on_event=on_event)
        health.put({"t_s": time.time(), "event": "mru_bridge_started", "source": source, "format": fmt.name,
                    "detail": f"{fmt.description} from {where}"})
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        if a.duration is not None:
            threading.Thread(target=lambda: (stop.wait(a.duration), stop.set()), daemon=True).start()
        print(f"hil mru-bridge: reading {fmt.name} from {where}, publishing {keys.mru} as {source}",
              file=sys.stderr, flush=True)
        reader.run(lambda data, t, byte_s, datagram: bridge.feed(data, t, byte_s, datagram=datagram), stop)
    finally:
        reader.close()
        if health is not None:
            health.close()
        if pub is not None:
            try:
                pub.undeclare()
            except zenoh.ZError:
                pass
        session.close()
    c = bridge.counters()
    print(f"hil mru-bridge: {c['published']} samples published, rejected {c['rejected'] or 'none'}, "
          f"{c['ignored']} ignored, {c['degraded']} degraded", file=sys.stderr, flush=True)
    if a.json:
        print(json.dumps(c), flush=True)
    return 0
