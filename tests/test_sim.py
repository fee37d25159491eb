"""The offline closed loop (hil sim): compensation, the summary, and what it writes."""

import json
import subprocess
import sys

import numpy as np
import pytest

from hil.core.params import load_config
from hil.tools.report import read_csv
from hil.tools.sim import COLUMNS, run_sim, summarize


@pytest.fixture(scope="module")
def short_run():
    cfg = load_config(overrides={"sim": {"duration_s": 12.0, "seed": 3}})
    return cfg, run_sim(cfg)


def test_short_run_compensates_within_a_loose_bound(short_run):
    cfg, r = short_run
    s = r.summary
    assert s["heave_rms_mm"] > 10.0           # the platform really moved
    assert s["error_ratio"] < 0.03             # loose: the 600 s bench target is the same 3 %
    assert s["error_peak_mm"] < 5.0
    assert min(s["min_limit_margin"]) > 0.0
    assert s["spool_saturated_frac"] < 0.01


def test_without_compensation_the_tool_follows_the_platform():
    """Sanity of the metric: with the law's gains and feed-forward zeroed the error ~ heave."""
    cfg = load_config(overrides={"sim": {"duration_s": 12.0, "seed": 3},
                                 "controller": {"kp_task_1_s": 0.0, "ff_weight": 0.0,
                                                "pi_kp_1_m_s": [0.0, 0.0, 0.0], "pi_ki_1_m": [0.0, 0.0, 0.0],
                                                "null_space": False}})
    s = run_sim(cfg).summary
    assert s["error_ratio"] > 0.5


def test_summary_matches_the_time_series(short_run):
    cfg, r = short_run
    again = summarize(r.data, cfg.manipulator.q_min, cfg.manipulator.q_max)
    for key in ("error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio", "spool_saturated_frac"):
        assert again[key] == pytest.approx(r.summary[key], rel=1e-12)
    err = np.hypot(r.col("err_x_m"), r.col("err_y_m"))
    assert 1e3 * np.sqrt(np.mean(err**2)) == pytest.approx(r.summary["error_rms_mm"], rel=1e-12)
    assert r.summary["duration_s"] == pytest.approx(12.0)
    m = cfg.manipulator
    for i, name in enumerate(("q1_rad", "q2_rad", "q3_m")):
        q = r.col(name)
        assert r.summary["min_limit_margin"][i] == pytest.approx(
            float(np.min(np.minimum(q - m.q_min[i], m.q_max[i] - q))), abs=1e-12)


def test_same_seed_same_run():
    cfg = load_config(overrides={"sim": {"duration_s": 2.0, "seed": 5}})
    a, b = run_sim(cfg), run_sim(cfg)
    np.testing.assert_array_equal(a.data, b.data)
    c = run_sim(load_config(overrides={"sim": {"duration_s": 2.0, "seed": 6}}))
    assert not np.array_equal(a.data[:, COLUMNS.index("heave_m")], c.data[:, COLUMNS.index("heave_m")])


def test_cli_json_and_out_dir_agree(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "hil", "sim", "--duration", "4", "--seed", "2", "--json", "--no-progress",
         "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout)
    for key in ("duration_s", "error_rms_mm", "error_peak_mm", "heave_rms_mm", "error_ratio",
                "min_limit_margin", "spool_saturated_frac", "realtime_factor"):
        assert key in summary
    assert len(summary["min_limit_margin"]) == 3
    data, columns = read_csv(out / "timeseries.csv")
    assert columns == COLUMNS
    assert data.shape == (2000, len(COLUMNS))
    err = np.hypot(data[:, columns.index("err_x_m")], data[:, columns.index("err_y_m")])
    heave = data[:, columns.index("heave_m")]
    # the CSV keeps 9 significant digits
    assert 1e3 * np.sqrt(np.mean(err**2)) == pytest.approx(summary["error_rms_mm"], rel=1e-5)
    assert 1e3 * np.sqrt(np.mean(heave**2)) == pytest.approx(summary["heave_rms_mm"], rel=1e-6)
    assert json.loads((out / "summary.json").read_text()) == summary
    for name in ("fig7_wave.png", "fig9_pressures.png", "fig10_joints.png", "fig11_error.png"):
        assert (out / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_hil_sim_runs_the_gateways_loop_its_checks_and_safe_state_included():
    """hil sim is the product's ControlLoop: a joint inside the loop's limit margin is the
    gateway's fault, the safe state (valves neutral from that cycle on), named in the summary."""
    cfg = load_config(overrides={"sim": {"duration_s": 1.0, "seed": 3}, "loop": {"limit_margin": [0.02, 0.02, 0.05]}})
    r = run_sim(cfg)                                 # q3 = 0.04 m starts inside the 0.05 m margin
    assert r.summary["safe_state"].startswith("joint 3: q = ")
    u = r.data[:, COLUMNS.index("u1_cmd"):COLUMNS.index("u3_cmd") + 1]
    assert np.all(u == 0.0)                          # the first cycle is already safe
    healthy = run_sim(load_config(overrides={"sim": {"duration_s": 1.0, "seed": 3}}))
    assert healthy.summary["safe_state"] is None and np.any(healthy.data[:, COLUMNS.index("u1_cmd")] != 0.0)
