"""The whole system, each part its own process: Zenoh router, virtual CAN bus,
simulated rig (with the tracker), Stewart platform simulator, gateway (`hil run`),
and this test as the operator and subscriber: commands, compensation, stop latching,
a silent device, a clean shutdown. The system is shared by the module, but no test
relies on another's leftovers (they pass in any order: ``pytest --reverse``): each
starts with :func:`tests.helpers.ready_idle`, which restarts what an earlier test stopped, resets the
latches and waits for a fresh "idle, not stopped, not safe" state. Every process is
stopped by its pid at the end, also on failure.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from simulated_bus.system import System, wait_for
from tests.helpers import ready_idle

RIG = "e2e"


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    # this tests function, not timing: System(tolerant=True) uses hil demo's thresholds, far
    # above the VM's stalls (up to ~35 ms, more while the rest of the suite has just run)
    s = System(tmp_path_factory.mktemp("e2e"), RIG, tolerant=True, record_frames=False, watch_bus=False)
    with s:
        yield s
    for name, p in s.procs.items():        # nothing left behind
        assert not p.alive(), f"{name} still running"
        with pytest.raises(ProcessLookupError):
            os.kill(p.pid, 0)


def test_commands_are_answered(system):
    s = system
    op = s.operator
    t = ready_idle(s)
    r = op.command("mode", mode="sideways")
    assert r["accepted"] is False and "not one of" in r["reason"]
    assert op.command("launch")["accepted"] is False
    assert s.wait_state(lambda st: st.get("mode") == "idle", time.time())     # refused: nothing changed
    assert op.command("mode", mode="hold") == {"accepted": True}
    assert s.wait_state(lambda st: st.get("mode") == "hold", t)


def test_compensation_within_a_loose_bound(system):
    s = system
    op = s.operator
    ready_idle(s)
    assert wait_for(lambda: op.accepts("mode", mode="compensate"), 10.0)
    t = time.time()
    assert s.wait_state(lambda st: st.get("mode") == "compensate", t)
    target = op.last_state()["target_earth_m"]
    time.sleep(10.0)                                 # 3 s ramp, then compensating
    st = op.last_state()
    assert st["mode"] == "compensate" and not st["safe"], st.get("faults")
    window_s = 5.0
    with op.lock:
        recent = [d for d in op.tracker if d["t_s"] > time.time() - window_s]
    # the tracker's samples cover the window (their number depends on the machine: 50 Hz at best)
    assert len(recent) >= 10 and recent[-1]["t_s"] - recent[0]["t_s"] > 0.8 * window_s, len(recent)
    err = [math.hypot(d["tool_earth_m"][0] - target[0], d["tool_earth_m"][1] - target[1]) for d in recent]
    heave = [abs(d["heave_m"]) for d in recent]
    assert max(heave) > 0.005                        # the platform moves
    rms = math.sqrt(sum(e * e for e in err) / len(err))
    assert rms < 5e-3, f"tool-point error RMS {1e3 * rms:.2f} mm"
    mon = subprocess.run([sys.executable, "-m", "hil", "monitor", "--once", "--interval", "20", "--rig-name", RIG,
                          "--zenoh-port", str(op.port)], capture_output=True, text=True, timeout=60)   # <= 20 s
    assert mon.returncode == 0, mon.stderr
    assert "gateway ALIVE" in mon.stdout and "mode compensate" in mon.stdout and "error earth" in mon.stdout


def test_stop_latches_until_reset(system):
    s = system
    op = s.operator
    ready_idle(s)
    assert op.command("mode", mode="hold")["accepted"]
    t = time.time()
    assert s.wait_state(lambda st: st.get("mode") == "hold", t)
    assert op.command("stop") == {"accepted": True}
    assert s.wait_state(lambda st: st.get("stopped") is True and st.get("mode") == "idle", t)
    r = op.command("mode", mode="hold")
    assert r == {"accepted": False, "reason": "stop is latched: send reset first"}
    t_stop = time.time()
    assert wait_for(lambda: [d for d in op.tracker_between(t_stop, math.inf)
                             if all(abs(v) < 0.01 for v in d["spool"])])          # valves neutral in the rig
    assert op.command("reset")["accepted"]
    assert s.wait_state(lambda st: st.get("stopped") is False, time.time())
    assert op.command("mode", mode="hold")["accepted"]
    assert s.wait_state(lambda st: st.get("mode") == "hold", time.time())


def test_a_silent_rig_puts_the_gateway_in_the_safe_state(system):
    s = system
    op = s.operator
    ready_idle(s)
    t_kill = s.kill("rig")                            # SIGKILL: every device falls silent at once
    assert wait_for(lambda: op.health_since(t_kill, "safe_state"), 10.0)
    ev = op.health_since(t_kill, "safe_state")[0]
    assert ev["fault_kind"] in ("input_silent", "input_late", "heartbeat_lost"), ev      # its TPDOs or heartbeats
    assert "silent" in ev["fault"] or "heartbeat" in ev["fault"] or "late" in ev["fault"]
    assert s.wait_state(lambda st: st.get("safe") is True, t_kill)
    assert op.command("mode", mode="hold")["accepted"] is False


def test_gateway_stops_cleanly_on_sigterm(system):
    s = system
    op = s.operator
    ready_idle(s)
    n_alive = len(op.alive)
    gw = s.procs["gateway"]
    assert s.stop_process("gateway", timeout_s=10.0) == 0     # SIGTERM: safe state, recordings flushed, exit 0
    assert any(line.startswith("{") for line in gw.lines)
    assert wait_for(lambda: len(op.alive) > n_alive and op.alive[-1] is False, 10.0)
