"""Configuration: defaults load, and every bad value names its field (CLI exit code 2)."""

import subprocess
import sys

import pytest

from hil.core.params import ConfigError, check_live, default_config, load_config


def test_defaults_load_and_carry_the_paper_values():
    c = default_config()
    m = c.manipulator
    assert (m.link1_m, m.link2_m) == (0.93, 0.88)
    assert (m.levers[0].radius_m, m.levers[1].radius_m) == (0.28, 0.10)
    assert m.q_min == (1.1, 0.98, 0.0) and m.q_max == (2.7, 2.2, 0.2)


@pytest.mark.parametrize("overrides, field", [
    ({"controller": {"rate_hz": -5.0}}, "controller.rate_hz"),
    ({"controller": {"rate_hz": "fast"}}, "controller.rate_hz"),
    ({"controler": {"rate_hz": 5.0}}, "controler"),
    ({"controller": {"rate_hzz": 5.0}}, "controller.rate_hzz"),
    ({"controller": {"pi_kp_1_m_s": [1.0, 2.0]}}, "controller.pi_kp_1_m_s"),
    ({"controller": {"pi_ki_1_m": [1.0, -2.0, 1.0]}}, "controller.pi_ki_1_m[1]"),
    ({"controller": {"qd_min": [0.1, -1.0, -1.0]}}, "controller.qd_min[0]"),
    ({"geometry": {"q_min": [2.8, 0.98, 0.0]}}, "geometry.q_max[0]"),
    ({"geometry": {"link1_m": float("nan")}}, "geometry.link1_m"),
    ({"cylinder": {"joint2": {"rod_m": 0.05}}}, "cylinder.joint2.rod_m"),
    ({"lever": {"joint1": {"psi0_rad": -1.5}}}, "lever.joint1.psi0_rad"),
    ({"supply": {"tank_pressure_pa": 2e7}}, "supply.tank_pressure_pa"),
    ({"sea": {"spectrum": "bretschneider"}}, "sea.spectrum"),
    ({"sea": {"components": 0}}, "sea.components"),
    ({"sim": {"q0": [1.0, 1.3, 0.05]}}, "sim.q0[0]"),
    ({"sim": {"rig_step_s": 0.0007}}, "sim.rig_step_s"),
    ({"sim": {"seed": 1.5}}, "sim.seed"),
    ({"controller": {"null_space": 1}}, "controller.null_space"),
    ({"sensors": {"encoder_counts_per_rev": 1}}, "sensors.encoder_counts_per_rev"),
])
def test_bad_values_name_their_field(overrides, field):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides=overrides)
    assert str(exc.value).startswith(field + ":")


def test_file_over_defaults(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text("[controller]\nkp_task_1_s = 7\n[sea]\nspectrum = 'jonswap'\n")
    c = load_config(p)
    assert c.controller.kp_task_1_s == 7.0 and c.sea.spectrum == "jonswap"
    assert c.controller.rate_hz == 500.0


@pytest.mark.parametrize("text, field", [
    ("[controller]\nrate_hz = 'x'\n", "controller.rate_hz"),
    ("[sim\n", "not valid TOML"),
])
def test_cli_config_error_is_one_line_and_exit_2(tmp_path, text, field):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    proc = subprocess.run([sys.executable, "-m", "hil", "sim", "--config", str(p), "--no-progress"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and field in lines[0] and "Traceback" not in proc.stderr


def test_cli_missing_config_file_exit_2(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "hil", "sim", "--config", str(tmp_path / "nope.toml")],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2 and "cannot read" in proc.stderr


@pytest.mark.parametrize("q0, field", [
    ([1.11, 1.30, 0.04], "sim.q0[0]"),      # 10 mrad above q_min = 1.1, margin 0.02
    ([2.69, 1.30, 0.04], "sim.q0[0]"),      # 10 mrad below q_max = 2.7
    ([1.45, 0.99, 0.04], "sim.q0[1]"),
    ([1.45, 2.19, 0.04], "sim.q0[1]"),
    ([1.45, 1.30, 0.004], "sim.q0[2]"),     # 4 mm above q_min = 0, margin 5 mm
    ([1.45, 1.30, 0.196], "sim.q0[2]"),
])
def test_live_check_refuses_a_start_inside_the_limit_margins(q0, field):
    cfg = load_config(overrides={"sim": {"q0": q0}})     # inside the joint limits: load_config accepts it
    with pytest.raises(ConfigError) as exc:
        check_live(cfg, 500.0)
    msg = str(exc.value)
    assert msg.startswith(field + ":") and "loop.limit_margin" in msg and "\n" not in msg


def test_live_check_accepts_the_defaults_and_a_start_just_inside_the_margins():
    check_live(default_config(), 500.0)
    cfg = load_config(overrides={"sim": {"q0": [1.131, 2.179, 0.0061]}, "loop": {"limit_margin": [0.03, 0.02, 0.006]}})
    check_live(cfg, 500.0)                                # 1 mrad, 1 mrad, 0.1 mm inside
    narrow = load_config(overrides={"sim": {"q0": [1.11, 1.30, 0.04]}, "loop": {"limit_margin": [0.005, 0.02, 0.005]}})
    check_live(narrow, 500.0)                             # 1.11 with a 5 mrad margin is fine


def test_cli_run_refuses_a_start_inside_the_margins_exit_2(tmp_path):
    p = tmp_path / "q0.toml"
    p.write_text("[sim]\nq0 = [1.11, 1.30, 0.04]\n")
    proc = subprocess.run([sys.executable, "-m", "hil", "run", "--config", str(p), "--duration", "1"],
                          capture_output=True, text=True, timeout=60)
    lines = proc.stderr.strip().splitlines()
    assert proc.returncode == 2 and len(lines) == 1 and "sim.q0[0]" in lines[0], proc.stderr[-600:]
