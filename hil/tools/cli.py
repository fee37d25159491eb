"""The ``hil`` command line.

    hil sim [options]      offline closed-loop simulation (law against the rig model)
    hil busload            the CAN frames of one cycle and the bus load of a rig configuration
    hil bus                the virtual CAN bus (socketcand protocol) on 127.0.0.1
    hil rig                the simulated rig (model + CANopen devices) on a CAN bus, in real time
    hil platform           the Stewart platform simulator: MRU samples on Zenoh
    hil run                the control process: devices over CAN, MRU over Zenoh, the law at a fixed rate
    hil demo               all of the above on loopback, each its own process, with a summary and plots
    hil monitor            a live terminal view of a running gateway over Zenoh
    hil record / report    telemetry to a file (JSON lines or MCAP); the summary and plots from such a file
    hil dashboard          the operator's page in a browser on 127.0.0.1 (and --foxglove: Foxglove WebSocket)
    hil tune               tune the controller's gains on the rig model; a [controller] fragment for --config
    hil operability        the sea-state envelope (Hs x T) of the rig and gains, on Dask; CSV, JSON, heatmap
    hil calibrate REC      fit the rig model's uncertain parameters to a recording (calibrated TOML, Fig. 9/10 plots)

A configuration error (a file that is missing or not TOML; a missing, misspelt,
mistyped, out-of-range or contradictory field; a bus layout over its budget; a bad
Zenoh config; a bad numeric option) prints one line naming the file and field and
exits with code 2, before any process, bus or session is started: :func:`_preflight`
validates every configuration the command was given first.
"""

from __future__ import annotations

import argparse
import json
import math
import re
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, NoReturn

from hil.link.rt import add_rt_argument, apply_rt_priority
from hil.model.params import ConfigError, load_config

__all__ = ["main"]


class _Parser(argparse.ArgumentParser):
    """argparse with its usage errors on one line (and exit code 2, as argparse)."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {_one_line(message)} (see {self.prog} --help)\n")


def _one_line(text: str) -> str:
    """A message on one line: Zenoh's source locations dropped, whitespace collapsed."""
    text = re.sub(r"\s+at \S+\.rs:\d+\.?", "", str(text))
    return " ".join(text.split())


# Numeric options by their dest, whichever command has them: (rule text, predicate).
_POSITIVE = ("must be > 0", lambda v: v > 0)
_NON_NEGATIVE = ("must be >= 0", lambda v: v >= 0)
_AT_LEAST_1 = ("must be >= 1", lambda v: v >= 1)
_OPTION_RULES: dict[str, tuple[str, Callable[[Any], bool]]] = {
    **{k: _POSITIVE for k in ("duration", "eval_duration", "rate", "interval", "max_time", "segment",
                              "max_rel_sigma", "sea_period", "bitrate")},
    **{k: _NON_NEGATIVE for k in ("seed", "sea_height", "kp", "null_gain", "pi_kp", "pi_ki", "latency_ms",
                                  "noise", "stats_interval", "robust_weight", "min_margin")},
    **{k: _AT_LEAST_1 for k in ("iterations", "workers", "queue_frames", "max_nfev")},
    "kd": ("must be in [0, 1]", lambda v: 0 <= v <= 1),
    "ff_weight": ("must be in [0, 2]", lambda v: 0 <= v <= 2),
    "max_saturation": ("must be in [0, 1]", lambda v: 0 <= v <= 1),
    "zenoh_port": ("must be a TCP port in 1..65535", lambda v: 1 <= v <= 65535),
    "port": ("must be a TCP port in 0..65535 (0: any free)", lambda v: 0 <= v <= 65535),
    "dashboard": ("must be a TCP port in 0..65535 (0: any free)", lambda v: v is None or 0 <= v <= 65535),
    "foxglove_port": ("must be a TCP port in 0..65535 (0: any free)", lambda v: 0 <= v <= 65535),
}


def check_options(a: argparse.Namespace) -> None:
    """Every numeric option finite and inside its rule (:data:`_OPTION_RULES`); ConfigError naming it."""
    for dest, value in sorted(vars(a).items()):
        values = value if isinstance(value, list) else [value]
        for v in values:
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                continue
            option = "--" + dest.replace("_", "-")
            if isinstance(v, float) and not math.isfinite(v):
                raise ConfigError(f"{option}: {v!r} must be finite")
            rule = _OPTION_RULES.get(dest)
            if rule is not None and not rule[1](v):
                raise ConfigError(f"{option}: {v!r} {rule[0]}")


def _in_file(path: Any, exc: ConfigError) -> ConfigError:
    """The error with the file it came from in front (once)."""
    msg = str(exc)
    return ConfigError(msg if path is None or msg.startswith(str(path)) else f"{path}: {msg}")


def _params(a: argparse.Namespace):
    """The --config file over the defaults, validated; errors name the file and the field."""
    path = getattr(a, "config", None)
    try:
        return load_config(path)
    except ConfigError as exc:
        raise _in_file(path, exc) from None


def _demo_params(a: argparse.Namespace):
    """What ``hil demo`` will run with: defaults, hil/data/demo.toml, then the user's --config."""
    from importlib import resources

    from hil.model.params import build_config, merge_overrides, raw_defaults, read_toml

    demo = read_toml(Path(str(resources.files("hil").joinpath("data", "demo.toml"))))
    raw = merge_overrides(raw_defaults(), demo)
    try:
        if a.config:
            raw = merge_overrides(raw, read_toml(a.config))
        return build_config(raw)
    except ConfigError as exc:
        raise _in_file(a.config, exc) from None


def _rig(path: str | None):
    from devices.config import load_rig_config

    try:
        return load_rig_config(path)
    except ConfigError as exc:
        raise _in_file(path, exc) from None


def _live_checks(params, rig, rig_path: str | None) -> None:
    """The [loop] settings against the rig's rate, and the rig's cycle against its bus budget."""
    from devices.busload import cycle_budget
    from hil.model.params import check_live

    check_live(params, rig.gateway.rate_hz, "gateway.rate_hz")
    b = cycle_budget(rig)
    if not b.ok:
        raise _in_file(rig_path, ConfigError(
            f"bus.max_load_frac: the cycle's {b.frames_per_cycle} frames ({b.bits_per_cycle} bits) load the bus "
            f"{100 * b.load_frac:.0f} % at gateway.rate_hz = {b.rate_hz:g} and bus.bitrate = {b.bitrate}, above "
            f"{100 * b.max_load_frac:.0f} % (see hil busload)"))


_PARAMS_COMMANDS = ("sim", "run", "rig", "platform", "tune", "calibrate", "report", "dashboard")


def _preflight(a: argparse.Namespace) -> None:
    """Validate every configuration of the command before it starts anything (ConfigError)."""
    check_options(a)
    cmd = a.command
    params = None
    if cmd in _PARAMS_COMMANDS and getattr(a, "config", None):
        params = _params(a)
    if cmd == "demo":
        from importlib import resources

        from devices.config import parse_rig_config

        params = _demo_params(a)
        import tomllib

        rig = parse_rig_config(tomllib.loads(resources.files("devices").joinpath("data", "rig.toml").read_text("utf-8")))
        _live_checks(params, rig, None)
    if cmd in ("run", "rig", "busload"):
        rig = _rig(a.rig)
        if cmd == "run":
            _live_checks(params if params is not None else load_config(), rig, a.rig)
    if hasattr(a, "zenoh_mode"):
        _zenoh_config(a)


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


def _sim_overrides(a: argparse.Namespace) -> dict[str, Any]:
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


def _cmd_sim(a: argparse.Namespace) -> int:
    from hil.tools.progress import ProgressBar
    from hil.tools.report import format_summary, write_run
    from hil.tools.sim import COLUMNS, run_sim

    cfg = load_config(a.config, _sim_overrides(a))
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


def _cmd_busload(a: argparse.Namespace) -> int:
    from devices.busload import cycle_budget
    from devices.config import load_rig_config

    budget = cycle_budget(load_rig_config(a.rig), a.rate)
    if a.json:
        print(json.dumps(budget.as_dict()))
    else:
        print(budget.format())
    return 0 if budget.ok else 1


def _cmd_bus(a: argparse.Namespace) -> int:
    from simulated_bus import vbus

    return vbus.run(a)


def _zenoh_config(a: argparse.Namespace):
    from hil.link import zenoh_link as zl
    try:
        if a.zenoh_config:
            if not Path(a.zenoh_config).is_file():
                raise ConfigError(f"{a.zenoh_config}: cannot read (no such file)")
            return zl.make_config(config_file=a.zenoh_config, allow_non_loopback=a.zenoh_allow_non_loopback)
        mode = "router" if a.command == "router" else a.zenoh_mode
        return zl.make_config(mode, port=a.zenoh_port)
    except ValueError as exc:
        raise ConfigError(_one_line(f"zenoh: {exc}")) from None


def _add_zenoh_args(p: argparse.ArgumentParser, default_mode: str = "client") -> None:
    p.add_argument("--rig-name", default="rig1", help="Zenoh keys are hil/<rig-name>/... (default rig1)")
    p.add_argument("--zenoh-port", type=int, default=7447, help="the router's port on 127.0.0.1 (default 7447)")
    p.add_argument("--zenoh-mode", default=default_mode, choices=("client", "peer", "router"),
                   help=f"session mode on 127.0.0.1 (default {default_mode})")
    p.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config for a lab network instead")
    p.add_argument("--zenoh-allow-non-loopback", action="store_true",
                   help="let --zenoh-config listen on a non-loopback address (refused otherwise)")


def _cmd_calibrate(a: argparse.Namespace) -> int:
    from hil.tools.calibrate import main_calibrate

    return main_calibrate(a)


def _cmd_tune(a: argparse.Namespace) -> int:
    from hil.tools.tune import main_tune

    return main_tune(a)


def _cmd_operability(a: argparse.Namespace) -> int:
    from hil.tools.operability import main_operability

    return main_operability(a)


def _cmd_demo(a: argparse.Namespace) -> int:
    from hil.tools.demo import main_demo

    return main_demo(a.duration, a.out, a.json, not a.no_progress, a.config, interface=a.interface,
                     channel=a.channel, rate_hz=a.rate, bus_port=a.bus_port, zenoh_port=a.zenoh_port,
                     write_config=a.write_config, dashboard_port=a.dashboard)


def _cmd_monitor(a: argparse.Namespace) -> int:
    import zenoh

    from hil.tools.monitor import run_monitor

    session = zenoh.open(_zenoh_config(a))
    try:
        return run_monitor(session, a.rig_name, a.interval, a.once, a.duration)
    finally:
        session.close()


def _cmd_record(a: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh

    from hil.link import zenoh_link as zl
    from hil.tools.recording import Recorder

    session = zenoh.open(_zenoh_config(a))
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


def _cmd_report(a: argparse.Namespace) -> int:
    from pathlib import Path

    from hil.tools.recording import TIMESERIES_COLUMNS, load_recording, summarize, to_timeseries
    from hil.tools.report import write_csv, write_plots

    cfg = load_config(a.config)
    try:
        rec = load_recording(a.file)
    except OSError as exc:
        raise ConfigError(f"{a.file}: cannot read ({exc.strerror})") from None
    except ValueError as exc:                      # a damaged MCAP file
        raise ConfigError(str(exc)) from None
    m = cfg.manipulator
    s = summarize(rec, m.q_min, m.q_max, cfg.loop.ramp_s)
    out = Path(a.out) if a.out else Path(a.file).with_suffix("")
    data = to_timeseries(rec)
    if len(data):
        out.mkdir(parents=True, exist_ok=True)
        write_csv(out / "timeseries.csv", data, TIMESERIES_COLUMNS)
        s["plots"] = [str(p) for p in write_plots(out, data, TIMESERIES_COLUMNS, m.q_min, m.q_max)]
    print(json.dumps(s) if a.json else json.dumps(s, indent=2))
    return 0 if "error" not in s else 1


def _cmd_dashboard(a: argparse.Namespace) -> int:
    import zenoh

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
    limits = limits_from_config(load_config(a.config), _rig(a.rig))
    session = zenoh.open(_zenoh_config(a))
    try:
        return run_dashboard(session, a.rig_name, host=a.host, port=a.port, limits=limits,
                             foxglove_port=a.foxglove_port if a.foxglove else None, duration_s=a.duration,
                             allow_non_loopback=a.allow_non_loopback)
    finally:
        session.close()


def _cmd_router(a: argparse.Namespace) -> int:
    import signal
    import threading

    import zenoh


    cfg = _zenoh_config(a)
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


def _cmd_platform(a: argparse.Namespace) -> int:
    import threading
    import time

    import zenoh

    from hil.link import zenoh_link as zl
    from simulated_bus.stewart import StewartSimulator

    params = load_config(a.config)
    session = zenoh.open(_zenoh_config(a))
    try:
        sim = StewartSimulator(session, zl.Keys(a.rig_name), params.sea, params.manipulator.base_offset_m,
                               params.sim.seed, a.epoch if a.epoch is not None else time.time(), a.rate,
                               a.latency_ms / 1000.0, tuple(a.noise))
        stop = threading.Event()
        th = threading.Thread(target=lambda: (stop.wait(), sim.stop()), daemon=True)
        th.start()
        print(f"hil platform: publishing {zl.Keys(a.rig_name).mru} at {a.rate:g} Hz", file=sys.stderr, flush=True)
        import signal

        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
        n = sim.run(a.duration)
        print(f"hil platform: {n} samples", file=sys.stderr)
    finally:
        session.close()
    return 0


def _cmd_run(a: argparse.Namespace) -> int:
    import threading
    import time

    from devices.config import load_rig_config
    from devices.deviceset import AnotherMasterError, BusOpenError
    from devices.node import DeviceError
    from hil.gateway.process import GatewayProcess, install_signal_handlers

    rig = load_rig_config(a.rig)
    params = load_config(a.config)
    gw = GatewayProcess(params, rig, a.rig_name, _zenoh_config(a), a.record)
    try:
        try:
            gw.start()
        except DeviceError as exc:
            print(f"hil run: device start-up failed: {exc}", file=sys.stderr)
            return 3
        except (BusOpenError, AnotherMasterError) as exc:     # one line, nothing sent on the bus
            print(f"hil run: {_one_line(str(exc))}", file=sys.stderr)
            return 2
        for n in gw.ds.nodes_found():                         # who answered, and who is there unasked
            if n["known"]:
                i = n["identity"]
                print(f"hil run: node {n['node_id']} {n['name']} ({n['profile']}, vendor 0x{i['vendor_id']:08X} "
                      f"product 0x{i['product_code']:08X} revision 0x{i['revision']:08X}, identity checked): "
                      f"{n['state']}", file=sys.stderr)
            else:
                print(f"hil run: node {n['node_id']} is not in the rig file but produces a heartbeat "
                      f"({n['state']}): unknown node on the bus, not used", file=sys.stderr)
        install_signal_handlers(gw)
        if a.start_mode != "idle":
            def request() -> None:
                end = time.monotonic() + 10.0
                while time.monotonic() < end:
                    if gw.loop.command("mode", {"mode": a.start_mode})["accepted"]:
                        return
                    time.sleep(0.05)
            threading.Thread(target=request, daemon=True).start()
        print(f"hil run: {len(rig.devices)} devices up, loop at {gw.cfg.controller.rate_hz:g} Hz, "
              f"keys hil/{a.rig_name}/...", file=sys.stderr, flush=True)
        summary = gw.run(a.duration)
        summary["mru_rejected"] = dict(gw.loop.mru.rejected)
        summary["mru_accepted"] = gw.loop.mru.accepted
        summary["faults"] = list(gw.loop.faults)
        print(json.dumps(summary) if a.json else "\n".join(f"{k}: {v}" for k, v in summary.items()))
        return 0
    finally:
        gw.close()


def _cmd_rig(a: argparse.Namespace) -> int:
    import signal
    import threading
    import time

    from devices.config import load_rig_config
    from simulated_bus.platform import PlatformMotion
    from simulated_bus.rig_runner import RigRunner

    rig = load_rig_config(a.rig)
    params = load_config(a.config)
    platform = None
    if a.platform:
        platform = PlatformMotion(params.sea, params.manipulator.base_offset_m, params.sim.seed)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    runner = RigRunner(rig, params, platform=platform, epoch_s=a.epoch)
    from devices.deviceset import BusOpenError

    try:
        runner.start()
    except BusOpenError as exc:                               # one line: interface, channel, error, what to check
        print(f"hil rig: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    from hil.gateway.process import realtime_tuning

    realtime_tuning()
    tracker = None
    if a.tracker:
        tracker = _Tracker(runner, params, a)
    print(f"hil rig: {len(rig.devices)} simulated devices on {rig.bus.interface} {rig.bus.channel}"
          f"{' ' + str(rig.bus.options) if rig.bus.options else ''}; Ctrl-C stops", file=sys.stderr, flush=True)
    t0 = time.monotonic()
    try:
        while not stop.wait(1.0):
            if a.duration is not None and time.monotonic() - t0 >= a.duration:
                break
            if a.verbose:
                q = runner.x[:3]
                states = " ".join(v.state for v in runner.valve_nodes)
                print(f"t {runner.sim_time_s:7.2f} s  q {q[0]:.4f} {q[1]:.4f} {q[2]:.4f}  valves {states}",
                      file=sys.stderr, flush=True)
    finally:
        if tracker is not None:
            tracker.close()
        runner.stop()
    return 0


class _Tracker:
    """The laser tracker of the paper's rig: the true earth-frame tool point of the
    simulated rig, published on hil/<rig>/tracker at 50 Hz (JSON: t_s, tool_earth_m,
    heave_m, pitch_rad, q). Its session also serves the rig's fault-injection queryable
    (simulated_bus.faults.RigFaultServer, hil/<rig>/sim/fault)."""

    def __init__(self, runner, params, a: argparse.Namespace) -> None:
        import threading

        import zenoh

        from hil.link import zenoh_link as zl
        self.runner, self.params = runner, params
        from simulated_bus.faults import RigFaultServer

        self.session = zenoh.open(_zenoh_config(a))
        self.faults = RigFaultServer(self.session, zl.Keys(a.rig_name), runner)
        self.pub = zl.Publisher(self.session, f"{zl.Keys(a.rig_name).prefix}/tracker")
        self.epoch = a.epoch
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        import time

        import numpy as np

        from hil.control.reference import tool_point_earth
        from hil.model.kinematics import forward_kinematics

        m = self.params.manipulator
        while not self._stop.wait(0.02):
            x = self.runner.x
            q = (x[0], x[1], x[2])
            now = time.time()
            h = ph = 0.0
            if self.runner.platform is not None:
                t = now - self.epoch if self.epoch is not None else self.runner.sim_time_s
                p = self.runner.platform.sample(np.array([t]))
                h, ph = float(p.heave_m[0]), float(p.pitch_rad[0])
            xe = tool_point_earth(*forward_kinematics(*q, m.link1_m, m.link2_m), h, ph, m.base_offset_m)
            self.pub.put({"t_s": now, "tool_earth_m": list(xe), "heave_m": h, "pitch_rad": ph, "q": list(q),
                          "spool": [x[12], x[13], x[14]]})

    def close(self) -> None:
        self.faults.close()
        self._stop.set()
        self._thread.join(1.0)
        self.pub.close()
        self.session.close()


def _parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="hil", description="Heave-compensation HIL gateway")
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser(
        "sim", help="offline closed-loop simulation of the tool-point law on the rig model",
        description="Run the tool-point law against the simulated rig under the platform motion, "
                    "as fast as the machine allows, and print the compensation summary. "
                    "Defaults: hil/data/manipulator.toml and hil/data/control.toml.")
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
    s.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    s.add_argument("--out", metavar="DIR", help="write timeseries.csv, summary.json and PNG plots here")
    s.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")
    s.set_defaults(func=_cmd_sim)

    from hil.tools.calibrate import DESCRIPTION as CALIBRATE_DESCRIPTION
    from hil.tools.calibrate import add_arguments as add_calibrate_arguments

    ca = sub.add_parser("calibrate", help="fit the rig model's uncertain parameters to a recording (Figs. 9-10)",
                        description=CALIBRATE_DESCRIPTION)
    add_calibrate_arguments(ca)
    ca.set_defaults(func=_cmd_calibrate)

    b = sub.add_parser("busload", help="frames of one control cycle and the CAN bus load",
                       description="Each frame of the cycle (SYNC, TPDOs, RPDOs) with its worst-case bits "
                                   "(bit stuffing), the total and the load at the configured rate and bitrate. "
                                   "Exit code 1 if the load is above bus.max_load_frac.")
    b.add_argument("--rig", "--config", dest="rig", metavar="FILE",
                   help="rig configuration (default: the simulated rig, devices/data/rig.toml); --config is the old name")
    b.add_argument("--rate", type=float, metavar="HZ", help="control rate to evaluate (default: gateway.rate_hz)")
    b.add_argument("--json", action="store_true", help="one JSON object: frames_per_cycle, bits_per_cycle, load_frac, ...")
    b.set_defaults(func=_cmd_busload)

    from simulated_bus.vbus import DESCRIPTION, add_arguments

    v = sub.add_parser("bus", help="virtual CAN bus: socketcand protocol server on 127.0.0.1",
                       description=DESCRIPTION)
    add_arguments(v)
    v.set_defaults(func=_cmd_bus)

    r = sub.add_parser("rig", help="simulated rig with its CANopen devices on a CAN bus, in real time",
                       description="Runs the rig model in real time behind simulated CANopen devices "
                                   "(encoders, measuring amplifiers, servo valves) on the bus of the rig "
                                   "configuration, until Ctrl-C, SIGTERM or --duration.")
    r.add_argument("--rig", metavar="FILE", help="rig configuration (default devices/data/rig.toml: socketcand on "
                                                  "127.0.0.1:29536, start `hil bus` first)")
    r.add_argument("--config", metavar="FILE", help="model parameters over the defaults (as for hil sim)")
    r.add_argument("--platform", action="store_true", help="drive the base with the platform motion of the sea state")
    r.add_argument("--duration", type=float, metavar="S", help="stop after this many seconds")
    r.add_argument("--verbose", action="store_true", help="print the joint positions and valve states every second")
    r.add_argument("--epoch", type=float, metavar="UNIX_S", help="platform time 0 (with --platform; shared with "
                                                                "hil platform)")
    r.add_argument("--tracker", action="store_true", help="publish the true tool point on hil/<rig>/tracker (Zenoh), "
                                                          "and serve the fault-injection queryable hil/<rig>/sim/fault "
                                                          "(docs/faults.md)")
    _add_zenoh_args(r)
    add_rt_argument(r)
    r.set_defaults(func=_cmd_rig)

    pf = sub.add_parser("platform", help="Stewart platform simulator: MRU samples on Zenoh in real time",
                        description="Publishes MRU samples (heave, pitch and their rates) on hil/<rig>/mru from "
                                    "the wave generator of the sea state, in real time.")
    pf.add_argument("--config", metavar="FILE", help="sea state etc. over the defaults")
    pf.add_argument("--rate", type=float, default=100.0, metavar="HZ", help="MRU rate (default 100 Hz)")
    pf.add_argument("--epoch", type=float, metavar="UNIX_S", help="platform time 0 (default: now)")
    pf.add_argument("--latency-ms", type=float, default=0.0, help="publish each sample this late (default 0)")
    pf.add_argument("--noise", type=float, nargs=4, default=[0.0, 0.0, 0.0, 0.0],
                    metavar=("H_M", "HD_M_S", "PHI_RAD", "PHID_RAD_S"), help="Gaussian noise std per field")
    pf.add_argument("--duration", type=float, metavar="S")
    _add_zenoh_args(pf)
    add_rt_argument(pf)
    pf.set_defaults(func=_cmd_platform)

    de = sub.add_parser("demo", help="the closed-loop demo: bus, rig, platform and gateway processes on loopback",
                        description="Starts, on 127.0.0.1, a Zenoh router, the virtual CAN bus, the simulated rig "
                                    "with its CANopen devices, the Stewart platform simulator and the gateway, each "
                                    "its own process; the gateway compensates for --duration seconds; prints the "
                                    "summary and writes the plots; stops every process it started.")
    de.add_argument("--duration", type=float, default=30.0, metavar="S", help="gateway run time (default 30 s)")
    de.add_argument("--out", metavar="DIR", help="where to write telemetry, plots and summary (default: a temp dir)")
    de.add_argument("--config", metavar="FILE", help="parameters over the defaults (as for hil sim)")
    de.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    de.add_argument("--no-progress", action="store_true")
    de.add_argument("--interface", default="socketcand", metavar="NAME",
                    help="python-can interface of the rig and the gateway (default socketcand: the virtual bus, "
                         "`hil bus`; socketcan: kernel SocketCAN, e.g. vcan0, and no bus process)")
    de.add_argument("--channel", default="vcan0", metavar="CH", help="CAN channel (default vcan0)")
    de.add_argument("--rate", type=float, metavar="HZ", help="SYNC and control rate (default: the rig file's "
                                                             "500 Hz; e.g. 20 in a slow emulated guest)")
    de.add_argument("--bus-port", type=int, metavar="P", help="the virtual bus's port on 127.0.0.1 (default: a free one)")
    de.add_argument("--zenoh-port", type=int, metavar="P", help="the Zenoh router's port on 127.0.0.1 "
                                                                "(default: a free one)")
    de.add_argument("--write-config", metavar="DIR",
                    help="do not run: write the demo's rig.toml and config.toml (its tolerance of a busy "
                         "machine) to DIR and print the by-hand commands that use them")
    de.add_argument("--dashboard", nargs="?", type=int, const=8080, metavar="PORT",
                    help="serve the operator's page on http://127.0.0.1:PORT/ for the run (default port 8080; "
                         "0: a free one) and print its URL")
    de.set_defaults(func=_cmd_demo)

    from hil.tools.tune import add_tune_arguments

    tu = sub.add_parser("tune", help="tune the controller's gains on the rig model over sea states and seeds",
                        description="Optimises the gains on the model (parallel pattern search over several sea "
                                    "states and seeds, with gain-margin runs), compares them with the starting "
                                    "gains on held-out seeds and writes a [controller] TOML fragment for "
                                    "hil sim/run --config. Exit: 0 better on the held-out seeds, 1 not better, "
                                    "2 configuration error.")
    add_tune_arguments(tu)
    tu.set_defaults(func=_cmd_tune)

    from hil.tools.operability import add_operability_arguments

    op = sub.add_parser("operability", help="the sea-state envelope of the rig and gains over Hs x T, on Dask",
                        description="Runs the closed loop of hil sim (vectorised batches as Dask tasks: a "
                                    "LocalCluster on 127.0.0.1, or --scheduler) over a grid of sea states and "
                                    "seeds; per cell error RMS/peak, error/heave, margins to the joint limits, "
                                    "spool saturation and whether it is operable. Writes operability.csv, "
                                    ".json and a heatmap .png. Exit: 0 done, 2 configuration error.")
    add_operability_arguments(op)
    op.set_defaults(func=_cmd_operability)

    mo = sub.add_parser("monitor", help="live terminal view of a running gateway over Zenoh")
    mo.add_argument("--interval", type=float, default=0.5, metavar="S", help="redraw period (default 0.5 s)")
    mo.add_argument("--once", action="store_true", help="print one view and exit")
    mo.add_argument("--duration", type=float, metavar="S")
    _add_zenoh_args(mo)
    mo.set_defaults(func=_cmd_monitor)

    rc = sub.add_parser("record", help="record a gateway's telemetry (state, health, MRU, tracker) to a file")
    rc.add_argument("--out", required=True, metavar="FILE", help="recording to write (JSON lines, or MCAP)")
    rc.add_argument("--format", choices=("jsonl", "mcap"),
                    help="file format (default: mcap if FILE ends in .mcap, else jsonl); MCAP opens in Foxglove")
    rc.add_argument("--duration", type=float, metavar="S")
    _add_zenoh_args(rc)
    rc.set_defaults(func=_cmd_record)

    rp = sub.add_parser("report", help="summary and plots (Fig. 7, 9, 10, 11) from a recording")
    rp.add_argument("file", metavar="FILE",
                    help="a recording of hil record or hil demo (telemetry.jsonl or telemetry.mcap)")
    rp.add_argument("--out", metavar="DIR", help="where to write the plots (default: next to FILE)")
    rp.add_argument("--config", metavar="FILE", help="parameters over the defaults (joint limits, ramp)")
    rp.add_argument("--json", action="store_true")
    rp.set_defaults(func=_cmd_report)

    da = sub.add_parser("dashboard", help="the operator's live page in a browser (and Foxglove WebSocket)",
                        description="Serves, on http://127.0.0.1:PORT/, one page (no network needed) with the "
                                    "gateway's live telemetry from Zenoh: tool-point error, base motion, joints "
                                    "against their limits, spools, pressures, loop health, mode, faults, health "
                                    "events, and buttons that send the cmd/... commands and show the reply. "
                                    "--foxglove also serves the telemetry on the Foxglove WebSocket protocol "
                                    "(Foxglove, PlotJuggler).")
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
    _add_zenoh_args(da)
    da.set_defaults(func=_cmd_dashboard)

    ro = sub.add_parser("router", help="a Zenoh router on 127.0.0.1 for the other processes to connect to",
                        description="A Zenoh session in router mode listening on tcp/127.0.0.1:PORT, multicast "
                                    "scouting off (there is no pip zenohd). Start it first.")
    ro.add_argument("--duration", type=float, metavar="S")
    _add_zenoh_args(ro)
    add_rt_argument(ro)
    ro.set_defaults(func=_cmd_router)

    rn = sub.add_parser("run", help="the control process: CANopen devices, MRU over Zenoh, the tool-point law",
                        description="Opens the bus, brings the devices up (identity checked), opens a Zenoh "
                                    "session, and runs the tool-point law at the rig's SYNC rate until SIGINT/"
                                    "SIGTERM or --duration. Exit: 0 done, 2 configuration error, 3 a device "
                                    "failed its start-up.")
    rn.add_argument("--rig", metavar="FILE", help="rig configuration (default: the simulated rig)")
    rn.add_argument("--config", metavar="FILE", help="controller, loop and MRU settings over the defaults")
    rn.add_argument("--record", metavar="FILE", help="record every CAN frame (.blf, .asc, .log)")
    rn.add_argument("--duration", type=float, metavar="S")
    rn.add_argument("--start-mode", default="idle", choices=("idle", "hold", "compensate"),
                    help="mode requested once running (default idle)")
    rn.add_argument("--json", action="store_true", help="print the loop statistics as JSON at exit")
    _add_zenoh_args(rn)
    rn.set_defaults(func=_cmd_run)
    return ap


def main(argv: list[str] | None = None) -> int:
    """Exit codes: 0 done, 2 a configuration or usage error (one line on stderr), 1 Zenoh
    could not open a session (one line), 130 interrupted; commands add their own."""
    args = _parser().parse_args(argv)
    try:
        _preflight(args)
        if getattr(args, "rt_priority", 0) and args.func is not _cmd_bus:   # hil bus applies its own
            apply_rt_priority(args.rt_priority, f"hil {args.command}")
        return args.func(args)
    except ConfigError as exc:
        print(f"hil: config error: {_one_line(str(exc))}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("hil: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:
        if type(exc).__module__.split(".")[0] != "zenoh":
            raise
        print(f"hil {args.command}: zenoh: {_one_line(str(exc))}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
