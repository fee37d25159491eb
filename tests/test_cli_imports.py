"""``hil run`` loads only what the rig PC needs (issue 12, item 2): each command is its own
module, imported only when that command runs.

Each case runs the real entry point (:func:`hil.tools.cli.main`) in a fresh interpreter and
reads its ``sys.modules`` afterwards. ``hil run`` is run to the end of its start-up with its
usual options and a rig file whose bus cannot be opened (python-can's interface "nosuch"):
its parser, its pre-flight of every configuration and its run() with all its imports, then
the one-line bus error, exit 2, nothing sent.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from importlib import resources
from pathlib import Path

import pytest

from hil.tools.cli import COMMANDS

#: never in a ``hil run`` process: the simulator, the offline tools, plotting, the optimisers, Dask
FORBIDDEN_IN_RUN = ("simulated_bus", "hil.tools.calibrate", "hil.tools.tune", "hil.tools.sim", "hil.tools.demo",
                    "hil.tools.operability", "hil.tools.report", "hil.tools.recording", "hil.tools.dashboard",
                    "hil.tools.monitor", "matplotlib", "scipy", "dask", "distributed")
#: the whole of hil.tools that ``hil run`` (hil.gateway.command) may load: the registry and the shared helpers
TOOLS_IN_RUN = {"hil.tools", "hil.tools.cli", "hil.tools.commands", "hil.tools.commands.common"}

_SCRIPT = """
import json, sys
from hil.tools import cli
try:
    rc = cli.main({argv!r})
except SystemExit as exc:
    rc = exc.code
print("RESULT " + json.dumps({{"rc": rc, "modules": sorted(sys.modules)}}))
"""


def _main_in_fresh_process(argv: list[str]) -> tuple[int, set[str], str, str]:
    """(exit code, modules loaded, stdout before the result line, stderr) of ``hil ARGV``."""
    proc = subprocess.run([sys.executable, "-c", _SCRIPT.format(argv=argv)], capture_output=True, text=True,
                          timeout=120)
    out, _, last = proc.stdout.rstrip("\n").rpartition("\n")
    assert last.startswith("RESULT "), (proc.returncode, proc.stdout[-2000:], proc.stderr[-2000:])
    result = json.loads(last[len("RESULT "):])
    return result["rc"], set(result["modules"]), out, proc.stderr


def _loaded(modules: set[str], prefixes: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if any(m == p or m.startswith(p + ".") for p in prefixes))


@pytest.fixture
def unopenable_rig(tmp_path: Path) -> Path:
    text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    assert 'interface = "socketcand"' in text
    text = text.replace('interface = "socketcand"', 'interface = "nosuch"', 1)
    text = re.sub(r"^(host|port|tcp_tune) = .*\n", "", text, flags=re.M)     # the socketcand options
    path = tmp_path / "rig.toml"
    path.write_text(text, encoding="utf-8")
    return path


def test_hil_run_loads_neither_the_simulator_nor_the_offline_tools(tmp_path, unopenable_rig):
    config = tmp_path / "config.toml"
    config.write_text("[mru]\nstale_s = 0.2\n", encoding="utf-8")
    rc, modules, _, err = _main_in_fresh_process([
        "run", "--rig", str(unopenable_rig), "--config", str(config), "--start-mode", "compensate", "--json",
        "--duration", "5", "--rig-name", "rig9", "--zenoh-port", "7999"])
    assert rc == 2 and err.startswith("hil run: bus nosuch vcan0: cannot open"), (rc, err[-2000:])
    assert {"hil.gateway.process", "devices.deviceset", "hil.control.law"} <= modules   # run() got that far
    assert _loaded(modules, FORBIDDEN_IN_RUN) == []
    assert _loaded(modules, ("hil.tools",)) == sorted(TOOLS_IN_RUN)


def test_hil_run_help_loads_only_its_own_command_module():
    rc, modules, out, _ = _main_in_fresh_process(["run", "--help"])
    assert rc == 0 and out.startswith("usage: hil run ") and "--start-mode" in out
    assert _loaded(modules, FORBIDDEN_IN_RUN) == []
    assert _loaded(modules, ("hil.tools",)) == sorted(TOOLS_IN_RUN)


def test_hil_help_lists_every_command_and_imports_no_command_module():
    rc, modules, out, _ = _main_in_fresh_process(["--help"])
    assert rc == 0 and out.startswith("usage: hil ")
    listed = re.findall(r"^    ([\w-]+) ", out, flags=re.M)
    assert listed == [c.name for c in COMMANDS]
    assert " ".join(out.split()).count(COMMANDS[0].help) == 1
    assert _loaded(modules, ("hil.tools",)) == ["hil.tools", "hil.tools.cli", "hil.tools.commands",
                                                 "hil.tools.commands.common"]
    assert _loaded(modules, ("simulated_bus", "hil.gateway", "devices", "matplotlib", "scipy", "numpy")) == []
