"""``hil demo``: the closed loop on loopback, each part its own process, with a summary and plots."""

from __future__ import annotations

import argparse

DESCRIPTION = ("Starts, on 127.0.0.1, a Zenoh router, the virtual CAN bus, the simulated rig "
               "with its CANopen devices, the Stewart platform simulator and the gateway, each "
               "its own process; the gateway compensates for --duration seconds; prints the "
               "summary and writes the plots; stops every process it started.")


def add_arguments(de: argparse.ArgumentParser) -> None:
    de.add_argument("--duration", type=float, default=30.0, metavar="S", help="gateway run time (default 30 s)")
    de.add_argument("--out", metavar="DIR", help="where to write telemetry, plots and summary (default: a temp dir)")
    de.add_argument("--config", metavar="FILE", help="parameters over the defaults (as for hil sim)")
    de.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    de.add_argument("--no-progress", action="store_true")
    de.add_argument("--interface", default="socketcand", metavar="NAME",
                    help="python-can interface of the rig and the gateway (default socketcand: the virtual bus, "
                         "`hil bus`; socketcan: kernel SocketCAN, e.g. vcan0, and no bus process)")
    de.add_argument("--channel", default="vcan0", metavar="CH", help="CAN channel (default vcan0)")
    de.add_argument("--rate", type=float, metavar="HZ",
                    help="SYNC and control rate (default: the rig file's 500 Hz where this machine carries it, "
                         "else 250, 125 or 50 Hz, chosen from the law step's cost and said on the first line; "
                         "e.g. 20 in a slow emulated guest)")
    de.add_argument("--bus-port", type=int, metavar="P", help="the virtual bus's port on 127.0.0.1 (default: a free one)")
    de.add_argument("--zenoh-port", type=int, metavar="P", help="the Zenoh router's port on 127.0.0.1 "
                                                                "(default: a free one)")
    de.add_argument("--write-config", metavar="DIR",
                    help="do not run: write the demo's rig.toml and config.toml (its tolerance of a busy "
                         "machine) to DIR and print the by-hand commands that use them")
    from hil.link.mru_formats import FORMATS

    de.add_argument("--mru-format", choices=list(FORMATS), metavar="F",
                    help=f"the platform sends its motion as a real MRU does, in format F ({', '.join(FORMATS)}), "
                         "over UDP on 127.0.0.1 to hil mru-bridge, which publishes the MRU samples")
    de.add_argument("--dashboard", nargs="?", type=int, const=8080, metavar="PORT",
                    help="serve the operator's page on http://127.0.0.1:PORT/ for the run (default port 8080; "
                         "0: a free one) and print its URL")


def run(a: argparse.Namespace) -> int:
    from hil.tools.demo import main_demo

    return main_demo(a.duration, a.out, a.json, not a.no_progress, a.config, interface=a.interface,
                     channel=a.channel, rate_hz=a.rate, bus_port=a.bus_port, zenoh_port=a.zenoh_port,
                     write_config=a.write_config, dashboard_port=a.dashboard, mru_format=a.mru_format)
