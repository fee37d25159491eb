"""hil tune: the vectorised closed loop against run_sim, the search, penalties, the fragment."""

import argparse
import json
import math

import pytest

from hil.core.params import ConfigError, build_config, load_config
from hil.core.toml_tables import merge_overrides, raw_defaults
from hil.tools import tune
from hil.tools.sim import run_sim


def _cfg(seed=3, duration=3.0, **ctrl):
    return load_config(overrides={"controller": ctrl, "sim": {"duration_s": duration, "seed": seed}})


def test_batch_run_reproduces_run_sim():
    """The vectorised loop is the same model: summaries agree with run_sim, stable and unstable gains alike."""
    cfgs = [_cfg(), _cfg(seed=4, kp_task_1_s=9.0, pi_ki_1_m=[12.0, 3.0, 8.0], null_space_gain=0.1),
            _cfg(kd_task=0.4)]  # the last one rings (unstable oil-column mode)
    got = tune.batch_run(cfgs)
    for c, b in zip(cfgs, got):
        r = run_sim(c).summary
        for key in ("error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "spool_saturated_frac"):
            assert b[key] == pytest.approx(r[key], rel=1e-4, abs=1e-9), key
        assert b["min_limit_margin"] == pytest.approx(r["min_limit_margin"], abs=1e-9)
        assert b["final_limit_margin"] == pytest.approx(r["final_limit_margin"], abs=1e-9)
    assert got[2]["error_ratio"] > 10 * got[0]["error_ratio"]


def test_batch_run_refuses_mixed_durations():
    with pytest.raises(ValueError):
        tune.batch_run([_cfg(duration=1.0), _cfg(duration=2.0)])


def test_gain_space_names_bounds_and_unit_map():
    space = tune.gain_space(tune.DEFAULT_GAINS)
    assert [g.name for g in space] == [
        "kp_task_1_s", "kd_task", "pi_kp_1_m_s[0]", "pi_kp_1_m_s[1]", "pi_kp_1_m_s[2]",
        "pi_ki_1_m[0]", "pi_ki_1_m[1]", "pi_ki_1_m[2]", "null_space_gain", "ff_weight"]
    assert [g.name for g in tune.gain_space(["pi_ki_1_m[1]", "kd_task"])] == ["pi_ki_1_m[1]", "kd_task"]
    for g in space:
        for v in (g.lo, 0.5 * (g.lo + g.hi), g.hi):
            assert g.from_unit(g.to_unit(v)) == pytest.approx(v, rel=1e-12, abs=1e-15)
    assert tune.gain_space(["kp_task_1_s"], {"kp_task_1_s": (1.0, 2.0)})[0].hi == 2.0
    for bad in (["rate_hz"], ["kp_task_1_s[0]"], ["pi_ki_1_m[3]"], ["kd_task", "kd_task"], []):
        with pytest.raises(ConfigError):
            tune.gain_space(bad)


def test_unstable_and_failed_candidates_are_penalised_not_raised(monkeypatch):
    margin, sat = (0.02, 0.02, 0.005), 0.01
    assert tune.scenario_cost(None, margin, sat) == tune.FAILED_COST
    nan = {"error_ratio": math.nan, "spool_saturated_frac": 0.0, "min_limit_margin": [0.1, 0.1, 0.1]}
    assert tune.scenario_cost(nan, margin, sat) == tune.FAILED_COST
    hit = {"error_ratio": 0.003, "spool_saturated_frac": 0.2, "min_limit_margin": [0.1, 0.1, -0.001]}
    assert tune.scenario_cost(hit, margin, sat) > 1.0
    # a violently unstable candidate through the real objective: a large cost, no exception
    raw = raw_defaults()
    space = tune.gain_space(["kp_task_1_s", "kd_task", "pi_kp_1_m_s"])
    scen = tune.scenarios_for([tune.DEFAULT_SEAS[1]], [0], 2.0)
    with tune.Evaluator("vector", workers=1) as ev:
        obj = tune.make_objective(raw, space, scen, ev, margin, sat)
        good, bad = obj([tune.gains_from_raw(raw, space), [40.0, 0.5, 1.0, 1.0, 1.0]])
    assert math.isfinite(bad) and bad > 20 * good
    # the model raising inside a run is a failed run, not a crash
    def boom(cfg, progress=None):
        raise FloatingPointError("diverged")
    monkeypatch.setattr("hil.tools.sim.run_sim", boom)
    with tune.Evaluator("process", workers=1) as ev:
        assert ev.run([_cfg(duration=0.1)]) == [None]
    # and the search shrugs off non-finite costs
    res = tune.pattern_search(lambda cands, progress=None: [math.nan if c[0] > 5.0 else c[0] for c in cands],
                              tune.gain_space(["kp_task_1_s"]), [5.0], iterations=4)
    assert res.values[0] < 5.0 and math.isfinite(res.cost)


def test_tuning_improves_on_poor_gains():
    """Deliberately poor gains (weak Kp, weak integral action), one short scenario, two iterations
    (each already improves the cost several times over: the bounds below leave room for that)."""
    raw = raw_defaults()
    raw["controller"].update(kp_task_1_s=1.0, pi_ki_1_m=[0.5, 0.5, 0.5])
    space = tune.gain_space(["kp_task_1_s", "pi_ki_1_m"])
    scen = tune.scenarios_for([tune.DEFAULT_SEAS[1]], [0], 4.0)
    with tune.Evaluator("vector", workers=1) as ev:
        obj = tune.make_objective(raw, space, scen, ev, (0.02, 0.02, 0.005), 0.01)
        res = tune.pattern_search(obj, space, tune.gains_from_raw(raw, space), iterations=2, step0=0.25)
    assert res.cost < res.start_cost / 1.5
    assert res.values[0] > 1.0
    # and on a seed it never saw, with the reference model
    held = tune.scenarios_for([tune.DEFAULT_SEAS[1]], [9], 4.0)[0]
    tuned_raw = merge_overrides(raw, tune.controller_overrides(raw, space, res.values))
    before = run_sim(build_config(tune.scenario_raw(raw, held))).summary["error_rms_mm"]
    after = run_sim(build_config(tune.scenario_raw(tuned_raw, held))).summary["error_rms_mm"]
    assert after < before / 1.3


def test_process_pool_backend_matches_vector():
    cfgs = [_cfg(seed=1, duration=1.0), _cfg(seed=2, duration=1.0, kp_task_1_s=8.0)]
    with tune.Evaluator("process", workers=2) as ev:
        a = ev.run(cfgs)
        b = ev.run(cfgs, backend="vector")
    for x, y in zip(a, b):
        assert x["error_rms_mm"] == pytest.approx(y["error_rms_mm"], rel=1e-4)


def test_hil_tune_writes_a_fragment_the_gateway_reads(tmp_path, capsys):
    from devices.config import default_rig_config
    from hil.gateway.process import live_config

    ap = argparse.ArgumentParser()
    tune.add_tune_arguments(ap)
    out = tmp_path / "tuned.toml"
    a = ap.parse_args(["--gains", "kp_task_1_s,pi_ki_1_m[0],ff_weight", "--seas", "2.5:8", "--seeds", "0",
                       "--holdout-seeds", "5", "--duration", "2", "--eval-duration", "2", "--iterations", "1",
                       "--workers", "1", "--out", str(out), "--json", "--no-progress"])
    code = tune.main_tune(a)
    res = json.loads(capsys.readouterr().out)
    assert code == (0 if res["improved"] else 1)
    assert set(res["gains"]) == {"kp_task_1_s", "pi_ki_1_m[0]", "ff_weight"}
    assert res["held_out"]["sea_states"][0]["seeds"] == [5]
    text = out.read_text()
    assert "[controller]" in text and "[sea]" not in text and "[sim]" not in text
    cfg = load_config(out)
    assert cfg.controller.kp_task_1_s == res["gains"]["kp_task_1_s"]
    assert cfg.controller.pi_ki_1_m[0] == res["gains"]["pi_ki_1_m[0]"]
    assert cfg.controller.pi_ki_1_m[1:] == load_config().controller.pi_ki_1_m[1:]
    assert cfg.controller.ff_weight == res["gains"]["ff_weight"]
    live = live_config(cfg, default_rig_config())
    assert live.controller.kp_task_1_s == res["gains"]["kp_task_1_s"]
    assert live.controller.pi_ki_1_m == cfg.controller.pi_ki_1_m
    assert live.controller.rate_hz == default_rig_config().gateway.rate_hz


def test_write_fragment_round_trips_every_default_gain(tmp_path):
    raw = raw_defaults()
    space = tune.gain_space(tune.DEFAULT_GAINS)
    values = [tune.round_sig(g.from_unit(0.37)) for g in space]
    p = tune.write_fragment(tmp_path / "f.toml", raw, space, values, ["a comment"])
    c = load_config(p).controller
    got = [getattr(c, g.key) if g.index is None else getattr(c, g.key)[g.index] for g in space]
    assert got == values


def test_bad_options_name_the_field():
    ap = argparse.ArgumentParser()
    tune.add_tune_arguments(ap)
    for argv, field in ((["--seas", "2.5"], "tune.seas"), (["--seeds", "0", "--holdout-seeds", "0"],
                                                            "tune.holdout_seeds"),
                        (["--gains", "rate_hz"], "tune.gains"), (["--bounds", "kp_task_1_s=3"], "tune.bounds"),
                        (["--duration", "0"], "tune.duration")):
        with pytest.raises(ConfigError, match=field):
            tune.main_tune(ap.parse_args(argv + ["--no-progress"]))
