"""One clock for the whole system (issue 22, item 1): the modules that decide how the gateway
and the simulated rig behave in time take time, sleeping, timers and threads from an injected
clock (hil.core.clock), never from :mod:`time` or :mod:`threading` directly, so the same code
runs on the machine's clock and on a simulated one.

The check reads their code (as test_architecture.py reads imports) and names the file and line
of any direct ``time.time``, ``time.monotonic``, ``time.perf_counter``, ``time.sleep``, thread or
timer start, python-can ``Notifier`` or canopen ``Network.connect`` (which starts a ``Notifier``).
"""

from __future__ import annotations

import ast
from pathlib import Path

from hil.core.clock import SimClock, WallClock

ROOT = Path(__file__).resolve().parents[1]
SEAM = ("hil/gateway/loop.py", "hil/gateway/mru.py", "hil/core/rt.py", "devices/deviceset.py", "devices/bus.py",
        "devices/one_master.py", "devices/profiles.py", "devices/receive.py", "devices/recorder.py", "devices/startup.py",
        "simulated_bus/nodes.py", "simulated_bus/sync_responder.py", "simulated_bus/rig_answer_ahead.py",
        "simulated_bus/rig_runner.py", "simulated_bus/wire.py", "simulated_bus/faults.py",
        "simulated_bus/mru_faults.py", "simulated_bus/simbus.py", "hil/tools/sim_system.py")
TIME_CALLS = {"time", "monotonic", "perf_counter", "sleep"}


def direct_time_uses(source: str) -> list[tuple[int, str]]:
    """(line, what) for each direct use of the time module, a thread, a timer or a notifier."""
    tree = ast.parse(source)
    time_names = {"time"}
    found: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.module == "time":
            for a in node.names:
                if a.name in TIME_CALLS:
                    found.append((node.lineno, f"from time import {a.name}"))
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name == "time" and a.asname:
                    time_names.add(a.asname)
        if isinstance(node, ast.Attribute):
            base = node.value
            if isinstance(base, ast.Name) and base.id in time_names and node.attr in TIME_CALLS:
                found.append((node.lineno, f"{base.id}.{node.attr}"))
            if isinstance(base, ast.Name) and base.id == "threading" and node.attr in ("Thread", "Timer"):
                found.append((node.lineno, f"threading.{node.attr}"))
            if node.attr == "Notifier":
                found.append((node.lineno, "a python-can Notifier"))
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "connect" \
                and isinstance(node.func.value, ast.Attribute) and node.func.value.attr == "network":
            found.append((node.lineno, "canopen Network.connect (starts a Notifier thread)"))
    return found


def test_the_seam_modules_take_time_only_from_the_clock():
    bad = []
    for rel in SEAM:
        src = (ROOT / rel).read_text()
        for line, what in direct_time_uses(src):
            bad.append(f"{rel}:{line}: {what} (take it from the injected clock, hil.core.clock)")
    assert not bad, "\n".join(bad)


def test_the_check_finds_each_kind_of_direct_use():
    src = ("import time\nimport threading\nfrom time import sleep\nimport time as t\n"
           "def f(net):\n    time.monotonic()\n    t.perf_counter()\n    threading.Thread(target=f)\n"
           "    can.Notifier(bus, [])\n    self.network.connect()\n")
    what = [w for _, w in sorted(direct_time_uses(src))]
    assert what == ["from time import sleep", "time.monotonic", "t.perf_counter", "threading.Thread",
                    "a python-can Notifier", "canopen Network.connect (starts a Notifier thread)"], what


def test_virtual_time_runs_events_in_time_then_scheduling_order():
    c = SimClock()
    seen = []
    c.call_at(0.003, lambda: seen.append(("c", c.monotonic())))
    c.call_at(0.001, lambda: seen.append(("a", c.monotonic())))
    c.call_at(0.001, lambda: seen.append(("b", c.monotonic())))
    n = []
    timer = c.call_every(0.002, lambda: n.append(c.monotonic()))
    c.sleep(0.0045)
    assert seen == [("a", 0.001), ("b", 0.001), ("c", 0.003)]
    assert n == [0.0, 0.002, 0.004] and c.monotonic() == 0.0045 and c.time() == c.epoch_s + 0.0045
    timer.cancel()
    c.sleep(1.0)
    assert len(n) == 3


def test_an_event_may_not_wait_inside_itself():
    c = SimClock()
    errors = []

    def bad():
        try:
            c.sleep(0.1)
        except RuntimeError as exc:
            errors.append(str(exc))

    c.call_at(0.0, bad)
    c.sleep(0.01)
    assert errors and "inside an event" in errors[0]


def test_wait_until_stops_at_the_event_that_makes_it_true():
    c = SimClock()
    box = []
    c.call_at(0.25, lambda: box.append(1))
    assert c.wait_until(lambda: bool(box), 1.0) and c.monotonic() == 0.25
    assert not c.wait_until(lambda: len(box) > 1, 0.5) and c.monotonic() == 0.75


def test_the_wall_clock_is_the_machine_s():
    import time

    w = WallClock()
    assert not w.simulated and abs(w.time() - time.time()) < 1.0
    hits = []
    timer = w.call_every(0.01, lambda: hits.append(1))
    time.sleep(0.1)
    timer.cancel()
    assert hits
