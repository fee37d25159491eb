"""The demo's loop rate on this machine (hil.tools.demo_rate): chosen from the law step's cost
where the user gives no --rate, said on the first line and in the summary, never where a rate is given."""

from __future__ import annotations

import itertools

import pytest

from hil.tools import demo
from hil.tools.demo_rate import LAW_US_PER_S_MAX, demo_rate_hz, law_step_us, missed_line, rate_line


@pytest.mark.parametrize(("step_us", "rate_hz"), [(4.0, 500.0), (12.0, 500.0), (12.01, 250.0), (16.6, 250.0),
                                                   (24.0, 250.0), (24.1, 125.0), (48.0, 125.0), (60.0, 50.0),
                                                   (500.0, 50.0)])
def test_the_rate_is_the_highest_rig_rate_divisor_within_the_law_budget(step_us, rate_hz):
    assert demo_rate_hz(step_us, 500.0) == rate_hz
    if rate_hz > 50.0:
        assert step_us * rate_hz <= LAW_US_PER_S_MAX


def test_a_rig_file_at_another_rate_is_divided_the_same_way():
    assert demo_rate_hz(10.0, 1000.0) == 500.0
    assert demo_rate_hz(1.0, 1000.0) == 1000.0


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), float("inf")])
def test_a_step_cost_that_is_no_cost_is_refused(bad):
    with pytest.raises(ValueError, match="law step"):
        demo_rate_hz(bad, 500.0)
    with pytest.raises(ValueError, match="rig rate"):
        demo_rate_hz(5.0, bad)


def test_the_law_step_cost_is_the_median_of_the_repeats_per_step():
    ticks = itertools.accumulate([0.0, 0.004, 0.0, 0.010, 0.0, 0.006])   # 3 repeats of 1000 steps: 4, 10, 6 ms
    times = iter(ticks)
    assert law_step_us(steps=1000, repeats=3, clock=lambda: next(times)) == pytest.approx(6.0)


def test_the_law_step_cost_is_measured_on_the_real_law():
    assert 0.0 < law_step_us(steps=50, repeats=2) < 10_000.0
    with pytest.raises(ValueError, match="steps"):
        law_step_us(steps=0)


def test_the_line_names_the_cost_the_bound_and_the_way_to_insist():
    line = rate_line(16.6, 250.0, 500.0)
    assert line == ("this machine takes 16.6 us per law step, too slow for 500 Hz (at most 12 us); "
                    "running at 250 Hz (give --rate 500 to insist)")
    assert rate_line(4.0, 500.0, 500.0) == ""


def _fake_demo(monkeypatch, step_us: float) -> list:
    calls = []

    def run_demo(*args, **kwargs):
        calls.append(kwargs["rate_hz"])
        kwargs["announce"](demo.DemoEndpoints("socketcand", "vcan0", 1, 2))
        return {"out_dir": "x"}

    monkeypatch.setattr(demo, "run_demo", run_demo)
    monkeypatch.setattr(demo, "format_demo_summary", lambda s: "summary")
    monkeypatch.setattr(demo, "law_step_us", lambda: step_us)
    return calls


def test_a_slow_machine_runs_the_demo_at_a_lower_rate_and_says_so(monkeypatch, capsys):
    calls = _fake_demo(monkeypatch, 20.0)
    assert demo.main_demo(1.0, None, True, False, None) == 0
    assert calls == [250.0]
    out, err = capsys.readouterr()
    assert err.startswith("hil demo: this machine takes 20.0 us per law step, too slow for 500 Hz")
    assert '"rate_choice": {"law_step_us": 20.0, "rig_rate_hz": 500.0, "rate_hz": 250.0}' in out


def test_a_fast_machine_keeps_the_rig_files_rate_silently(monkeypatch, capsys):
    calls = _fake_demo(monkeypatch, 5.0)
    assert demo.main_demo(1.0, None, True, False, None) == 0
    assert calls == [None]
    out, err = capsys.readouterr()
    assert "law step" not in err
    assert '"rate_hz": 500.0' in out


def test_a_given_rate_is_never_changed_nor_measured(monkeypatch, capsys):
    calls = _fake_demo(monkeypatch, 1e6)
    monkeypatch.setattr(demo, "law_step_us", lambda: pytest.fail("measured although --rate was given"))
    assert demo.main_demo(1.0, None, True, False, None, rate_hz=500.0) == 0
    assert calls == [500.0]
    assert "rate_choice" not in capsys.readouterr().out



def _summary(rate_hz):
    return {"duration_s": 7.0, "error_rms_mm": 0.2, "error_peak_mm": 0.5, "error_source": "tracker",
            "heave_rms_mm": 24.0, "error_ratio": 0.009, "min_limit_margin": [0.3, 0.3, 0.08],
            "spool_saturated_frac": 0.0, "loop_lateness_p99_us": 100.0, "compute_p99_us": 500.0,
            "overrun_frac": 0.01, "overruns": 1, "cycles": 100, "skipped": 1, "cpu_frac": 0.3,
            "mru_rate_hz": 100.0, "mru_age_p99_ms": 11.0, "mru_rejected": {}, "faults": [], "out_dir": "x",
            "bus_frames_s": 2962.0, "bus_load_frac": 0.28,
            "endpoints": {"rate_hz": rate_hz}}


def test_the_summary_says_the_rate_the_loop_ran_at_when_it_is_not_the_rig_files():
    loop = next(ln for ln in demo.format_demo_summary(_summary(250.0)).splitlines() if ln.startswith("loop "))
    assert loop.split(None, 1)[1].startswith("250 Hz, lateness p99 100 us")
    loop = next(ln for ln in demo.format_demo_summary(_summary(None)).splitlines() if ln.startswith("loop "))
    assert loop.split(None, 1)[1].startswith("lateness p99 100 us")


def test_a_demo_without_compensation_says_when_the_rigs_answers_missed_their_syncs():
    # this morning's failing 500 Hz demo (docs/benchmarks.md) and a 250 Hz one that compensated
    failing = {"sent": 7328, "late": 600, "expired": 11240, "waiting": 0}
    assert missed_line(failing, 500.0) == ("the simulated rig's answers missed their SYNC for 62 % of their frames "
                                           "(600 sent late, 11240 expired): the machine is too slow for 500 Hz; "
                                           "try --rate 250")
    assert missed_line({"sent": 18200, "late": 1800, "expired": 352, "waiting": 16}, 250.0) == ""
    assert missed_line(None, 500.0) == "" and missed_line({"sent": 0, "late": 0, "expired": 0}, 500.0) == ""


def test_the_demos_last_line_names_the_missed_answers(monkeypatch, capsys):
    _fake_demo(monkeypatch, 5.0)
    monkeypatch.setattr(demo, "run_demo", lambda *a, **k: {"error": "no stretch of compensate mode", "out_dir": "x",
                                                            "bus_mailbox": {"sent": 10, "late": 5, "expired": 85}})
    assert demo.main_demo(1.0, None, True, False, None) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert last == ("hil demo: the gateway never compensated long enough to measure it (the simulated rig's answers "
                    "missed their SYNC for 90 % of their frames (5 sent late, 85 expired): the machine is too slow "
                    "for 500 Hz; try --rate 250)")
