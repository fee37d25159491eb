"""Soak of the demo: resident memory of every process and the gateway's overruns over time.

Runs the whole demo (hil.tools.demo.run_demo: router, bus, rig, platform, gateway at the
rig's 500 Hz, each its own process) for --duration s (default 600) and every
--interval s (default 10) samples
  - VmRSS (/proc/PID/status) of every process the demo started, found as children
    of this process by their command line (``-m hil router|bus|rig|platform|run``),
    and of this process (it records the telemetry);
  - the gateway's loop counters (cycles, overruns) from the ``loop`` field of its
    telemetry on hil/demo/state, over a Zenoh client session of our own on the
    demo's router (its port read from the router's command line).
Prints a table per minute (RSS per process in MiB at the end of the minute,
overruns and cycles in the minute) and a trend test per series: least-squares
slope over time, after --warmup s (start-up allocations are not a leak), with a
95 % moving-block bootstrap interval (blocks of one minute of samples, so the
interval respects the autocorrelation of the series; fixed seed). The trend test and
the /proc helpers are simulated_bus.soak_trend's (tests/test_soak_trend.py).

Verdict per series: "upward trend" only if the interval lies wholly above zero AND
the slope is above the practical threshold (RSS: --rss-threshold MiB/min, default
0.1 = 1 MiB per 10 min; overruns: --overrun-threshold overruns/min per min,
default 1); otherwise "no upward trend" (within noise, or too small to matter).
Exit code 0 if no series trends upward, 1 otherwise.

    python bench/soak.py [--duration 600] [--interval 10] [--json] [--out DIR]

A benchmark, not a CI test: run it on a quiet machine (other load shows up as overruns).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from dataclasses import asdict

import numpy as np

from simulated_bus.soak_trend import ORDER, children, option, rates_per_min, role_of, rss_kib, trend

# --------------------------------------------------------------------------- the soak

class LoopWatch:
    """The latest ``loop`` counters of the gateway's telemetry (hil/<rig>/state) over Zenoh."""

    def __init__(self, port: int, rig_name: str) -> None:
        import zenoh

        from hil.link import zenoh_link as zl
        self.lock = threading.Lock()
        self.last: dict | None = None
        self.samples = 0
        self.session = zenoh.open(zl.make_config("client", port=port))
        self.sub = zl.Subscriber(self.session, zl.Keys(rig_name).state, self._on)

    def _on(self, data: dict, info=None) -> None:
        loop = data.get("loop") if isinstance(data, dict) else None
        if isinstance(loop, dict):
            with self.lock:
                self.last = dict(loop)
                self.samples += 1

    def latest(self) -> dict | None:
        with self.lock:
            return None if self.last is None else dict(self.last)

    def close(self) -> None:
        try:
            self.sub.close()
        finally:
            self.session.close()


def soak(duration_s: float, interval_s: float = 10.0, out_dir: str | None = None,
         say=lambda *a: None) -> dict:
    """Run the demo for ``duration_s`` and sample it every ``interval_s``; the raw samples."""
    from hil.tools.demo import RIG_NAME, run_demo

    me = os.getpid()
    result: dict = {}

    def demo() -> None:
        try:
            result["summary"] = run_demo(duration_s, out_dir, progress=False)
        except BaseException as exc:  # noqa: BLE001 - reported, the sampler must stop
            result["error"] = f"{type(exc).__name__}: {exc}"

    th = threading.Thread(target=demo, name="demo", daemon=True)
    th.start()
    samples: list[dict] = []
    watch: LoopWatch | None = None
    pids: dict[str, int] = {}
    port: str | None = None
    try:
        # wait for the gateway: the demo starts it after the others are ready
        end = time.monotonic() + 120.0
        while th.is_alive() and time.monotonic() < end and "gateway" not in pids:
            for pid, argv in children(me).items():
                role = role_of(argv)
                if role is not None:
                    pids.setdefault(role, pid)
                    if role == "router":
                        port = option(argv, "--zenoh-port")
            time.sleep(0.2)
        pids["soak"] = me
        if port is not None:
            import zenoh

            for _ in range(20):
                try:
                    watch = LoopWatch(int(port), RIG_NAME)
                    break
                except zenoh.ZError as exc:
                    say(f"soak: Zenoh router not reachable yet ({exc}); retrying")
                    time.sleep(0.5)
        say(f"soak: processes {pids}; sampling every {interval_s:g} s for {duration_s:g} s")
        t0 = time.monotonic()
        k = 0
        while th.is_alive():
            now = time.monotonic() - t0
            rss = {role: rss_kib(pid) for role, pid in pids.items()}
            if rss.get("gateway") is None:
                break                      # the gateway has finished: the run is over
            loop = watch.latest() if watch is not None else None
            samples.append({"t_s": now, "rss_kib": rss,
                            "cycles": loop.get("cycles") if loop else None,
                            "overruns": loop.get("overruns") if loop else None})
            if k % max(1, round(60.0 / interval_s)) == 0:
                say(f"soak: t {now:6.0f} s  " + "  ".join(
                    f"{r} {v / 1024:.1f}" for r, v in rss.items() if v is not None) + " MiB"
                    + (f"  overruns {loop['overruns']} of {loop['cycles']}" if loop else ""))
            k += 1
            next_t = t0 + k * interval_s
            while th.is_alive() and time.monotonic() < next_t:
                time.sleep(min(0.5, max(0.0, next_t - time.monotonic())))
    finally:
        if watch is not None:
            watch.close()
        th.join(duration_s + 120.0)
    return {"duration_s": duration_s, "interval_s": interval_s, "pids": pids, "samples": samples,
            "telemetry_samples": watch.samples if watch is not None else 0,
            "demo_error": result.get("error"),
            "demo_summary": {k: result.get("summary", {}).get(k) for k in
                             ("cycles", "overruns", "overrun_frac", "loop_lateness_p99_us", "faults", "error_ratio",
                              "out_dir")}}


def analyse(raw: dict, warmup_s: float, rss_threshold: float, overrun_threshold: float) -> dict:
    """Per-minute table and trends from the raw samples of :func:`soak`."""
    samples = raw["samples"]
    roles = [r for r in ORDER if r in raw["pids"]]
    t = np.array([s["t_s"] for s in samples], float)
    minutes = []
    per_min = max(1, round(60.0 / raw["interval_s"]))
    marks = list(range(per_min, len(samples), per_min))
    if len(samples) > 1 and (not marks or marks[-1] != len(samples) - 1):
        marks.append(len(samples) - 1)        # a last, partial minute
    prev = 0
    for j in marks:
        a, b = samples[prev], samples[j]
        row = {"t_s": b["t_s"], "rss_mib": {r: (b["rss_kib"].get(r) or 0) / 1024.0 for r in roles},
               "overruns": None, "cycles": None}
        if a["cycles"] is not None and b["cycles"] is not None:
            row["overruns"] = b["overruns"] - a["overruns"]
            row["cycles"] = b["cycles"] - a["cycles"]
        minutes.append(row)
        prev = j
    loop_ok = [s for s in samples if s["cycles"] is not None]
    w = min(warmup_s, 0.25 * (t[-1] if len(t) else 0.0))
    keep = t >= w
    block = max(2, round(60.0 / raw["interval_s"]))
    trends = {}
    for r in roles:
        y = np.array([(s["rss_kib"].get(r) or math.nan) / 1024.0 for s in samples], float)
        ok = keep & np.isfinite(y)
        trends[f"rss_{r}_mib_per_min"] = asdict(trend(t[ok] / 60.0, y[ok], rss_threshold, block=block))
    lt = np.array([s["t_s"] for s in loop_ok], float)
    lo = np.array([s["overruns"] for s in loop_ok], float)
    if len(lt) >= 2:
        tm, rate = rates_per_min(lt, lo)
        ok = tm * 60.0 >= w
        trends["overruns_per_min_per_min"] = asdict(trend(tm[ok], rate[ok], overrun_threshold, block=block))
    first = samples[0]["rss_kib"] if samples else {}
    last = samples[-1]["rss_kib"] if samples else {}
    return {
        "warmup_s": w,
        "rss_start_mib": {r: (first.get(r) or 0) / 1024.0 for r in roles},
        "rss_end_mib": {r: (last.get(r) or 0) / 1024.0 for r in roles},
        "overruns_total": loop_ok[-1]["overruns"] if loop_ok else None,
        "cycles_total": loop_ok[-1]["cycles"] if loop_ok else None,
        "minutes": minutes,
        "trends": trends,
        "upward": sorted(k for k, v in trends.items() if v["verdict"] == "upward trend"),
    }


def format_report(raw: dict, an: dict) -> str:
    roles = [r for r in ORDER if r in raw["pids"]]
    head = f"{'t_s':>6} " + " ".join(f"{r:>9}" for r in roles) + f" {'overruns':>9} {'cycles':>8}"
    lines = ["RSS (MiB) per process at the end of each minute; gateway overruns and cycles since the row before",
             head]
    for row in an["minutes"]:
        lines.append(f"{row['t_s']:6.0f} " + " ".join(f"{row['rss_mib'][r]:9.1f}" for r in roles)
                     + f" {row['overruns'] if row['overruns'] is not None else '-':>9}"
                     + f" {row['cycles'] if row['cycles'] is not None else '-':>8}")
    lines.append("start  " + "  ".join(f"{r} {v:.1f}" for r, v in an["rss_start_mib"].items()) + " MiB")
    lines.append("end    " + "  ".join(f"{r} {v:.1f}" for r, v in an["rss_end_mib"].items()) + " MiB")
    lines.append(f"gateway: {an['overruns_total']} overruns in {an['cycles_total']} cycles; "
                 f"{raw['telemetry_samples']} telemetry samples")
    lines.append(f"trends after {an['warmup_s']:.0f} s warm-up (OLS slope, 95 % block-bootstrap interval):")
    for k, v in an["trends"].items():
        lines.append(f"  {k:<32} {v['slope']:+9.4f}  [{v['lo']:+9.4f}, {v['hi']:+9.4f}]  n {v['n']:3d}  "
                     f"threshold {v['threshold']:g}: {v['verdict']}")
    if raw.get("demo_error"):
        lines.append(f"demo error: {raw['demo_error']}")
    lines.append("verdict: " + ("no upward trend" if not an["upward"] else "upward trend in " + ", ".join(an["upward"])))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=600.0, metavar="S", help="gateway run time (default 600 s)")
    ap.add_argument("--interval", type=float, default=10.0, metavar="S", help="sampling period (default 10 s)")
    ap.add_argument("--warmup", type=float, default=60.0, metavar="S",
                    help="samples before this are left out of the trends (default 60 s, at most a quarter of the run)")
    ap.add_argument("--rss-threshold", type=float, default=0.1, metavar="MIB_PER_MIN",
                    help="smallest RSS slope called a trend (default 0.1 MiB/min)")
    ap.add_argument("--overrun-threshold", type=float, default=1.0, metavar="PER_MIN_PER_MIN",
                    help="smallest slope of the overrun rate called a trend (default 1 overrun/min per min)")
    ap.add_argument("--out", metavar="DIR", help="the demo's output directory (default: a temp dir)")
    ap.add_argument("--json", action="store_true", help="print raw samples, table and trends as one JSON object")
    a = ap.parse_args(argv)
    for name in ("duration", "interval"):
        v = getattr(a, name)
        if not (math.isfinite(v) and v > 0):
            ap.error(f"--{name}: {v} must be > 0")
    say = (lambda *x: None) if a.json else (lambda *x: print(*x, file=sys.stderr, flush=True))
    raw = soak(a.duration, a.interval, a.out, say)
    if not raw["samples"]:
        print(f"soak: no samples ({raw.get('demo_error') or 'the gateway never came up'})", file=sys.stderr)
        return 2
    an = analyse(raw, a.warmup, a.rss_threshold, a.overrun_threshold)
    if a.json:
        print(json.dumps({**raw, **an}))
    else:
        print(format_report(raw, an))
    return 0 if not an["upward"] else 1


if __name__ == "__main__":
    sys.exit(main())
