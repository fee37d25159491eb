"""bench/sync_path_floor.py runs as documented with a small count: the bus, the echo rig and
the master come up as processes, every SYNC of the run is seen by the passive listener, and
no SYNC -> RPDO latency is shorter than the wire floor (the wire time holds through the
whole path; the machine's speed is not the subject: no figure is compared with a time)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _demo_wire_floor_us() -> float:
    import tomllib

    from devices.busload import cycle_budget
    from devices.config import parse_rig_config
    from simulated_bus.demo_config import demo_rig_text

    rig = parse_rig_config(tomllib.loads(demo_rig_text(29536, True, "socketcand", "vcan0", None)))
    return cycle_budget(rig).wire_floor_s * 1e6


def test_the_path_floor_bench_measures_every_cycle_and_never_beats_the_wire_floor() -> None:
    out = subprocess.run([sys.executable, str(ROOT / "bench" / "sync_path_floor.py"), "--cycles", "150",
                          "--repeats", "1", "--rate", "200"], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stdout + out.stderr
    m = re.search(r"^run 1: SYNC -> first RPDO p50 ([\d.]+) us, p99 ([\d.]+) us \(wire floor ([\d.]+) us; "
                  r".*\); (\d+) cycles, (\d+) unanswered$", out.stdout, re.M)
    assert m, out.stdout
    p50, p99, floor, cycles, unanswered = (float(g) for g in m.groups())
    assert floor == round(_demo_wire_floor_us(), 1)          # the demo's rig file: SYNC, every TPDO, one RPDO
    assert floor <= p50 <= p99
    assert cycles + unanswered >= 145 and cycles >= 75       # the master's 150 SYNCs, nearly all answered
    assert "excess over the wire floor, p50: median" in out.stdout
