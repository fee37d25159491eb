"""``hil calibrate`` (hil/tools/calibrate/): the batched rig model against RigModel, recordings,
the fit on a short synthetic recording, refusals of unidentifiable recordings, the
calibrated TOML and the residual report. Fixed seeds throughout; no timing assertions.
"""

import argparse
import dataclasses
import json
import logging
import math

import numpy as np
import pytest

from hil.core.params import ConfigError, load_config
from hil.tools import calibrate as cal
from hil.tools.calibrate import command
from hil.tools.calibrate.synthetic import make_recording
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
    return make_recording(CFG, DURATION_S, SEED, tmp_path_factory.mktemp("rec") / "timeseries.csv")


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


# The batched model against RigModel (fitted parameters, spools, openings): tests/test_batch_rig.py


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
    """The command on the recording's first half in quarter-second segments: the payload alone is
    pinned down by far less than the whole fit needs (its 1-sigma is 0.1 % there)."""
    data, cols = read_csv(recording)
    half = tmp_path / "half.csv"
    write_csv(half, data[: len(data) // 2], cols)
    ap = argparse.ArgumentParser()
    cal.add_arguments(ap)
    a = ap.parse_args([str(half), "--fit", "payload", "--segment", "0.25", "--out",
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


# =========================================================================== the library logs, the command prints


def test_the_library_logs_its_progress_and_prints_nothing(recording, caplog, capsys):
    """run_calibrate reports through the logger of hil.tools.calibrate.fit, never on stdout/stderr."""
    with caplog.at_level(logging.INFO, logger="hil.tools.calibrate.fit"), pytest.raises(cal.CalibrationError):
        cal.run_calibrate(recording, None, ("payload",), start={"sea": {"ramp_s": 1.0}}, segment_s=SEGMENT_S,
                          max_rel_sigma=1e-7)
    lines = [r.getMessage() for r in caplog.records if r.name == "hil.tools.calibrate.fit"]
    assert lines and lines[0].startswith("hil calibrate: 1 parameters, 12 segments x 250 rows")
    assert capsys.readouterr() == ("", "")


def test_the_command_writes_progress_on_stderr(recording, tmp_path, capsys):
    """Without --quiet, `hil calibrate` (command.run) writes the progress lines on stderr, not stdout."""
    ap = argparse.ArgumentParser()
    command.add_arguments(ap)
    a = ap.parse_args([str(recording), "--fit", "payload", "--segment", "0.5", "--out", str(tmp_path / "cli"),
                       "--config", str(_start_file(tmp_path)), "--max-rel-sigma", "1e-7"])
    with pytest.raises(cal.CalibrationError, match="mass.payload_kg"):
        command.run(a)
    out, err = capsys.readouterr()
    assert out == "" and err.startswith("hil calibrate: 1 parameters, 12 segments x 250 rows")
    assert command.main_calibrate is command.run and cal.main_calibrate is command.run
