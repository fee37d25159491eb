"""``hil demo`` can be attached to and run by hand (issue 10, item 6): the endpoints and
the commands it prints are ones that can.viewer and ``hil`` accept, the ports can be
fixed, the by-hand recipe uses the demo's tolerances, and the progress bar does not
flood a file. The interface/rate options of the rig file: the vcan tier runs them."""

from __future__ import annotations

import io
import shlex
import socket
import tomllib

import pytest

from devices.config import load_rig_config, parse_rig_config
from hil.core.params import load_config
from hil.tools import cli
from hil.tools.demo import DemoEndpoints, write_by_hand
from hil.tools.progress import ProgressBar
from simulated_bus.demo_config import DEMO_RIG_REPLACEMENTS, demo_overrides, demo_rig_text


class _Clock:
    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t


class _Stream(io.StringIO):
    def __init__(self, tty: bool) -> None:
        super().__init__()
        self._tty = tty

    def isatty(self) -> bool:
        return self._tty


def _run_bar(tty: bool, duration_s: float = 30.0, step_s: float = 0.1) -> tuple[ProgressBar, str]:
    clock, stream = _Clock(), _Stream(tty)
    bar = ProgressBar("demo", stream=stream, clock=clock)
    n = round(duration_s / step_s)
    for i in range(n + 1):
        clock.t = i * step_s
        bar(clock.t / duration_s)
    bar.close()
    return bar, stream.getvalue()


def test_progress_to_a_file_writes_a_line_every_few_seconds_not_every_redraw():
    bar, text = _run_bar(tty=False)
    lines = text.splitlines()
    assert "\r" not in text
    assert len(lines) == bar.writes
    assert 30.0 / bar.min_gap_s <= len(lines) <= 30.0 / bar.min_gap_s + 2      # 30 s at one line per 5 s, and 100 %
    assert "100.0 %" in lines[-1] and text.count("100.0 %") == 1


def test_progress_on_a_terminal_redraws_in_place():
    bar, text = _run_bar(tty=True)
    assert text.count("\r") == bar.writes and bar.writes > 30.0 / 5.0 + 2
    assert text.endswith("\n") and text.count("\n") == 1


def test_the_printed_attach_commands_parse():
    import can.viewer

    e = DemoEndpoints("socketcand", "vcan0", 40123, 40124)
    text = "\n".join(e.lines())
    assert "127.0.0.1:40123" in text and "tcp/127.0.0.1:40124" in text
    viewer = shlex.split(e.viewer_command)
    assert viewer[:3] == ["python3", "-m", "can.viewer"]
    ns, _ = can.viewer._parse_viewer_args(viewer[3:])
    assert (ns.interface, ns.channel, ns.bus_kwargs) == ("socketcand", "vcan0", {"host": "127.0.0.1", "port": 40123})
    mon = shlex.split(e.monitor_command)
    assert mon[:3] == ["python3", "-m", "hil"]
    a = cli.parser().parse_args(mon[3:])
    assert (a.command, a.zenoh_port, a.rig_name) == ("monitor", 40124, "demo")
    k = DemoEndpoints("socketcan", "vcan0", None, 40124)
    ns, _ = can.viewer._parse_viewer_args(shlex.split(k.viewer_command)[3:])
    assert (ns.interface, ns.channel) == ("socketcan", "vcan0")


def test_a_bus_port_in_use_is_a_config_error_naming_the_option(capsys):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        assert cli.main(["demo", "--bus-port", str(port), "--duration", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("hil: config error: --bus-port: ") and str(port) in err[0]


def test_the_rig_file_on_another_interface_and_rate():
    rig = parse_rig_config(tomllib.loads(demo_rig_text(29536, True, "socketcan", "vcan1", 20.0)))
    assert (rig.bus.interface, rig.bus.channel, rig.bus.options, rig.gateway.rate_hz) == ("socketcan", "vcan1", {}, 20.0)
    same = parse_rig_config(tomllib.loads(demo_rig_text(4242)))
    assert (same.bus.interface, same.bus.options["port"], same.gateway.rate_hz) == ("socketcand", 4242, 500.0)


def test_the_by_hand_recipe_uses_the_demos_tolerances(tmp_path):
    commands = write_by_hand(tmp_path).splitlines()
    rig = load_rig_config(tmp_path / "rig.toml")
    valves = [d for d in rig.devices if d.profile == "cia408"]
    for new in DEMO_RIG_REPLACEMENTS.values():
        key, value = new.split(" = ")
        if hasattr(rig.gateway, key):
            assert getattr(rig.gateway, key) == float(value), key
        else:
            assert all(getattr(v, key) == int(value) for v in valves), key
    assert all(d.heartbeat_ms == 200 for d in rig.devices)          # silent after 600 ms, not 300
    cfg = load_config(tmp_path / "config.toml")
    tol = demo_overrides()
    assert cfg.mru.stale_s == tol["mru"]["stale_s"] and cfg.loop.missing_cycles_fault == tol["loop"]["missing_cycles_fault"]
    parser = cli.parser()
    used = set()
    for line in commands:
        if line.startswith("T="):
            continue
        argv = shlex.split(line.rstrip(" &").replace("$T", "1700000000.0"))
        assert argv[0] == "hil"
        a = parser.parse_args(argv[1:])
        used.add(a.command)
        if a.command in ("rig", "run"):
            assert a.rig == str(tmp_path / "rig.toml")
        if a.command in ("rig", "platform", "run"):
            assert a.config == str(tmp_path / "config.toml")
    assert used == {"router", "bus", "rig", "platform", "run"}


@pytest.mark.parametrize("rate", [20.0, 10.0])
def test_a_low_rate_brings_telemetry_down_to_it(tmp_path, rate):
    write_by_hand(tmp_path, rate_hz=rate)
    assert load_config(tmp_path / "config.toml").loop.telemetry_hz == rate
    assert load_rig_config(tmp_path / "rig.toml").gateway.rate_hz == rate
