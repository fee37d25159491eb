"""``hil router``: a Zenoh router on 127.0.0.1 for the other processes to connect to.

Its line ``hil router: Zenoh router listening on ...`` on stderr is the readiness line
that hil demo and the tests wait for."""

from __future__ import annotations

import argparse
import sys

from hil.core.errors import ConfigError
from hil.core.rt import add_rt_argument
from hil.tools.commands.common import add_zenoh_args, zenoh_config

DESCRIPTION = ("A Zenoh session in router mode listening on tcp/127.0.0.1:PORT, multicast "
               "scouting off (there is no pip zenohd). Start it first.")


def add_arguments(ro: argparse.ArgumentParser) -> None:
    ro.add_argument("--duration", type=float, metavar="S")
    add_zenoh_args(ro)
    add_rt_argument(ro)


def run(a: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    cfg = zenoh_config(a)
    zenoh.init_log_from_env_or("error")      # RUST_LOG=...access_control=trace shows refusals
    try:
        session = zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ConfigError(f"zenoh: the router did not start: {exc}") from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    endpoints = cfg.get_json("listen/endpoints")
    print(f"hil router: Zenoh router listening on {endpoints}", file=sys.stderr, flush=True)
    try:
        stop.wait(a.duration)
    finally:
        session.close()
    return 0
