"""``hil dashboard``: the operator's live page in a browser on 127.0.0.1 (and Foxglove WebSocket)."""

from __future__ import annotations

import argparse

from hil.core.errors import ConfigError
from hil.tools.commands.common import add_zenoh_args, rig_config, zenoh_config

DESCRIPTION = ("Serves, on http://127.0.0.1:PORT/, one page (no network needed) with the "
               "gateway's live telemetry from Zenoh: tool-point error, base motion, joints "
               "against their limits, spools, pressures, loop health, mode, faults, health "
               "events, and buttons that send the cmd/... commands and show the reply. "
               "--foxglove also serves the telemetry on the Foxglove WebSocket protocol "
               "(Foxglove, PlotJuggler).")


def add_arguments(da: argparse.ArgumentParser) -> None:
    da.add_argument("--port", type=int, default=8080, help="HTTP port on 127.0.0.1 (default 8080; 0: any free)")
    da.add_argument("--host", default="127.0.0.1", help="address to bind (loopback only unless "
                                                         "--allow-non-loopback)")
    da.add_argument("--allow-non-loopback", action="store_true",
                    help="let --host be a non-loopback address (the page has command buttons, no login)")
    da.add_argument("--foxglove", action="store_true", help="also serve ws://127.0.0.1:FOXGLOVE_PORT")
    da.add_argument("--foxglove-port", type=int, default=8765, help="Foxglove WebSocket port (default 8765)")
    da.add_argument("--config", metavar="FILE", help="parameters over the defaults (joint limits, margins, MRU)")
    da.add_argument("--rig", metavar="FILE", help="rig configuration, for the bus-load estimate "
                                                  "(default: the shipped rig)")
    da.add_argument("--duration", type=float, metavar="S")
    add_zenoh_args(da)


def run(a: argparse.Namespace) -> int:
    import zenoh

    from hil.core.params import load_config
    from hil.tools.dashboard import check_host, limits_from_config, run_dashboard

    try:
        check_host(a.host, a.allow_non_loopback)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    if a.foxglove:
        from hil.tools.foxglove_bridge import foxglove_available

        reason = foxglove_available()
        if reason:
            raise ConfigError(f"--foxglove: {reason}")
    limits = limits_from_config(load_config(a.config), rig_config(a.rig))
    session = zenoh.open(zenoh_config(a))
    try:
        return run_dashboard(session, a.rig_name, host=a.host, port=a.port, limits=limits,
                             foxglove_port=a.foxglove_port if a.foxglove else None, duration_s=a.duration,
                             allow_non_loopback=a.allow_non_loopback)
    finally:
        session.close()
