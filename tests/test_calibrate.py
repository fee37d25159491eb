"""``hil calibrate`` (hil/tools/calibrate.py): the batched rig model against RigModel, recordings,
the fit on a short synthetic recording, refusals of unidentifiable recordings, the
calibrated TOML and the residual report. Fixed seeds throughout; no timing assertions.
"""

import argparse
import dataclasses
import json
import math

import numpy as np
import pytest

from hil.model.params import ConfigError, load_config
from hil.tools import calibrate as cal
from hil.tools.report import read_csv, write_csv
from hil.tools.sim import COLUMNS, run_sim
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import RigModel
from simulated_bus.sensors import SensorModel

# motion from the first second on (the shipped 5 s ramp-in would leave a short recording idle)
CFG = load_config(overrides={"sea": {"ramp_s": 1.0}})
TRUE = CFG.manipulator
DURATION_S, SEED, SEGMENT_S = 6.0, 11, 0.5


def off_by(frac: float) -> dict:
    """Start values `frac` off the truth, alternating up and down."""
    up, dn = 1.0 + frac, 1.0 - frac
    return {
        "valve": {"nominal_flow_m3_s": [v * f for v, f in zip(TRUE.valve_nominal_flow_m3_s, (up, dn, up))]},
        "oil": {"bulk_modulus_pa": TRUE.bulk_modulus_pa * dn},
        "friction": {"viscous_n_s_m": [v * f for v, f in zip(TRUE.viscous_n_s_m, (up, dn, up))],
                     "coulomb_n": [v * f for v, f in zip(TRUE.coulomb_n, (dn, up, dn))]},
        "mass": {"payload_kg": TRUE.payload_kg * up},
        "sea": {"ramp_s": 1.0},
    }


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return cal.make_recording(CFG, DURATION_S, SEED, tmp_path_factory.mktemp("rec") / "timeseries.csv")


@pytest.fixture(scope="module")
def fitted(recording, tmp_path_factory):
    out = tmp_path_factory.mktemp("fit")
    res = cal.run_calibrate(recording, out, cal.DEFAULT_PARAMS, start=off_by(0.2), segment_s=SEGMENT_S,
                            max_rel_sigma=0.1, verbose=False)
    return res, out


def open_loop_recording(path, u_of_t, duration_s=2.0):
    """A recording of the rig driven open loop by u_of_t(t) -> (u1, u2, u3), no noise."""
    rig = RigModel(TRUE, 5e-4)
    x = rig.equilibrium_state(CFG.sim.q0)
    plat = PlatformMotion(CFG.sea, TRUE.base_offset_m, 0)
    n = round(duration_s * 500)
    ts = np.arange(n) * 2e-3
    ps = plat.sample(ts + 3.0)
    rows = []
    for k, t in enumerate(ts.tolist()):
        u = u_of_t(t)
        rows.append([t, ps.heave_m[k], ps.heave_rate_m_s[k], ps.pitch_rad[k], ps.pitch_rate_rad_s[k],
                     *x[0:3], *x[6:12], *u])
        b = (ps.pitch_rad[k], ps.pitch_rate_rad_s[k], ps.pitch_acc_rad_s2[k], ps.base_acc_x_m_s2[k],
             ps.base_acc_y_m_s2[k])
        for _ in range(4):
            rig.step(x, u, b)
    cols = ("t_s", "heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s", *cal.SIGNALS,
            "u1_cmd", "u2_cmd", "u3_cmd")
    write_csv(path, np.array(rows, dtype=float), cols)
    return path


# =========================================================================== the batched model


def test_batch_rig_equals_rig_model_step():
    """Four trajectories with different fitted parameters, one pressed into end stops,
    under base motion and sign-changing spools: BatchRig tracks RigModel.step."""
    rng = np.random.default_rng(5)
    S, dt, n = 4, 5e-4, 800
    scale = 1.0 + 0.3 * rng.standard_normal((5, S))
    mans = [dataclasses.replace(
        TRUE, valve_nominal_flow_m3_s=tuple(np.array(TRUE.valve_nominal_flow_m3_s) * scale[0, s]),
        bulk_modulus_pa=TRUE.bulk_modulus_pa * scale[1, s],
        viscous_n_s_m=tuple(np.array(TRUE.viscous_n_s_m) * scale[2, s]),
        coulomb_n=tuple(np.array(TRUE.coulomb_n) * scale[3, s]), payload_kg=TRUE.payload_kg * scale[4, s])
        for s in range(S)]
    rigs = [RigModel(m, dt) for m in mans]
    q0s = [(1.45, 1.30, 0.04), (1.11, 2.19, 0.199), (2.69, 0.99, 0.001), (1.9, 1.6, 0.1)]
    xs = [r.equilibrium_state(q0) for r, q0 in zip(rigs, q0s)]
    br = cal.BatchRig(TRUE, dt, batch_ndim=1)
    q = np.array([x[0:3] for x in xs]).T.copy()
    w = np.array([x[3:6] for x in xs]).T.copy()
    pa = np.array([x[6:12:2] for x in xs]).T.copy()
    pb = np.array([x[7:12:2] for x in xs]).T.copy()
    kv = np.array([[m.valve_gain(i) for m in mans] for i in range(3)])
    beta = np.array([m.bulk_modulus_pa for m in mans])
    visc = np.array([m.viscous_n_s_m for m in mans]).T
    coul = np.array([m.coulomb_n for m in mans]).T
    pay = np.array([m.payload_kg for m in mans])
    ps = PlatformMotion(CFG.sea, TRUE.base_offset_m, 0).sample(np.arange(n) * dt + 10.0)
    hit_stop = False
    for k in range(n):
        t = k * dt
        us = [(0.4 * math.sin(9 * t + s), 0.3 * math.sin(13 * t + 2 * s), -0.5 * math.sin(7 * t + s)) for s in range(S)]
        base = (ps.pitch_rad[k], ps.pitch_rate_rad_s[k], ps.pitch_acc_rad_s2[k], ps.base_acc_x_m_s2[k],
                ps.base_acc_y_m_s2[k])
        for s in range(S):
            rigs[s].step(xs[s], us[s], base)
        opening = np.clip(np.array([[xs[s][12 + i] for s in range(S)] for i in range(3)]), -1.0, 1.0)
        br.step(q, w, pa, pb, opening, [np.full(S, v) for v in base], kv, beta, visc, coul, pay)
        hit_stop |= any(x[2] > TRUE.q_max[2] or x[2] < TRUE.q_min[2] for x in xs)
    X = np.array(xs)
    assert hit_stop
    np.testing.assert_allclose(q, X[:, 0:3].T, rtol=0, atol=1e-10)
    np.testing.assert_allclose(w, X[:, 3:6].T, rtol=0, atol=1e-8)
    np.testing.assert_allclose(pa, X[:, 6:12:2].T, rtol=1e-10, atol=1e-3)
    np.testing.assert_allclose(pb, X[:, 7:12:2].T, rtol=1e-10, atol=1e-3)


def test_spool_openings_follow_the_rig_spools():
    rig = RigModel(TRUE, 5e-4)
    x = rig.equilibrium_state(CFG.sim.q0)
    u = np.array([(1.5 * math.sin(0.05 * k), 0.2 * math.cos(0.11 * k), -0.01 * k) for k in range(60)])
    op = cal.spool_openings(u, TRUE, 5e-4, 4)
    ref = []
    for row in u:
        for _ in range(4):
            rig.step(x, tuple(row), (0.0,) * 5)
            ref.append([min(1.0, max(-1.0, v)) for v in x[12:15]])
    np.testing.assert_allclose(op, np.array(ref), rtol=0, atol=1e-13)


# =========================================================================== recordings


def test_make_recording_applies_the_sensor_model(recording):
    data, cols = read_csv(recording)
    assert cols == COLUMNS and len(data) == round(DURATION_S * CFG.controller.rate_hz)
    c = {n: data[:, i] for i, n in enumerate(cols)}
    rad_per_count = 2 * math.pi / TRUE.encoder_counts_per_rev
    for n in ("q1_rad", "q2_rad"):
        counts = c[n] / rad_per_count
        assert np.max(np.abs(counts - np.round(counts))) < 1e-4
    lsb = TRUE.pressure_range_pa / 32767
    raw = c["pa1_pa"] / lsb
    assert np.max(np.abs(raw - np.round(raw))) < 1e-3
    cfg = dataclasses.replace(CFG, sim=dataclasses.replace(CFG.sim, duration_s=DURATION_S, seed=SEED))
    true = run_sim(cfg)
    for n in ("pa1_pa", "pb2_pa", "pa3_pa"):
        err = c[n] - true.col(n)
        assert np.std(err) == pytest.approx(TRUE.pressure_noise_pa, rel=0.1)
    assert np.std(c["q3_m"] - true.col("q3_m")) == pytest.approx(cal.sensor_sigma(TRUE)[2], rel=0.15)
    # spool commands and base motion are the simulation's own
    np.testing.assert_allclose(c["u1_cmd"], true.col("u1_cmd"), rtol=1e-8, atol=1e-12)


def test_base_motion_from_the_recorded_rates_matches_the_platform(recording):
    rec = cal.load_recording(recording)
    base = cal.base_motion(rec, TRUE.base_offset_m)
    exact = PlatformMotion(CFG.sea, TRUE.base_offset_m, SEED).sample(rec.t_s)
    # away from the ramp's end at 1 s (its second derivative jumps there) and the ends
    keep = (np.abs(rec.t_s - CFG.sea.ramp_s) > 0.05) & (rec.t_s > 0.05) & (rec.t_s < rec.t_s[-1] - 0.05)
    for k, ref in ((2, exact.pitch_acc_rad_s2), (3, exact.base_acc_x_m_s2), (4, exact.base_acc_y_m_s2)):
        err = base[keep, k] - ref[keep]
        assert np.sqrt(np.mean(err**2)) < 1e-3 * np.sqrt(np.mean(ref[keep] ** 2)) + 1e-9


def test_load_recording_refuses_bad_files(tmp_path, recording):
    data, cols = read_csv(recording)
    drop = cols.index("pb2_pa")
    p = tmp_path / "missing.csv"
    write_csv(p, np.delete(data, drop, axis=1), [c for c in cols if c != "pb2_pa"])
    with pytest.raises(cal.CalibrationError, match="pb2_pa"):
        cal.load_recording(p)
    uneven = data.copy()
    uneven[100:, 0] += 0.001
    p = tmp_path / "uneven.csv"
    write_csv(p, uneven, cols)
    with pytest.raises(cal.CalibrationError, match="evenly spaced"):
        cal.load_recording(p)
    assert cal.load_recording(recording.parent).y.shape == (len(data), 9)  # a directory: its timeseries.csv


def test_parse_params():
    names = [s.name for s in cal.parse_params(cal.DEFAULT_PARAMS)]
    assert names == ["valve_flow[0]", "valve_flow[1]", "valve_flow[2]", "bulk_modulus", "viscous[0]",
                     "viscous[1]", "viscous[2]", "coulomb[0]", "coulomb[1]", "coulomb[2]", "payload"]
    specs = cal.parse_params("payload, viscous[1],friction.coulomb_n[2],viscous[1]")
    assert [s.name for s in specs] == ["viscous[1]", "coulomb[2]", "payload"]
    assert [s.path for s in specs] == ["friction.viscous_n_s_m[1]", "friction.coulomb_n[2]", "mass.payload_kg"]
    for bad, why in (("damping", "unknown"), ("viscous[3]", "out of range"), ("payload[0]", "single value")):
        with pytest.raises(ConfigError, match=why):
            cal.parse_params([bad])


# =========================================================================== the fit


def test_calibration_recovers_the_parameters(fitted):
    res, _ = fitted
    assert res.n_segments == round(DURATION_S / SEGMENT_S)
    for spec in cal.parse_params(cal.DEFAULT_PARAMS):
        truth = spec.get(TRUE)
        assert res.start[spec.name] == pytest.approx(truth, rel=0.21)
        assert res.fitted[spec.name] == pytest.approx(truth, rel=0.05), spec.name
        assert 0.0 < res.sigma[spec.name] < 0.05 * truth
    sig = res.sensor_sigma
    for s in cal.SIGNALS:
        assert res.residual_rms[s] < 1.5 * sig[s]
        assert res.residual_rms[s] < res.residual_rms_start[s]
    assert res.pressure_rms_pa < 2.0 * sig["pa1_pa"]


def test_written_toml_loads_and_carries_the_fitted_values(fitted):
    res, out = fitted
    path = out / "manipulator_calibrated.toml"
    cfg = load_config(path)
    m, start = cfg.manipulator, load_config(overrides=off_by(0.2)).manipulator
    for spec in cal.parse_params(cal.DEFAULT_PARAMS):
        assert spec.get(m) == pytest.approx(res.fitted[spec.name], rel=1e-5)
        assert spec.get(res.manipulator) == pytest.approx(res.fitted[spec.name], rel=1e-12)
    for f in ("link1_m", "cylinders", "levers", "valve_nominal_dp_pa", "supply_pa", "link2_kg", "pressure_noise_pa"):
        assert getattr(m, f) == getattr(start, f)
    text = path.read_text()
    assert text.count("# fitted by hil calibrate:") == 5    # five keys, 11 scalars
    line = next(ln for ln in text.splitlines() if ln.startswith("coulomb_n ="))
    assert line.count("1-sigma") == 3 and "start" in line
    assert "[controller]" not in text  # the manipulator tables only
    summary = json.loads((out / "calibration.json").read_text())
    assert summary["fitted"] == pytest.approx(res.fitted)
    for name in ("fig9_pressures_fit", "fig10_joints_fit"):
        assert (out / f"{name}.png").stat().st_size > 10_000


def test_residuals_are_reported_per_signal(fitted):
    res, out = fitted
    assert set(res.residual_rms) == set(cal.SIGNALS) == set(res.residual_rms_start)
    assert all(math.isfinite(v) and v > 0 for v in res.residual_rms.values())
    text = cal.format_result(res)
    for s in cal.SIGNALS:
        line = next(ln for ln in text.splitlines() if ln.startswith(s))
        assert f"{res.residual_rms[s]:.4g}" in line
    assert "pressures (Pa)" in text
    for n in res.params:
        assert n in text
    assert json.loads((out / "calibration.json").read_text())["residual_rms"] == pytest.approx(res.residual_rms)


def test_cli_entry_point(recording, tmp_path, capsys):
    ap = argparse.ArgumentParser()
    cal.add_arguments(ap)
    a = ap.parse_args([str(recording), "--fit", "payload", "--segment", "0.5", "--out",
                       str(tmp_path / "cli"), "--config", str(_start_file(tmp_path)), "--quiet", "--no-plots"])
    assert cal.main_calibrate(a) == 0
    printed = capsys.readouterr().out
    for s in cal.SIGNALS:
        assert s in printed
    assert load_config(tmp_path / "cli" / "manipulator_calibrated.toml").manipulator.payload_kg == pytest.approx(
        TRUE.payload_kg, rel=0.02)


def _start_file(tmp_path):
    p = tmp_path / "start.toml"
    p.write_text("[mass]\npayload_kg = 6.0\n[sea]\nramp_s = 1.0\n")
    return p


# =========================================================================== refusals


def test_refuses_a_valve_that_is_never_commanded(tmp_path):
    rec = open_loop_recording(tmp_path / "closed2.csv",
                              lambda t: (0.15 * math.sin(3 * t), 0.0, 0.2 * math.sin(2 * t + 1)))
    out = tmp_path / "out"
    with pytest.raises(cal.CalibrationError) as exc:
        cal.run_calibrate(rec, out, cal.DEFAULT_PARAMS, verbose=False)
    msg = str(exc.value)
    assert "valve.nominal_flow_m3_s[1]" in msg and "valve 2 is never commanded" in msg
    assert "valve_flow[1]" in exc.value.params
    assert "valve_flow[0]" not in exc.value.params and "valve_flow[2]" not in exc.value.params
    assert isinstance(exc.value, ConfigError)  # the CLI prints it on one line, exit code 2
    assert not out.exists()


def test_refuses_a_clamped_joint(recording, tmp_path):
    data, cols = read_csv(recording)
    data[:, cols.index("q3_m")] = 0.1   # telescope clamped: commanded, but it never moves
    p = tmp_path / "clamped.csv"
    write_csv(p, data, cols)
    with pytest.raises(cal.CalibrationError) as exc:
        cal.run_calibrate(p, None, ("viscous", "coulomb", "payload"), verbose=False)
    assert set(exc.value.params) == {"viscous[2]", "coulomb[2]"}
    msg = str(exc.value)
    assert "friction.viscous_n_s_m[2]" in msg and "friction.coulomb_n[2]" in msg and "joint 3 does not move" in msg
    assert "--fit viscous[0],viscous[1],coulomb[0],coulomb[1],payload" in msg


def test_refuses_without_pressure_excitation(tmp_path):
    """The rig at rest, valves closed, base still: every reading constant but for the sensor noise."""
    x = RigModel(TRUE, 5e-4).equilibrium_state(CFG.sim.q0)
    sensors = SensorModel(TRUE, seed=3)
    rows = []
    for k in range(1000):
        q, p = sensors.measure(x)
        rows.append([k * 2e-3, 0.0, 0.0, 0.0, 0.0, *q, *p[:6], 0.0, 0.0, 0.0])
    rec = tmp_path / "rest.csv"
    write_csv(rec, np.array(rows), ("t_s", "heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s",
                                    *cal.SIGNALS, "u1_cmd", "u2_cmd", "u3_cmd"))
    with pytest.raises(cal.CalibrationError) as exc:
        cal.run_calibrate(rec, None, ("bulk_modulus", "coulomb[0]"), verbose=False)
    assert set(exc.value.params) == {"bulk_modulus", "coulomb[0]"}
    assert "oil.bulk_modulus_pa (bulk_modulus): no pressure excitation" in str(exc.value)


def test_refuses_a_parameter_the_jacobian_cannot_pin_down(recording):
    """The Jacobian check: with a (deliberately) tiny limit the payload's 1-sigma is too large."""
    with pytest.raises(cal.CalibrationError) as exc:
        cal.run_calibrate(recording, None, ("payload",), start={"sea": {"ramp_s": 1.0}}, segment_s=SEGMENT_S,
                          max_rel_sigma=1e-7, verbose=False)
    assert exc.value.params == ("payload",)
    assert "mass.payload_kg (payload): its 1-sigma would be" in str(exc.value)
