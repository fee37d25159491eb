"""The table of docs/faults.md, "Reactions in virtual time": each CAN-side fault on the whole
system in virtual time (hil.tools.sim_system), read off exactly.

Every row is one run of ``tests/sim_faults_support.run_fault`` (the same harness the tests of
tests/test_sim_faults.py judge), seed 11, the fault at --onset s. Nothing here depends on the
machine's speed: the figures are the same on every machine, and the script prints them as the
Markdown rows of the document.

    python bench/sim_reactions.py [--onset 2.5] [--seed 11]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from sim_faults_support import run_fault  # noqa: E402

from hil.tools.fault_schedule import Event  # noqa: E402

ENC1, ENC2, POT3, PRESS2 = 0x18B, 0x18C, 0x18D, 0x28E

#: (scenario, its schedule's first event as (kind, body)), in the document's order
SCENARIOS: tuple[tuple[str, str, dict], ...] = (
    ("sensor_silent (encoder2 silent)", "rig", {"op": "silent", "device": "encoder2"}),
    ("tpdo_drop_all (0x18C)", "bus", {"op": "drop", "cob_id": ENC2, "share": 1.0}),
    ("wrong_dlc (0x18C to 2)", "bus", {"op": "dlc", "cob_id": ENC2, "dlc": 2}),
    ("tpdo_late (0x18D held to 0.15 ms before the next SYNC)", "bus",
     {"op": "delay", "cob_id": POT3, "before_sync_ms": 0.15}),
    ("tpdo_drop_30pct (0x28E)", "bus", {"op": "drop", "cob_id": PRESS2, "share": 0.3, "seed": 1}),
    ("garbage_wrong_length (0x28E, DLC 3)", "bus",
     {"op": "garbage", "cob_id": PRESS2, "count": 50, "rate_hz": 500, "dlc": 3, "seed": 3}),
    ("garbage on 0x18B (DLC 4, 50 frames)", "bus",
     {"op": "garbage", "cob_id": ENC1, "count": 50, "rate_hz": 500, "dlc": 4, "seed": 3}),
    ("unknown_id_flood (capacity, 0.5 s)", "bus", {"op": "flood", "rate_hz": "capacity", "duration_s": 0.5, "seed": 2}),
    ("foreign SYNC", "bus", {"op": "garbage", "cob_id": 0x080, "count": 1, "rate_hz": 500, "dlc": 0, "seed": 3}),
    ("valve_emcy (valve2, 0x5000)", "rig", {"op": "emcy", "device": "valve2", "code": 0x5000}),
    ("valve_reset (valve2)", "rig", {"op": "reset", "device": "valve2"}),
    ("bus_lost (gateway's connection)", "bus", {"op": "down"}),
    ("valve silent (valve1)", "rig", {"op": "silent", "device": "valve1", "what": "all"}),
)


def _ms(t_s: float | None, onset_s: float) -> str:
    return "-" if t_s is None else f"{1e3 * (t_s - onset_s):.3f}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--onset", type=float, default=2.5, help="the fault's start (virtual s)")
    ap.add_argument("--seed", type=int, default=11)
    a = ap.parse_args()
    print("| scenario | fault (source) | cycles | safe ms | neutral on the wire ms | excursion mm | base mm |")
    print("|---|---|---|---|---|---|---|")
    for name, kind, body in SCENARIOS:
        r = run_fault([Event(a.onset, kind, body)], a.onset, a.onset + 1.0, seed=a.seed)
        fault = f"{r.fault_kind} ({r.fault_source})" if r.fault_kind else "-"
        cycles = "-" if r.safe_cycle is None else str(r.safe_cycle - r.onset_cycle)
        print(f"| {name} | {fault} | {cycles} | {_ms(r.safe_s, a.onset)} | {_ms(r.neutral_wire_s, a.onset)} | "
              f"{r.excursion_mm:.3f} | {r.base_mm:.3f} |", flush=True)


if __name__ == "__main__":
    main()
