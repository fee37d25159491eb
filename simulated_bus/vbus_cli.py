"""The ``hil bus`` command line: its options, running the virtual bus server until a signal
while printing its statistics, and ``--query`` of a running one.

``hil bus`` (:mod:`hil.tools.commands.bus`) and ``python -m simulated_bus.vbus`` both come
here; :func:`add_arguments` and :func:`run` are the two halves the ``hil`` command joins.
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from collections.abc import Sequence

from simulated_bus.vbus_client import DEFAULT_BITRATE, DEFAULT_HOST, DEFAULT_PORT, query_stats
from simulated_bus.vbus_server import DEFAULT_BURST_HOLD_S, DEFAULT_QUEUE_FRAMES, VirtualBusServer
from simulated_bus.vbus_stats import format_stats

__all__ = ["DESCRIPTION", "add_arguments", "build_parser", "main", "run"]

DESCRIPTION = ("Cross-process virtual CAN bus: a socketcand-compatible server on loopback. Attach with "
               "python-can: can.Bus(interface='socketcand', host=HOST, port=PORT, channel=CH).")


def add_arguments(ap: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """The ``hil bus`` options, onto ``ap`` (a parser or a subparser); see :func:`run`."""
    ap.add_argument("--host", default=DEFAULT_HOST, help="address to bind (default 127.0.0.1; "
                    "0.0.0.0 only if you mean every interface)")
    ap.add_argument("--port", type=int, default=DEFAULT_PORT, help=f"TCP port (default {DEFAULT_PORT}; 0: any free)")
    ap.add_argument("--channels", default="vcan0", help="comma-separated channel names (default vcan0)")
    ap.add_argument("--bitrate", type=int, default=DEFAULT_BITRATE,
                    help="bitrate of every channel, bit/s: the wire time and the load figure (default 1000000)")
    ap.add_argument("--no-wire-time", dest="wire_time", action="store_false",
                    help="deliver frames as fast as the sockets allow, without serialising them at the bitrate "
                         "in arbitration order (throughput tests)")
    ap.add_argument("--burst-hold-us", type=float, default=DEFAULT_BURST_HOLD_S * 1e6, metavar="US",
                    help="with wire time, frames back to back on the wire reach each client together when the wire "
                         "falls idle, the first at most this long after its end (default "
                         f"{DEFAULT_BURST_HOLD_S * 1e6:g}; 0: each frame at its own end)")
    ap.add_argument("--burst-split", action="store_true",
                    help="deliver a burst in two parts: what is done when its last frame starts, then that frame "
                         "(one more wake-up per receiver, a shorter path from the last frame to an answer)")
    ap.add_argument("--stats-interval", type=float, default=0.0, metavar="S",
                    help="print the bus statistics every S seconds (default: never)")
    ap.add_argument("--queue-frames", type=int, default=DEFAULT_QUEUE_FRAMES, metavar="N",
                    help=f"per-client send queue, frames (default {DEFAULT_QUEUE_FRAMES})")
    ap.add_argument("--query", action="store_true",
                    help="print the statistics of the server running at --host/--port as JSON and exit")
    from hil.core.rt import add_rt_argument

    add_rt_argument(ap)
    return ap


def build_parser(prog: str = "hil bus") -> argparse.ArgumentParser:
    """A parser with the ``hil bus`` options, named ``prog`` in its usage line."""
    return add_arguments(argparse.ArgumentParser(prog=prog, description=DESCRIPTION))


def main(argv: Sequence[str] | None = None, prog: str = "hil bus") -> int:
    """``hil bus``: run the virtual bus until SIGINT/SIGTERM (exit 0), or ``--query`` it."""
    return run(build_parser(prog).parse_args(argv), prog)


def run(a: argparse.Namespace, prog: str = "hil bus") -> int:
    """Run what :func:`add_arguments` parsed: the server until SIGINT/SIGTERM, or ``--query``.

    Exit codes: 0 stopped cleanly (or query answered), 1 no server to query / the
    loop failed, 2 bad arguments or the address is taken.
    """
    if a.query:
        try:
            print(json.dumps(query_stats(a.host, a.port), indent=2))
        except OSError as exc:
            print(f"{prog}: no server at {a.host}:{a.port}: {exc}", file=sys.stderr)
            return 1
        return 0
    if a.rt_priority:
        from hil.core.rt import apply_rt_priority

        note = apply_rt_priority(a.rt_priority, prog)      # before the server's thread: it inherits it
        if note:
            print(note, file=sys.stderr, flush=True)
    try:
        server = VirtualBusServer(host=a.host, port=a.port, channels=a.channels, bitrate=a.bitrate,
                                  queue_frames=a.queue_frames, wire_time=a.wire_time,
                                  burst_hold_s=a.burst_hold_us * 1e-6, burst_split=a.burst_split)
        server.start()
    except (ValueError, OSError) as exc:
        print(f"{prog}: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    old = {}
    in_main = threading.current_thread() is threading.main_thread()
    if in_main:
        for s in (signal.SIGINT, signal.SIGTERM):
            old[s] = signal.signal(s, on_signal)
    try:
        print(f"{prog}: listening on {server.host}:{server.port}, channels {','.join(server.channel_names)}, "
              f"bitrate {server.bitrate} bit/s, wire time {'on' if server.wire_time else 'off'}", flush=True)
        next_print = time.monotonic() + a.stats_interval if a.stats_interval > 0 else None
        while not stop.is_set() and server.running:
            wait = 0.5 if next_print is None else max(0.0, min(0.5, next_print - time.monotonic()))
            stop.wait(wait)
            if next_print is not None and time.monotonic() >= next_print:
                print(format_stats(server.stats()), flush=True)
                next_print += a.stats_interval
    except KeyboardInterrupt:
        pass
    finally:
        final = server.stats()
        server.stop()
        for s, h in old.items():
            signal.signal(s, h)
    print(f"{prog}: stopped; " + format_stats(final), flush=True)
    return 0 if server.error is None else 1
