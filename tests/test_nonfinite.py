"""Issue 10 item 5: no single bad reading has a lasting effect.

Every input the loop reads (each joint, each chamber and the supply pressure, each
MRU field) is made non-finite (NaN; +inf and -inf for one input of each kind: MEAS_CASES,
MRU_CASES) for one cycle in idle, hold and compensate, on the mock hardware
(simulated_bus.mock_hardware.SimHardware) in virtual time, cycles stepped by hand (deterministic: fixed
seeds, no wall-clock timing). Each faulted run is compared with the same run without the
bad value: within a second of the last bad value the error is back within the unfaulted
run's (normal) error, every state of the filters is finite, and the bad value is counted. A non-finite input that
stays for ``loop.missing_cycles_fault`` cycles is a named fault and the safe state.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from hil.control.estimator import VelocityEstimator
from hil.core.faults import FaultKind
from hil.core.params import load_config
from hil.gateway.loop import COMPENSATE, HOLD, IDLE
from tests.helpers import Harness

RAMP_S = 0.5                       # a short compensate ramp, so that a run fits in a few seconds
SEA_RAMP_S = 0.2                   # the platform's motion ramped in over this (the default 5 s is longer than a run)
SETTLE_S = 1.0                     # after the ramp, before the bad value
AFTER_S = 1.0                      # "within a second of the last bad value"
WINDOW_S = 0.5                     # the error is compared over this window after AFTER_S
MEAS_INPUTS = ("q1_rad", "q2_rad", "q3_m", "pa1_pa", "pa2_pa", "pa3_pa", "pb1_pa", "pb2_pa", "pb3_pa", "ps_pa")
MRU_INPUTS = ("mru.t_s", "mru.heave_m", "mru.heave_rate_m_s", "mru.pitch_rad", "mru.pitch_rate_rad_s")
BAD = {"nan": math.nan, "+inf": math.inf, "-inf": -math.inf}
# The cases: every input with NaN, and +-inf for one input of each kind (a joint, a chamber, the
# supply; one MRU field). Where the loop takes an input (ControlLoop._condition: ``v - v == 0.0``)
# and where the MRU filter takes a field (``math.isfinite``), the three are refused by one test,
# whatever the input; the infinities of every input again would run the same lines.
MEAS_CASES = [(n, "nan") for n in MEAS_INPUTS] + [(n, b) for n in ("q1_rad", "pa1_pa", "ps_pa") for b in ("+inf", "-inf")]
MRU_CASES = [(n, "nan") for n in MRU_INPUTS] + [("mru.heave_m", b) for b in ("+inf", "-inf")]


def _replace(m, name: str, value: float):
    """The measurement with input ``name`` (q1_rad .. q3_m, pa1_pa .. pb3_pa, ps_pa) set to ``value``."""
    if name == "ps_pa":
        return dataclasses.replace(m, ps_pa=value)
    field, i = ("q", int(name[1]) - 1) if name[0] == "q" else (name[:2], int(name[2]) - 1)
    vals = list(getattr(m, field))
    vals[i] = value
    return dataclasses.replace(m, **{field: tuple(vals)})


class Rig(Harness):
    """tests.helpers.Harness (ControlLoop on SimHardware, MRU at 100 Hz from the platform's
    true motion) with the platform at full motion from the start and a short compensate
    ramp; ``bad`` (input name -> value) replaces inputs in the cycles that follow, while it
    is set (``mru.<field>``: in the MRU samples offered)."""

    def __init__(self, seed: int = 4) -> None:
        super().__init__({"sim": {"seed": seed}, "loop": {"ramp_s": RAMP_S}, "sea": {"ramp_s": SEA_RAMP_S}})
        self.k = 0
        self.bad: dict[str, float] = {}
        read = self.hw.read

        def read_with_bad_values():
            m = read()
            for name, v in self.bad.items():
                if not name.startswith("mru."):
                    m = _replace(m, name, v)
            return m

        self.hw.read = read_with_bad_values

    def offer_mru(self, **changes) -> tuple[bool, str]:
        for name, v in self.bad.items():
            if name.startswith("mru."):
                changes[name[4:]] = v
        return super().offer_mru(**changes)

    def cycles(self, n: int, sample=None) -> list:
        out = []
        for _ in range(n):
            if self.k % 5 == 0:
                self.offer_mru()
            self.loop.cycle()
            self.k += 1
            if sample is not None and self.k % 10 == 0:
                out.append(sample(self))
        return out

    def run(self, seconds: float, sample=None) -> list:
        return self.cycles(round(seconds * self.cfg.controller.rate_hz), sample)

    def error_m(self) -> float:
        """Compensate: the true earth-frame distance from the target; hold: the base-frame
        distance of the true tool point from the held point."""
        if self.loop.mode == HOLD:
            x = self.loop.law.tool_point(tuple(self.hw.x[:3]))
            h = self.loop.law.hold_point
            return math.hypot(x[0] - h[0], x[1] - h[1])
        return self.hw.tool_error_m(self.loop.law.target)


def _scenario(mode: str, name: str | None, value: float, bad_cycles: int = 1) -> tuple[Rig, list[float]]:
    """Run up to the bad value(s) in ``mode``, then on; the errors over the window
    [AFTER_S, AFTER_S + WINDOW_S] after the last bad value. In idle the loop is told to
    compensate right after the bad value (the issue's case)."""
    r = Rig()
    r.run(0.2)
    if mode != IDLE:
        assert r.loop.command("mode", {"mode": mode}) == {"accepted": True}
        r.run(RAMP_S + SETTLE_S)
        assert r.loop.mode == mode and not r.loop.safe
    if name is not None:
        r.bad = {name: value}
        if name.startswith("mru."):      # the next cycle offers an MRU sample: make it the bad one
            r.cycles((-r.k) % 5)
            r.bad = {name: value}
        r.cycles(bad_cycles if not name.startswith("mru.") else 1)
        r.bad = {}
    else:
        r.cycles(bad_cycles)
    if mode == IDLE:
        assert r.loop.command("mode", {"mode": COMPENSATE}) == {"accepted": True}
    r.run(AFTER_S)
    errors = r.run(WINDOW_S, sample=Rig.error_m)
    return r, errors


@pytest.fixture(scope="module")
def normal():
    """The unfaulted runs, one per mode: their peak error over the window (m)."""
    return {mode: max(_scenario(mode, None, 0.0)[1]) for mode in (IDLE, HOLD, COMPENSATE)}


def _assert_recovered(r: Rig, errors: list[float], normal_m: float, mode: str) -> None:
    loop = r.loop
    assert not loop.safe, loop.faults
    assert loop.mode == (COMPENSATE if mode == IDLE else mode)
    assert all(math.isfinite(v) for v in loop.est.qd), f"velocity estimate {loop.est.qd}"
    assert all(math.isfinite(v) for v in loop.law.integral), f"integrators {loop.law.integral}"
    assert all(math.isfinite(v) for v in loop.last_u) and r.hw.active
    # back within the normal error: the unfaulted run's peak over the same window, plus
    # a tenth of a millimetre for the different noise the changed commands meet
    assert max(errors) <= normal_m * 1.1 + 1e-4, f"error {1e3 * max(errors):.2f} mm, normal {1e3 * normal_m:.2f} mm"


@pytest.mark.parametrize("mode", [IDLE, HOLD, COMPENSATE])
@pytest.mark.parametrize("name, bad", MEAS_CASES, ids=[f"{n}-{b}" for n, b in MEAS_CASES])
def test_one_nonfinite_reading_has_no_lasting_effect(normal, mode, bad, name):
    r, errors = _scenario(mode, name, BAD[bad])
    _assert_recovered(r, errors, normal[mode], mode)
    tel = r.loop.telemetry(r.hw.t_s, (0.0, 0.0, 0.0, 0.0))
    assert tel["nonfinite_inputs"][name] == 1
    assert sum(tel["nonfinite_inputs"].values()) == 1
    assert not any(e["event"] == "safe_state" for e in r.health)


@pytest.mark.parametrize("mode", [IDLE, HOLD, COMPENSATE])
@pytest.mark.parametrize("name, bad", MRU_CASES, ids=[f"{n}-{b}" for n, b in MRU_CASES])
def test_one_nonfinite_mru_field_has_no_lasting_effect(normal, mode, bad, name):
    r, errors = _scenario(mode, name, BAD[bad])
    _assert_recovered(r, errors, normal[mode], mode)
    c = r.mru.counters()
    assert r.mru.rejected["nonfinite"] == 1 and c["nonfinite_fields"] == {name[4:]: 1}
    tel = r.loop.telemetry(r.hw.t_s, (0.0, 0.0, 0.0, 0.0))
    assert tel["mru_filter"]["nonfinite_fields"] == {name[4:]: 1}


@pytest.mark.parametrize("name", ["q2_rad", "pb1_pa", "ps_pa"])
def test_a_burst_shorter_than_the_missing_threshold_is_held_and_recovers(normal, name):
    n = load_config().loop.missing_cycles_fault
    r, errors = _scenario(COMPENSATE, name, math.nan, bad_cycles=n - 1)
    _assert_recovered(r, errors, normal[COMPENSATE], COMPENSATE)
    assert r.loop.telemetry(r.hw.t_s, (0.0,) * 4)["nonfinite_inputs"][name] == n - 1


@pytest.mark.parametrize("mode", [IDLE, HOLD, COMPENSATE])
@pytest.mark.parametrize("name", ["q1_rad", "q3_m", "pa2_pa", "ps_pa"])
def test_a_nonfinite_input_for_the_missing_threshold_is_a_named_fault(mode, name):
    r = Rig()
    r.run(0.2)
    if mode != IDLE:
        r.loop.command("mode", {"mode": mode})
        r.run(RAMP_S + SETTLE_S)
    n = r.cfg.loop.missing_cycles_fault
    r.bad = {name: math.inf}
    r.cycles(n - 1)
    assert not r.loop.safe, r.loop.faults
    r.cycles(1)
    ms = round(1e3 * n / r.cfg.controller.rate_hz)
    assert r.loop.safe and r.loop.mode == IDLE and not r.hw.active
    assert [(f.kind, f.source) for f in r.loop.faults] == [(FaultKind.INPUT_NONFINITE, name)]
    assert r.loop.faults[0].text == f"{name}: not finite for {ms} ms (>= {n} cycles)"
    assert [e["event"] for e in r.health if e["event"].startswith("safe")][0] == "safe_state"


def test_a_nonfinite_mru_feed_is_the_stale_fault_in_compensate():
    r = Rig()
    r.run(0.2)
    r.loop.command("mode", {"mode": COMPENSATE})
    r.run(RAMP_S + SETTLE_S)
    r.bad = {"mru.heave_m": math.nan}
    r.run(2 * r.cfg.mru.stale_s)
    assert r.loop.safe and r.loop.faults[0].kind is FaultKind.MRU_STALE
    assert r.mru.counters()["nonfinite_fields"]["heave_m"] >= 1


def test_velocity_estimator_skips_a_nonfinite_joint_and_bridges_the_gap():
    est = VelocityEstimator(0.002, 1e9)         # no filtering: the estimate is the backward difference
    est.update((math.nan, 0.0, 0.0))            # no first value for joint 1 yet
    est.update((1.0, 0.002, 0.0))
    assert est.qd == pytest.approx([0.0, 1.0, 0.0])
    est.update((1.002, math.inf, 0.0))          # joint 2 skipped: its estimate held
    held = est.qd[1]
    assert est.qd[0] == pytest.approx(1.0) and held == pytest.approx(1.0)
    est.update((1.004, 0.008, -math.inf))       # joint 2 back: difference over the two periods
    assert est.qd[1] == pytest.approx(1.5) and est.qd[2] == 0.0
    assert est.skipped == [1, 1, 1]


def test_velocity_estimator_takes_the_time_each_update_stands_for():
    """A loop that skipped deadlines updates less often: the difference is over the time that
    passed (dt_s), not the nominal period, and a gap is bridged over its time."""
    est = VelocityEstimator(0.002, 1e9)         # no filtering: the estimate is the backward difference
    est.update((0.0, 0.0, 0.0))
    est.update((0.004, 0.0, 0.0), dt_s=0.004)   # one deadline skipped: 4 ms, 1 rad/s
    assert est.qd == pytest.approx([1.0, 0.0, 0.0])
    est.update((math.nan, 0.0, 0.0), dt_s=0.006)
    est.update((0.024, 0.0, 0.0), dt_s=0.010)   # back after 16 ms in all: 20 mrad over 16 ms
    assert est.qd[0] == pytest.approx(0.020 / 0.016)
    filtered = VelocityEstimator(0.002, 10.0)   # the filter's step follows dt too: alpha = dt / (tau + dt)
    filtered.update((0.0, 0.0, 0.0))
    filtered.update((0.004, 0.0, 0.0), dt_s=0.004)
    tau = 1.0 / (2.0 * math.pi * 10.0)
    assert filtered.qd[0] == pytest.approx(0.004 / (tau + 0.004) * 1.0)
