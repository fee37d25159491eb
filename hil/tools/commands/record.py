"""``hil record``: a gateway's telemetry (state, health, MRU, tracker) to a file (JSON lines or MCAP)."""

from __future__ import annotations

import argparse
import sys

from hil.tools.commands.common import add_zenoh_args, zenoh_config

DESCRIPTION = None


def add_arguments(rc: argparse.ArgumentParser) -> None:
    rc.add_argument("--out", required=True, metavar="FILE", help="recording to write (JSON lines, or MCAP)")
    rc.add_argument("--format", choices=("jsonl", "mcap"),
                    help="file format (default: mcap if FILE ends in .mcap, else jsonl); MCAP opens in Foxglove")
    rc.add_argument("--duration", type=float, metavar="S")
    add_zenoh_args(rc)


def run(a: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    from hil.link import zenoh_link as zl
    from hil.tools.recording import Recorder

    session = zenoh.open(zenoh_config(a))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    fmt = a.format or ("mcap" if str(a.out).endswith(".mcap") else "jsonl")
    rec = Recorder(session, zl.Keys(a.rig_name), a.out, format=fmt)
    print(f"hil record: hil/{a.rig_name}/... -> {a.out} ({fmt}); Ctrl-C stops", file=sys.stderr, flush=True)
    try:
        stop.wait(a.duration)
    finally:
        rec.close()
        session.close()
    print(f"hil record: {rec.count} samples", file=sys.stderr)
    return 0
