"""Fault campaign, the MRU / Zenoh / operator-command half (issue 5): scenarios and figures.

``SCENARIOS`` (simulated_bus.fault_campaign.Scenario) are run by the campaign (bench/faults.py);
``MEASURES`` maps a scenario name to its extra figures ``measure(system, t_fault, t_end)``.
Run standalone, with the same figures (detection, time from fault to safe state, largest
tool-point excursion from the fault to the safe state, or over the observation window
where there is none, as on the CAN side; ``window_mm`` in the rows: over the whole
window; recovery, plus the extras) as medians / p99 over repeats:

    python3 -m bench.faults_zenoh [--repeats 3] [--only NAME ...] [--json]

Faults are set through the platform simulator's ``hil/<rig>/sim/mru_fault``
(simulated_bus.mru_faults), a second ``hil platform`` process, killing and restarting
the Zenoh router by its pid, and operator command floods. Times are ``time.time()`` on
this one machine: the fault's time is the simulator's own (when it took the request).
The reaction table and the figures are in docs/faults-zenoh.md.
"""

from __future__ import annotations

import argparse
import atexit
import contextlib
import json
import math
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from hil.link import zenoh_link as zl
from simulated_bus.fault_campaign import Scenario, event_time, observe_fault
from simulated_bus.mru_faults import fault_key
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.system import VALVE_TPDO_IDS, System, wait_for

__all__ = ["MEASURES", "SCENARIOS", "run_scenario", "valves_neutral_time"]

_STATE: dict[tuple[int, str], Any] = {}      # per (system, scenario): what inject left for clear/measure
_CHILDREN: list[contextlib.AbstractContextManager] = []


@atexit.register
def _stop_children() -> None:
    """Any second platform process still running is stopped by its pid at exit."""
    while _CHILDREN:
        with contextlib.suppress(Exception):
            _CHILDREN.pop().__exit__(None, None, None)


# --------------------------------------------------------------------------- observation helpers
def set_fault(s: System, **req: Any) -> dict:
    """Set an MRU fault (``{}``: status); raises RuntimeError if the simulator refuses it."""
    r = s.operator.query(fault_key(s.keys.prefix), req)
    if r.get("accepted") is not True:
        raise RuntimeError(f"mru_fault {req}: {r}")
    return r


def _states(s: System, t0_s: float = -math.inf, t1_s: float = math.inf) -> list[dict]:
    with s.operator.lock:
        return [d for d in s.operator.states if t0_s <= d["_rx_s"] <= t1_s]


def _before(s: System, t_s: float) -> dict | None:
    st = _states(s, t1_s=t_s)
    return st[-1] if st else None


def counter_time(get: Callable[[dict], float]) -> Callable[[System, float], float | None]:
    """detect_time: the time of the first state sample after the fault whose counter ``get``
    exceeds its value before the fault (an upper bound: telemetry comes every few cycles)."""
    def f(s: System, t_fault: float) -> float | None:
        b = _before(s, t_fault)
        v0 = get(b) if b else 0
        for d in _states(s, t_fault):
            if get(d) > v0:
                return d["t_s"]
        return None
    return f


def _undecodable(d: dict) -> float:
    return d.get("mru_undecodable") or 0


def _rejected(reason: str) -> Callable[[dict], float]:
    return lambda d: (d.get("mru_filter") or {}).get("rejected", {}).get(reason, 0)


def valves_neutral_time(s: System, t_fault: float) -> float | None:
    """The bus time at which every valve's status TPDO first reports neutral after the fault
    (HOLD / FAULT_HOLD / DISABLED and |spool| < 1 %), from the passive bus listener; None if
    not seen or no listener. Independent of Zenoh, so it works while the router is down."""
    from devices.valve import STATE_FAULT_HOLD, STATE_HOLD, ValveStatus

    watch = _STATE.get((id(s), "watch")) or s.watch
    if watch is None:
        return None
    neutral: dict[int, bool] = {}
    for fr in watch.kept_since(t_fault, VALVE_TPDO_IDS):
        if len(fr.data) < 4:
            continue
        word, spool = struct.unpack_from("<Hh", fr.data)
        state = ValveStatus(word).state
        neutral[fr.cob_id] = state in (STATE_HOLD, STATE_FAULT_HOLD, "DISABLED") and abs(spool / 16384.0) < 0.01
        if len(neutral) == len(VALVE_TPDO_IDS) and all(neutral.values()):
            return fr.t_s
    return None


def _loop_rates(s: System, t0_s: float, t1_s: float) -> dict[str, float | None]:
    """Cycles and overruns per second in [t0_s, t1_s] from the gateway's telemetry."""
    st = _states(s, t0_s, t1_s)
    if len(st) < 2:
        return {"cycles_per_s": None, "overruns_per_s": None}
    a, b = st[0], st[-1]
    dt = b["t_s"] - a["t_s"]
    if dt <= 0:
        return {"cycles_per_s": None, "overruns_per_s": None}
    return {"cycles_per_s": (b["loop"]["cycles"] - a["loop"]["cycles"]) / dt,
            "overruns_per_s": (b["loop"]["overruns"] - a["loop"]["overruns"]) / dt}


# --------------------------------------------------------------------------- scenario building blocks
def _inject(req: dict[str, Any]) -> Callable[[System], float]:
    def inject(s: System) -> float:
        return float(set_fault(s, **req)["stats"]["t_set_s"])
    return inject


def _clear(s: System) -> None:
    set_fault(s, mode="none")


def _clear_step(s: System) -> None:
    """End a step: the feed steps back, which is a jump again: wait out resync_s (+ margin)."""
    set_fault(s, mode="none")
    time.sleep(1.3)


_second_n = [0]


def _inject_second(s: System) -> float:
    """A second source ahead in sequence, 1 cm off; a new source name each time (one event per source)."""
    _second_n[0] += 1
    return float(set_fault(s, mode="second", seq_start=10**9, offset=0.01,
                           source=f"intruder-{_second_n[0]}")["stats"]["t_set_s"])


def _mru(name: str, req: dict[str, Any], expected: str, *, safe: bool, detect=None, recovery: bool = True,
         clear: bool | Callable[[System], None] = True, observe_s: float = 2.0,
         inject: Callable[[System], float] | None = None) -> Scenario:
    cl = clear if callable(clear) else (_clear if clear else None)
    return Scenario(name=name, inject=inject or _inject(req), expected=expected, recovery=recovery,
                    expect_safe=safe, clear=cl, detect_time=detect,
                    safe_time=valves_neutral_time if safe else None, observe_s=observe_s, tags=("mru", "zenoh"))


# second platform process ------------------------------------------------------------
def _inject_second_process(s: System) -> float:
    cmd = python_cmd("-m", "hil", "platform", "--epoch", repr(s.epoch - 100.0), "--config", str(s.config_path),
                     "--zenoh-port", str(s.zenoh_port), "--rig-name", s.rig_name, "--duration", "20")
    cm = run_process(cmd, r"hil platform: publishing", 20.0)
    child = cm.__enter__()
    _CHILDREN.append(cm)
    _STATE[(id(s), "mru_second_process")] = (cm, child)
    return time.time()


def _clear_second_process(s: System) -> None:
    cm, _child = _STATE.pop((id(s), "mru_second_process"), (None, None))
    if cm is not None:
        with contextlib.suppress(ValueError):
            _CHILDREN.remove(cm)
        cm.__exit__(None, None, None)


# Zenoh router killed and restarted ---------------------------------------------------
OUTAGE_S = 1.0
RAMP_S = 3.0       # hil/data/control.toml loop.ramp_s: compensation blends in over this time


def _inject_router(mode: str) -> Callable[[System], float]:
    def inject(s: System) -> float:
        if mode == "hold":
            s.operator.command("mode", mode="hold")
            wait_for(lambda: s.operator.last_state().get("mode") == "hold", 5.0)
        t_kill = s.kill("router")
        time.sleep(OUTAGE_S)
        t_restart = time.time()
        s.start_process("router")
        _STATE[(id(s), f"zenoh_router_restart_{mode}")] = (t_kill, t_restart)
        wait_for(lambda: bool(_states(s, time.time() - 0.2)), 20.0)     # telemetry back (bounded)
        return t_kill
    return inject


def _measure_router(mode: str) -> Callable[[System, float, float], dict]:
    def measure(s: System, t_fault: float, t_end: float) -> dict:
        t_kill, t_restart = _STATE.pop((id(s), f"zenoh_router_restart_{mode}"), (t_fault, math.nan))
        b = _before(s, t_kill)
        after = _states(s, t_restart)
        if b is None or not after:
            return {"telemetry_resumed": False}
        a = after[0]
        dt = a["t_s"] - b["t_s"]
        cycles, overruns = a["loop"]["cycles"] - b["loop"]["cycles"], a["loop"]["overruns"] - b["loop"]["overruns"]
        skipped = a["loop"].get("skipped", a["loop"]["overruns"]) - b["loop"].get("skipped", b["loop"]["overruns"])
        fresh = [d for d in after if (d.get("mru_age_s") or 1.0) < 0.1]
        return {"telemetry_gap_s": dt, "telemetry_back_after_restart_s": a["_rx_s"] - t_restart,
                "mru_back_after_restart_s": (fresh[0]["_rx_s"] - t_restart) if fresh else None,
                "cycles_in_gap": cycles, "overruns_in_gap": overruns,
                "skipped_in_gap": skipped,
                "cycles_frac_of_deadlines": cycles / (cycles + skipped) if cycles + skipped > 0 else None,
                "mode_after": a["mode"], "safe_after": a["safe"], "faults_after": a["faults"]}
    return measure


# operator command flood ----------------------------------------------------------------
FLOOD_N = 1000
FLOOD_BODIES = ({"mode": "compensate"}, {"mode": "bad"}, {"mode": 7}, {"mode": "compensate", "junk": 1})


def _inject_flood(s: System) -> float:
    op = s.operator
    t0 = time.time()
    pending = [op.session.get(op.keys.cmd("mode"), payload=zl.encode_json(FLOOD_BODIES[i % len(FLOOD_BODIES)]),
                              encoding=zl.JSON_ENCODING, timeout=30.0) for i in range(FLOOD_N)]
    t_sent = time.time()
    replies: list[dict] = []
    for h in pending:
        for r in h:
            if r.ok is not None:
                replies.append(zl.decode_json(r.ok.payload.to_bytes(), str(r.ok.encoding)))
    _STATE[(id(s), "command_flood")] = (t0, t_sent, time.time(), replies)
    return t0


def _measure_flood(s: System, t_fault: float, t_end: float) -> dict:
    t0, t_sent, t_done, replies = _STATE.pop((id(s), "command_flood"), (t_fault, t_fault, t_fault, []))
    span = max(t_done - t0, 0.5)
    during = _loop_rates(s, t0, t0 + span)
    before = _loop_rates(s, t0 - 3.0 - span, t0 - 3.0)
    return {"sent": FLOOD_N, "answered": len(replies), "accepted": sum(r["accepted"] for r in replies),
            "busy": sum(r.get("reason") == "busy" for r in replies), "flood_s": t_done - t0,
            "send_s": t_sent - t0, "commands_per_s": FLOOD_N / max(t_done - t0, 1e-9),
            "overruns_per_s_during": during["overruns_per_s"], "overruns_per_s_before": before["overruns_per_s"]}


# malformed commands ------------------------------------------------------------------
MALFORMED: tuple[tuple[str, bytes, str], ...] = (
    ("mode", b'{"mode": "hold"', "application/json"),
    ("mode", b"\xff\xfe", "application/json"),
    ("mode", b'{"mode": NaN}', "application/json"),
    ("mode", b'["hold"]', "application/json"),
    ("mode", b'{"mode": "hold"}', "text/plain"),
    ("mode", json.dumps({"mode": "hold", "pad": "x" * 70_000}).encode(), "application/json"),
    ("mode", b'{"a":' * 5000 + b"1" + b"}" * 5000, "application/json"),
    ("mode", b'{"mode": "__import__(\'os\').system(\'true\')"}', "application/json"),
    ("launch", b"{}", "application/json"),
)


def _inject_malformed(s: System) -> float:
    import zenoh

    op = s.operator
    t0 = time.time()
    replies = []
    for name, payload, enc in MALFORMED * 10:
        for r in op.session.get(op.keys.cmd(name), payload=payload, encoding=zenoh.Encoding(enc), timeout=5.0):
            if r.ok is not None:
                replies.append(zl.decode_json(r.ok.payload.to_bytes(), str(r.ok.encoding)))
    _STATE[(id(s), "malformed_commands")] = replies
    return t0


def _measure_malformed(s: System, t_fault: float, t_end: float) -> dict:
    replies = _STATE.pop((id(s), "malformed_commands"), [])
    return {"sent": len(MALFORMED) * 10, "answered": len(replies),
            "refused_with_reason": sum((not r["accepted"]) and bool(r.get("reason")) for r in replies),
            "accepted": sum(bool(r["accepted"]) for r in replies)}


# --------------------------------------------------------------------------- the scenarios
_NO_SAFE = "rejected and counted; compensation continues"
SCENARIOS: list[Scenario] = [
    _mru("mru_stop", {"mode": "stop"}, "feed stale after stale_s -> safe state, latched until reset", safe=True),
    _mru("mru_stall_1s", {"mode": "stall", "duration_s": 1.0},
         "stale -> safe state; the feed is taken again when it resumes (resync after 1 s); latched until reset",
         safe=True, clear=False),
    _mru("mru_stall_short", {"mode": "stall", "duration_s": 0.1},
         "shorter than stale_s: predicted forward, nothing happens", safe=False,
         detect=lambda s, t: None, clear=False),
    _mru("mru_nan_burst", {"mode": "nan", "count": 3}, "NaN token refused before the filter (mru_undecodable); "
         + _NO_SAFE, safe=False, detect=counter_time(_undecodable)),
    _mru("mru_nan_persistent", {"mode": "nan", "count": 0}, "every sample refused -> stale -> safe state",
         safe=True),
    _mru("mru_inf_burst", {"mode": "inf", "count": 3}, "rejected 'nonfinite'; " + _NO_SAFE, safe=False,
         detect=counter_time(_rejected("nonfinite"))),
    _mru("mru_jump_spike", {"mode": "jump", "offset": 0.05}, "rejected 'jump'; " + _NO_SAFE, safe=False,
         detect=counter_time(_rejected("jump"))),
    _mru("mru_jump_step", {"mode": "jump", "offset": 0.05, "count": 0},
         "rejected 'jump' -> stale -> safe state; the new level is taken after resync_s", safe=True,
         clear=_clear_step),
    _mru("mru_repeat", {"mode": "repeat", "count": 20}, "duplicates rejected 'sequence'; " + _NO_SAFE, safe=False,
         detect=counter_time(_rejected("sequence"))),
    _mru("mru_backwards", {"mode": "backwards", "count": 20}, "old samples rejected 'sequence'; " + _NO_SAFE,
         safe=False, detect=counter_time(_rejected("sequence"))),
    _mru("mru_seq_reset", {"mode": "seq_reset"},
         "restarted seq rejected 'sequence' -> stale -> safe state; taken afresh after resync_s", safe=True,
         clear=False),
    _mru("mru_future_timestamp", {"mode": "future", "offset": 3600.0},
         "one sample taken, then 'time' rejections -> stale -> safe state; resync after resync_s", safe=True,
         clear=False),
    _mru("mru_not_json", {"mode": "not_json", "count": 5}, "refused before the filter; " + _NO_SAFE, safe=False,
         detect=counter_time(_undecodable)),
    _mru("mru_wrong_encoding", {"mode": "wrong_encoding", "count": 5}, "refused before the filter; " + _NO_SAFE,
         safe=False, detect=counter_time(_undecodable)),
    _mru("mru_second_source", {"mode": "second", "seq_start": 10**9, "offset": 0.01},
         "other source rejected 'source' (health mru_second_source); the locked source keeps the feed",
         safe=False, detect=event_time("mru_second_source"), inject=_inject_second),
    Scenario("mru_second_process", _inject_second_process,
             "a second hil platform: rejected 'source', health mru_second_source; compensation continues",
             recovery=True, expect_safe=False, clear=_clear_second_process,
             detect_time=event_time("mru_second_source"), observe_s=2.0, tags=("mru", "zenoh", "process")),
    Scenario("zenoh_router_restart_compensate", _inject_router("compensate"),
             "router killed 1 s: MRU stale -> safe state (valves neutral on the bus); the loop keeps cycling; "
             "sessions reconnect; latched until reset",
             recovery=True, expect_safe=True, safe_time=valves_neutral_time, detect_time=valves_neutral_time,
             observe_s=1.0, tags=("zenoh", "process")),
    Scenario("zenoh_router_restart_hold", _inject_router("hold"),
             "router killed 1 s in hold: telemetry pauses, the loop does not; sessions reconnect",
             recovery=True, expect_safe=False, detect_time=lambda s, t: None, observe_s=1.0,
             tags=("zenoh", "process")),
    Scenario("command_flood", _inject_flood,
             f"{FLOOD_N} commands in flight: every one answered (accepted, refused, or busy); loop unaffected",
             recovery=True, expect_safe=False, detect_time=lambda s, t: None, observe_s=1.0, tags=("commands",)),
    Scenario("malformed_commands", _inject_malformed,
             "bad JSON / encoding / types / huge / unknown: refused with a reason, never evaluated",
             recovery=True, expect_safe=False, detect_time=lambda s, t: None, observe_s=0.5, tags=("commands",)),
]

MEASURES: dict[str, Callable[[System, float, float], dict]] = {
    "zenoh_router_restart_compensate": _measure_router("compensate"),
    "zenoh_router_restart_hold": _measure_router("hold"),
    "command_flood": _measure_flood,
    "malformed_commands": _measure_malformed,
}


# --------------------------------------------------------------------------- standalone runner
def run_scenario(s: System, sc: Scenario) -> dict[str, Any]:
    """Compensate, inject, observe, measure, clear, reset and check recovery: one row of figures."""
    from simulated_bus.buswatch import BusWatch

    key = (id(s), "comp_t")
    for _ in range(3):                      # compensating, past the ramp, for a second at least
        st = s.operator.last_state()
        if st.get("mode") != "compensate" or st.get("safe") or st.get("stopped"):
            s.operator.command("reset")
            if not s.compensate():
                continue
            _STATE[key] = time.time()
        wait = _STATE.get(key, 0.0) + RAMP_S + 1.0 - time.time()
        if wait > 0:
            time.sleep(wait)
        st = s.operator.last_state()
        if st.get("mode") == "compensate" and not st.get("safe"):
            break
    else:
        return {"name": sc.name, "error": "could not enter compensate before the fault"}
    watch = BusWatch("127.0.0.1", s.bus_port, valve_tpdo_ids=VALVE_TPDO_IDS).start()
    _STATE[(id(s), "watch")] = watch
    try:
        return _run_fault(s, sc)
    finally:
        _STATE.pop((id(s), "watch"), None)
        watch.close()
        if sc.name == "command_flood":      # its mode commands re-capture the target (gateway request G6)
            _STATE[key] = time.time()


def _run_fault(s: System, sc: Scenario) -> dict[str, Any]:
    settled = s.settle() if s.operator.last_state().get("mode") == "compensate" else {}
    t_fault, t_end, row = observe_fault(s, sc)
    row.update(settled)
    w = min(sc.observe_s, 2.0)
    earth = s.operator.last_state().get("mode") == "compensate" or sc.expect_safe
    # like the CAN side: from the fault to the safe state (the error the gateway is
    # answerable for; after it the valves are neutral and the tool rides with the base)
    safe_at = t_fault + row["safe_s"] if row.get("safe_s") is not None else t_end
    ex = s.operator.tool_error_m(t_fault, safe_at) if "hold" not in sc.name else None     # hold: earth target is moot
    base = s.operator.tool_error_m(t_fault - 0.2 - min(w, 0.5), t_fault - 0.2) if earth else None
    row["excursion_mm"] = None if ex is None else 1e3 * ex
    whole = s.operator.tool_error_m(t_fault, t_end) if "hold" not in sc.name else None
    row["window_mm"] = None if whole is None else 1e3 * whole          # over the whole observation window
    row["baseline_mm"] = None if base is None else 1e3 * base
    if sc.name in MEASURES:
        row.update(MEASURES[sc.name](s, t_fault, t_end))
    if sc.clear is not None:
        sc.clear(s)
    if sc.recovery:
        t_r = time.time()
        st = s.operator.last_state()
        ok = st.get("mode") == "compensate" and not st.get("safe")
        if not ok:
            ok = s.compensate(20.0)
            _STATE[(id(s), "comp_t")] = time.time()
        row["recovered"] = ok
        row["recover_s"] = time.time() - t_r if ok else None
    row["as_designed"] = (row["safe"] == sc.expect_safe) and row.get("recovered", True) is not False
    return row


def _summarise(rows: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {"repeats": len(rows), "as_designed": sum(bool(r.get("as_designed")) for r in rows)}
    for k in ("detect_s", "safe_s", "excursion_mm", "baseline_mm", "recover_s", "overruns_per_s_during",
              "overruns_per_s_before", "telemetry_gap_s", "telemetry_back_after_restart_s",
              "mru_back_after_restart_s", "cycles_frac_of_deadlines", "commands_per_s", "answered", "busy"):
        v = np.array([r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None], dtype=float)
        if v.size:
            out[k] = {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max()),
                      "n": int(v.size)}
    out["detected"] = sum(bool(r.get("detected")) for r in rows)
    out["safe"] = sum(bool(r.get("safe")) for r in rows)
    out["recovered"] = sum(bool(r.get("recovered")) for r in rows)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--only", nargs="*", help="scenario names")
    ap.add_argument("--json", action="store_true")
    a = ap.parse_args(argv)
    chosen = [sc for sc in SCENARIOS if not a.only or sc.name in a.only]
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp, System(tmp, rig_name="fzb", record_frames=False,
                                                       watch_bus=False) as s:
        for sc in chosen:
            rows = []
            for _ in range(a.repeats):
                try:
                    rows.append(run_scenario(s, sc))
                except Exception as exc:  # noqa: BLE001 - a failed repeat is a figure too
                    rows.append({"name": sc.name, "error": f"{type(exc).__name__}: {exc}"})
            results[sc.name] = {"expected": sc.expected, "summary": _summarise(rows), "rows": rows}
            if not a.json:
                sm = results[sc.name]["summary"]
                fig = " ".join(f"{k}={v['median']:.4g}/{v['p99']:.4g}" for k, v in sm.items() if isinstance(v, dict))
                print(f"{sc.name:34s} designed {sm['as_designed']}/{sm['repeats']} detected {sm['detected']} "
                      f"safe {sm['safe']} recovered {sm['recovered']}  {fig}", flush=True)
        s.stop_process("gateway")
        results["_gateway_summary"] = s.gateway_summary()
    _stop_children()
    if a.json:
        print(json.dumps(results, default=str))
    return 0


if __name__ == "__main__":
    threading.current_thread().name = "faults_zenoh"
    sys.exit(main())
