"""``hil run``: the product's entry point, the control process of the rig PC: CANopen devices
over CAN, MRU over Zenoh, the tool-point law at the rig's SYNC rate.

It lives beside the loop it runs; the command registry (hil.tools.cli) finds it by name. It
loads only what the rig PC needs: hil.gateway, devices, hil.control, the bottom layers and the
registry (tests/test_cli_imports.py checks that none of the simulator or the offline tools is
loaded)."""

from __future__ import annotations

import argparse
import json
import sys

from hil.core.errors import one_line
from hil.link.zenoh_args import add_zenoh_args, zenoh_config

DESCRIPTION = ("Opens the bus, brings the devices up (identity checked), opens a Zenoh "
               "session, and runs the tool-point law at the rig's SYNC rate until SIGINT/"
               "SIGTERM or --duration. Exit: 0 done, 2 configuration error, 3 a device "
               "failed its start-up.")


def add_arguments(rn: argparse.ArgumentParser) -> None:
    rn.add_argument("--rig", metavar="FILE", help="rig configuration (default: the simulated rig)")
    rn.add_argument("--config", metavar="FILE", help="controller, loop and MRU settings over the defaults")
    rn.add_argument("--record", metavar="FILE", help="record every CAN frame (.blf, .asc, .log)")
    rn.add_argument("--duration", type=float, metavar="S")
    rn.add_argument("--start-mode", default="idle", choices=("idle", "hold", "compensate"),
                    help="mode requested once running (default idle)")
    rn.add_argument("--json", action="store_true", help="print the loop statistics as JSON at exit")
    add_zenoh_args(rn)


def _print_nodes(nodes: list[dict]) -> None:
    """Who answered on the bus, and who is there unasked."""
    for n in nodes:
        if n["known"]:
            i = n["identity"]
            print(f"hil run: node {n['node_id']} {n['name']} ({n['profile']}, vendor 0x{i['vendor_id']:08X} "
                  f"product 0x{i['product_code']:08X} revision 0x{i['revision']:08X}, identity checked): "
                  f"{n['state']}", file=sys.stderr)
        else:
            print(f"hil run: node {n['node_id']} is not in the rig file but produces a heartbeat "
                  f"({n['state']}): unknown node on the bus, not used", file=sys.stderr)


def run(a: argparse.Namespace) -> int:
    import threading

    from devices.config import load_rig_config
    from devices.deviceset import AnotherMasterError, BusOpenError
    from devices.node import DeviceError
    from hil.core.params import load_config
    from hil.gateway.process import GatewayProcess, enter_mode, install_signal_handlers

    rig = load_rig_config(a.rig)
    params = load_config(a.config)
    gw = GatewayProcess(params, rig, a.rig_name, zenoh_config(a), a.record)
    try:
        try:
            gw.start()
        except DeviceError as exc:
            print(f"hil run: device start-up failed: {exc}", file=sys.stderr)
            return 3
        except (BusOpenError, AnotherMasterError) as exc:     # one line, nothing sent on the bus
            print(f"hil run: {one_line(str(exc))}", file=sys.stderr)
            return 2
        if gw.rt_note:
            print(f"hil run: {gw.rt_note}", file=sys.stderr, flush=True)
        _print_nodes(gw.ds.nodes_found())
        install_signal_handlers(gw)
        if a.start_mode != "idle":
            def request() -> None:
                why = enter_mode(gw.loop, a.start_mode)
                if why is not None:
                    print(f"hil run: --start-mode {a.start_mode}: not entered ({why}); the loop is in {gw.loop.mode}",
                          file=sys.stderr, flush=True)
            threading.Thread(target=request, daemon=True).start()
        print(f"hil run: {len(rig.devices)} devices up, loop at {gw.cfg.controller.rate_hz:g} Hz, "
              f"keys hil/{a.rig_name}/...", file=sys.stderr, flush=True)
        summary = gw.run(a.duration)
        summary["mru_rejected"] = dict(gw.loop.mru.rejected)
        summary["mru_accepted"] = gw.loop.mru.accepted
        summary["faults"] = [f.text for f in gw.loop.faults]
        print(json.dumps(summary) if a.json else "\n".join(f"{k}: {v}" for k, v in summary.items()))
        return 0
    finally:
        gw.close()
