"""Fault campaign (issue 5): the whole system through every fault, with figures.

    python3 -m bench.faults [--repeats 5] [--only NAME ...] [--product] [--no-zenoh] [--json]

Starts one system (simulated_bus.system: router, virtual bus, simulated rig, platform,
gateway, each its own process on loopback) and runs each scenario ``--repeats`` times:
the CAN-side ones here (faults in the simulated rig and the virtual bus,
simulated_bus.faults) and, unless ``--no-zenoh``, ``SCENARIOS`` of bench/faults_zenoh.py
(MRU, Zenoh, operator commands) if that module is present. For each: compensate,
inject, watch ``observe_s``, clear, ``reset``, check that compensation resumes where
recovery is designed, restore a clean system if the scenario needs one. Printed per
scenario (median and p99 over the repeats):

- detected: repeats in which the fault was detected (default: a ``safe_state`` event);
- to safe: time from the fault to the safe state (default: ``safe_state_confirmed``,
  the valves report neutral; for a killed gateway or bus: the rig's spools neutral);
- excursion: the largest distance of the true tool point (the rig's tracker, earth
  frame) from the gateway's target while the fault lasted (fault -> safe, or the
  observation window), mm; ``base`` is the same over 0.5 s before the fault. Each fault
  is injected from a settled arm (System.settle): the error within SETTLE_MM for SETTLE_HOLD_S (waited
  for at most SETTLE_TIMEOUT_S; ``settled`` in the rows, the count in the table). For a
  fault without a safe state also the RMS error over the window against the RMS over as
  long a window before the fault (``rms_ratio``: the normal error's multiple);
- recovered: repeats in which compensation resumed after ``reset`` (where designed).

Then the "nothing lost" check: the gateway's .blf frames (``hil run --record``) against
what the bus server delivered to it and got from it; the telemetry samples received
against the gateway's published count (cycles / decimation); the passive bus
listener against the server's count for it.

``--product``: the product defaults (MRU stale 50 ms, a device silent after 50
cycles, valve watchdogs 100/200 ms) instead of hil demo's stall-tolerant values.

``--model [--policies P ...]``: no processes; the degraded-mode policies of the loop
(hil.gateway.loop.DEGRADED_POLICIES) compared on the rig model in virtual time
(simulated_bus.mock_hardware.SimHardware, deterministic): for each policy, fault and seed the
excursion from the fault to the safe state (or over ``observe_s``), the base error
before it, and the largest cycle-to-cycle command change after the input returns
against the largest in normal cycles (docs/faults.md, "Degraded mode").
Times are ``time.time()`` of this one machine (the gateway's, the bus's, the rig's).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import sys
import tempfile
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from simulated_bus.fault_campaign import Scenario, observe_fault
from simulated_bus.system import SETTLE_HOLD_S, System, wait_for

__all__ = ["CAN_SCENARIOS", "nothing_lost", "run_scenario"]

ENC1, ENC2, POT3, PRESS1, PRESS2 = 0x18B, 0x18C, 0x18D, 0x18E, 0x28E
OWN_IDS = frozenset({0x000, 0x080, 0x701, 0x215, 0x216, 0x217, *range(0x600, 0x680)})   # sent by the gateway
RAMP_S = 3.0


# --------------------------------------------------------------------------- observation
def _states(s: System, t0_s: float = -math.inf, t1_s: float = math.inf) -> list[dict]:
    with s.operator.lock:
        return [d for d in s.operator.states if t0_s <= d["_rx_s"] <= t1_s]


def spools_neutral_time(s: System, t_fault: float, hold_s: float = 0.2) -> float | None:
    """The rig's truth: the first tracker time after the fault from which all three spools
    stay below 1 % for ``hold_s`` (the tracker publishes the model's spool positions)."""
    tr = s.operator.tracker_between(t_fault, math.inf)
    start = None
    for d in tr:
        if all(abs(u) < 0.01 for u in d["spool"]):
            start = d["t_s"] if start is None else start
            if d["t_s"] - start >= hold_s:
                return start
        else:
            start = None
    return None


def first_emcy_time(s: System, t_fault: float) -> float | None:
    ev = s.watch.emcy_since(t_fault) if s.watch is not None else []
    return min(f.t_s for f in ev) if ev else None


def excursion_mm(s: System, t0_s: float, t1_s: float) -> float | None:
    """Largest tool-point distance (mm) from the gateway's earth-frame target set before t0_s."""
    e = s.operator.tool_error_m(t0_s, t1_s)
    return None if e is None else 1e3 * e


def rms_against_normal(s: System, t_fault: float, t_end: float) -> dict[str, Any]:
    """For a fault that compensation rides through: the RMS tool error (mm) over the
    observation window against the normal error, the RMS over a window as long just
    before the fault (ending 0.2 s before it, the target of the same state), and their
    ratio (the "no worse than twice the normal error" of a fault without a safe state)."""
    w = t_end - t_fault
    target = s.operator.target_before(t_fault)
    rms = s.operator.tool_error_rms_m(t_fault, t_end, target)
    normal = s.operator.tool_error_rms_m(t_fault - 0.2 - w, t_fault - 0.2, target)
    return {"rms_mm": None if rms is None else 1e3 * rms, "normal_rms_mm": None if normal is None else 1e3 * normal,
            "rms_ratio": rms / normal if rms is not None and normal else None}


# --------------------------------------------------------------------------- CAN scenarios
def _injector(channel: str, cmd: dict) -> Callable[[System], float]:
    """Inject ``cmd`` through ``System.bus_fault`` or ``System.rig_fault``; returns its t_s."""
    def inject(s: System) -> float:
        ans = getattr(s, f"{channel}_fault")(cmd)
        if not ans.get("ok"):
            raise RuntimeError(f"{channel} fault {cmd}: {ans}")
        return float(ans["t_s"])
    return inject


def _bus(cmd: dict) -> Callable[[System], float]:
    return _injector("bus", cmd)


def _rig(cmd: dict) -> Callable[[System], float]:
    return _injector("rig", cmd)


def _bus_clear(s: System) -> None:
    s.bus_fault({"op": "clear"})


def _resume(device: str) -> Callable[[System], None]:
    return lambda s: s.rig_fault({"op": "resume", "device": device})


def fresh(s: System) -> None:
    """Gateway stopped, rig restarted (fresh nodes), gateway started: a valve's FAULT_HOLD is
    never reset by the gateway today (gateway request C2)."""
    if s.alive("gateway"):
        s.stop_process("gateway")
    s.restart("rig")
    s.start_process("gateway")


def _kill_bus(s: System) -> float:
    t = s.kill("bus")
    time.sleep(0.5)
    s.start_process("bus")
    return t


def _bus_back(s: System) -> None:
    wait_for(lambda: s.operator.health_since(time.time() - 30.0, "bus_back"), 15.0)


def _injection_done(s: System) -> None:
    wait_for(lambda: not s.bus_fault({"op": "list"})["injections"], 10.0)
    _bus_clear(s)


def _none(s: System, t: float) -> None:
    return None


def _can(name: str, inject: Callable[[System], float], expected: str, *, safe: bool, clear=_bus_clear,
         recovery: bool = True, detect=None, safe_time=None, restore=None, observe_s: float = 1.5) -> Scenario:
    return Scenario(name=name, inject=inject, expected=expected, recovery=recovery, expect_safe=safe, clear=clear,
                    detect_time=detect if detect is not None else (None if safe else _none),
                    safe_time=safe_time, observe_s=observe_s, tags=("can",), restore=restore)


CAN_SCENARIOS: list[Scenario] = [
    _can("sensor_silent", _rig({"op": "silent", "device": "encoder2"}),
         "TPDO and heartbeat stop: missing for missing_cycles_fault cycles or heartbeat silent -> safe state",
         safe=True, clear=_resume("encoder2")),
    _can("sensor_pdo_silent", _rig({"op": "silent", "device": "pressure", "what": "pdo"}),
         "TPDOs stop, heartbeat goes on: missing for missing_cycles_fault cycles -> safe state",
         safe=True, clear=_resume("pressure")),
    _can("tpdo_late_3ms", _bus({"op": "delay", "cob_id": POT3, "delay_ms": 3.0}),
         "misses every cycle's read: consecutive / share-of-recent missing cycles -> safe state", safe=True),
    _can("tpdo_late_5ms", _bus({"op": "delay", "cob_id": POT3, "delay_ms": 5.0}),
         "2.5 periods: often lands in a later cycle's window and is used as its reading; the share of "
         "missed reads decides (no SYNC counter)", safe=True),
    _can("tpdo_drop_30pct", _bus({"op": "drop", "cob_id": PRESS2, "share": 0.3, "seed": 5}),
         "counted missing; the last value held; safe state only after missing_cycles_fault in a row", safe=False),
    _can("tpdo_drop_all", _bus({"op": "drop", "cob_id": ENC1}),
         "missing for missing_cycles_fault cycles -> safe state", safe=True),
    _can("wrong_dlc", _bus({"op": "dlc", "cob_id": ENC1, "dlc": 2}),
         "each frame refused and counted (bad_frames); missing -> safe state after missing_cycles_fault", safe=True),
    _can("garbage_wrong_length", _bus({"op": "garbage", "cob_id": PRESS1, "count": 200, "rate_hz": 500, "dlc": 3}),
         "refused and counted (bad_frames); nothing else", safe=False, clear=_injection_done),
    _can("garbage_encoder", _bus({"op": "garbage", "cob_id": ENC2, "count": 200, "rate_hz": 500, "dlc": "same"}),
         "decodes as a joint angle: out of its limits -> safe state when one is read before the real frame",
         safe=True, clear=_injection_done),
    _can("garbage_pressure", _bus({"op": "garbage", "cob_id": PRESS1, "count": 200, "rate_hz": 500, "dlc": "same"}),
         "decodes as pressures: used by the law when read (C5: no plausibility check)", safe=False,
         clear=_injection_done),
    _can("unknown_id_flood", _bus({"op": "flood", "rate_hz": "capacity", "duration_s": 1.5}),
         "counted (unknown_ids), dropped; the loop keeps its rate", safe=False, clear=_injection_done,
         observe_s=2.0),
    _can("valve_emcy", _rig({"op": "emcy", "device": "valve2", "code": 0x5000}),
         "EMCY -> safe state at once; the valve in FAULT_HOLD (recovery needs its fault reset: C2)",
         safe=True, clear=None, restore=fresh),
    _can("valve_reset", _rig({"op": "reset", "device": "valve1"}),
         "boot-up message mid-run -> safe state; the valve pre-operational with defaults (recovery: C3)",
         safe=True, clear=None, safe_time=spools_neutral_time, restore=fresh),
    _can("bus_restart", _kill_bus,
         "bus lost -> safe state at once, Zenoh side up, reopened with identity checks when back, latched; "
         "the rig reconnects by itself (recovery needs the valves' fault reset: C2)",
         safe=True, clear=_bus_back, safe_time=spools_neutral_time, restore=fresh, observe_s=1.0),
    _can("gateway_sigkill", lambda s: s.kill("gateway"),
         "valves neutral by their own watchdogs (setpoint timeout EMCY 0x8250 first, heartbeat consumer 0x8130); "
         "restarting the gateway recovers only once it resets the valves (C2)",
         safe=True, clear=lambda s: s.start_process("gateway"), detect=first_emcy_time,
         safe_time=spools_neutral_time, restore=fresh),
]


# --------------------------------------------------------------------------- the runner
def run_scenario(s: System, sc: Scenario, measures: dict[str, Callable] | None = None) -> dict[str, Any]:
    """Compensate, inject, observe, clear, reset, check recovery, restore: one row of figures."""
    s.wait_state(lambda st: True, time.time(), 10.0)     # a current state, not one of a gateway just replaced
    st = s.operator.last_state()
    if st.get("mode") != "compensate" or st.get("safe") or st.get("stopped") or not s.alive("gateway"):
        if not s.compensate(20.0):
            fresh(s)
            if not s.compensate(20.0):
                return {"name": sc.name, "error": "could not enter compensate before the fault"}
    since = s.compensating_since() or time.time()
    time.sleep(max(0.5, since + RAMP_S + 1.0 - time.time()))     # past the ramp, then a baseline
    # a fault compensation rides through is judged against the normal error over as long a
    # window before it (rms_against_normal): that whole window must be settled too
    settled = s.settle(SETTLE_HOLD_S if sc.expect_safe else max(SETTLE_HOLD_S, sc.observe_s + 0.5))
    t_fault, t_end, row = observe_fault(s, sc)
    row.update(settled)
    safe_at = t_fault + row["safe_s"] if row["safe_s"] is not None else t_end
    row["excursion_mm"] = excursion_mm(s, t_fault, safe_at)
    row["base_mm"] = excursion_mm(s, t_fault - 0.7, t_fault - 0.2)
    if not sc.expect_safe:                 # compensation goes on: its error against the normal error
        row.update(rms_against_normal(s, t_fault, t_end))
    if measures and sc.name in measures:
        row.update(measures[sc.name](s, t_fault, t_end))
    if sc.clear is not None:
        sc.clear(s)
    if sc.recovery:
        t_r = time.time()
        st = s.operator.last_state()
        ok = (st.get("mode") == "compensate" and not st.get("safe")) or s.compensate(10.0)
        row["recovered"] = bool(ok)
        row["recover_s"] = time.time() - t_r if ok else None
    if sc.restore is not None:
        sc.restore(s)
    row["as_designed"] = row["safe"] == sc.expect_safe
    return row


def _stat(rows: list[dict], key: str) -> dict[str, float] | None:
    v = np.array([r[key] for r in rows if isinstance(r.get(key), (int, float))], dtype=float)
    if not v.size:
        return None
    return {"median": float(np.median(v)), "p99": float(np.percentile(v, 99)), "max": float(v.max()), "n": int(v.size)}


def summarise(rows: list[dict]) -> dict[str, Any]:
    out: dict[str, Any] = {"repeats": len(rows), "errors": sum("error" in r for r in rows),
                           "detected": sum(bool(r.get("detected")) for r in rows),
                           "safe": sum(bool(r.get("safe")) for r in rows),
                           "recovered": sum(bool(r.get("recovered")) for r in rows),
                           "as_designed": sum(bool(r.get("as_designed")) for r in rows),
                           "settled": sum(bool(r.get("settled")) for r in rows)}
    for k in ("detect_s", "safe_s", "excursion_mm", "base_mm", "recover_s", "rms_ratio"):
        out[k] = _stat(rows, k)
    return out


# --------------------------------------------------------------------------- nothing lost
def nothing_lost(s: System) -> dict[str, Any]:
    """Frames and telemetry recorded against those sent (stops the gateway by SIGTERM)."""
    import can

    out: dict[str, Any] = {}
    w = s.watch
    st = s.bus_stats()
    me = next((c for c in st["clients"] if w is not None and c["peer"].endswith(f":{w.local_port}")), None)
    if me is not None:
        wait_for(lambda: w.frames >= me["frames_out"], 5.0)
        out["listener"] = {"delivered": me["frames_out"], "received": w.frames, "server_drops": me["drops"],
                           "malformed": w.malformed, "lost": max(0, me["frames_out"] - w.frames)}
    s.stop_process("gateway")
    summary = s.gateway_summary() or {}
    st = s.bus_stats()
    port = s.gateway_bus_ports[-1] if s.gateway_bus_ports else None
    gw = next((c for c in st["closed_clients"] if port and c["peer"].endswith(f":{port}")), None)
    if gw is not None and s.recordings and s.recordings[-1].exists():
        rx = tx = 0
        for m in can.BLFReader(str(s.recordings[-1])):
            if m.arbitration_id in OWN_IDS:
                tx += 1
            else:
                rx += 1
        out["recording"] = {"file": str(s.recordings[-1]), "recorded_rx": rx, "delivered_to_gateway": gw["frames_out"],
                            "recorded_tx": tx, "sent_by_gateway": gw["frames_in"],
                            "gateway_counted_rx": (summary.get("bus") or {}).get("frames")}
    runs, cur = [], []
    for d in _states(s):
        if not d.get("loop"):
            continue
        if cur and d["loop"]["cycles"] < cur[-1]["loop"]["cycles"]:
            runs.append(cur)
            cur = []
        cur.append(d)
    runs.append(cur)
    tel = []
    for r in runs:
        if len(r) < 3:
            continue
        decim = min(b["loop"]["cycles"] - a["loop"]["cycles"] for a, b in zip(r, r[1:]))
        published = (r[-1]["loop"]["cycles"] - r[0]["loop"]["cycles"]) // max(decim, 1) + 1
        tel.append({"received": len(r), "published": published, "lost": published - len(r)})
    out["telemetry"] = tel
    s.start_process("gateway")
    return out


# --------------------------------------------------------------------------- the rig model, virtual time
#: fault -> (input frames that stop arriving (SimHardware labels) or "mru", share of cycles dropped)
MODEL_FAULTS: dict[str, tuple[tuple[str, ...], float]] = {
    "tpdo_drop_all": (("encoder1 TPDO1",), 1.0),      # also what wrong_dlc on ENC1 is to the loop
    "sensor_silent": (("encoder2 TPDO1",), 1.0),
    "pot_silent": (("pot3 TPDO1",), 1.0),
    "pressure_silent": (("pressure TPDO1",), 1.0),
    "tpdo_drop_30pct": (("pressure TPDO2",), 0.3),
    "encoder_drop_30pct": (("encoder1 TPDO1",), 0.3),
    "encoder_gap_20": (("encoder1 TPDO1",), 20),     # an int: that many cycles missing, then back
    "mru_stale": (("mru",), 1.0),
}


def model_run(policy: str, fault: str, seed: int, t_fault_s: float = 9.0, observe_s: float = 1.5,
              product: bool = False) -> dict[str, Any]:
    """One fault on the rig model in virtual time: the loop in compensate from 0.2 s (ramp
    3 s; the sea ramps in over 5 s), the fault at ``t_fault_s``, until the safe state is
    confirmed or ``observe_s``. Figures in mm; ``du_*``: largest cycle-to-cycle change of
    any spool command (fraction) in the 0.5 s before the fault and in the 0.2 s after the
    input returned (gap faults)."""
    import random

    from hil.core.params import load_config
    from hil.gateway.loop import ControlLoop
    from hil.gateway.mru import MruFilter
    from simulated_bus.mock_hardware import SimHardware
    from simulated_bus.system import TOLERANT_CONTROL

    over = {} if product else {k: dict(v) for k, v in TOLERANT_CONTROL.items()}
    over.setdefault("sim", {})["seed"] = seed
    cfg = load_config(overrides=over)
    hw = SimHardware(cfg)
    mru = MruFilter(cfg.mru)
    loop = ControlLoop(cfg, hw, mru, clock=hw.clock, degraded_policy=policy)
    rate = cfg.controller.rate_hz
    frames, share = MODEL_FAULTS[fault]
    rng = random.Random(seed)
    seq = 0
    k_fault = round(t_fault_s * rate)
    k_end = k_fault + round(observe_s * rate)
    gap = share if isinstance(share, int) else None
    base, exc, du_norm, du_back = 0.0, 0.0, 0.0, 0.0
    safe_k = None
    u_prev = None
    for k in range(k_end):
        in_fault = k >= k_fault and (gap is None or k < k_fault + gap)
        feed = not (in_fault and frames == ("mru",))
        if k % 5 == 0 and feed:
            (h, hd, ph, phd), _ = hw.motion(hw.t_s)
            seq += 1
            mru.offer({"t_s": hw.t_s, "seq": seq, "heave_m": h, "heave_rate_m_s": hd, "pitch_rad": ph,
                       "pitch_rate_rad_s": phd}, hw.t_s)
        if in_fault and frames != ("mru",):
            hw.silent = set(frames) if (gap is not None or share >= 1.0 or rng.random() < share) else set()
        else:
            hw.silent = set()
        if k == round(0.2 * rate):
            loop.command("mode", {"mode": "compensate"})
        loop.cycle()
        u = loop.last_u
        if u_prev is not None and k >= k_fault - round(0.5 * rate):
            d = max(abs(a - b) for a, b in zip(u, u_prev))
            if k < k_fault:
                du_norm = max(du_norm, d)
            elif gap is not None and k_fault + gap <= k < k_fault + gap + round(0.2 * rate):
                du_back = max(du_back, d)
        u_prev = u
        if k >= k_fault - round(0.5 * rate):
            err = hw.tool_error_m(loop.law.target)
            if k < k_fault:
                base = max(base, err)
            elif safe_k is None:
                exc = max(exc, err)
        if k >= k_fault and safe_k is None and loop.safe and loop.safe_confirmed:
            safe_k = k
            break
    return {"policy": policy, "fault": fault, "seed": seed, "base_mm": 1e3 * base, "excursion_mm": 1e3 * exc,
            "safe": loop.safe, "to_safe_ms": 1e3 * (safe_k - k_fault) / rate if safe_k is not None else None,
            "fault_text": loop.faults[0].text if loop.faults else None, "du_normal": du_norm, "du_back": du_back}


def model_comparison(policies, faults, seeds, product: bool = False, out=print) -> list[dict]:
    """Every policy x fault x seed on the rig model; prints one line per policy and fault
    (median / worst over the seeds) and returns the rows."""
    rows = []
    out(f"{'fault':20s} {'policy':14s} {'excursion mm':>14s} {'base mm':>9s} {'safe':>5s} {'to safe ms':>11s} "
        f"{'du back/normal':>15s}   (median/worst over seeds {','.join(map(str, seeds))})")
    for fault in faults:
        for policy in policies:
            rs = [model_run(policy, fault, sd, product=product) for sd in seeds]
            rows += rs
            exc = [r["excursion_mm"] for r in rs]
            base = [r["base_mm"] for r in rs]
            ts = [r["to_safe_ms"] for r in rs if r["to_safe_ms"] is not None]
            du = max(r["du_back"] for r in rs), max(r["du_normal"] for r in rs)
            out(f"{fault:20s} {policy:14s} {np.median(exc):6.2f}/{max(exc):6.2f} {np.median(base):4.2f}/{max(base):4.2f} "
                f"{sum(r['safe'] for r in rs):>5d} {(f'{np.median(ts):.0f}' if ts else '-'):>11s} "
                f"{du[0]:7.4f}/{du[1]:.4f}")
    return rows


# --------------------------------------------------------------------------- command line
def _fmt(v: dict | None, scale: float = 1.0, digits: int = 0) -> str:
    if not v:
        return "-"
    return f"{scale * v['median']:.{digits}f}/{scale * v['p99']:.{digits}f}"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m bench.faults", description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3, help="repeats per scenario (default 3)")
    ap.add_argument("--only", nargs="*", metavar="NAME", help="only these scenarios")
    ap.add_argument("--product", action="store_true", help="product defaults instead of the stall-tolerant ones")
    ap.add_argument("--no-zenoh", action="store_true", help="only the CAN-side scenarios")
    ap.add_argument("--json", action="store_true", help="one JSON object instead of the table")
    ap.add_argument("--model", action="store_true",
                    help="compare the degraded-mode policies on the rig model in virtual time (no processes)")
    ap.add_argument("--policies", nargs="*", metavar="P", help="with --model: these policies (default all)")
    a = ap.parse_args(argv)
    if a.repeats < 1:
        ap.error("--repeats must be >= 1")
    if a.model:
        from hil.gateway.loop import DEGRADED_POLICIES

        bad = [p for p in (a.policies or []) if p not in DEGRADED_POLICIES]
        if bad:
            ap.error(f"--policies: {bad[0]!r} is not one of {', '.join(DEGRADED_POLICIES)}")
        faults = [f for f in MODEL_FAULTS if not a.only or f in a.only]
        rows = model_comparison(a.policies or DEGRADED_POLICIES, faults, list(range(a.repeats)), a.product,
                                out=(lambda *_: None) if a.json else print)
        if a.json:
            print(json.dumps(rows))
        return 0
    scenarios, run_zenoh, zenoh_names = list(CAN_SCENARIOS), None, set()
    if not a.no_zenoh:
        # the Zenoh side's scenarios run through their own runner (it settles compensation
        # past the ramp before each fault and takes its extra figures), on this system
        from bench.faults_zenoh import SCENARIOS
        from bench.faults_zenoh import run_scenario as run_zenoh

        scenarios += list(SCENARIOS)
        zenoh_names = {sc.name for sc in SCENARIOS}
    chosen = [sc for sc in scenarios if not a.only or sc.name in a.only]
    results: dict[str, Any] = {"product_defaults": a.product, "repeats": a.repeats, "scenarios": {}}
    if not a.json:
        print(f"{'scenario':34s} {'designed':>8s} {'detect':>6s} {'safe':>5s} {'to safe ms':>11s} "
              f"{'excursion mm':>13s} {'base mm':>8s} {'recovered':>9s} {'settled':>7s}   (median/p99 over {a.repeats})",
              flush=True)
    with tempfile.TemporaryDirectory() as tmp, System(tmp, rig_name="fcb", tolerant=not a.product) as s:
        for sc in chosen:
            rows = []
            for _ in range(a.repeats):
                try:
                    if sc.name in zenoh_names:
                        row = run_zenoh(s, sc)
                        row["base_mm"] = row.pop("baseline_mm", None)
                        rows.append(row)
                    else:
                        rows.append(run_scenario(s, sc, {}))
                except Exception as exc:  # noqa: BLE001 - a failed repeat is a figure too
                    rows.append({"name": sc.name, "error": f"{type(exc).__name__}: {exc}"})
                    with contextlib.suppress(Exception):
                        fresh(s)
            sm = summarise(rows)
            results["scenarios"][sc.name] = {"expected": sc.expected, "recovery_designed": sc.recovery,
                                             "summary": sm, "rows": rows}
            if not a.json:
                rec = f"{sm['recovered']}/{sm['repeats']}" if sc.recovery else "n/a"
                err = f"  errors {sm['errors']}" if sm["errors"] else ""
                print(f"{sc.name:34s} {sm['as_designed']:>4d}/{sm['repeats']:<3d} {sm['detected']:>6d} {sm['safe']:>5d} "
                      f"{_fmt(sm['safe_s'], 1e3):>11s} {_fmt(sm['excursion_mm'], 1, 1):>13s} "
                      f"{_fmt(sm['base_mm'], 1, 1):>8s} "
                      f"{rec:>9s} {sm['settled']:>3d}/{sm['repeats']:<3d}{err}"
                      + (f"  RMS error / normal {_fmt(sm['rms_ratio'], 1, 2)}" if sm["rms_ratio"] else ""), flush=True)
        results["nothing_lost"] = nothing_lost(s)
    if a.json:
        print(json.dumps(results, default=str))
    else:
        print("nothing lost: " + json.dumps(results["nothing_lost"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
