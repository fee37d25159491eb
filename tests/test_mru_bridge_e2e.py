"""``hil platform --format F --udp`` -> UDP on 127.0.0.1 -> ``hil mru-bridge`` -> Zenoh, as real
processes, for every format; and the whole demo that way (``hil demo --mru-format``), the gateway
(``hil run``) compensating on the bridged feed. What is asserted does not depend on the machine's
speed: the processes started, the bridge's samples came through with its source name and were
decoded (every datagram published, none rejected), and the end state (the gateway locked on the
bridge's source). Where the format carries the sender's time (KM Binary), the decoded heave is
compared with the platform's motion at that time, which no delay changes.

Configuration errors of both commands: one line on stderr, exit 2, before anything starts.
Every process is stopped by its pid (simulated_bus.proc.run_process), also on failure.
"""

from __future__ import annotations

import json
import re
import socket
import subprocess
import sys
import threading
import time

import numpy as np
import pytest
import zenoh

from hil.core.params import default_config
from hil.link import zenoh_link as zl
from hil.link.mru_formats import FORMATS
from hil.link.mru_input import free_udp_port
from simulated_bus.platform import PlatformMotion
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.system import wait_for
from tests.test_mru_bridge import good_and_bad_psxn23


def _hil(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, timeout=timeout)


# --------------------------------------------------------------------------- configuration errors
def test_config_errors_are_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('[mru_bridge]\nx1_toward = "aft"\n')
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as taken:
        taken.bind(("127.0.0.1", 0))
        port = taken.getsockname()[1]
        cases = [
            (["mru-bridge", "--format", "tss1", "--udp", "10.1.2.3:5602"], "--udp: 10.1.2.3 is not a loopback"),
            (["mru-bridge", "--format", "tss1", "--udp", "127.0.0.1:x"], "--udp:"),
            (["mru-bridge", "--format", "tss1", "--udp", f"127.0.0.1:{port}"], "--udp: cannot bind"),
            (["mru-bridge", "--format", "kmb", "--udp", "127.0.0.1:5602", "--config", str(bad)], "mru_bridge.x1_toward"),
            (["mru-bridge", "--format", "kmb", "--serial", "/dev/hil-no-such-tty"], "--serial:"),
            (["mru-bridge", "--format", "kmb", "--udp", "127.0.0.1:5602", "--source", "x" * 70], "--source:"),
            (["platform", "--format", "kmb"], "--format and --udp go together"),
            (["platform", "--format", "kmb", "--udp", "192.168.0.9:5602"], "--udp: 192.168.0.9 is not a loopback"),
        ]
        results = [_hil(*args) for args, _ in cases]
    for (args, needle), r in zip(cases, results):
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, (args, r.stderr)
        assert lines[0].startswith("hil: config error: ") and needle in lines[0], (args, lines[0])
    r = _hil("mru-bridge", "--format", "nmea", "--udp", "127.0.0.1:5602")
    assert r.returncode == 2 and "invalid choice" in r.stderr and len(r.stderr.strip().splitlines()) == 1


# --------------------------------------------------------------------------- every format, platform to Zenoh
class _Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.samples: list[dict] = []
        self.health: list[dict] = []

    def mru(self, d: dict, _info) -> None:
        with self.lock:
            self.samples.append(d)

    def event(self, d: dict, _info) -> None:
        with self.lock:
            self.health.append(d)


@pytest.fixture(scope="module")
def zenoh_client(router):
    s = zenoh.open(zl.make_config("client", port=router))
    try:
        yield router, s
    finally:
        s.close()


@pytest.mark.parametrize("name", list(FORMATS))
def test_each_format_goes_from_the_platform_through_the_bridge_to_zenoh(zenoh_client, name):
    port, session = zenoh_client
    rig = f"mb-{name}"
    keys = zl.Keys(rig)
    got = _Collector()
    subs = [zl.Subscriber(session, keys.mru, got.mru), zl.Subscriber(session, keys.health, got.event)]
    udp = f"127.0.0.1:{free_udp_port()}"
    epoch = time.time() - 60.0                       # past the platform's ramp-in: the platform moves
    z = ["--zenoh-port", str(port), "--rig-name", rig]
    try:
        with run_process(python_cmd("-m", "hil", "mru-bridge", "--format", name, "--udp", udp, "--json", *z),
                         r"hil mru-bridge: reading \w+ from udp .* as (\S+)", start_timeout=60.0) as bridge:
            source = bridge.match.group(1)
            with run_process(python_cmd("-m", "hil", "platform", "--format", name, "--udp", udp, "--epoch", repr(epoch),
                                        *z), r"hil platform: publishing", start_timeout=60.0):
                assert wait_for(lambda: len(got.samples) >= 300, 60.0), bridge.lines[-5:]
        lines = list(bridge.lines)
    finally:
        for s in subs:
            s.close()
    summary = next(json.loads(line) for line in reversed(lines) if line.startswith("{"))
    with got.lock:
        samples = list(got.samples)
        health = list(got.health)
    assert summary["format"] == name and summary["source"] == source
    assert summary["rejected"] == {} and summary["published"] >= len(samples) >= 300
    assert {s["source"] for s in samples} == {source}
    seq = [s["seq"] for s in samples]
    assert seq == sorted(seq) and len(set(seq)) == len(seq)
    t = [s["t_s"] for s in samples]
    assert all(b > a for a, b in zip(t, t[1:]))
    heave = np.array([s["heave_m"] for s in samples])
    pitch = np.array([s["pitch_rad"] for s in samples])
    assert np.all(np.abs(heave) < 0.5) and np.all(np.abs(pitch) < 0.3)       # decoded: in the platform's range
    # and moving: over the >= 3 s of platform time that 300 samples span, heave or its quadrature partner
    # pitch (phi ~ d zeta / dt) changes by at least 6.8 mm or mrad, at a format's resolution too, wherever
    # in the first 1000 s of this sea state the window falls
    assert np.ptp(heave) > 0.004 or np.ptp(pitch) > 0.004
    assert any(h.get("event") == "mru_bridge_started" and h.get("source") == source for h in health)
    if FORMATS[name].carries_time:                    # the sender's time: the motion at that time, exactly
        cfg = default_config()
        motion = PlatformMotion(cfg.sea, cfg.manipulator.base_offset_m, cfg.sim.seed)
        truth = motion.sample(np.array(t) - epoch)
        assert np.max(np.abs(heave - truth.heave_m)) < 1e-5
        assert np.max(np.abs(pitch - truth.pitch_rad)) < 1e-6


# --------------------------------------------------------------------------- bad input, as a real process
def test_a_stream_with_bad_input_publishes_exactly_its_good_samples(zenoh_client):
    """Datagrams with a bad checksum, a truncated or unknown sentence and values out of range
    between six good ones, into ``hil mru-bridge`` over UDP: exactly the six are published, in
    order, and the rest are counted by reason in its summary.

    Zenoh delivers only to subscribers it has routed, so first a good and an unknown sentence go
    every 0.1 s until a sample and a health event naming the reject have come through (counted:
    the summary has them too); the stream is sent after that, once."""
    port, session = zenoh_client
    rig = "mb-bad-input"
    keys = zl.Keys(rig)
    got = _Collector()
    subs = [zl.Subscriber(session, keys.mru, got.mru), zl.Subscriber(session, keys.health, got.event)]
    good, bad = good_and_bad_psxn23()
    probe_good, probe_bad = good[0], bad[2]                  # heave 0 (as the stream's first), and unknown
    udp = ("127.0.0.1", free_udp_port())
    z = ["--zenoh-port", str(port), "--rig-name", rig]

    def rejecting() -> list[dict]:
        with got.lock:
            return [h for h in got.health if h.get("event") == "mru_bridge_rejecting"]

    try:
        with run_process(python_cmd("-m", "hil", "mru-bridge", "--format", "psxn23", "--udp", f"{udp[0]}:{udp[1]}",
                                    "--json", *z), r"hil mru-bridge: reading", start_timeout=60.0) as bridge:
            with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
                probes = 0
                while not (got.samples and rejecting()) and probes < 600:
                    tx.sendto(probe_good, udp)
                    tx.sendto(probe_bad, udp)
                    probes += 1
                    time.sleep(0.1)                          # pacing the probes, not a bound on anything
                assert got.samples and rejecting(), (probes, bridge.lines[-5:])
                for g, x in zip(good, bad + [b""]):          # the last datagram is good: when its sample
                    for d in (g, x):                         # is here, every one before it was read
                        if d:
                            tx.sendto(d, udp)
            assert wait_for(lambda: len(got.samples) > 0 and got.samples[-1]["seq"] == probes + len(good), 60.0), \
                bridge.lines[-5:]
        lines = list(bridge.lines)
    finally:
        for s in subs:
            s.close()
    summary = next(json.loads(line) for line in reversed(lines) if line.startswith("{"))
    assert summary["published"] == probes + len(good)
    assert summary["rejected"] == {"checksum": 1, "truncated": 1, "unknown": 1 + probes, "range": 2}
    stream = [s for s in got.samples if s["seq"] > probes]
    assert [s["heave_m"] for s in stream] == [pytest.approx(i / 100) for i in range(6)]    # heave up
    assert [s["seq"] for s in stream] == list(range(probes + 1, probes + 7))
    assert rejecting()[0]["reason"] == "unknown"


# --------------------------------------------------------------------------- the whole demo through the bridge
def test_demo_runs_with_the_feed_through_the_bridge(tmp_path):
    """``hil demo --mru-format tss1``: router, bus, rig, bridge, platform (tss1 over UDP), gateway; the
    gateway compensates on the bridge's feed and locks on its source."""
    out = tmp_path / "demo"
    r = _hil("demo", "--mru-format", "tss1", "--duration", "5", "--rate", "100", "--out", str(out), "--json",
             "--no-progress", timeout=300.0)
    assert r.returncode == 0, r.stderr[-2000:]
    s = json.loads(r.stdout.strip().splitlines()[-1])
    assert s["mru_format"] == "tss1" and "error" not in s, s.get("error")
    b = s["mru_bridge"]
    assert b["format"] == "tss1" and b["rejected"] == {} and b["published"] > 0
    assert s["mru_source"] == b["source"] and re.fullmatch(r"mru-tss1-\d+", b["source"])
    assert s["mru_rejected"] == {}
    assert (out / "summary.json").is_file()
