"""bench/cpu_per_cycle.py runs as documented (``python3 -m bench.cpu_per_cycle``) with a short
demo and tiny floor counts, and prints its table: every process of ``hil demo`` with its CPU per
cycle (user, sys, total, share of a core), its threads, the floors of the gateway, the bus and
the rig with their ratios, and the total. Functional only: no figure is compared with a time."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
NUM = r"(\d+\.\d+)"
PROCESSES = ("hil run (gateway)", "hil bus (virtual bus)", "hil rig (simulated rig)", "hil demo (parent)",
             "hil platform", "hil router (Zenoh)")


def test_cpu_per_cycle_prints_every_process_with_its_floor_and_the_total():
    r = subprocess.run([sys.executable, "-m", "bench.cpu_per_cycle", "--duration", "3", "--warmup", "2",
                        "--floor-cycles", "40", "--floor-repeats", "1"], cwd=ROOT, capture_output=True, text=True,
                       timeout=300)
    out = r.stdout
    assert r.returncode == 0, out + r.stderr
    assert re.search(rf"^cpu_per_cycle: hil demo, window {NUM} s = \d+ cycles at \d+ Hz", out, re.M), out
    for name in PROCESSES:
        m = re.search(rf"^{re.escape(name)}\s+{NUM}\s+{NUM}\s+{NUM}\s+{NUM}", out, re.M)
        assert m, f"no row for {name!r} in:\n{out}"
        user, sys_, total, _share = (float(g) for g in m.groups())
        assert abs(user + sys_ - total) < 0.2, name
    for name in PROCESSES[:3]:                        # those three have a floor and a ratio
        assert re.search(rf"^{re.escape(name)}(\s+{NUM}){{7}}\s*$", out, re.M), f"{name}: no floor and ratio\n{out}"
        assert f"floor {name}: " in out
    assert re.search(r"^  (MainThread|main)\s", out, re.M), out   # threads under their process (named, or the tid's)
    assert re.search(rf"^all six processes\s+{NUM}\s+{NUM}\s*$", out, re.M), out
    # the demo's own summary, whether or not it compensated long enough to measure (on a machine too
    # slow for the bench's 500 Hz it says why: "demo: NOT MEASURED: ...")
    assert re.search(r"^demo: .*sync_to_rpdo_p50_us \d+.*; faults ", out, re.M), out


def test_cpu_per_cycle_refuses_counts_below_one():
    r = subprocess.run([sys.executable, "-m", "bench.cpu_per_cycle", "--floor-cycles", "0"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "--floor-cycles and --floor-repeats must be at least 1" in r.stderr
