"""The whole system, each part its own process: Zenoh router, virtual CAN bus,
simulated rig (with the tracker), Stewart platform simulator, gateway (`hil run`),
and this test as the operator and subscriber. Tests run in file order on one
system: commands, compensation, stop latching, a silent device, a clean shutdown.
Every process is stopped by its pid at the end, also on failure.
"""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time

import pytest

from simulated_bus.system import System, wait_for

RIG = "e2e"


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    # this tests function, not timing: System(tolerant=True) uses hil demo's thresholds, far
    # above the VM's stalls (up to ~35 ms, more while the rest of the suite has just run)
    s = System(tmp_path_factory.mktemp("e2e"), RIG, tolerant=True, record_frames=False, watch_bus=False)
    with s:
        yield s.operator, s.procs
    for name, p in s.procs.items():        # nothing left behind
        assert not p.alive(), f"{name} still running"
        with pytest.raises(ProcessLookupError):
            os.kill(p.pid, 0)


def test_commands_are_answered(system):
    op, _ = system
    assert wait_for(lambda: op.last_state().get("mode") == "idle")
    assert wait_for(lambda: op.alive and op.alive[-1] is True)
    r = op.command("mode", mode="sideways")
    assert r["accepted"] is False and "not one of" in r["reason"]
    assert op.command("launch")["accepted"] is False
    assert op.command("mode", mode="hold") == {"accepted": True}
    assert wait_for(lambda: op.last_state().get("mode") == "hold")


def test_compensation_within_a_loose_bound(system):
    op, _ = system
    assert wait_for(lambda: op.command("mode", mode="compensate")["accepted"], 10.0)
    assert wait_for(lambda: op.last_state().get("mode") == "compensate")
    target = op.last_state()["target_earth_m"]
    time.sleep(10.0)                                 # 3 s ramp, then compensating
    st = op.last_state()
    assert st["mode"] == "compensate" and not st["safe"], st.get("faults")
    with op.lock:
        recent = [d for d in op.tracker if d["t_s"] > time.time() - 5.0]
    assert len(recent) > 100
    err = [math.hypot(d["tool_earth_m"][0] - target[0], d["tool_earth_m"][1] - target[1]) for d in recent]
    heave = [abs(d["heave_m"]) for d in recent]
    assert max(heave) > 0.005                        # the platform moves
    rms = math.sqrt(sum(e * e for e in err) / len(err))
    assert rms < 5e-3, f"tool-point error RMS {1e3 * rms:.2f} mm"
    mon = subprocess.run([sys.executable, "-m", "hil", "monitor", "--once", "--rig-name", RIG,
                          "--zenoh-port", str(op.port)], capture_output=True, text=True, timeout=60)
    assert mon.returncode == 0, mon.stderr
    assert "gateway ALIVE" in mon.stdout and "mode compensate" in mon.stdout and "error earth" in mon.stdout


def test_stop_latches_until_reset(system):
    op, _ = system
    assert op.command("stop") == {"accepted": True}
    assert wait_for(lambda: op.last_state().get("stopped") is True and op.last_state().get("mode") == "idle")
    r = op.command("mode", mode="hold")
    assert r == {"accepted": False, "reason": "stop is latched: send reset first"}
    assert wait_for(lambda: all(abs(v) < 0.01 for v in op.tracker[-1]["spool"]))     # valves neutral in the rig
    assert op.command("reset")["accepted"]
    assert wait_for(lambda: op.last_state().get("stopped") is False)
    assert op.command("mode", mode="hold")["accepted"]
    assert wait_for(lambda: op.last_state().get("mode") == "hold")


def test_a_silent_rig_puts_the_gateway_in_the_safe_state(system):
    op, procs = system
    procs["rig"].stop(sig=signal.SIGKILL)            # every device falls silent at once
    assert wait_for(lambda: any(h.get("event") == "safe_state" for h in op.health), 10.0)
    ev = next(h for h in op.health if h.get("event") == "safe_state")
    assert "silent" in ev["fault"] or "heartbeat" in ev["fault"]
    assert wait_for(lambda: op.last_state().get("safe") is True)
    assert op.command("mode", mode="hold")["accepted"] is False


def test_gateway_stops_cleanly_on_sigterm(system):
    op, procs = system
    gw = procs["gateway"]
    assert gw.stop(timeout=10.0) == 0                # SIGTERM: safe state, recordings flushed, exit 0
    assert any(line.startswith("{") for line in gw.lines)
    assert wait_for(lambda: op.alive and op.alive[-1] is False, 10.0)
