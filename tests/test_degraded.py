"""Issue 17: the degraded mode between healthy and safe, on the mock hardware
(simulated_bus.mock_hardware.SimHardware) in virtual time, cycles stepped by hand (deterministic).

An input frame that does not arrive keeps its last value on the bus (as the device
set does) and is named in ``Measurement.stale``. The loop's policy (``predict_ref``,
docs/faults.md "Degraded mode"): a missing joint is predicted from its last good
position and the law's joint velocity reference, the PI integrators are frozen, the
feed-forward goes on; a missing pressure is held. Telemetry says which inputs and for
how many cycles. The thresholds are hil demo's tolerant ones (a device silent after
150 cycles), as in the fault campaign; the safe state and its thresholds are unchanged.
"""

from __future__ import annotations

import functools

import numpy as np
import pytest

from hil.control.law import ToolPointLaw
from hil.core.faults import FaultKind
from hil.core.params import load_config
from hil.gateway.loop import COMPENSATE, DEGRADED_POLICIES, ControlLoop
from simulated_bus.system import TOLERANT_CONTROL
from tests.helpers import Harness

JOINT_FRAMES = {"q1_rad": "encoder1 TPDO1", "q2_rad": "encoder2 TPDO1", "q3_m": "pot3 TPDO1"}
RAMP_S = 0.5


def _overrides(seed: int = 4) -> dict:
    return {"mru": dict(TOLERANT_CONTROL["mru"]), "loop": {**TOLERANT_CONTROL["loop"], "ramp_s": RAMP_S},
            "sea": {"ramp_s": 0.2}, "sim": {"seed": seed}}


class Rig(Harness):
    """Harness in compensate, settled; per-cycle figures: the true earth-frame error (m) and
    the largest change of any spool command from the cycle before (fraction)."""

    def __init__(self, policy: str = "predict_ref", seed: int = 4) -> None:
        super().__init__(_overrides(seed))
        if policy != "predict_ref":
            self.loop = ControlLoop(self.cfg, self.hw, self.mru, publish_health=self.health.append,
                                    clock=self.hw.clock, degraded_policy=policy)
        self.k = 0
        self.u_prev = (0.0, 0.0, 0.0)
        self.run(0.2)
        assert self.loop.command("mode", {"mode": COMPENSATE}) == {"accepted": True}
        self.run(RAMP_S + 1.0)
        assert self.loop.mode == COMPENSATE and not self.loop.safe

    def cycles(self, n: int, each=None) -> list[tuple[float, float]]:
        """n cycles; (error m, command change) per cycle; ``each(rig)`` before each cycle."""
        out = []
        for _ in range(n):
            if self.feed and self.k % 5 == 0:
                self.offer_mru()
            if each is not None:
                each(self)
            self.loop.cycle()
            self.k += 1
            u = self.loop.last_u
            out.append((self.hw.tool_error_m(self.loop.law.target),
                        max(abs(a - b) for a, b in zip(u, self.u_prev))))
            self.u_prev = u
        return out

    def run(self, seconds: float):
        return self.cycles(round(seconds * self.cfg.controller.rate_hz))

    def telemetry(self) -> dict:
        return self.loop.telemetry(self.hw.t_s, (0.0, 0.0, 0.0, 0.0))


def _gap(r: Rig, frame: str, n: int, checks=None) -> list[tuple[float, float]]:
    """``frame`` missing for n cycles; ``checks(rig, i)`` after the i-th (1-based)."""
    rows = []
    r.hw.silent = {frame}
    for i in range(1, n + 1):
        rows += r.cycles(1)
        if checks is not None:
            checks(r, i)
    r.hw.silent = set()
    return rows


@functools.cache
def _twin(n_cycles: int) -> tuple[float, float]:
    """The same run without the fault: its peak error (m) over the same cycles (gap + 0.2 s)
    and its largest cycle-to-cycle command change over 1 s from the same cycle (the normal
    change: what sensor noise and the sea make of the command in normal running). A pure
    function of ``n_cycles`` (the Rig is seeded, virtual time): computed once per value."""
    r = Rig()
    rate = r.cfg.controller.rate_hz
    rows = r.cycles(n_cycles + round(rate))
    return max(e for e, _ in rows[:n_cycles + round(0.2 * rate)]), max(d for _, d in rows)


@pytest.mark.parametrize("cycles", [1, 5, 50])
@pytest.mark.parametrize("joint", list(JOINT_FRAMES))
def test_a_missing_joint_is_predicted_integration_frozen_and_told(joint, cycles):
    r = Rig()
    frozen = list(r.loop.law.integral)

    def checks(rig, i):
        d = rig.telemetry()["degraded"]
        assert d["active"] and d["inputs"] == {joint: i}
        assert rig.loop.law.integral == frozen                  # no integration on stale feedback
        assert rig.loop.last_u != (0.0, 0.0, 0.0) and rig.hw.active   # the feed-forward goes on

    during = _gap(r, JOINT_FRAMES[joint], cycles, checks)
    back = r.cycles(round(0.2 * r.cfg.controller.rate_hz))
    tel = r.telemetry()
    assert not tel["degraded"]["active"] and tel["loop"]["degraded"] == cycles and not r.loop.safe
    assert r.loop.law.integral != frozen                        # integrating again
    normal_err, normal_du = _twin(cycles)
    # the error no worse than twice the normal one, during the gap and after it
    worst = max(e for e, _ in during + back)
    assert worst <= 2.0 * normal_err, f"{1e3 * worst:.2f} mm against normal {1e3 * normal_err:.2f} mm"
    # recovery: no jump in the command larger than the normal cycle-to-cycle change
    assert max(d for _, d in back) <= normal_du, f"{max(d for _, d in back):.5f} > normal {normal_du:.5f}"


def test_a_predicted_joint_follows_the_truth_better_than_its_last_value():
    r = Rig()
    true_q = []
    _gap(r, JOINT_FRAMES["q2_rad"], 50, lambda rig, i: true_q.append((rig.loop.q_used[1], rig.hw.x[1])))
    last_good = true_q[0][0]
    pred_err = max(abs(u - t) for u, t in true_q)
    held_err = max(abs(last_good - t) for _, t in true_q)
    assert pred_err < 0.2 * held_err, (pred_err, held_err)


def test_a_predicted_joint_advances_by_the_time_that_passed_when_deadlines_are_skipped():
    """A loaded machine skips deadlines (overruns): each cycle then stands for more than a
    period, and the valves moved the joint all that time. The prediction steps by the loop
    clock's time since the previous cycle, not by one period: exactly, and it stays far
    closer to the truth (the joint at the cycle's own time) than the held last value."""
    r = Rig()
    write = r.hw.write                            # from here on every cycle covers two periods
    r.hw.write = lambda u, active: (write(u, active), r.hw.start_cycle(), write(u, active))
    r.cycles(1)
    x_now: list[float] = []                       # the true q1 when each cycle reads (rad)
    truth = lambda rig: x_now.append(rig.hw.x[0])  # noqa: E731
    r.hw.silent = {JOINT_FRAMES["q1_rad"]}
    r.cycles(1, each=truth)                       # the first degraded cycle
    last_good = x_now[-1]
    steps, err, held = [], 0.0, 0.0
    for _ in range(40):
        q_before, rate = r.loop.q_used[0], r.loop.law.qd_ref[0]
        t_before = r.hw.t_s
        r.cycles(1, each=truth)
        steps.append((r.loop.q_used[0] - q_before, rate * (r.hw.t_s - t_before)))   # this write: as long as the last
        err = max(err, abs(r.loop.q_used[0] - x_now[-1]))
        held = max(held, abs(last_good - x_now[-1]))
    for got, want in steps:                        # dt = 2 periods: the clock between the two cycles
        assert got == pytest.approx(want, rel=1e-9, abs=1e-15)
    assert any(abs(want) > 0 for _, want in steps)
    assert err < 0.1 * held, (err, held)           # stepping by one period would be about half of held


def test_the_law_integrates_the_time_that_passed_when_deadlines_are_skipped(monkeypatch):
    """With every cycle standing for two periods (the valves written twice, the mock rig
    advanced twice), the loop hands the law its clock's time since the previous cycle, so
    the PI integrators integrate 2 periods per cycle, as the valves acted (not 1)."""
    r = Rig()
    write, step = r.hw.write, ToolPointLaw.step
    r.hw.write = lambda u, active: (write(u, active), r.hw.start_cycle(), write(u, active))
    seen = []

    def spy(law, q, qd, pa, pb, mru, dt_s=None):
        seen.append((dt_s, r.hw.t_s))
        return step(law, q, qd, pa, pb, mru, dt_s)

    monkeypatch.setattr(ToolPointLaw, "step", spy)
    r.cycles(20)
    period = 1.0 / r.cfg.controller.rate_hz
    assert len(seen) == 20
    for (dt, t), (_, t_next) in zip(seen[1:], seen[2:]):
        assert dt == pytest.approx(2.0 * period, rel=1e-9)
        assert t_next - t == pytest.approx(dt, rel=1e-9)


def test_a_missing_pressure_frame_is_held_and_told():
    r = Rig()
    seen = []

    def checks(rig, i):
        tel = rig.telemetry()
        assert tel["degraded"]["inputs"] == {"pa1_pa": i, "pb1_pa": i, "pa2_pa": i, "pb2_pa": i}
        seen.append((tuple(tel["pa_pa"]), tuple(tel["pb_pa"])))

    held = r.telemetry()
    rows = _gap(r, "pressure TPDO1", 50, checks)
    rows += r.cycles(round(0.2 * r.cfg.controller.rate_hz))
    # the law was given the last values that arrived for the four, the fresh ones for cylinder 3
    assert {s[0][:2] for s in seen} == {tuple(held["pa_pa"][:2])} and {s[1][:2] for s in seen} == \
        {tuple(held["pb_pa"][:2])}
    assert len({s[0][2] for s in seen}) > 1
    normal_err, _ = _twin(50)
    assert max(e for e, _ in rows) <= 2.0 * normal_err and not r.loop.safe


def test_the_missing_threshold_still_ends_in_the_safe_state():
    r = Rig()
    n = r.cfg.loop.missing_cycles_fault
    _gap(r, "encoder1 TPDO1", n - 1)
    assert not r.loop.safe
    r.hw.silent = {"encoder1 TPDO1"}
    r.cycles(1 + n)
    assert r.loop.safe and (r.loop.faults[0].kind, r.loop.faults[0].source) == (FaultKind.INPUT_SILENT,
                                                                                   "encoder1 TPDO1")


@pytest.mark.parametrize("policy", ["predict_ref", "last_value"])
def test_every_tpdo_of_a_joint_dropped_until_the_safe_state_stays_within_a_few_mm(policy):
    """The issue's bound for the campaign's tpdo_drop_all (3 mm), on the model: the
    policy keeps it; the behaviour before it (last value as if fresh) does not."""
    r = Rig(policy)
    r.hw.silent = {"encoder1 TPDO1"}
    rows = []
    while not (r.loop.safe and r.loop.safe_confirmed):
        rows += r.cycles(1)
        assert len(rows) < 2 * r.cfg.loop.missing_cycles_fault
    excursion = max(e for e, _ in rows)
    if policy == "predict_ref":
        assert excursion <= 3e-3, f"{1e3 * excursion:.2f} mm"
    else:
        assert excursion > 3e-3, f"{1e3 * excursion:.2f} mm"


def test_a_stale_mru_is_predicted_at_most_max_predict_then_the_safe_state():
    r = Rig()
    lim, rate = r.cfg.mru, r.cfg.controller.rate_hz
    normal_err = max(e for e, _ in Rig().run(lim.stale_s))
    r.feed = False
    preds, rows, tel = [], [], []
    while not r.loop.safe:
        integ = list(r.loop.law.integral)
        rows += r.cycles(1)
        age = r.mru.age(r.hw.t_s, 0.0)
        preds.append((age, r.mru.predict(r.hw.t_s, 0.0)))
        d = r.telemetry()["degraded"]
        if not r.loop.safe:                       # the age the cycle saw: one period earlier
            tel.append((age - 1.0 / rate, d["inputs"].get("mru", 0), r.loop.law.integral == integ))
        assert len(rows) < 2 * lim.stale_s * rate
    s = r.mru.last
    for age, (h, _, ph, _) in preds:
        t = min(age, lim.max_predict_s)           # predicted at most max_predict_s ahead
        assert h == pytest.approx(s.heave_m + s.heave_rate_m_s * t) and \
            ph == pytest.approx(s.pitch_rad + s.pitch_rate_rad_s * t)
    # degraded (and the PI integration frozen) exactly while the sample is older than max_predict_s
    assert [n > 0 for _, n, _ in tel] == [age > lim.max_predict_s for age, _, _ in tel]
    assert all(frozen for age, _, frozen in tel if age > lim.max_predict_s)
    assert any(n > 0 for _, n, _ in tel)
    assert r.loop.faults[0].kind is FaultKind.MRU_STALE
    # the error before the safe state: within what the prediction allows (docs/faults.md):
    # constant-rate extrapolation for t_p = max_predict_s (0.5 a_max t_p^2), then the
    # reference held there while its rate goes on (at most v_max (stale_s - t_p))
    t = np.arange(0.0, r.hw.t_s, 1.0 / rate)
    p = r.hw.platform.sample(t)
    a_max = float(np.abs(np.gradient(p.heave_rate_m_s, t)).max())
    v_max = float(np.abs(p.heave_rate_m_s).max())
    bound = normal_err + 0.5 * a_max * lim.max_predict_s ** 2 + v_max * (lim.stale_s - lim.max_predict_s)
    assert max(e for e, _ in rows) <= bound


def test_an_unknown_policy_is_refused_naming_it():
    cfg = load_config()
    with pytest.raises(ValueError, match="degraded_policy: 'sideways' is not one of predict_ref"):
        ControlLoop(cfg, None, None, degraded_policy="sideways")
    assert DEGRADED_POLICIES[0] == "predict_ref"


def test_the_gateway_names_the_signals_of_its_missing_frames_as_stale():
    from devices.config import default_rig_config
    from devices.deviceset import DeviceSet
    from hil.gateway.loop import INPUTS
    from hil.gateway.process import DeviceSetHardware

    ds = DeviceSet(default_rig_config())            # not opened: no frame has arrived
    m = DeviceSetHardware(ds).read()
    assert "encoder1 TPDO1" in m.missing and "pressure TPDO2" in m.missing
    assert set(INPUTS) <= set(m.stale)              # every input the loop reads is named
    assert {"q1_rad", "pa3_pa", "ps_pa"} <= set(m.stale)
