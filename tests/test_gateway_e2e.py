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
import threading
import time
from importlib import resources

import pytest
import zenoh

from hil import zenoh_link as zl
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.vbus import run_server_process

RIG = "e2e"


class Operator:
    """A Zenoh client: sends commands, keeps the last state, every health event and tracker sample."""

    def __init__(self, port: int) -> None:
        self.port = port
        self.session = zenoh.open(zl.make_config("client", port=port))
        self.keys = zl.Keys(RIG)
        self.lock = threading.Lock()
        self.states: list[dict] = []
        self.health: list[dict] = []
        self.tracker: list[dict] = []
        self.alive: list[bool] = []
        self.subs = [
            zl.Subscriber(self.session, self.keys.state, lambda d, i: self._add(self.states, d)),
            zl.Subscriber(self.session, self.keys.health, lambda d, i: self._add(self.health, d)),
            zl.Subscriber(self.session, f"{self.keys.prefix}/tracker", lambda d, i: self._add(self.tracker, d)),
        ]
        self.watch = zl.watch_alive(self.session, self.keys, self.alive.append)

    def _add(self, lst, d):
        with self.lock:
            lst.append(d)

    def command(self, name: str, **args) -> dict:
        return zl.send_command(self.session, self.keys, name, args, timeout_s=5.0)

    def last_state(self) -> dict:
        with self.lock:
            return self.states[-1] if self.states else {}

    def close(self) -> None:
        self.watch.close()
        for s in self.subs:
            s.close()
        self.session.close()


def wait_for(cond, timeout_s: float = 10.0) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.05)
    return cond()


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("e2e")
    zport = zl.free_tcp_port()
    zargs = ["--zenoh-port", str(zport), "--rig-name", RIG]
    cfg = tmp / "cfg.toml"
    # this tests function, not timing: thresholds far above the VM's stalls (up to ~35 ms, more
    # while the rest of the suite has just run), so a stall cannot trip the safe state
    cfg.write_text("[mru]\nstale_s = 0.3\n[loop]\nmissing_cycles_fault = 150\n", encoding="utf-8")
    epoch = time.time() + 2.0
    with run_process(python_cmd("-m", "hil", "router", *zargs), r"hil router:") as router, \
            run_server_process(channels=("vcan0",)) as bus:
        rig_toml = tmp / "rig.toml"
        text = resources.files("hil").joinpath("data", "rig.toml").read_text(encoding="utf-8")
        text = text.replace("port = 29536", f"port = {bus.port}")
        text = text.replace("setpoint_timeout_ms = 100", "setpoint_timeout_ms = 400")
        text = text.replace("consumer_heartbeat_ms = 200", "consumer_heartbeat_ms = 600")
        rig_toml.write_text(text, encoding="utf-8")
        op = Operator(zport)
        try:
            with run_process(python_cmd("-m", "hil", "rig", "--rig", str(rig_toml), "--platform", "--epoch",
                                        repr(epoch), "--tracker", "--config", str(cfg), *zargs),
                             r"hil rig: \d+ simulated") as rig, \
                    run_process(python_cmd("-m", "hil", "platform", "--epoch", repr(epoch), "--config", str(cfg),
                                           *zargs), r"hil platform: publishing") as platform, \
                    run_process(python_cmd("-m", "hil", "run", "--rig", str(rig_toml), "--config", str(cfg),
                                           "--json", *zargs), r"hil run: \d+ devices up",
                                stop_timeout=10.0) as gateway:
                procs = {"router": router, "rig": rig, "platform": platform, "gateway": gateway}
                yield op, procs
        finally:
            op.close()
    for name, p in procs.items():        # nothing left behind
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
