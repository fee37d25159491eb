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

At start it says where everything is (:class:`DemoEndpoints`: the bus, the router,
and commands to paste into another terminal: ``python3 -m can.viewer`` on the bus,
``python3 -m hil monitor`` on the router); ``bus_port`` and ``zenoh_port`` fix the
ports (default: free ones). With ``interface="socketcan"``, ``channel="vcan0"`` the
rig and the gateway use kernel SocketCAN instead of ``hil bus`` (no bus process),
and ``rate_hz`` sets the SYNC rate (e.g. 20 Hz in a slow QEMU guest).
:func:`write_by_hand` writes the demo's rig file and configuration for the
by-hand recipe of docs/demo.md and returns its commands.
"""

from __future__ import annotations

import contextlib
import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from hil.core.params import ConfigError, load_config
from hil.core.rt import SIM_PRIORITY
from hil.link import zenoh_link as zl
from hil.link.zenoh_session import free_tcp_port, make_config
from hil.tools.demo_mru import mru_feed_line, mru_feed_summary, start_mru_feed
from hil.tools.demo_rate import demo_rate_hz, law_step_us, missed_line, rate_line
from hil.tools.progress import ProgressBar
from hil.tools.recording import (
    TIMESERIES_COLUMNS,
    Recorder,
    load_recording,
    summarize,
    to_timeseries,
)
from simulated_bus.demo_config import demo_overrides, demo_rig_file, to_toml
from simulated_bus.processes import Loopback

__all__ = ["DemoEndpoints", "format_demo_summary", "run_demo", "write_by_hand"]

RIG_NAME = "demo"
RIG_BEHIND = "behind real time"       # in the simulated rig's line when the machine is too slow for it


def _free_port() -> int:
    return free_tcp_port()


def _demo_config(out: Path, user_config: str | None, rate_hz: float | None = None,
                 name: str = "demo-config.toml") -> Path:
    """hil/data/demo.toml, with the user's file (if any) merged on top, written to ``out``.
    At a ``rate_hz`` below the telemetry rate, telemetry comes at the loop rate."""
    from hil.core.toml_tables import merge_overrides, raw_defaults, read_toml

    base = demo_overrides()
    if user_config:
        base = _deep_merge(base, read_toml(user_config))
    merged = merge_overrides(raw_defaults(), base)  # refuses unknown keys, naming them
    if rate_hz is not None and merged["loop"]["telemetry_hz"] > rate_hz:
        base = _deep_merge(base, {"loop": {"telemetry_hz": float(rate_hz)}})
    path = out / name
    path.write_text(to_toml(base), encoding="utf-8")
    return path


def _check_rate(rate_hz: float | None) -> None:
    import math

    if rate_hz is not None and not (math.isfinite(rate_hz) and rate_hz > 0.0):
        raise ConfigError(f"--rate: {rate_hz} must be a rate > 0 Hz")


def _port_or_free(port: int | None, option: str) -> int:
    """``port`` if 127.0.0.1 has it free (ConfigError naming ``option`` if not), else a free one."""
    import socket

    if port is None:
        return _free_port()
    if not 1 <= port <= 65535:
        raise ConfigError(f"{option}: {port} must be a TCP port in 1..65535")
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError as exc:
            raise ConfigError(f"{option}: 127.0.0.1:{port} is not free ({exc.strerror})") from None
    return port


@dataclass(frozen=True)
class DemoEndpoints:
    """Where the demo's bus and router are, and how to attach to them."""

    interface: str
    channel: str
    bus_port: int | None           # the virtual bus (socketcand protocol) on 127.0.0.1; None on other interfaces
    zenoh_port: int                # the Zenoh router, tcp/127.0.0.1
    rig_name: str = RIG_NAME

    @property
    def viewer_command(self) -> str:
        if self.interface == "socketcand":
            return (f"python3 -m can.viewer -i socketcand -c {self.channel} "
                    f"--bus-kwargs host=127.0.0.1 port={self.bus_port}")
        return f"python3 -m can.viewer -i {self.interface} -c {self.channel}"

    @property
    def monitor_command(self) -> str:
        return f"python3 -m hil monitor --zenoh-port {self.zenoh_port} --rig-name {self.rig_name}"

    def lines(self) -> list[str]:
        if self.interface == "socketcand":
            bus = f"virtual CAN bus (hil bus, socketcand protocol) on 127.0.0.1:{self.bus_port}, channel {self.channel}"
        else:
            bus = f"python-can {self.interface} channel {self.channel} (no hil bus)"
        out = [f"hil demo: CAN bus       {bus}",
               f"hil demo: Zenoh router  tcp/127.0.0.1:{self.zenoh_port}, keys hil/{self.rig_name}/...",
               f"hil demo: attach with   {self.viewer_command}",
               f"hil demo:          and  {self.monitor_command}"]
        if self.interface == "socketcan":
            out.append(f"hil demo:           or  candump -t a {self.channel}")
        return out


def write_by_hand(out_dir: str | Path, bus_port: int = 29536, zenoh_port: int = 7447, config: str | None = None,
                  interface: str = "socketcand", channel: str = "vcan0", rate_hz: float | None = None) -> str:
    """The by-hand recipe of docs/demo.md with the demo's tolerances: writes ``out_dir``/rig.toml
    (the valves' watchdogs of :data:`simulated_bus.demo_config.DEMO_RIG_REPLACEMENTS`) and ``out_dir``/config.toml
    (hil/data/demo.toml, and ``config`` over it) and returns the commands, one a line."""
    _check_rate(rate_hz)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    cfg = _demo_config(out, config, rate_hz, name="config.toml")
    load_config(cfg)
    rig = out / "rig.toml"
    rig.write_text(demo_rig_file(bus_port, interface, channel, rate_hz), encoding="utf-8")
    z = "" if zenoh_port == 7447 else f" --zenoh-port {zenoh_port}"     # keys hil/rig1/... (the default)
    rt = f" --rt-priority {SIM_PRIORITY}"
    lines = [f"hil router{z}{rt} &"]
    if interface == "socketcand":
        lines.append(f"hil bus --port {bus_port}{rt} &")
    lines += ["T=$(python3 -c 'import time; print(time.time() + 5)')",
              f"hil rig --rig {rig} --config {cfg} --platform --epoch $T --tracker{z}{rt} &",
              f"hil platform --config {cfg} --epoch $T{z}{rt} &",
              f"hil run --rig {rig} --config {cfg} --start-mode compensate{z}"]
    return "\n".join(lines)


def _deep_merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _deep_merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out




def run_demo(duration_s: float = 30.0, out_dir: str | Path | None = None, progress: bool = True,
             config: str | None = None, *, interface: str = "socketcand", channel: str = "vcan0",
             rate_hz: float | None = None, bus_port: int | None = None, zenoh_port: int | None = None,
             announce: Callable[[DemoEndpoints], None] | None = None, dashboard_port: int | None = None,
             on_dashboard: Callable[[str], None] | None = None, mru_format: str | None = None,
             on_rig_trouble: Callable[[str], None] | None = None) -> dict:
    """Run the demo (module docstring); ``announce(endpoints)`` is called once the router
    and the bus are up, before the rig and the gateway start. Returns the summary.
    Telemetry goes to ``telemetry.jsonl`` and, with the same samples, ``telemetry.mcap``
    (hil.tools.mcap_io). With ``dashboard_port`` (0: a free one) the operator's page
    (hil.tools.dashboard) is served on 127.0.0.1 for the run; ``on_dashboard(url)`` hears where.
    ``on_rig_trouble(line)`` hears, as it comes, the simulated rig's line saying that it falls
    behind real time (:mod:`simulated_bus.rig_runner`; also ``rig_behind`` in the summary)."""
    _check_rate(rate_hz)
    socketcand = interface == "socketcand"
    zport = _port_or_free(zenoh_port, "--zenoh-port")
    bport = _port_or_free(bus_port, "--bus-port") if socketcand else None
    out = Path(out_dir) if out_dir is not None else Path(tempfile.mkdtemp(prefix="hil-demo-"))
    out.mkdir(parents=True, exist_ok=True)
    config_path = _demo_config(out, config, rate_hz)
    cfg = load_config(config_path)
    endpoints = DemoEndpoints(interface, channel, bport, zport)
    procs = Loopback(zport, RIG_NAME, config_path)       # the processes' commands (simulated_bus.processes)
    rig_toml = out / "rig.toml"
    rig_toml.write_text(demo_rig_file(bport or 29536, interface, channel, rate_hz), encoding="utf-8")
    epoch = time.time() + 3.0
    recording = out / "telemetry.jsonl"
    gw_lines: list[str] = []
    rig_behind: list[str] = []
    bus_stats: dict = {}
    probed: dict | None = None
    mailbox: dict | None = None
    from devices.busload import cycle_budget
    from devices.config import load_rig_config

    budget = cycle_budget(load_rig_config(rig_toml))
    latency = budget.latency_probe()
    with contextlib.ExitStack() as stack:
        stack.enter_context(procs.router().run())
        if socketcand:
            stack.enter_context(procs.bus(bport).run())
            from simulated_bus.vbus_client import query_stats, start_probe

            start_probe("127.0.0.1", bport, channel, latency)    # SYNC -> RPDO measured by the bus, from its stamps
        if announce is not None:
            announce(endpoints)
        import zenoh

        session = zenoh.open(make_config("client", port=zport))
        stack.callback(session.close)
        recorder = Recorder(session, zl.Keys(RIG_NAME), recording, mcap_path=recording.with_suffix(".mcap"))
        stack.callback(recorder.close)
        if dashboard_port is not None:
            from hil.tools.dashboard import DashboardServer, limits_from_config

            dash = DashboardServer(session, zl.Keys(RIG_NAME), port=dashboard_port,
                                   limits=limits_from_config(cfg)).start()
            stack.callback(dash.close)
            if on_dashboard is not None:
                on_dashboard(dash.url)
        rig = stack.enter_context(procs.rig(rig_toml, epoch).run())
        rig_seen = 0
        bridge = start_mru_feed(stack, procs, epoch, mru_format)      # mru_format: through hil mru-bridge
        gw = stack.enter_context(procs.gateway(rig_toml, "compensate", "--duration", repr(duration_s)).run())
        bar = ProgressBar(f"hil demo {duration_s:g} s", enabled=progress)
        t0 = time.monotonic()
        try:
            while gw.alive() and time.monotonic() - t0 < duration_s + 20.0:
                el = time.monotonic() - t0
                bar(min(1.0, el / duration_s))
                for line in rig.lines[rig_seen:]:          # the rig says when it cannot keep up
                    rig_seen += 1
                    if RIG_BEHIND in line:
                        rig_behind.append(line.strip())
                        if on_rig_trouble is not None:
                            on_rig_trouble(line.strip())
                if socketcand and not bus_stats and el > 0.8 * duration_s:
                    with contextlib.suppress(OSError, ValueError):
                        bus_stats = query_stats("127.0.0.1", bport)
                time.sleep(0.1)
        finally:
            bar(1.0)
            bar.close()
        gw.stop(10.0)
        gw_lines = list(gw.lines)
        if socketcand:
            with contextlib.suppress(OSError, ValueError):            # the whole run's SYNC -> RPDO
                final = query_stats("127.0.0.1", bport)
                probed = final.get("probes", {}).get(channel)
                mailbox = final.get("mailboxes", {}).get(channel)
    rec = load_recording(recording)
    m = cfg.manipulator
    summary = summarize(rec, m.q_min, m.q_max, cfg.loop.ramp_s)
    gw_stats = next((json.loads(l) for l in reversed(gw_lines) if l.startswith("{")), None)
    if gw_stats is None:
        summary["gateway_error"] = " | ".join(gw_lines[-5:])
    else:
        for k in ("loop_lateness_p99_us", "overrun_frac", "compute_p99_us", "mru_age_p99_ms", "cycles",
                  "overruns", "skipped", "skipped_frac", "incomplete", "faults", "mru_rejected", "bus", "cpu_frac",
                  "compute_p50_us", "loop_lateness_p50_us", "stages_us"):
            summary[k] = gw_stats.get(k)
    summary["wire_floor_us"] = round(budget.wire_floor_s * 1e6, 1)
    if socketcand:
        summary.update(probed or latency.percentiles_us())
    ch = bus_stats.get("channels", {}).get(channel) if bus_stats else None
    summary["bus_load_frac"] = ch["load_pct"] / 100.0 if ch else float("nan")
    summary["bus_frames_s"] = ch["frames_s"] if ch else float("nan")
    summary["bus"] = {"interface": interface, "channel": channel, **(summary.get("bus") or {})}
    summary["endpoints"] = {"bus_port": bport, "zenoh_port": zport, "rate_hz": rate_hz}
    summary["out_dir"] = str(out)
    if rig_behind:
        summary["rig_behind"] = rig_behind
    if mailbox is not None:
        summary["bus_mailbox"] = mailbox          # SYNC answers the bus sent from the rig's mailbox, and expired
    summary.update(mru_feed_summary(mru_format, bridge, gw_stats))
    data = to_timeseries(rec)
    if len(data):
        from hil.tools.report import write_csv, write_plots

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
        rate_hz = (s.get("endpoints") or {}).get("rate_hz")
        at = "" if rate_hz is None else f"{rate_hz:g} Hz, "         # said when it is not the rig file's
        lines += [
            f"loop                   {at}lateness p99 {s['loop_lateness_p99_us']:.0f} us, compute p99 "
            f"{s['compute_p99_us']:.0f} us, overruns {100 * s['overrun_frac']:.2f} % "
            f"({s['overruns']} of {s['cycles']} cycles, {s['skipped']} deadlines skipped), gateway CPU "
            f"{100 * s['cpu_frac']:.0f} % of a core",
            f"MRU                    {s['mru_rate_hz']:.1f} Hz, age at use p99 {s['mru_age_p99_ms']:.1f} ms, "
            f"rejected {s['mru_rejected']}",
            f"faults                 {s['faults'] or 'none'}",
        ]
    else:
        lines.append(f"gateway                no statistics: {s.get('gateway_error', '')}")
    if s["bus_frames_s"] == s["bus_frames_s"]:          # measured by the virtual bus
        lines.append(f"CAN bus                {s['bus_frames_s']:.0f} frames/s, load {100 * s['bus_load_frac']:.1f} % "
                     f"of 1 Mbit/s")
    else:
        bus = s.get("bus") or {}
        lines.append(f"CAN bus                load not measured on {bus.get('interface', 'this interface')} "
                     f"(candump {bus.get('channel', '')} shows the frames)")
    if s.get("sync_to_rpdo_p50_us") is not None:
        lines.append(f"SYNC -> valve RPDO     p50 {s['sync_to_rpdo_p50_us']:.0f} us, p99 {s['sync_to_rpdo_p99_us']:.0f} us "
                     f"(bus stamps; wire floor {s['wire_floor_us']:.0f} us)")
    if s.get("stages_us"):
        lines.append("cycle stages p50/p99   " + ", ".join(f"{k} {v['p50']:.0f}/{v['p99']:.0f}"
                                                          for k, v in s["stages_us"].items()) + " us")
    if mru_feed_line(s):
        lines.append(mru_feed_line(s))
    lines.append(f"written to             {s['out_dir']}")
    return "\n".join(lines)


def choose_rate(interface: str, channel: str) -> dict:
    """The demo's rate on this machine (:mod:`hil.tools.demo_rate`): the law step's cost, us,
    the rig file's rate and the rate chosen, Hz."""
    import tomllib

    rig_rate_hz = float(tomllib.loads(demo_rig_file(29536, interface, channel, None))["gateway"]["rate_hz"])
    step_us = law_step_us()
    return {"law_step_us": round(step_us, 2), "rig_rate_hz": rig_rate_hz, "rate_hz": demo_rate_hz(step_us, rig_rate_hz)}


def main_demo(duration_s: float, out_dir, as_json: bool, progress: bool, config: str | None, *,
              interface: str = "socketcand", channel: str = "vcan0", rate_hz: float | None = None,
              bus_port: int | None = None, zenoh_port: int | None = None, write_config: str | None = None,
              dashboard_port: int | None = None, mru_format: str | None = None) -> int:
    if write_config is not None:
        print(write_by_hand(write_config, bus_port or 29536, zenoh_port or 7447, config, interface, channel, rate_hz))
        return 0

    choice, said = None, []
    if rate_hz is None:                  # the rig file's rate where this machine carries it (hil.tools.demo_rate)
        choice = choose_rate(interface, channel)
        if choice["rate_hz"] < choice["rig_rate_hz"]:
            rate_hz = choice["rate_hz"]
            said.append(f"hil demo: {rate_line(choice['law_step_us'], rate_hz, choice['rig_rate_hz'])}")

    def announce(e: DemoEndpoints) -> None:      # once the ports are taken: a config error stays one line
        print("\n".join(said + e.lines()), file=sys.stderr, flush=True)

    s = run_demo(duration_s, out_dir, progress, config, interface=interface, channel=channel, rate_hz=rate_hz,
                 bus_port=bus_port, zenoh_port=zenoh_port, announce=announce, dashboard_port=dashboard_port,
                 on_dashboard=lambda url: print(f"hil demo: dashboard {url}", file=sys.stderr, flush=True),
                 mru_format=mru_format,
                 on_rig_trouble=lambda line: print(f"hil demo: {line}", file=sys.stderr, flush=True))
    if choice is not None:
        s["rate_choice"] = choice
    print(json.dumps(s) if as_json else format_demo_summary(s))
    if "error" in s:
        ran_hz = rate_hz if rate_hz is not None else choice["rig_rate_hz"]
        why = s["rig_behind"][0] if s.get("rig_behind") else missed_line(s.get("bus_mailbox"), ran_hz)
        behind = f" ({why})" if why else ""
        print(f"hil demo: the gateway never compensated long enough to measure it{behind}", file=sys.stderr)
        return 1
    return 0
