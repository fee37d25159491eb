"""The live demo against the gateway issue's targets, with the machine's own jitter
as the baseline measured in the same run.

Runs `hil demo` --repeats times for --duration s and prints, per run and as
medians (min..max): loop lateness p99 (target <= 300 us), overruns (<= 0.5 % of
cycles), compute p99 (<= 200 us), earth-frame error / heave (<= 5 %), gateway CPU
(<= 40 % of one core), MRU age at use p99 (<= 20 ms at 100 Hz).
SYNC -> first valve RPDO (bus stamps, wire time on), as its excess over the rig file's wire
floor: p50 within 250 us, p99 within 1 ms of it.
Baseline: before the demos, a bare Python loop with the gateway's period, timing
rule (sleep, spin, skip missed deadlines) and scheduling priority, doing nothing,
alone on the machine for --baseline-s: its lateness p99 and overrun fraction are
the floor of this machine, what no program could beat here. Each timing figure is printed
with its ratio to that floor. The SYNC -> RPDO figures have a floor of their own,
measured next: the demo's bus path with the same frames, processes and priorities and
no application work in it (bench/sync_path_floor.py, --path-cycles SYNC cycles).

    python bench/demo_targets.py [--duration 30] [--repeats 3] [--baseline-s 10] [--path-cycles 3000]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from hil.core.params import load_config
from hil.core.rt import missed_deadlines, sched_fifo, sleep_until
from hil.tools.demo import run_demo

sys.path.insert(0, str(Path(__file__).resolve().parent))      # its sibling, run as a script or with -m
from sync_path_floor import measure as sync_path_floor  # noqa: E402
from sync_path_floor import over_floor  # noqa: E402

TARGETS = [  # key, label, scale, unit, limit (<=)
    ("loop_lateness_p99_us", "loop lateness p99", 1.0, "us", 300.0),
    ("overrun_frac", "overruns", 100.0, "%", 0.5),
    ("skipped_frac", "skipped deadlines", 100.0, "%", None),
    ("incomplete_frac", "incomplete inputs", 100.0, "%", None),   # cycles whose TPDOs were not all in by collect_frac
    ("compute_p99_us", "compute p99", 1.0, "us", 200.0),
    ("error_ratio", "error / heave", 100.0, "%", 5.0),
    ("cpu_frac", "gateway CPU", 100.0, "% core", 40.0),
    ("mru_age_p99_ms", "MRU age p99", 1.0, "ms", 20.0),
    # SYNC -> first valve RPDO, from the bus's own stamps, less the wire floor of the rig file (issue 13)
    ("sync_to_rpdo_p50_over_floor_us", "SYNC->RPDO p50 - floor", 1.0, "us", 250.0),
    ("sync_to_rpdo_p99_over_floor_us", "SYNC->RPDO p99 - floor", 1.0, "us", 1000.0),
]


def _derived(s: dict) -> dict:
    """The summary with the SYNC -> RPDO figures as excess over the wire floor."""
    s = over_floor(s)
    if s.get("cycles"):
        s["incomplete_frac"] = (s.get("incomplete") or 0) / s["cycles"]
    return s


def _work(n: int) -> float:
    """A fixed amount of pure-Python arithmetic (no allocation, no system call)."""
    x = 0.0
    for i in range(n):
        x += i * 1e-9
    return x


def _calibrate(target_s: float) -> int:
    """Iterations of :func:`_work` that take ``target_s`` on this machine (median of 21)."""
    n = 1000
    t = []
    for _ in range(21):
        t0 = time.perf_counter()
        _work(n)
        t.append(time.perf_counter() - t0)
    return max(1, round(n * target_s / statistics.median(t)))


def baseline(seconds: float, period_s: float = 0.002, spin_s: float = 0.0003,
             rt_priority: int = 0, work_s: float = 100e-6) -> dict:
    """The VM's own floor: a bare loop with the gateway's timing rule (sleep to ``spin_s``
    before each absolute deadline, spin, count and skip missed deadlines) and nothing
    to do, at the gateway's period and scheduling, alone on the machine.

    Each cycle also times a fixed ``work_s`` of pure-Python arithmetic (calibrated
    first; about the gateway's compute median): its p99 is the floor for the compute
    p99, what the machine adds to a fixed amount of work.

    Returns lateness p99 (us), overrun fraction (cycles that ended after the next
    deadline / cycles), skipped fraction (skipped deadlines / all deadlines), the fixed
    work's p50 and p99 (us), gaps over 10 ms and the longest gap (ms)."""
    note = (sched_fifo(rt_priority) or "") if rt_priority > 0 else ""
    n_work = _calibrate(work_s)
    late, work, overruns, skipped_total = [], [], 0, 0
    t = time.monotonic() + period_s
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sleep_until(t, spin_s)
        late.append(time.monotonic() - t)
        w0 = time.perf_counter()
        _work(n_work)
        work.append(time.perf_counter() - w0)
        t += period_s
        skipped = missed_deadlines(t, period_s, time.monotonic())
        if skipped:
            overruns += 1
            skipped_total += skipped
            t += skipped * period_s
    if rt_priority > 0 and not note:
        sched_fifo(0)
    a = np.array(late)
    return {"lateness_p99_us": float(np.percentile(a, 99) * 1e6), "overrun_frac": overruns / len(a),
            "skipped_frac": skipped_total / (len(a) + skipped_total),
            "work_p50_us": float(np.percentile(work, 50) * 1e6), "work_p99_us": float(np.percentile(work, 99) * 1e6),
            "gaps_10ms": int((a > 0.01).sum()), "max_gap_ms": float(a.max() * 1e3), "note": note}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--baseline-s", type=float, default=10.0)
    ap.add_argument("--path-cycles", type=int, default=3000)
    a = ap.parse_args()
    cfg = load_config(None)
    b = baseline(a.baseline_s, 1.0 / 500.0, cfg.loop.spin_s, cfg.loop.rt_priority)
    print(f"baseline: a bare loop at 500 Hz, the gateway's timing rule and priority (SCHED_FIFO "
          f"{cfg.loop.rt_priority}{', ' + b['note'] if b['note'] else ''}), nothing else running, {a.baseline_s:g} s:\n"
          f"  lateness p99 {b['lateness_p99_us']:.0f} us, overruns {100 * b['overrun_frac']:.2f} % of cycles, "
          f"skipped {100 * b['skipped_frac']:.2f} % of deadlines, "
          f"{b['gaps_10ms']} gaps > 10 ms, longest {b['max_gap_ms']:.1f} ms\n"
          f"  a fixed {b['work_p50_us']:.0f} us (median) of Python work each cycle: p99 {b['work_p99_us']:.0f} us")
    path = sync_path_floor(a.path_cycles, 500.0)
    print(f"path floor: the demo's bus path with no application work, {a.path_cycles} SYNC cycles: SYNC -> RPDO "
          f"p50 {path['sync_to_rpdo_p50_over_floor_us']:.0f} us, p99 {path['sync_to_rpdo_p99_over_floor_us']:.0f} us "
          f"above the wire floor of {path['wire_floor_us']:.0f} us")
    runs = []
    for i in range(a.repeats):
        s = _derived(run_demo(a.duration, None, progress=False))
        runs.append(s)
        vals = "  ".join(f"{lab} {s.get(k, float('nan')) * sc:.2f} {u}" for k, lab, sc, u, _ in TARGETS
                         if s.get(k) is not None)
        problem = f"  NOT MEASURED: {s['error']}" if s.get("error") else ""      # e.g. no stretch of compensation
        print(f"run {i + 1}: {vals}  faults {s.get('faults')}{problem}")
    print()
    floor = {"loop_lateness_p99_us": b["lateness_p99_us"], "overrun_frac": 100 * b["overrun_frac"],
             "skipped_frac": 100 * b["skipped_frac"], "compute_p99_us": b["work_p99_us"],
             "sync_to_rpdo_p50_over_floor_us": path["sync_to_rpdo_p50_over_floor_us"],
             "sync_to_rpdo_p99_over_floor_us": path["sync_to_rpdo_p99_over_floor_us"]}
    for k, lab, sc, u, lim in TARGETS:
        v = [r[k] * sc for r in runs if r.get(k) is not None]
        if not v:
            print(f"{lab:18}: no value")
            continue
        med = statistics.median(v)
        verdict = "no target" if lim is None else f"target <= {lim:g}: {'PASS' if med <= lim else 'FAIL'}"
        what = "the path floor" if k.startswith("sync_to_rpdo") else "the bare loop's floor"
        base = (f"; {what} here {floor[k]:.2f}, ratio {med / floor[k]:.2f}"
                if floor.get(k) is not None and floor[k] > 0 else "")
        print(f"{lab:18}: median {med:8.2f} {u:6} (min {min(v):.2f}, max {max(v):.2f}); {verdict}{base}")

if __name__ == "__main__":
    main()
