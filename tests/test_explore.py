"""The fault explorer (issue 22, item 7): random schedules over the whole system in virtual time,
invariants every cycle, a replay and a shrunk schedule per violation.

A fixed set of seeds must pass; and the explorer must find what it is there to find: a gateway
that forgets to latch the safe state, and a valve command out of range, each with a replay that
violates again and a shrunk schedule no longer than the original that still violates.
"""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from devices.config import default_rig_config
from hil.core.params import load_config
from hil.tools import explore as ex
from hil.tools.fault_schedule import parse_schedule

CFG = load_config()
RIG = default_rig_config()
SPAN = 24.0
SHRINK_SPAN = 12.0                 # the shrinking test: a try that no longer violates runs to its end


def test_schedules_are_seeded_cover_the_fault_kinds_and_parse_back():
    a, b = ex.random_schedule(3, RIG), ex.random_schedule(3, RIG)
    assert a == b and a != ex.random_schedule(4, RIG)
    kinds = {o.kind for seed in range(40) for o in ex.obligations(ex.random_schedule(seed, RIG), CFG, RIG)}
    assert {"sensor_silent", "tpdo_drop_all", "wrong_dlc", "tpdo_late", "valve_emcy", "valve_reset", "mru_stop",
            "bus_down", "operator_stop"} <= kinds
    import tomllib

    back = parse_schedule(tomllib.loads("".join(e.as_toml() for e in a)), RIG)
    assert back == a


@pytest.mark.parametrize("seed", [101, 202])
def test_fixed_seeds_hold_every_invariant(seed):
    r = ex.run_seed(CFG, RIG, seed, span_s=SPAN)
    assert r.cycles == round(SPAN * RIG.gateway.rate_hz)
    assert not r.violations, [v.line() for v in r.violations]
    assert any(o.latch_s for o in ex.obligations(r.events, CFG, RIG))     # it had something to judge


def test_a_gateway_that_does_not_latch_is_found_replayed_and_shrunk(monkeypatch):
    from hil.gateway.loop import ControlLoop

    monkeypatch.setattr(ControlLoop, "_enter_safe", lambda self, fault, others=(): None)
    seed = next(s for s in range(50) if any(o.latch_s for o in ex.obligations(ex.random_schedule(s, RIG, SHRINK_SPAN),
                                                                              CFG, RIG)))
    r = ex.run_seed(CFG, RIG, seed, span_s=SHRINK_SPAN, stop_on="latch")
    assert r.violations and r.violations[0].invariant == "latch"
    again = ex.run_seed(CFG, RIG, seed, span_s=SHRINK_SPAN, stop_on="latch")
    assert [v.line() for v in again.violations] == [v.line() for v in r.violations]     # the replay is exact
    small = ex.shrink(CFG, RIG, seed, r.events, "latch", SHRINK_SPAN, max_runs=3)
    assert len(small) < len(r.events)
    assert any(v.invariant == "latch" for v in ex.run_seed(CFG, RIG, seed, small, SHRINK_SPAN, stop_on="latch").violations)


def test_a_spool_command_out_of_range_on_the_wire_is_found(monkeypatch):
    from devices import valve

    real = valve.ValveDriver.encode_command

    def bad(self, state, spool_frac, reset=False):
        out = real(self, state, spool_frac, reset)
        return out[:2] + (0x7FFF).to_bytes(2, "little", signed=True) if state == valve.STATE_ACTIVE else out

    monkeypatch.setattr(valve.ValveDriver, "encode_command", bad)
    r = ex.run_seed(CFG, RIG, 5, [], SPAN, stop_on="spool_range")
    assert r.violations and r.violations[0].invariant == "spool_range" and "outside [-1, 1]" in r.violations[0].detail


def test_the_command_reports_and_exits_0_on_a_clean_seed(tmp_path):
    out = subprocess.run([sys.executable, "-m", "hil", "explore", "--seed", "7", "--seeds", "1", "--span", "12",
                          "--json", "--out", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stdout + out.stderr
    d = json.loads(out.stdout)
    assert d["seeds"] == 1 and d["violations"] == [] and d["cycles"] == 6000 and d["sim_hours_per_wall_minute"] > 0
    assert "hil explore: seed 7 (100 %): " in out.stderr and "every invariant held" in out.stderr   # told as it ends


def test_bad_explore_options_exit_2_with_one_line():
    out = subprocess.run([sys.executable, "-m", "hil", "explore", "--span", "3"], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 2 and "--span" in out.stderr and out.stderr.strip().count("\n") == 0


def test_a_fault_during_a_flood_at_capacity_owes_its_bound_from_the_floods_end():
    """A valve's boot-up heartbeat (0x700 + id) loses arbitration to a flood at the bus's capacity:
    the gateway hears of the reset when the flood ends (seed 7103 of `hil explore`)."""
    from hil.tools.fault_schedule import Event

    period = 1.0 / RIG.gateway.rate_hz
    events = [Event(1.0, "bus", {"op": "flood", "rate_hz": "capacity", "duration_s": 0.3, "seed": 1}),
              Event(1.1, "rig", {"op": "reset", "device": "valve1"}),
              Event(2.0, "rig", {"op": "reset", "device": "valve2"})]
    latch = {o.onset_s: o.latch_s for o in ex.obligations(events, CFG, RIG) if o.kind == "valve_reset"}
    assert latch[1.1] == pytest.approx(3 * period + 0.2)       # 0.2 s of the flood left at the reset
    assert latch[2.0] == pytest.approx(3 * period)             # after it: the bound itself


class _Loop:
    def __init__(self) -> None:
        self.faults: list = []


class _System:
    """What Checker reads of a system for the gateway's own joint-limit faults: the loop's
    fault list and the rig's true state."""

    def __init__(self, q) -> None:
        self.loop, self.q = _Loop(), list(q)

    def rig_state(self):
        return self.q


def _limit_fault(q2: float):
    from hil.core.faults import Fault, FaultKind

    return Fault("q2_rad", FaultKind.JOINT_LIMIT, f"q = {q2:.4f} within 0.02 of its limits [0.98, 2.2]", 0.0)


def test_a_joint_truly_at_its_limit_is_the_gateway_protecting_the_crane_not_a_failed_recovery():
    # seed 90004 (hil explore --replay 90004): a compensate at a pose from which the sea's swing
    # takes q2 to its margin; the gateway's joint-limit safe state then is no failed recovery
    c = ex.Checker([], CFG, RIG)
    q_min2, margin2 = CFG.manipulator.q_min[1], CFG.loop.limit_margin[1]
    s = _System((1.4, q_min2 + margin2 - 0.0002, 0.14))
    c._note_protective(29.0, s)
    assert c.protective == [] and not c._faulted_after(28.0, 30.0)
    s.loop.faults.append(_limit_fault(s.q[1]))
    c._note_protective(29.002, s)
    c._note_protective(29.004, s)                  # the same fault, seen again: counted once
    assert c.protective == [(29.002, "joint 2: q = 0.9998 within 0.02 of its limits [0.98, 2.2]")]
    assert c._faulted_after(24.5, 30.5) and not c._faulted_after(29.1, 35.0)


def test_a_joint_limit_fault_with_the_true_joint_far_from_it_excuses_nothing():
    c = ex.Checker([], CFG, RIG)
    s = _System((1.4, 1.6, 0.14))
    s.loop.faults.append(_limit_fault(0.99))       # what the gateway measured, not where the joint is
    c._note_protective(29.0, s)
    assert c.protective == [] and not c._faulted_after(24.5, 30.5)
    s.loop.faults.clear()                          # a reset clears the loop's list
    c._note_protective(30.0, s)
    s.q[1] = CFG.manipulator.q_min[1] + CFG.loop.limit_margin[1]
    s.loop.faults.append(_limit_fault(s.q[1]))
    c._note_protective(31.0, s)
    assert [t for t, _ in c.protective] == [31.0]
