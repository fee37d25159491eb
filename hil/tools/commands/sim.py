"""``hil sim``: the gateway's control loop against the rig model, in virtual time, as fast as the machine allows."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

DESCRIPTION = ("Run the gateway's control loop (the tool-point law, its input checks, degraded mode and safe "
               "state) against the simulated rig under the platform motion, in virtual time, as fast as the "
               "machine allows, and print the compensation summary. "
               "With --can the whole product runs on one simulated clock: the gateway's control loop "
               "and CANopen master, the simulated devices and rig, the CAN wire and the MRU feed, in "
               "virtual time, deterministic by --seed (--json prints trace_sha256, a hash of every frame "
               "and telemetry sample); --faults FILE applies a schedule of faults ([[event]] tables). "
               "Defaults: hil/data/manipulator.toml and hil/data/control.toml.")


def _floats3(text: str) -> list[float]:
    parts = text.split(",")
    try:
        vals = [float(p) for p in parts]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not three comma-separated numbers") from None
    if len(vals) == 1:
        vals = vals * 3
    if len(vals) != 3:
        raise argparse.ArgumentTypeError(f"{text!r} must be one number or three, comma-separated")
    return vals


def add_arguments(s: argparse.ArgumentParser) -> None:
    s.add_argument("--config", metavar="FILE", help="TOML file over the defaults (any subset of their keys)")
    s.add_argument("--duration", type=float, metavar="S", help="simulated time (s)")
    s.add_argument("--seed", type=int, metavar="N", help="sea-state and sensor-noise seed")
    s.add_argument("--sea-height", type=float, metavar="M", help="significant wave height H_1/3 (m)")
    s.add_argument("--sea-period", type=float, metavar="S", help="mean wave period T (s)")
    s.add_argument("--spectrum", choices=("pm", "jonswap"), help="wave spectrum")
    s.add_argument("--kp", type=float, metavar="1/S", help="task-space position gain Kp (1/s)")
    s.add_argument("--kd", type=float, metavar="X", help="task-space velocity gain Kd (-)")
    s.add_argument("--null-gain", type=float, metavar="X", help="null-space gain k_h")
    s.add_argument("--null-space", dest="null_space", action="store_true", default=None,
                   help="null-space joint-limit avoidance on")
    s.add_argument("--no-null-space", dest="null_space", action="store_false", help="null-space term off")
    s.add_argument("--pi-kp", type=_floats3, metavar="A[,B,C]", help="actuator PI proportional gains (1/(m/s))")
    s.add_argument("--pi-ki", type=_floats3, metavar="A[,B,C]", help="actuator PI integral gains (1/m)")
    s.add_argument("--ff-weight", type=float, metavar="X", help="feed-forward weight (1 = model)")
    s.add_argument("--rate", type=float, metavar="HZ", help="control rate (Hz)")
    s.add_argument("--can", action="store_true",
                   help="the real control loop, device set, simulated CANopen devices and CAN wire between the "
                        "law and the rig, all in virtual time (the rate is the rig file's gateway.rate_hz)")
    s.add_argument("--rig", metavar="FILE", help="rig file for --can (default: the shipped devices/data/rig.toml)")
    s.add_argument("--faults", metavar="FILE", help="with --can: a TOML schedule of [[event]] tables "
                   "(t_s and one of bus, rig, mru, operator; see hil/tools/fault_schedule.py)")
    from simulated_bus.mru_presets import PRESETS

    s.add_argument("--mru", choices=list(PRESETS), help="feed the loop a datasheet MRU's outputs (hil.tools.mru_sim: "
                   "the operator's way, compensating from t = 2 s; the summary adds the MRU's own error at the tool "
                   "point, floor_rms_mm); with --can the whole system's feed")
    s.add_argument("--mru-conditioning", action="store_true",
                   help="with --mru: the gateway's [mru.conditioning] on, with the preset's figures")
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("--out", metavar="DIR", help="write timeseries.csv, summary.json and PNG plots here")
    s.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")


def _overrides(a: argparse.Namespace) -> dict[str, Any]:
    """Command-line options as a dictionary in the shape of the TOML files."""
    ov: dict[str, dict[str, Any]] = {"sim": {}, "sea": {}, "controller": {}}
    for key, table, name in (
        ("duration", "sim", "duration_s"), ("seed", "sim", "seed"),
        ("sea_height", "sea", "significant_height_m"), ("sea_period", "sea", "mean_period_s"),
        ("spectrum", "sea", "spectrum"),
        ("kp", "controller", "kp_task_1_s"), ("kd", "controller", "kd_task"),
        ("null_gain", "controller", "null_space_gain"), ("null_space", "controller", "null_space"),
        ("pi_kp", "controller", "pi_kp_1_m_s"), ("pi_ki", "controller", "pi_ki_1_m"),
        ("ff_weight", "controller", "ff_weight"), ("rate", "controller", "rate_hz"),
    ):
        value = getattr(a, key)
        if value is not None:
            ov[table][name] = value
    return {k: v for k, v in ov.items() if v}


def _run_can(a: argparse.Namespace, cfg) -> int:
    from devices.config import default_rig_config, load_rig_config
    from hil.core.errors import ConfigError
    from hil.tools.fault_schedule import load_schedule
    from hil.tools.sim_system import SimSystem

    rig = load_rig_config(a.rig) if a.rig else default_rig_config()
    if a.rate is not None:
        raise ConfigError("--rate: with --can the rate is the rig file's gateway.rate_hz")
    schedule = load_schedule(a.faults, rig) if a.faults else []
    if a.mru is not None:
        from hil.tools.mru_sim import system_with_mru

        system = system_with_mru(cfg, rig, schedule, a.mru, a.mru_conditioning)
    else:
        system = SimSystem(cfg, rig, schedule=schedule)
    summary = system.run(cfg.sim.duration_s)
    if a.json:
        print(json.dumps(summary, default=str))
    else:
        keys = ("error_rms_mm", "error_ratio", "cycles", "incomplete", "faults", "health_events", "realtime_factor",
                "trace_sha256")
        for k in keys:
            print(f"{k}: {summary.get(k)}")
    return 0


def run(a: argparse.Namespace) -> int:
    from hil.core.params import load_config
    from hil.tools.progress import ProgressBar
    from hil.tools.report import format_summary, write_run
    from hil.tools.sim import COLUMNS, run_sim

    cfg = load_config(a.config, _overrides(a))
    if a.faults and not a.can:
        from hil.core.errors import ConfigError

        raise ConfigError("--faults: needs --can (the schedule acts on the bus, the devices and the feed)")
    if a.can:
        return _run_can(a, cfg)
    if a.mru is not None:
        from hil.tools.mru_sim import print_summary, run_mru

        return print_summary(run_mru(cfg, a.mru, a.mru_conditioning), a.json)
    bar = ProgressBar(f"hil sim {cfg.sim.duration_s:g} s", enabled=not a.no_progress)
    try:
        result = run_sim(cfg, progress=bar)
    finally:
        bar.close()
    written = []
    if a.out is not None:
        written = write_run(Path(a.out), result.data, COLUMNS, result.summary,
                            cfg.manipulator.q_min, cfg.manipulator.q_max)
    if a.json:
        print(json.dumps(result.summary))
    else:
        print(format_summary(result.summary))
        for p in written:
            print(f"wrote {p}")
    return 0
