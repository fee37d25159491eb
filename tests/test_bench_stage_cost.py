"""bench/stage_cost.py runs as documented (``python3 -m bench.stage_cost``) with tiny counts
and prints every stage of the loop, and every part, with a figure. Functional only: no
figure is compared with a time (the machine's speed is not the subject)."""

from __future__ import annotations

import math
import re
import subprocess
import sys
from pathlib import Path

from hil.gateway.loop import STAGES

ROOT = Path(__file__).resolve().parents[1]
NUMBER = r"(\d+\.\d+)"
PARTS = ("timer (perf_counter pair)", "loop compute (read..write)", "wait: socketcand recv + parse, 8 frames",
         "wait: route + decode, 8 frames", "baseline: PdoCodec.decode alone, 8 frames", "read: DeviceSet.read",
         "read: DeviceSetHardware.read", "read: one empty poll (bus.recv(0))", "write: encode 3 RPDOs",
         "write: DeviceSet.write", "write: send_frames, socketcand", "write: format 3 sends",
         "baseline: sock.sendall, same bytes", "write: send_frames, socketcand, reader process",
         "baseline: sock.sendall, reader process", "baseline: send_frames, python-can virtual",
         "baseline: ToolPointLaw.step alone")


def figure(out: str, name: str) -> tuple[float, float, float, float]:
    """(median, min, max, p99) printed on the line of ``name``; fails naming it if absent."""
    m = re.search(rf"^{re.escape(name)}\s+{NUMBER}\s+\({NUMBER}\.\.{NUMBER}\)\s+{NUMBER}\s*$", out, re.M)
    assert m, f"no figure line for {name!r} in:\n{out}"
    return tuple(float(g) for g in m.groups())


def test_stage_cost_prints_every_stage_and_part_with_a_figure():
    r = subprocess.run([sys.executable, "-m", "bench.stage_cost", "--cycles", "20", "--repeats", "2"], cwd=ROOT,
                       capture_output=True, text=True, timeout=180)
    assert r.returncode == 0, r.stdout + r.stderr
    out = r.stdout
    stages = [s for s in STAGES if s != "telemetry"]          # the bench publishes no telemetry
    assert stages == ["sync", "wait", "read", "checks", "law", "write"]
    for name in [f"loop {s}" for s in stages] + list(PARTS):
        med, lo, hi, p99 = figure(out, name)
        assert all(math.isfinite(x) and x >= 0.0 for x in (med, lo, hi, p99)), name
        assert lo <= med <= hi, f"{name}: median {med} outside its spread {lo}..{hi}"
    assert figure(out, "loop law")[0] > 0.0, "the law never ran in the timed cycles (the loop was not compensating)"
    assert re.search(rf"^compute floor {NUMBER} us median, p99 {NUMBER} us", out, re.M), out
    assert re.search(r"missing TPDOs 0, late 0, implausible 0, bad 0", out), out
    assert "ratios of medians (same run):" in out


def test_stage_cost_refuses_counts_below_one():
    r = subprocess.run([sys.executable, "-m", "bench.stage_cost", "--cycles", "0"], cwd=ROOT, capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "--cycles and --repeats must be at least 1" in r.stderr
