"""The ``hil`` command registry (hil.tools.cli) and the laser tracker of ``hil rig``
(simulated_bus.tracker), issue 12 items 2 and 5. What ``hil run`` imports:
tests/test_cli_imports.py."""

from __future__ import annotations

import importlib
import json
import math
from types import SimpleNamespace

import numpy as np
import pytest

from hil.control import oracle
from hil.core.kinematics import forward_kinematics
from hil.core.params import default_config
from hil.tools import cli
from simulated_bus.platform import PlatformMotion
from simulated_bus.tracker import tracker_sample


@pytest.mark.parametrize("command", cli.COMMANDS, ids=lambda c: c.name)
def test_every_command_module_has_its_description_options_and_run(command, capsys):
    mod = importlib.import_module(command.module)
    assert mod.DESCRIPTION is None or (isinstance(mod.DESCRIPTION, str) and mod.DESCRIPTION.strip())
    assert callable(mod.add_arguments) and callable(mod.run)
    with pytest.raises(SystemExit) as exc:
        cli.parser([command.name]).parse_args([command.name, "--help"])
    out = capsys.readouterr().out
    assert exc.value.code == 0 and out.startswith(f"usage: hil {command.name} [-h] ")
    if mod.DESCRIPTION is not None:
        assert "".join(mod.DESCRIPTION.split()) in "".join(out.split())      # argparse wraps at hyphens too


def test_a_command_not_asked_for_has_no_options():
    only_busload = cli.parser(["busload"])
    assert only_busload.parse_args(["busload", "--rate", "250"]).rate == 250.0
    with pytest.raises(SystemExit) as exc:
        only_busload.parse_args(["run", "--start-mode", "hold"])
    assert exc.value.code == 2
    assert cli.parser().parse_args(["run", "--start-mode", "hold"]).start_mode == "hold"


def test_main_runs_the_command_module_it_names(capsys):
    assert cli.main(["busload", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["frames_per_cycle"] > 0 and 0.0 < out["load_frac"] < 1.0


def test_a_config_error_is_one_line_and_exit_2(tmp_path, capsys):
    bad = tmp_path / "c.toml"
    bad.write_text("[controller]\nkp = 5.0\n")
    assert cli.main(["run", "--config", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith(f"hil: config error: {bad}: controller.kp: unknown key"), err


def _runner(platform, epoch_s):
    cfg = default_config()
    x = [0.0] * 15
    x[0:3] = [0.4, 0.9, 0.3]
    x[12:15] = [0.1, -0.2, 0.3]
    return SimpleNamespace(params=cfg, x=x, platform=platform, epoch_s=epoch_s, sim_time_s=7.0)


def test_a_tracker_sample_is_the_true_tool_point_under_the_platform_at_its_epoch():
    cfg = default_config()
    m = cfg.manipulator
    platform = PlatformMotion(cfg.sea, m.base_offset_m, seed=3)
    r = _runner(platform, epoch_s=1000.0)
    s = tracker_sample(r, 1012.5)
    p = platform.sample(np.array([12.5]))
    h, ph = float(p.heave_m[0]), float(p.pitch_rad[0])
    assert h != 0.0 and ph != 0.0
    assert (s["t_s"], s["heave_m"], s["pitch_rad"], s["q"], s["spool"]) == (1012.5, h, ph, [0.4, 0.9, 0.3],
                                                                           [0.1, -0.2, 0.3])
    want = oracle.tool_point_earth(forward_kinematics(0.4, 0.9, 0.3, m.link1_m, m.link2_m), h, ph, m.base_offset_m)
    np.testing.assert_allclose(s["tool_earth_m"], want, rtol=0, atol=1e-12)
    no_epoch = tracker_sample(_runner(platform, epoch_s=None), 1012.5)       # the rig's own time then
    assert no_epoch["heave_m"] == float(platform.sample(np.array([7.0])).heave_m[0])


def test_a_tracker_sample_without_a_platform_is_in_the_base_frame():
    s = tracker_sample(_runner(None, epoch_s=None), 5.0)
    m = default_config().manipulator
    x1, x2 = forward_kinematics(0.4, 0.9, 0.3, m.link1_m, m.link2_m)
    assert (s["heave_m"], s["pitch_rad"]) == (0.0, 0.0)
    assert s["tool_earth_m"] == pytest.approx([x1 - m.base_offset_m, x2], abs=1e-12)
    assert all(math.isfinite(v) for v in s["tool_earth_m"])
