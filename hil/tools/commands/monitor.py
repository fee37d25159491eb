"""``hil monitor``: a live terminal view of a running gateway over Zenoh."""

from __future__ import annotations

import argparse

from hil.tools.commands.common import add_zenoh_args, zenoh_config

DESCRIPTION = None


def add_arguments(mo: argparse.ArgumentParser) -> None:
    mo.add_argument("--interval", type=float, default=0.5, metavar="S", help="redraw period (default 0.5 s)")
    mo.add_argument("--once", action="store_true",
                    help="print one view and exit: once 5 state samples and the gateway's liveliness are in, "
                         "at most max(--interval, 3 s) after start")
    mo.add_argument("--duration", type=float, metavar="S")
    add_zenoh_args(mo)


def run(a: argparse.Namespace) -> int:
    import zenoh

    from hil.tools.monitor import run_monitor

    session = zenoh.open(zenoh_config(a))
    try:
        return run_monitor(session, a.rig_name, a.interval, a.once, a.duration)
    finally:
        session.close()
