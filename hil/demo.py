"""``hil demo``: the whole system on loopback, each part its own process.

    hil router     Zenoh router on tcp/127.0.0.1 (a free port)
    hil bus        the virtual CAN bus (socketcand protocol, a free port)
    hil rig        the simulated rig and its CANopen devices, base driven by the platform,
                   publishing the true tool point (the paper's laser tracker)
    hil platform   the Stewart platform simulator: MRU samples at 100 Hz
    hil run        the gateway, entering compensate as soon as the MRU feed is fresh
and this process records every telemetry sample. After ``duration_s`` the gateway
stops (valves neutral), then every other process is stopped by its pid, in
reverse order, also on Ctrl-C or an error. The summary comes from the recording
(error from the tracker), the gateway's loop statistics and the bus statistics.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import time
from importlib import resources
from pathlib import Path

from hil import zenoh_link as zl
from hil.params import load_config
from hil.progress import ProgressBar
from hil.recording import (
    TIMESERIES_COLUMNS,
    Recorder,
    load_recording,
    summarize,
    to_timeseries,
)
from hil.rt import SIM_PRIORITY
from simulated_bus.proc import python_cmd, run_process

__all__ = ["DEMO_RIG_REPLACEMENTS", "demo_overrides", "demo_rig_text", "format_demo_summary", "run_demo", "to_toml"]

RIG_NAME = "demo"


def _free_port() -> int:
    return zl.free_tcp_port()


#: the valves' watchdogs raised to match demo.toml's tolerance of VM stalls (rig.toml text replacements)
DEMO_RIG_REPLACEMENTS = {"setpoint_timeout_ms = 100": "setpoint_timeout_ms = 400",
                         "consumer_heartbeat_ms = 200": "consumer_heartbeat_ms = 600"}


def demo_overrides() -> dict:
    """hil/data/demo.toml as override tables (the demo's tolerance of a shared VM)."""
    import tomllib

    return tomllib.loads(resources.files("hil").joinpath("data", "demo.toml").read_text(encoding="utf-8"))


def demo_rig_text(bus_port: int, tolerant: bool = True) -> str:
    """The shipped rig.toml on the virtual bus at ``bus_port``; with ``tolerant`` the valve
    watchdogs of :data:`DEMO_RIG_REPLACEMENTS`."""
    text = resources.files("hil").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    text = text.replace("port = 29536", f"port = {bus_port}")
    if tolerant:
        for a, b in DEMO_RIG_REPLACEMENTS.items():
            text = text.replace(a, b)
    return text


def _demo_config(out: Path, user_config: str | None) -> Path:
    """hil/data/demo.toml, with the user's file (if any) merged on top, written to ``out``."""
    from hil.params import merge_overrides, raw_defaults, read_toml

    base = demo_overrides()
    if user_config:
        base = _deep_merge(base, read_toml(user_config))
    merge_overrides(raw_defaults(), base)  # refuses unknown keys, naming them
    path = out / "demo-config.toml"
    path.write_text(to_toml(base), encoding="utf-8")
    return path


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def to_toml(d: dict, prefix: str = "") -> str:
    """Enough TOML for override tables of scalars and lists of numbers."""
    lines, tables = [], []
    for k, v in d.items():
        if isinstance(v, dict):
            tables.append((k, v))
        else:
            lines.append(f"{k} = {json.dumps(v)}")
    out = ""
    if lines:
        out += (f"[{prefix}]\n" if prefix else "") + "\n".join(lines) + "\n"
    for k, v in tables:
        out += to_toml(v, f"{prefix}.{k}" if prefix else k)
    return out


def run_demo(duration_s: float = 30.0, out_dir: str | Path | None = None, progress: bool = True,
             config: str | None = None) -> dict:
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="hil-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    config_path = _demo_config(out, config)
    cfg = load_config(config_path)
    zport, bport = _free_port(), _free_port()
    zargs = ["--zenoh-port", str(zport), "--rig-name", RIG_NAME]
    cfg_args = ["--config", str(config_path)]
    rig_toml = out / "rig.toml"
    rig_toml.write_text(demo_rig_text(bport), encoding="utf-8")
    rt = ["--rt-priority", str(SIM_PRIORITY)]      # the simulated devices, as separate hardware (hil.rt)
    epoch = time.time() + 3.0
    recording = out / "telemetry.jsonl"
    gw_lines: list[str] = []
    bus_stats: dict = {}
    with contextlib.ExitStack() as stack:
        stack.enter_context(run_process(python_cmd("-m", "hil", "router", *zargs, *rt), r"hil router:"))
        bus = stack.enter_context(run_process(
            python_cmd("-m", "hil", "bus", "--port", str(bport), *rt), r"listening on"))
        import zenoh

        session = zenoh.open(zl.make_config("client", port=zport))
        stack.callback(session.close)
        recorder = Recorder(session, zl.Keys(RIG_NAME), recording)
        stack.callback(recorder.close)
        stack.enter_context(run_process(python_cmd(
            "-m", "hil", "rig", "--rig", str(rig_toml), "--platform", "--epoch", repr(epoch), "--tracker",
            *cfg_args, *zargs, *rt), r"hil rig: \d+ simulated"))
        stack.enter_context(run_process(python_cmd(
            "-m", "hil", "platform", "--epoch", repr(epoch), *cfg_args, *zargs, *rt), r"hil platform: publishing"))
        gw = stack.enter_context(run_process(python_cmd(
            "-m", "hil", "run", "--rig", str(rig_toml), "--start-mode", "compensate", "--json",
            "--duration", repr(duration_s), *cfg_args, *zargs), r"hil run: \d+ devices up", stop_timeout=10.0))
        bar = ProgressBar(f"hil demo {duration_s:g} s", enabled=progress)
        t0 = time.monotonic()
        try:
            while gw.alive() and time.monotonic() - t0 < duration_s + 20.0:
                el = time.monotonic() - t0
                bar(min(1.0, el / duration_s))
                if not bus_stats and el > 0.8 * duration_s:
                    with contextlib.suppress(OSError, ValueError):
                        from simulated_bus.vbus import query_stats

                        bus_stats = query_stats("127.0.0.1", bport)
                time.sleep(0.1)
        finally:
            bar(1.0)
            bar.close()
        gw.stop(10.0)
        gw_lines = list(gw.lines)
        del bus
    rec = load_recording(recording)
    m = cfg.manipulator
    summary = summarize(rec, m.q_min, m.q_max, cfg.loop.ramp_s)
    gw_stats = next((json.loads(l) for l in reversed(gw_lines) if l.startswith("{")), None)
    if gw_stats is None:
        summary["gateway_error"] = " | ".join(gw_lines[-5:])
    else:
        for k in ("loop_lateness_p99_us", "overrun_frac", "compute_p99_us", "mru_age_p99_ms", "cycles",
                  "overruns", "skipped", "skipped_frac", "incomplete", "faults", "mru_rejected", "bus", "cpu_frac"):
            summary[k] = gw_stats.get(k)
    ch = bus_stats.get("channels", {}).get("vcan0") if bus_stats else None
    summary["bus_load_frac"] = ch["load_pct"] / 100.0 if ch else float("nan")
    summary["bus_frames_s"] = ch["frames_s"] if ch else float("nan")
    summary["out_dir"] = str(out)
    data = to_timeseries(rec)
    if len(data):
        from hil.report import write_csv, write_plots

        write_csv(out / "timeseries.csv", data, TIMESERIES_COLUMNS)
        summary["plots"] = [str(p) for p in write_plots(out, data, TIMESERIES_COLUMNS, m.q_min, m.q_max)]
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n", encoding="utf-8")
    return summary


def format_demo_summary(s: dict) -> str:
    if "error" in s:
        return f"hil demo: {s['error']}\n{json.dumps(s, indent=2)}"
    units = ("rad", "rad", "m")
    lines = [
        f"compensating for       {s['duration_s']:.1f} s (after the ramp-in)",
        f"tool-point error       RMS {s['error_rms_mm']:.3f} mm   peak {s['error_peak_mm']:.3f} mm"
        f"   (earth frame, {s['error_source']})",
        f"base heave             RMS {s['heave_rms_mm']:.1f} mm",
        f"error / heave          {100 * s['error_ratio']:.2f} %",
        "min margin to limits   " + "   ".join(f"q{i + 1} {v:+.4f} {u}"
                                            for i, (v, u) in enumerate(zip(s["min_limit_margin"], units))),
        f"spools saturated       {100 * s['spool_saturated_frac']:.2f} % of telemetry samples",
    ]
    if s.get("loop_lateness_p99_us") is not None:
        lines += [
            f"loop                   lateness p99 {s['loop_lateness_p99_us']:.0f} us, compute p99 "
            f"{s['compute_p99_us']:.0f} us, overruns {100 * s['overrun_frac']:.2f} % "
            f"({s['overruns']} of {s['cycles']} cycles, {s['skipped']} deadlines skipped), gateway CPU "
            f"{100 * s['cpu_frac']:.0f} % of a core",
            f"MRU                    {s['mru_rate_hz']:.1f} Hz, age at use p99 {s['mru_age_p99_ms']:.1f} ms, "
            f"rejected {s['mru_rejected']}",
            f"faults                 {s['faults'] or 'none'}",
        ]
    else:
        lines.append(f"gateway                no statistics: {s.get('gateway_error', '')}")
    lines.append(f"CAN bus                {s['bus_frames_s']:.0f} frames/s, load {100 * s['bus_load_frac']:.1f} % "
                 f"of 1 Mbit/s")
    lines.append(f"written to             {s['out_dir']}")
    return "\n".join(lines)


def main_demo(duration_s: float, out_dir, as_json: bool, progress: bool, config: str | None) -> int:
    s = run_demo(duration_s, out_dir, progress, config)
    print(json.dumps(s) if as_json else format_demo_summary(s))
    if "error" in s:
        print("hil demo: the gateway never compensated long enough to measure it", file=sys.stderr)
        return 1
    return 0
