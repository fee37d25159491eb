"""The control loop (hil.gateway.loop) on mock hardware in virtual time: modes and commands,
compensation, the safe state and its triggers. Cycles are stepped by hand, so
nothing here depends on the machine's timing.
"""

from __future__ import annotations

import math
import time

import pytest

from hil.core.faults import Fault, FaultKind
from hil.core.params import load_config
from hil.gateway.loop import COMPENSATE, HOLD, IDLE
from tests.helpers import Harness


def test_idle_keeps_the_valves_neutral_and_hold_keeps_the_tool_still():
    h = Harness()
    h.run(0.5)
    assert h.loop.mode == IDLE and h.hw.active is False and h.loop.last_u == (0.0, 0.0, 0.0)
    assert h.loop.command("mode", {"mode": "hold"}) == {"accepted": True}
    h.run(2.0)
    assert h.loop.mode == HOLD and h.hw.active
    x0 = h.loop.law.hold_point
    q = h.hw.x[:3]
    x = h.loop.law.tool_point(tuple(q))
    assert math.hypot(x[0] - x0[0], x[1] - x0[1]) < 2e-3


def test_compensate_holds_the_tool_in_the_earth_frame():
    h = Harness()
    h.run(0.2)
    assert h.loop.command("mode", {"mode": "compensate"}) == {"accepted": True}
    h.run(0.1)
    target = h.loop.law.target
    errors = []
    for _ in range(12):
        h.run(1.0)
        errors.append(h.hw.tool_error_m(target))
    assert h.loop.mode == COMPENSATE and not h.loop.safe
    assert max(errors[4:]) < 5e-3            # after the 3 s ramp: within 5 mm while the platform heaves
    assert h.loop.law.blend == 1.0


def test_commands_are_answered_and_stop_latches():
    h = Harness()
    assert h.loop.command("mode", {"mode": "sideways"})["accepted"] is False
    assert "not one of" in h.loop.command("mode", {"mode": "sideways"})["reason"]
    assert h.loop.command("mode", "compensate")["accepted"] is False
    assert h.loop.command("jump", {})["reason"].startswith("unknown command")
    r = h.loop.command("mode", {"mode": "compensate"})       # no MRU yet
    assert r["accepted"] is False and "MRU" in r["reason"]
    h.run(0.2)
    assert h.loop.command("mode", {"mode": "hold"})["accepted"]
    h.run(0.2)
    assert h.loop.command("stop", {})["accepted"]
    h.run(0.2)
    assert h.loop.stopped and h.loop.mode == IDLE and not h.hw.active
    r = h.loop.command("mode", {"mode": "hold"})
    assert r == {"accepted": False, "reason": "stop is latched: send reset first"}
    h.run(0.1)
    assert h.loop.stopped                                # still latched
    assert h.loop.command("reset", {})["accepted"]
    h.run(0.1)
    assert not h.loop.stopped
    assert h.loop.command("mode", {"mode": "hold"})["accepted"]
    h.run(0.1)
    assert h.loop.mode == HOLD


def test_stale_mru_stops_compensation_on_purpose():
    h = Harness()
    h.run(0.2)
    h.loop.command("mode", {"mode": "compensate"})
    h.run(1.0)
    assert h.loop.mode == COMPENSATE
    h.feed = False
    h.run(0.2)                                           # 200 ms without MRU > 50 ms stale limit
    assert h.loop.safe and h.loop.mode == IDLE and not h.hw.active
    f = h.loop.faults[0]
    assert f.kind is FaultKind.MRU_STALE and f.source == "mru"
    assert 0.0 < f.t_s <= h.hw.clock.time()                   # the loop's (virtual) clock at the fault
    ev = h.health[0]
    assert ev["event"] == "safe_state" and ev["fault_kind"] == "mru_stale" and ev["fault_source"] == "mru"
    assert ev["fault"] == f.text and ev["fault"].startswith("mru: feed stale (")     # the published text
    assert ev["fault_records"] == [f.as_dict()]
    assert h.loop.safe_confirmed and h.health[-1]["event"] == "safe_state_confirmed"
    r = h.loop.command("mode", {"mode": "compensate"})
    assert r["accepted"] is False and "safe state" in r["reason"]
    h.feed = True
    h.run(0.1)
    assert h.loop.safe                                   # latched until reset
    h.loop.command("reset", {})
    h.run(0.05)
    assert h.loop.command("mode", {"mode": "compensate"})["accepted"]


def test_a_silent_device_puts_the_loop_in_the_safe_state():
    h = Harness()
    h.run(0.2)
    h.loop.command("mode", {"mode": "hold"})
    h.run(0.2)
    h.hw.silent = {"encoder1 TPDO1"}
    n = h.cfg.loop.missing_cycles_fault
    for _ in range(n - 1):
        h.offer_mru()
        h.loop.cycle()
    assert not h.loop.safe                               # n - 1 silent cycles: tolerated
    h.loop.cycle()
    ms = round(1e3 * n / h.cfg.controller.rate_hz)
    assert h.loop.safe and [(f.kind, f.source) for f in h.loop.faults] == [(FaultKind.INPUT_SILENT, "encoder1 TPDO1")]
    assert h.loop.faults[0].text == f"encoder1 TPDO1: silent for {ms} ms (>= {n} cycles)"     # the readable text
    assert not h.hw.active


def test_device_fault_and_joint_limit_are_faults():
    h = Harness()
    h.run(0.1)
    emcy = Fault("valve2", FaultKind.EMCY, "EMCY 0x8130 (life guard or heartbeat error)", 1.0)
    hb = Fault("pot3", FaultKind.HEARTBEAT_LOST, "heartbeat silent for more than 300 ms", 1.0)
    h.hw.faults = (emcy, hb)
    h.loop.cycle()
    assert h.loop.safe and h.loop.faults == [emcy]                 # the first of the cycle wins
    ev = next(e for e in h.health if e["event"] == "safe_state")
    assert ev["fault"] == "devices.valve2: EMCY 0x8130 (life guard or heartbeat error)"
    assert [r["kind"] for r in ev["fault_records"]] == ["emcy", "heartbeat_lost"]     # every one kept
    st = h.loop.telemetry(h.hw.clock.time(), (0.0, 0.0, 0.0, 0.0))
    assert st["faults"] == [emcy.text] and st["fault_records"] == [emcy.as_dict()]
    h2 = Harness({"sim": {"seed": 4, "q0": [1.11, 1.3, 0.04]}})     # 10 mrad from q1's lower limit
    h2.loop.cycle()
    f = h2.loop.faults[0]
    assert h2.loop.safe and (f.kind, f.source) == (FaultKind.JOINT_LIMIT, "q1_rad")
    assert f.text.startswith("joint 1: q = ")


@pytest.mark.parametrize("change, reason", [
    ({"heave_m": float("nan")}, "nonfinite"),
    ({"heave_m": 3.0}, "range"),
    ({"pitch_rate_rad_s": -7.0}, "range"),
    ({"seq": 0}, "sequence"),
    ({"heave_m": "0.1"}, "malformed"),
    ({"seq": 1.5}, "malformed"),
])
def test_bad_mru_samples_are_rejected_and_counted(change, reason):
    h = Harness()
    assert h.offer_mru()[0]
    ok, why = h.offer_mru(h.hw.t_s + 0.01, **change)
    assert not ok and h.mru.rejected[reason] == 1 and why.startswith("mru.")
    assert h.mru.accepted == 1


def test_backwards_time_and_jumps_are_rejected():
    h = Harness()
    assert h.offer_mru(10.0)[0]
    assert h.offer_mru(9.99)[1].startswith("mru.t_s")
    ok, why = h.offer_mru(10.01, heave_m=h.mru.last.heave_m + 0.05)
    assert not ok and h.mru.rejected["jump"] == 1
    assert h.offer_mru(10.01)[0]                         # the feed goes on


def test_an_overrun_is_one_event_and_its_missed_deadlines_are_skipped_not_caught_up():
    h = Harness()
    read = h.hw.read
    calls = {"n": 0}

    def slow_read():
        calls["n"] += 1
        if calls["n"] == 20:
            h.hw.clock.sleep(0.0075)      # in virtual time: this cycle takes 7.5 ms + its 2 ms period
        return read()

    h.hw.read = slow_read
    t0 = h.hw.clock.monotonic()
    summary = h.loop.run(duration_s=0.2)
    elapsed_deadlines = (h.hw.clock.monotonic() - t0) / h.loop.period_s
    st = h.loop.stats
    # cycle 20 ends 7.5 ms after the next deadline: that and the 3 after it are skipped, one overrun
    assert st.overruns == 1 and st.skipped == 4
    # nothing caught up: cycles run plus deadlines skipped are exactly the deadlines that passed
    # (each mock cycle lasts its period, so the run ends as deadline 100 comes, its cycle unstarted)
    assert st.n + st.skipped == round(elapsed_deadlines) - 1
    assert summary["overrun_frac"] == st.overruns / st.n
    assert summary["skipped_frac"] == st.skipped / (st.n + st.skipped)


def _hold(h):
    h.run(0.1)
    assert h.loop.command("mode", {"mode": "hold"})["accepted"]
    h.run(0.1)
    assert h.loop.mode == HOLD and not h.loop.safe


def test_an_input_late_in_most_cycles_is_a_fault_sporadic_misses_are_not():
    n = load_config().loop.missing_cycles_fault
    h = Harness()
    _hold(h)
    for k in range(10 * n):                      # 30 % of the cycles without the frame, never 2 in a row
        h.hw.silent = {"pot3 TPDO1"} if k % 10 in (0, 3, 6) else set()
        h.offer_mru()
        h.loop.cycle()
    assert not h.loop.safe, h.loop.faults
    h2 = Harness()
    _hold(h2)
    for k in range(6 * n):                       # 2 of 3 cycles late: never n in a row, but stale data
        h2.hw.silent = {"pot3 TPDO1"} if k % 3 else set()
        h2.offer_mru()
        h2.loop.cycle()
        if h2.loop.safe:
            break
    assert h2.loop.safe, h2.loop.faults
    assert (h2.loop.faults[0].kind, h2.loop.faults[0].source) == (FaultKind.INPUT_LATE, "pot3 TPDO1"), h2.loop.faults


def test_a_reset_leaves_the_safe_state_only_once_the_fault_is_gone():
    h = Harness()
    _hold(h)
    calls = []
    h.hw.reset_faults = lambda: calls.append(h.loop._k) or "fault reset sent to valve2"
    h.hw.faults = (Fault("valve2", FaultKind.VALVE_FAULT, "valve in FAULT_HOLD (setpoint timeout)", 0.0),)
    h.loop.cycle()
    assert h.loop.safe
    assert h.loop.command("reset", {})["accepted"]
    for _ in range(10):
        h.loop.cycle()
    assert h.loop.safe and len(calls) == 1           # still faulted: the reset waits
    assert h.loop.command("mode", {"mode": "hold"})["accepted"] is False
    h.hw.faults = ()                                 # the valve took the fault reset
    h.loop.cycle()
    assert not h.loop.safe and h.loop.faults == []
    events = [e["event"] for e in h.health]
    assert events[-1] == "reset" and "reset_requested" in events
    assert next(e for e in h.health if e["event"] == "reset_requested")["devices"] == "fault reset sent to valve2"


def test_a_reset_is_refused_after_the_wait_if_the_fault_stays():
    from hil.gateway.loop import RESET_WAIT_S

    h = Harness()
    _hold(h)
    h.hw.faults = (Fault("valve1", FaultKind.EMCY, "EMCY 0x5000 (device hardware)", 0.0),)
    h.loop.cycle()
    h.loop.command("reset", {})
    for _ in range(round(RESET_WAIT_S * h.cfg.controller.rate_hz) + 2):
        h.loop.cycle()
    assert h.loop.safe and h.loop._reset_cycles == 0
    refused = [e for e in h.health if e["event"] == "reset_refused"]
    assert len(refused) == 1 and (refused[0]["fault_kind"], refused[0]["fault_source"]) == ("emcy", "valve1")
    assert refused[0]["fault"] == "devices.valve1: EMCY 0x5000 (device hardware)"


def test_the_mode_the_loop_is_in_is_a_no_op_nothing_recaptured():
    h = Harness()
    h.run(0.2)
    assert h.loop.command("mode", {"mode": "compensate"})["accepted"]
    h.run(h.cfg.loop.ramp_s + 0.2)
    target = h.loop.law.target
    assert h.loop.law.blend == 1.0
    assert h.loop.command("mode", {"mode": "compensate"})["accepted"]
    h.run(0.01)
    assert h.loop.law.blend == 1.0 and h.loop.law.target == target


def test_a_reset_restarts_the_late_share_memory():
    h = Harness()
    _hold(h)
    n = h.cfg.loop.missing_cycles_fault
    for k in range(6 * n):                       # 2 of 3 cycles late: the late-share fault
        h.hw.silent = {"pot3 TPDO1"} if k % 3 else set()
        h.loop.cycle()
        if h.loop.safe:
            break
    assert h.loop.safe
    h.hw.silent = set()
    h.loop.command("reset", {})
    h.loop.cycle()
    assert not h.loop.safe
    h.hw.silent = {"pot3 TPDO1"}                 # one sporadic miss after the reset: no fault
    h.loop.cycle()
    assert not h.loop.safe, h.loop.faults


# --------------------------------------------------------------------------- the cycle's budget, per stage
def test_stage_times_are_the_differences_of_the_cycle_boundaries():
    from hil.gateway.loop import STAGES, LoopStats

    st = LoopStats(size=8)
    for k in range(10):                           # wraps the ring: only the last 8 cycles count
        bounds = [0.0]
        for j in range(len(STAGES)):
            bounds.append(bounds[-1] + (j + 1) * 1e-6 * (1 + k))
        st.record_stages(bounds)
        st.record(0.0, 0.0, 0.0)
    got = st.stages_us()
    assert list(got) == list(STAGES)
    for j, name in enumerate(STAGES):             # cycles k = 2..9: stage j took (j + 1)(1 + k) us
        assert got[name]["p50"] == pytest.approx((j + 1) * (1 + 5.5), rel=1e-6)
        assert got[name]["p99"] == pytest.approx((j + 1) * 10, rel=0.02)
    last2 = st.stages_us(last=2)                  # the two most recent: k = 8, 9
    j = STAGES.index("law")
    assert last2["law"]["p50"] == pytest.approx((j + 1) * 9.5, rel=1e-6)


def test_a_running_loop_reports_every_stage_in_its_summary_and_telemetry():
    from hil.gateway.loop import STAGES

    h = Harness()
    samples = []
    h.loop.publish = samples.append
    h.offer_mru()
    summary = h.loop.run(duration_s=0.3)
    assert summary["cycles"] > 10
    assert set(summary["stages_us"]) == set(STAGES)
    assert all(v["p99"] >= v["p50"] >= 0.0 for v in summary["stages_us"].values())
    # the harness runs on a simulated clock: work takes no virtual time; the mock's write stands
    # for the period it integrates the rig over
    assert all(summary["stages_us"][k] == {"p50": 0.0, "p99": 0.0} for k in STAGES if k not in ("wait", "write"))
    assert summary["stages_us"]["write"]["p50"] == 1e6 / h.cfg.controller.rate_hz
    assert samples and set(samples[-1]["loop"]["stages_us"]) == set(STAGES)     # some cycles published


def _cycling(h: Harness, on_cycle=None):
    """The harness's loop cycling in a thread (1 ms of real time per cycle), as hil run's
    loop does beside the thread that asks for the start mode; returns its stop function."""
    import threading

    stop = threading.Event()

    def run() -> None:
        k = 0
        while not stop.is_set():
            if k % 5 == 0:
                h.offer_mru()
            h.loop.cycle()
            if on_cycle is not None:
                on_cycle()
            k += 1
            time.sleep(0.001)

    th = threading.Thread(target=run, daemon=True)
    th.start()

    def halt() -> None:
        stop.set()
        th.join(5.0)
    return halt


def test_the_start_mode_is_asked_again_when_the_cycle_refuses_it_for_want_of_a_joint_reading():
    from hil.gateway.process import enter_mode

    h = Harness()
    h.hw.silent = {"encoder1 TPDO1"}          # joint 1 not read yet: the first cycles have no q1
    h.run(0.02)                               # MRU fresh, far from the silent-input fault (50 cycles)
    assert not h.loop.safe

    def first_reading_after_a_refusal() -> None:
        if any(e.get("event") == "mode_refused" for e in h.health):
            h.hw.silent = set()

    halt = _cycling(h, first_reading_after_a_refusal)
    try:
        why = enter_mode(h.loop, COMPENSATE, timeout_s=20.0)
    finally:
        halt()
    refused = [e for e in h.health if e.get("event") == "mode_refused"]
    assert refused and refused[0]["mode"] == COMPENSATE      # the first request was accepted, then refused
    assert why is None and h.loop.mode == COMPENSATE


def test_the_start_mode_gives_up_at_once_on_a_latched_stop_and_says_why():
    from hil.gateway.process import enter_mode

    h = Harness()
    h.run(0.2)
    assert h.loop.command("stop", {})["accepted"]
    h.run(0.1)
    why = enter_mode(h.loop, COMPENSATE, timeout_s=20.0)
    assert why == "stop is latched: send reset first" and h.loop.mode == IDLE


def test_a_cycles_sample_goes_out_after_the_next_sync_before_its_wait_with_that_cycles_values():
    """The state sample is built in the next cycle's wire time (between start_cycle and
    wait_inputs), and carries the cycle it was marked for: its time and its commands."""
    h = Harness()
    calls: list[tuple] = []
    hw = h.loop.hw

    class Recording:
        def __getattr__(self, name):
            f = getattr(hw, name)
            if name in ("start_cycle", "wait_inputs", "write"):
                def rec(*a):
                    calls.append((name, a[0] if name == "write" else None))
                    return f(*a)
                return rec
            return f

    h.run(0.2)
    assert h.loop.command("mode", {"mode": "hold"})["accepted"]
    h.run(0.5)                                     # holding: the commands change from cycle to cycle
    h.loop.hw = Recording()
    h.loop.publish = lambda sample: calls.append(("publish", sample))
    h.offer_mru()
    h.loop.run(duration_s=0.2)
    us = [c[1] for c in calls if c[0] == "write"]
    assert len(set(us)) > len(us) // 2 and any(u != (0.0, 0.0, 0.0) for u in us)
    pubs = [i for i, c in enumerate(calls) if c[0] == "publish"]
    assert len(pubs) >= 3
    for i in pubs:
        if i == len(calls) - 1:                    # the run's last cycle's sample, published as the loop ends
            assert calls[i - 1][0] == "write"
        else:
            assert calls[i - 1][0] == "start_cycle" and calls[i + 1][0] == "wait_inputs"
        writes = [c for c in calls[:i] if c[0] == "write"]
        assert tuple(calls[i][1]["u_cmd"]) == tuple(writes[-1][1])     # the cycle before's command


def test_missed_deadlines_counts_the_deadlines_passed_and_none_ahead():
    from hil.core.rt import missed_deadlines

    assert missed_deadlines(1.0, 0.002, 0.999) == 0 and missed_deadlines(1.0, 0.002, 1.0) == 0
    assert missed_deadlines(1.0, 0.002, 1.0005) == 1          # the next deadline passed
    assert missed_deadlines(1.0, 0.002, 1.0045) == 3          # 1.0, 1.002 and 1.004 passed
