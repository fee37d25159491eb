"""MCAP recordings (hil/tools/mcap_io.py, hil/tools/recording.py): the Recorder writes JSON lines
and MCAP from one queue; both read back (load_recording tells them apart) to the same
samples; the MCAP file has one channel per key with the JSON schemas of
hil/link/telemetry_schemas.py; `hil report` gives the same summary from either file; a
damaged MCAP file is a one-line config error (exit 2).

Zenoh on loopback: a router session and client sessions, synthetic telemetry.
"""

from __future__ import annotations

import itertools
import json
import math
import subprocess
import sys
import time
from collections.abc import Iterator

import pytest
import zenoh

from hil.link import zenoh_link as zl
from hil.link.telemetry_schemas import SCHEMAS
from hil.tools.mcap_io import McapSink, is_mcap, load_mcap
from hil.tools.recording import Recorder, load_recording, summarize
from simulated_bus.system import wait_for

pytest.importorskip("mcap")

_ids = itertools.count()


@pytest.fixture
def session(router: int) -> Iterator[zenoh.Session]:
    s = zenoh.open(zl.make_config("client", port=router))
    try:
        yield s
    finally:
        s.close()


def state_sample(i: int, t0: float, mode: str = "compensate") -> dict:
    """A gateway-like state sample at 100 Hz (deterministic)."""
    t = t0 + 0.01 * i
    h = 0.05 * math.sin(0.8 * t)
    return {"t_s": t, "mode": mode, "safe": False, "stopped": False, "faults": [],
            "q": [1.9 + 0.01 * math.sin(t), 1.6, 0.1], "qd": [0.0, 0.0, 0.0],
            "pa_pa": [5e6, 4e6, 3e6], "pb_pa": [2e6, 2.5e6, 1e6], "ps_pa": 14e6,
            "u_cmd": [0.1 * math.sin(t), -0.05, 0.0], "spool_actual": [0.09, -0.05, 0.0],
            "tool_earth_m": [1.2 + 1e-3 * math.sin(3 * t), 0.4 + 1e-3 * math.cos(3 * t)],
            "target_earth_m": [1.2, 0.4], "error_earth_m": [1e-3 * math.sin(3 * t), 1e-3 * math.cos(3 * t)],
            "mru": {"heave_m": h, "heave_rate_m_s": 0.0, "pitch_rad": 0.01, "pitch_rate_rad_s": 0.0},
            "mru_age_s": 0.004, "loop": {"cycles": 5 * i, "overruns": 0, "skipped": 0, "incomplete": 0,
                                         "nonfinite": 0}}


def publish_run(session: zenoh.Session, keys: zl.Keys, n: int = 600) -> None:
    """n state samples, n/2 MRU and tracker samples, two health events."""
    pubs = {k: session.declare_publisher(f"{keys.prefix}/{k}", encoding=zenoh.Encoding.APPLICATION_JSON,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
            for k in ("state", "mru", "tracker", "health")}
    assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10.0)   # subscribers known
    t0 = time.time()
    pubs["health"].put(zl.encode_json({"t_s": t0, "event": "started", "devices": ["encoder1"]}))
    for i in range(n):
        st = state_sample(i, t0)
        pubs["state"].put(zl.encode_json(st))
        if i % 2 == 0:
            pubs["mru"].put(zl.encode_json({"t_s": st["t_s"], "seq": i, **st["mru"]}))
            pubs["tracker"].put(zl.encode_json({"t_s": st["t_s"], "tool_earth_m": st["tool_earth_m"],
                                                "heave_m": st["mru"]["heave_m"], "pitch_rad": 0.01,
                                                "q": st["q"], "spool": st["spool_actual"]}))
        if i % 50 == 0:
            time.sleep(0.005)                      # let the subscribers keep up
    pubs["health"].put(zl.encode_json({"t_s": time.time(), "event": "safe_state", "fault": "test"}))
    for p in pubs.values():
        p.undeclare()


@pytest.fixture
def recorded(tmp_path, session, router):
    """One synthetic run recorded to telemetry.jsonl and telemetry.mcap by one Recorder."""
    keys = zl.Keys(f"mcap{next(_ids)}")
    jl, mc = tmp_path / "telemetry.jsonl", tmp_path / "telemetry.mcap"
    rec = Recorder(session, keys, jl, mcap_path=mc)
    pub_session = zenoh.open(zl.make_config("client", port=router))
    try:
        time.sleep(0.3)                                 # subscriptions reach the router
        publish_run(pub_session, keys)
        assert wait_for(lambda: rec.count >= 600 + 300 + 300 + 2, 10.0), rec.count
    finally:
        pub_session.close()
        rec.close()
    return keys, jl, mc, rec


def test_mcap_and_jsonl_hold_the_same_samples(recorded):
    keys, jl, mc, rec = recorded
    assert is_mcap(mc) and not is_mcap(jl)
    a, b = load_recording(jl), load_recording(mc)
    assert {k: len(v) for k, v in a.items()} == {k: len(v) for k, v in b.items()}
    assert len(a["state"]) == 600 and len(a["mru"]) == 300 and len(a["tracker"]) == 300 and len(a["health"]) == 2
    for kind in ("state", "mru", "tracker", "health"):
        for (rx_a, d_a), (rx_b, d_b) in zip(a[kind], b[kind]):
            assert d_a == d_b
            assert abs(rx_a - rx_b) < 1e-6               # ns in MCAP
    assert rec.errors == 0


def test_mcap_channels_and_schemas(recorded):
    from mcap.reader import make_reader

    keys, _, mc, _ = recorded
    with open(mc, "rb") as fh:
        reader = make_reader(fh)
        summary = reader.get_summary()
        channels = {c.topic: c for c in summary.channels.values()}
        assert set(channels) == {f"{keys.prefix}/{k}" for k in ("state", "mru", "tracker", "health")}
        for topic, ch in channels.items():
            kind = topic.rsplit("/", 1)[-1]
            schema = summary.schemas[ch.schema_id]
            assert ch.message_encoding == "json" and schema.encoding == "jsonschema"
            assert json.loads(schema.data) == SCHEMAS[kind]
        counts = summary.statistics.channel_message_counts
        by_topic = {channels_topic: counts[c.id] for channels_topic, c in channels.items()}
        assert by_topic[f"{keys.prefix}/state"] == 600
        # publish_time is the sample's own t_s
        first = next(reader.iter_messages(topics=[f"{keys.prefix}/state"], log_time_order=False))
        assert first[2].publish_time == round(json.loads(first[2].data)["t_s"] * 1e9)


def test_report_reads_mcap_as_jsonl(recorded, tmp_path):
    _, jl, mc, _ = recorded
    outs = []
    for f in (jl, mc):
        r = subprocess.run([sys.executable, "-m", "hil", "report", str(f), "--json", "--out",
                            str(tmp_path / f"rep-{f.suffix[1:]}")], capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        outs.append(json.loads(r.stdout))
    for o in outs:
        o.pop("plots")
    assert outs[0] == outs[1]
    assert outs[0]["samples_state"] == 600 and outs[0]["error_source"] == "tracker"
    assert (tmp_path / "rep-mcap" / "fig11_error.png").is_file()


def test_summary_from_mcap_matches(recorded):
    _, jl, mc, _ = recorded
    q_min, q_max = (1.1, 0.98, 0.0), (2.7, 2.2, 0.2)
    assert summarize(load_mcap(mc), q_min, q_max, 1.0) == summarize(load_recording(jl), q_min, q_max, 1.0)


def test_damaged_mcap_is_a_one_line_error(tmp_path, recorded):
    _, _, mc, _ = recorded
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(mc.read_bytes()[:200])          # magic, then a truncated record
    with pytest.raises(ValueError, match="cut.mcap: not a readable MCAP file"):
        load_mcap(bad)
    r = subprocess.run([sys.executable, "-m", "hil", "report", str(bad)], capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "cut.mcap" in r.stderr and "MCAP" in r.stderr


def test_sink_registers_unknown_keys_without_schema(tmp_path):
    p = tmp_path / "x.mcap"
    sink = McapSink(p)
    sink.write("hil/r/other", 1.0, {"a": 1})
    sink.write("hil/r/state", 2.0, {"t_s": 2.0, "mode": "idle"})
    sink.close()
    sink.close()                                    # idempotent
    rec = load_mcap(p)
    assert rec["other"] == [(1.0, {"a": 1})] and rec["state"] == [(2.0, {"t_s": 2.0, "mode": "idle"})]


def test_record_command_writes_mcap(tmp_path, router):
    keys = zl.Keys(f"mcap{next(_ids)}")
    out = tmp_path / "rec.mcap"
    proc = subprocess.Popen([sys.executable, "-m", "hil", "record", "--out", str(out), "--format", "mcap",
                             "--duration", "4", "--rig-name", keys.rig, "--zenoh-port", str(router)],
                            stderr=subprocess.PIPE, text=True)
    try:
        line = proc.stderr.readline()
        assert "(mcap)" in line, line
        pub = zenoh.open(zl.make_config("client", port=router))
        try:
            time.sleep(0.5)
            publish_run(pub, keys, n=100)
        finally:
            pub.close()
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(5)
    rec = load_recording(out)
    assert len(rec["state"]) == 100 and len(rec["health"]) == 2
