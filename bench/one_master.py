"""One master per rig (issue 16): how fast the gateway reacts to someone else with its voice.

    python3 bench/one_master.py [--repeats 5] [--json]

On the whole system (simulated_bus.system, stall-tolerant thresholds, device heartbeats
every 300 ms), compensating:

- ``foreign_sync``: python-can's stock socketcand client sends one SYNC on the gateway's
  SYNC COB-id; ``foreign_rpdo``: the project's client (devices.socketcand) one RPDO on
  valve 1's COB-id (HOLD, spool 0). Time zero is the client's ``time.time()`` just
  before the send; "detected" is the gateway's ``safe_state`` health event, "safe" its
  ``safe_state_confirmed`` (every valve reports neutral on the bus). Reset and
  compensate again between repeats.
- ``second_gateway``: a second ``hil run`` on the same bus and rig name: its wall time
  from start to exit (exit code 2 expected: python start-up + the listen of
  ``gateway.listen_before_start_s``), and whether the first gateway left compensation.

Prints median and spread (min-max) in ms over the repeats; every repeat's figures with
``--json``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import can  # noqa: E402

from devices.config import load_rig_config  # noqa: E402
from devices.socketcand import SocketcandBus  # noqa: E402
from devices.valve import STATE_HOLD, ValveDriver  # noqa: E402
from simulated_bus.proc import ROOT, python_cmd  # noqa: E402
from simulated_bus.system import System, wait_for  # noqa: E402

RIG = "bench1m"


def stock_socketcand(port: int, tries: int = 5) -> can.BusABC:
    """python-can's own socketcand client on the virtual bus. Its handshake compares each
    reply read whole, so on a loaded machine frames that follow the server's last ``< ok >``
    (held only 50 ms) make it fail: try again (DESIGN.md, python-can 4.6's client)."""
    for i in range(tries):
        try:
            return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        except can.CanError:
            if i == tries - 1:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def _send_sync(s: System) -> float:
    bus = stock_socketcand(s.bus_port)
    try:
        time.sleep(0.1)                       # past the server's hold after rawmode
        t = time.time()
        bus.send(can.Message(arbitration_id=s_rig(s).gateway.sync_cob_id, data=b"", is_extended_id=False))
        return t
    finally:
        bus.shutdown()


def _send_rpdo(s: System) -> float:
    rig = s_rig(s)
    v1 = rig.device("valve1")
    bus = SocketcandBus(port=s.bus_port)
    try:
        time.sleep(0.1)
        t = time.time()
        bus.send_many([(v1.rpdos[0].cob_id, ValveDriver(v1).encode_command(STATE_HOLD, 0.0))])
        return t
    finally:
        bus.shutdown()


def s_rig(s: System):
    return load_rig_config(s.rig_path)


def _settled(s: System) -> float:
    for _ in range(5):
        if s.compensate(15.0):
            t = time.time()
            time.sleep(1.0)
            if not s.operator.health_since(t, "safe_state"):
                return time.time()
    raise RuntimeError(f"no stable compensation: {s.operator.last_state().get('faults')}")


def foreign_frame(s: System, send) -> dict:
    _settled(s)
    t0 = send(s)
    op = s.operator
    wait_for(lambda: op.health_since(t0, "safe_state_confirmed"), 10.0)
    det = op.health_since(t0, "safe_state")
    conf = op.health_since(t0, "safe_state_confirmed")
    return {"detect_ms": 1e3 * (det[0]["t_s"] - t0) if det else None,
            "safe_ms": 1e3 * (conf[0]["t_s"] - t0) if conf else None,
            "fault": det[0]["fault"] if det else None}


def second_gateway(s: System) -> dict:
    t_settled = _settled(s)
    t0 = time.monotonic()
    r = subprocess.run(python_cmd("-m", "hil", "run", "--rig", str(s.rig_path), "--config", str(s.config_path),
                                  "--rig-name", RIG, "--zenoh-port", str(s.zenoh_port), "--duration", "5"),
                       capture_output=True, text=True, timeout=60, cwd=ROOT)
    wall = time.monotonic() - t0
    time.sleep(0.3)
    safe = s.operator.health_since(t_settled, "safe_state")
    return {"exit": r.returncode, "wall_ms": 1e3 * wall, "line": r.stderr.strip()[-300:],
            "first_left_compensation": bool(safe) or s.operator.last_state().get("mode") != "compensate",
            "first_fault": safe[0]["fault"] if safe else None,
            "foreign_frames_seen_by_first": (s.operator.last_state().get("bus") or {}).get("foreign_frames")}


def _slow_heartbeats(text: str) -> str:
    """Device heartbeats every 300 ms (silent after 900 ms): on this shared VM a 300 ms stall
    of the rig must not end compensation between repeats; the path measured is not theirs."""
    return text.replace("heartbeat_ms = 100", "heartbeat_ms = 300")


def _stat(xs: list) -> str:
    xs = [x for x in xs if x is not None]
    if not xs:
        return "-"
    return f"{statistics.median(xs):.0f} ({min(xs):.0f}-{max(xs):.0f})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args()
    rows: dict[str, list[dict]] = {"foreign_sync": [], "foreign_rpdo": [], "second_gateway": []}
    with tempfile.TemporaryDirectory() as tmp, System(tmp, RIG, tolerant=True, record_frames=False,
                                                     rig_edit=_slow_heartbeats) as s:
        for _ in range(a.repeats):
            rows["foreign_sync"].append(foreign_frame(s, _send_sync))
            rows["foreign_rpdo"].append(foreign_frame(s, _send_rpdo))
            rows["second_gateway"].append(second_gateway(s))
    if a.json:
        print(json.dumps(rows))
        return
    print(f"one master per rig, {a.repeats} repeats, median (min-max) ms")
    for name in ("foreign_sync", "foreign_rpdo"):
        r = rows[name]
        named = sum(1 for x in r if x["fault"] and x["fault"].startswith("another master on the bus:"))
        print(f"{name:15s} detected {_stat([x['detect_ms'] for x in r])}  safe (valves neutral) "
              f"{_stat([x['safe_ms'] for x in r])}  fault named {named}/{len(r)}")
    r = rows["second_gateway"]
    print(f"{'second_gateway':15s} exit 2: {sum(x['exit'] == 2 for x in r)}/{len(r)}  wall "
          f"{_stat([x['wall_ms'] for x in r])}  first left compensation: "
          f"{sum(x['first_left_compensation'] for x in r)}/{len(r)} "
          f"({'; '.join(sorted({x['first_fault'] for x in r if x['first_fault']})) or 'no fault'})")


if __name__ == "__main__":
    main()
