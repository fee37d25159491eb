"""``hil busload``: the frames of one control cycle and the CAN bus load of a rig configuration."""

from __future__ import annotations

import argparse
import json

DESCRIPTION = ("Each frame of the cycle (SYNC, TPDOs, RPDOs) with its worst-case bits "
               "(bit stuffing), the total and the load at the configured rate and bitrate. "
               "Exit code 1 if the load is above bus.max_load_frac.")


def add_arguments(b: argparse.ArgumentParser) -> None:
    b.add_argument("--rig", "--config", dest="rig", metavar="FILE",
                   help="rig configuration (default: the simulated rig, devices/data/rig.toml); --config is the old name")
    b.add_argument("--rate", type=float, metavar="HZ", help="control rate to evaluate (default: gateway.rate_hz)")
    b.add_argument("--json", action="store_true", help="one JSON object: frames_per_cycle, bits_per_cycle, load_frac, ...")


def run(a: argparse.Namespace) -> int:
    from devices.busload import cycle_budget
    from devices.config import load_rig_config

    budget = cycle_budget(load_rig_config(a.rig), a.rate)
    if a.json:
        print(json.dumps(budget.as_dict()))
    else:
        print(budget.format())
    return 0 if budget.ok else 1
