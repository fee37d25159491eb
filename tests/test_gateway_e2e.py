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
import re
import subprocess
import sys
import time

import pytest

from simulated_bus.system import System, wait_for
from tests.helpers import ready_idle

RIG = "e2e"


def _slow_heartbeats(text: str) -> str:
    """The rig file with the devices' heartbeats every 500 ms (the gateway's own stays 20 ms) and
    the gateway at 100 Hz: what these tests show does not depend on the rate, and a fifth of the
    product's 500 Hz leaves the processes a fifth of the work (the product's rate is the
    virtual-time tests' and bench/'s)."""
    text, n = re.subn(r"(?m)^heartbeat_ms = 100\b", "heartbeat_ms = 500", text)
    assert n == 7, f"rig file: {n} device heartbeats at 100 ms, not 7"
    text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", "rate_hz = 100.0", text, count=1)
    assert n == 1, "rig file: no gateway.rate_hz"
    return text


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    # this tests function, not timing: hil demo's thresholds (System(tolerant=True)) and, on top,
    # input checks far above a loaded machine's stalls: a device silent after 200 cycles (2 s), no
    # late-share check (a loaded machine makes the rig's answers late), the MRU stale after
    # 0.8 s, the devices' heartbeats every 500 ms (silent after 1.5 s). The silent rig below is
    # silent for good: it is seen whatever the thresholds.
    s = System(tmp_path_factory.mktemp("e2e"), RIG, tolerant=True, record_frames=False, watch_bus=False,
               control={"loop": {"missing_cycles_fault": 200, "late_share_fault": 1.0}, "mru": {"stale_s": 0.8}},
               rig_edit=_slow_heartbeats)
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
    assert s.wait_state(lambda st: st.get("mode") == "idle", time.time(), 30.0)     # refused: nothing changed
    assert op.command("mode", mode="hold") == {"accepted": True}
    assert s.wait_state(lambda st: st.get("mode") == "hold", t, 30.0)


def test_compensation_runs_through_the_ramp_and_the_monitor_shows_it(system):
    """Compensation accepted, compensating (not safe) past its ramp on the gateway's own
    clock, the platform moving, the rig's tracker sampling the tool point, and ``hil
    monitor`` showing it. How small the error is depends on the machine: it is judged in
    virtual time (tests/test_sim.py: the law on the rig model; tests/test_sim_faults.py:
    the whole product over CAN on one simulated clock) and on the live demo by
    bench/demo_targets.py (earth-frame error / heave)."""
    s = system
    op = s.operator
    ready_idle(s)
    assert wait_for(lambda: op.accepts("mode", mode="compensate"), 30.0)
    t = time.time()
    assert s.wait_state(lambda st: st.get("mode") == "compensate", t, 30.0)
    st0 = op.last_state()
    target = st0["target_earth_m"]
    assert target and None not in target, st0.get("target_earth_m")
    ramp_s = s.control.get("loop", {}).get("ramp_s", 3.0)
    # past the ramp by the gateway's own clock (the samples' t_s), however fast this machine runs
    assert s.wait_state(lambda st: st["t_s"] > st0["t_s"] + ramp_s + 1.0, t, 60.0)
    st = op.last_state()
    assert st["mode"] == "compensate" and not st["safe"], st.get("faults")
    assert st["target_earth_m"] == target                         # fixed in the earth frame
    assert st["error_earth_m"] and None not in st["error_earth_m"], st.get("error_earth_m")
    assert st["loop"]["cycles"] > st0["loop"]["cycles"]
    with op.lock:
        seen = [d for d in op.tracker if d["_rx_s"] > t]
    assert len(seen) >= 2 and all(None not in d["tool_earth_m"] for d in seen), len(seen)
    assert max(abs(d["heave_m"]) for d in seen) > 0.005          # the platform moves
    mon = subprocess.run([sys.executable, "-m", "hil", "monitor", "--once", "--interval", "20", "--rig-name", RIG,
                          "--zenoh-port", str(op.port)], capture_output=True, text=True, timeout=90)   # <= 20 s
    assert mon.returncode == 0, mon.stderr
    assert "gateway ALIVE" in mon.stdout and "mode compensate" in mon.stdout and "error earth" in mon.stdout


def test_stop_latches_until_reset(system):
    s = system
    op = s.operator
    ready_idle(s)
    assert op.command("mode", mode="hold")["accepted"]
    t = time.time()
    assert s.wait_state(lambda st: st.get("mode") == "hold", t, 30.0)
    assert op.command("stop") == {"accepted": True}
    assert s.wait_state(lambda st: st.get("stopped") is True and st.get("mode") == "idle", t, 30.0)
    r = op.command("mode", mode="hold")
    assert r == {"accepted": False, "reason": "stop is latched: send reset first"}
    t_stop = time.time()
    assert wait_for(lambda: [d for d in op.tracker_between(t_stop, math.inf)
                             if all(abs(v) < 0.01 for v in d["spool"])], 30.0)          # valves neutral in the rig
    assert op.command("reset")["accepted"]
    assert s.wait_state(lambda st: st.get("stopped") is False, time.time(), 30.0)
    assert op.command("mode", mode="hold")["accepted"]
    assert s.wait_state(lambda st: st.get("mode") == "hold", time.time(), 30.0)


def test_a_silent_rig_puts_the_gateway_in_the_safe_state(system):
    s = system
    op = s.operator
    ready_idle(s)
    t_kill = s.kill("rig")                            # SIGKILL: every device falls silent at once
    assert wait_for(lambda: op.health_since(t_kill, "safe_state"), 30.0)
    ev = op.health_since(t_kill, "safe_state")[0]
    assert ev["fault_kind"] in ("input_silent", "input_late", "heartbeat_lost"), ev      # its TPDOs or heartbeats
    assert "silent" in ev["fault"] or "heartbeat" in ev["fault"] or "late" in ev["fault"]
    assert s.wait_state(lambda st: st.get("safe") is True, t_kill, 30.0)
    assert op.command("mode", mode="hold")["accepted"] is False


def test_gateway_stops_cleanly_on_sigterm(system):
    s = system
    op = s.operator
    ready_idle(s)
    n_alive = len(op.alive)
    gw = s.procs["gateway"]
    assert s.stop_process("gateway", timeout_s=10.0) == 0     # SIGTERM: safe state, recordings flushed, exit 0
    assert any(line.startswith("{") for line in gw.lines)
    assert wait_for(lambda: len(op.alive) > n_alive and op.alive[-1] is False, 30.0)
