"""`hil operability`: the sea-state grid on Dask against the scalar `hil sim`, in the same run (issue 15).

1. Scalar: `hil sim` (hil.tools.sim.run_sim) of the shipped configuration, --scalar-duration simulated
   seconds, --repeats times: real-time factor on one core (median, min, max).
2. The grid: `hil operability` with its defaults, 11 Hs (0.5:3.0:0.25) x 9 T (5:13:1) x 3 seeds x
   600 s = 178,200 s simulated, on a LocalCluster of --workers processes (127.0.0.1). Prints the
   wall time, the aggregate real-time factor and its ratio to the scalar one.
   Target: <= 600 s on 2 cores, i.e. >= 300x real time in aggregate.
3. Contention: the machine's busy CPU time during the grid (/proc/stat) against the CPU time of
   this process and the cluster's workers (psutil), and the load average before and after. On a
   shared machine the grid gets only part of the 2 cores; the wall figure printed is what it got,
   and the simulated seconds per CPU-second used (for the grid and for the scalar hil sim) give
   the speed on cores of its own. A line every 30 s shows the progress.

    python bench/operability.py [--workers 2] [--out DIR] [--hs ... --period ... --seeds N --duration S]

--out DIR keeps the grid's operability.csv/.json/.png (docs/tools.md's docs/operability.png is the PNG of
the default grid). The grid is one long measurement (about 10 minutes): run it once.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path


def _busy_jiffies() -> tuple[int, int]:
    """(busy, total) clock ticks of all CPUs since boot (/proc/stat)."""
    with open("/proc/stat", encoding="ascii") as fh:
        vals = [int(v) for v in fh.readline().split()[1:]]
    idle = vals[3] + vals[4]
    return sum(vals) - idle, sum(vals)


def _cpu(p) -> float:
    """User + system CPU seconds of a psutil.Process (0 once it is gone)."""
    try:
        t = p.cpu_times()
        return t.user + t.system
    except Exception:  # noqa: BLE001 - psutil.NoSuchProcess
        return 0.0


def scalar_speed(duration_s: float, repeats: int) -> dict:
    from hil.core.params import load_config
    from hil.tools.sim import run_sim

    cfg = load_config(overrides={"sim": {"duration_s": duration_s}})
    run_sim(load_config(overrides={"sim": {"duration_s": 0.5}}))  # imports and caches
    rtf, per_cpu = [], []
    for _ in range(repeats):
        c0 = time.process_time()
        rtf.append(run_sim(cfg).summary["realtime_factor"])
        per_cpu.append(duration_s / (time.process_time() - c0))
        print(f"  hil sim {duration_s:g} s: {rtf[-1]:.1f}x real time (wall), {per_cpu[-1]:.1f} simulated s per "
              "CPU-s", flush=True)
    return {"duration_s": duration_s, "realtime_factor": rtf, "median": statistics.median(rtf),
            "min": min(rtf), "max": max(rtf), "per_cpu_s": per_cpu, "per_cpu_median": statistics.median(per_cpu),
            "per_cpu_min": min(per_cpu), "per_cpu_max": max(per_cpu)}


def grid(argv: list[str], workers: int, out: Path) -> dict:
    import psutil

    from hil.tools.commands.operability import add_arguments, run
    from hil.tools.executor import DaskExecutor

    ap = argparse.ArgumentParser()
    add_arguments(ap)
    a = ap.parse_args(argv + ["--out", str(out), "--workers", str(workers)])
    with DaskExecutor(n_workers=workers) as ex:
        pids = list(ex.worker_pids().values())
        procs = [psutil.Process(p) for p in pids] + [psutil.Process(os.getpid())]
        cpu0 = [_cpu(p) for p in procs]
        load0 = os.getloadavg()
        busy0, tot0 = _busy_jiffies()
        t0 = time.perf_counter()
        done: dict[str, tuple[float, float]] = {}
        last = [t0]

        def report(msg: dict) -> None:   # a line every 30 s (the progress bar draws only on a terminal)
            if msg["start"] >= done.get(msg["key"], (-1.0, 0.0))[0]:
                done[msg["key"]] = (msg["start"], msg["done_s"])
            now = time.perf_counter()
            if now - last[0] >= 30.0:
                last[0] = now
                sim = sum(v[1] for v in done.values())
                cpu = sum(_cpu(p) for p in procs) - sum(cpu0)
                print(f"  {now - t0:6.0f} s: {sim:,.0f} s simulated, {cpu:.0f} CPU-s used "
                      f"({sim / max(cpu, 1e-9):.0f} simulated s per CPU-s), load {os.getloadavg()[0]:.1f}", flush=True)

        code = run(a, executor=ex, on_event=report)
        wall = time.perf_counter() - t0
        busy1, tot1 = _busy_jiffies()
        load1 = os.getloadavg()
        cpu1 = [_cpu(p) for p in procs]
        restarted = not all(p.is_running() for p in procs)
    res = json.loads((out / "operability.json").read_text())
    hz = os.sysconf("SC_CLK_TCK")
    ours = sum(b - a for a, b in zip(cpu0, cpu1))
    machine = (busy1 - busy0) / hz
    return {"exit": code, "wall_s": wall, "run_wall_s": res["run_wall_s"], "simulated_s": res["simulated_s"],
            "runs": res["runs"], "aggregate_realtime_factor": res["simulated_s"] / res["run_wall_s"],
            "cells": len(res["cells"]), "operable": sum(1 for c in res["cells"] if c["operable"]),
            "cpu_ours_s": ours, "cpu_machine_s": machine, "cpu_others_s": machine - ours,
            "cores": os.cpu_count(), "loadavg_before": load0, "loadavg_after": load1,
            "worker_restarted": restarted}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--scalar-duration", type=float, default=60.0, metavar="S")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", metavar="DIR", help="keep the grid's CSV/JSON/PNG here (default: a temporary dir)")
    ap.add_argument("--json", metavar="FILE", help="also write the figures as JSON here")
    ap.add_argument("--hs", default="0.5:3.0:0.25")
    ap.add_argument("--period", default="5:13:1")
    ap.add_argument("--seeds", default="3")
    ap.add_argument("--duration", default="600")
    a = ap.parse_args()
    print(f"1. scalar hil sim, shipped configuration, {a.repeats} x {a.scalar_duration:g} s:", flush=True)
    sc = scalar_speed(a.scalar_duration, a.repeats)
    print(f"  median {sc['median']:.1f}x real time (min {sc['min']:.1f}, max {sc['max']:.1f}); "
          f"{sc['per_cpu_median']:.1f} simulated s per CPU-s (min {sc['per_cpu_min']:.1f}, max {sc['per_cpu_max']:.1f})",
          flush=True)
    out = Path(a.out) if a.out else Path(tempfile.mkdtemp(prefix="hil_operability_"))
    argv = ["--hs", a.hs, "--period", a.period, "--seeds", a.seeds, "--duration", a.duration, "--no-progress"]
    print(f"\n2. hil operability {' '.join(argv[:-1])} on a LocalCluster of {a.workers} workers:", flush=True)
    g = grid(argv, a.workers, out)
    agg = g["aggregate_realtime_factor"]
    print(f"\n  {g['runs']} runs, {g['simulated_s']:,.0f} s simulated in {g['run_wall_s']:.1f} s of evaluation "
          f"({g['wall_s']:.1f} s with the grid's set-up and outputs): {agg:.0f}x real time in aggregate, "
          f"{agg / sc['median']:.1f}x the scalar hil sim's {sc['median']:.1f}x")
    print(f"  contention: the machine was busy {g['cpu_machine_s']:.0f} CPU-s of {g['cores'] * g['wall_s']:.0f} "
          f"available; this run used {g['cpu_ours_s']:.0f} CPU-s, other processes {g['cpu_others_s']:.0f} CPU-s; "
          f"load average {g['loadavg_before'][0]:.1f} before, {g['loadavg_after'][0]:.1f} after"
          + ("; a worker restarted during the run" if g["worker_restarted"] else ""))
    if g["cpu_ours_s"] > 0:
        per_cpu = g["simulated_s"] / g["cpu_ours_s"]
        g["per_cpu_s"] = per_cpu
        print(f"  per CPU-second used: {per_cpu:.0f} simulated s, {per_cpu / sc['per_cpu_median']:.1f}x the scalar "
              f"hil sim's {sc['per_cpu_median']:.1f}; on 2 cores of its own that is {2 * per_cpu:.0f}x real time, "
              f"{g['simulated_s'] / (2 * per_cpu):.0f} s for this grid (estimated from CPU time)")
    ok = g["run_wall_s"] <= 600.0 and agg >= 300.0
    print(f"  target <= 600 s (>= 300x real time) for the default grid: {'PASS' if ok else 'FAIL'}")
    print(f"  {g['operable']}/{g['cells']} cells operable; outputs in {out}")
    if a.json:
        Path(a.json).write_text(json.dumps({"scalar": sc, "grid": g}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
