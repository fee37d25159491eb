"""The ``hil`` command line: the registry of commands and :func:`main`.

    hil sim [options]      offline closed-loop simulation (law against the rig model)
    hil busload            the CAN frames of one cycle and the bus load of a rig configuration
    hil bus                the virtual CAN bus (socketcand protocol) on 127.0.0.1
    hil rig                the simulated rig (model + CANopen devices) on a CAN bus, in real time
    hil platform           the Stewart platform simulator: MRU samples on Zenoh
    hil mru-bridge         a real MRU's stream (UDP or serial) in, MRU samples on Zenoh out
    hil run                the control process: devices over CAN, MRU over Zenoh, the law at a fixed rate
    hil demo               all of the above on loopback, each its own process, with a summary and plots
    hil monitor            a live terminal view of a running gateway over Zenoh
    hil record / report    telemetry to a file (JSON lines or MCAP); the summary and plots from such a file
    hil dashboard          the operator's page in a browser on 127.0.0.1 (and --foxglove: Foxglove WebSocket)
    hil tune               tune the controller's gains on the rig model; a [controller] fragment for --config
    hil operability        the sea-state envelope (Hs x T) of the rig and gains, on Dask; CSV, JSON, heatmap
    hil calibrate REC      fit the rig model's uncertain parameters to a recording (calibrated TOML, Fig. 9/10 plots)

Each command is one module (:data:`COMMANDS`) with ``DESCRIPTION`` (its ``--help`` text),
``add_arguments(parser)`` and ``run(args) -> int``. :func:`main` imports only the module of
the command it runs, so ``hil run`` on the rig PC loads neither the simulator nor the
offline tools, and ``hil --help`` imports no command module.

A configuration error prints one line naming the file and field and exits with code 2,
before any process, bus or session is started:
:func:`hil.tools.commands.common.preflight` validates every configuration first.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from types import ModuleType

from hil.core.errors import ConfigError
from hil.tools.commands.common import Parser, one_line, preflight

__all__ = ["COMMANDS", "Command", "main", "parser"]


@dataclass(frozen=True)
class Command:
    """One ``hil`` command: its name, its line in ``hil --help`` and the module that implements it."""

    name: str
    help: str
    module: str


#: every command, in the order of ``hil --help``
COMMANDS: tuple[Command, ...] = (
    Command("sim", "offline closed-loop simulation of the tool-point law on the rig model",
            "hil.tools.commands.sim"),
    Command("explore", "the fault explorer: random fault schedules in virtual time, invariants checked",
            "hil.tools.commands.explore"),
    Command("calibrate", "fit the rig model's uncertain parameters to a recording (Figs. 9-10)",
            "hil.tools.calibrate.command"),
    Command("busload", "frames of one control cycle and the CAN bus load", "hil.tools.commands.busload"),
    Command("bus", "virtual CAN bus: socketcand protocol server on 127.0.0.1", "hil.tools.commands.bus"),
    Command("rig", "simulated rig with its CANopen devices on a CAN bus, in real time", "hil.tools.commands.rig"),
    Command("platform", "Stewart platform simulator: MRU samples on Zenoh in real time",
            "hil.tools.commands.platform"),
    Command("mru-bridge", "a real MRU's stream (UDP or serial, six formats) in, MRU samples on Zenoh out",
            "hil.tools.commands.mru_bridge"),
    Command("demo", "the closed-loop demo: bus, rig, platform and gateway processes on loopback",
            "hil.tools.commands.demo"),
    Command("tune", "tune the controller's gains on the rig model over sea states and seeds",
            "hil.tools.tune.command"),
    Command("operability", "the sea-state envelope of the rig and gains over Hs x T, on Dask",
            "hil.tools.commands.operability"),
    Command("monitor", "live terminal view of a running gateway over Zenoh", "hil.tools.commands.monitor"),
    Command("record", "record a gateway's telemetry (state, health, MRU, tracker) to a file",
            "hil.tools.commands.record"),
    Command("report", "summary and plots (Fig. 7, 9, 10, 11) from a recording", "hil.tools.commands.report"),
    Command("dashboard", "the operator's live page in a browser (and Foxglove WebSocket)",
            "hil.tools.commands.dashboard"),
    Command("router", "a Zenoh router on 127.0.0.1 for the other processes to connect to",
            "hil.tools.commands.router"),
    Command("run", "the control process: CANopen devices, MRU over Zenoh, the tool-point law",
            "hil.gateway.command"),
)
_BY_NAME = {c.name: c for c in COMMANDS}


def _module(name: str) -> ModuleType:
    return importlib.import_module(_BY_NAME[name].module)


def parser(commands: Iterable[str] | None = None) -> argparse.ArgumentParser:
    """The ``hil`` parser. Every command is listed with its help line; only those in
    ``commands`` (all of them when None) get their options, which imports their modules."""
    load = set(_BY_NAME) if commands is None else set(commands)
    ap = Parser(prog="hil", description="Heave-compensation HIL gateway")
    sub = ap.add_subparsers(dest="command", required=True)
    for c in COMMANDS:
        if c.name in load:
            mod = _module(c.name)
            mod.add_arguments(sub.add_parser(c.name, help=c.help, description=mod.DESCRIPTION))
        else:
            sub.add_parser(c.name, help=c.help)
    return ap


def _command_in(argv: Sequence[str]) -> str | None:
    """The command named on the command line (the first word that is not an option), if known."""
    name = next((a for a in argv if not a.startswith("-")), None)
    return name if name in _BY_NAME else None


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 2 a configuration or usage error (one line on stderr), 1 Zenoh
    could not open a session (one line), 130 interrupted; commands add their own."""
    argv = sys.argv[1:] if argv is None else list(argv)
    name = _command_in(argv)
    args = parser([name] if name else []).parse_args(argv)
    try:
        preflight(args)
        if getattr(args, "rt_priority", 0) and args.command != "bus":      # hil bus applies its own
            from hil.core.rt import apply_rt_priority

            note = apply_rt_priority(args.rt_priority, f"hil {args.command}")
            if note:
                print(note, file=sys.stderr, flush=True)
        return _module(args.command).run(args)
    except ConfigError as exc:
        print(f"hil: config error: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if type(exc).__module__.split(".")[0] != "zenoh":
            raise
        print(f"hil {args.command}: zenoh: {one_line(str(exc))}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
