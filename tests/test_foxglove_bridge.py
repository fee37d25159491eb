"""The Foxglove WebSocket bridge (hil/tools/foxglove_bridge.py), checked with a plain
``websockets`` client speaking the protocol (subprotocol foxglove.sdk.v1), as
Foxglove and PlotJuggler do: serverInfo, advertise (one JSON channel per telemetry
key with its JSON schema), subscribe, binary message data whose payload is the
Zenoh sample's JSON and whose log time is its t_s. Also ``hil dashboard --foxglove``
as a process. Zenoh: a router session and clients on loopback; synthetic telemetry.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import struct
import time
from collections.abc import Iterator

import pytest
import zenoh

from hil.link import zenoh_link as zl
from hil.link.telemetry_schemas import CHANNEL_KINDS, SCHEMAS
from simulated_bus.system import wait_for

pytest.importorskip("foxglove")
websockets = pytest.importorskip("websockets")

SUBPROTOCOL = "foxglove.sdk.v1"
_ids = itertools.count()


@pytest.fixture
def sessions(router: int) -> Iterator[list]:
    opened: list = []

    def open_one() -> zenoh.Session:
        s = zenoh.open(zl.make_config("client", port=router))
        opened.append(s)
        return s

    try:
        yield open_one
    finally:
        for s in opened:
            s.close()


def sample(kind: str, i: int, t0: float) -> dict:
    t = t0 + 0.01 * i
    if kind == "state":
        return {"t_s": t, "mode": "compensate", "safe": False, "stopped": False, "faults": [],
                "q": [1.9, 1.6, 0.1 + 1e-4 * i], "error_earth_m": [1e-4 * i, -1e-4 * i], "ps_pa": 14e6,
                "mru": {"heave_m": 0.01 * i, "pitch_rad": 0.0}}
    if kind == "mru":
        return {"t_s": t, "seq": i, "heave_m": 0.01 * i, "heave_rate_m_s": 0.0, "pitch_rad": 0.001 * i,
                "pitch_rate_rad_s": 0.0}
    if kind == "health":
        return {"t_s": t, "event": "safe_state", "fault": f"fault {i}"}
    return {"t_s": t, "tool_earth_m": [1.0, 0.5 + 1e-4 * i], "heave_m": 0.01 * i, "pitch_rad": 0.0,
            "q": [1.9, 1.6, 0.1], "spool": [0.0, 0.0, 0.0]}


async def _client(url: str, keys: zl.Keys, publish, n_each: int) -> tuple[dict, dict[str, list]]:
    """Connect, read the advertisement, subscribe to every channel, trigger ``publish``,
    collect (log_time_ns, payload) per kind until n_each of each arrived (bounded)."""
    got: dict[str, list] = {k: [] for k in CHANNEL_KINDS}
    async with websockets.connect(url, subprotocols=[SUBPROTOCOL], max_size=None, open_timeout=10) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        channels: dict[int, dict] = {}
        server_info = None
        end = time.monotonic() + 10
        while len(channels) < len(CHANNEL_KINDS) and time.monotonic() < end:
            msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
            if msg["op"] == "serverInfo":
                server_info = msg
            elif msg["op"] == "advertise":
                for ch in msg["channels"]:
                    channels[ch["id"]] = ch
        assert server_info is not None
        subs = {i + 1: cid for i, cid in enumerate(channels)}
        await ws.send(json.dumps({"op": "subscribe",
                                  "subscriptions": [{"id": sid, "channelId": cid} for sid, cid in subs.items()]}))
        await asyncio.sleep(0.5)                          # the subscriptions take effect
        await asyncio.get_running_loop().run_in_executor(None, publish)
        end = time.monotonic() + 15
        while any(len(v) < n_each for v in got.values()) and time.monotonic() < end:
            try:
                m = await asyncio.wait_for(ws.recv(), 2)
            except TimeoutError:
                continue
            if isinstance(m, bytes) and m[0] == 0x01:     # MessageData
                sid, log_ns = struct.unpack_from("<IQ", m, 1)
                ch = channels[subs[sid]]
                got[ch["topic"].rsplit("/", 1)[-1]].append((log_ns, json.loads(m[13:])))
        return channels, got


def test_every_channel_is_advertised_and_delivers_the_telemetry(sessions):
    from hil.tools.foxglove_bridge import FoxgloveBridge

    keys = zl.Keys(f"fox{next(_ids)}")
    bridge = FoxgloveBridge(sessions(), keys, port=0)
    pub_s = sessions()
    n = 20
    t0 = time.time()
    sent = {k: [sample(k, i, t0) for i in range(n)] for k in CHANNEL_KINDS}

    def publish() -> None:
        pubs = {k: pub_s.declare_publisher(f"{keys.prefix}/{k}", encoding=zenoh.Encoding.APPLICATION_JSON,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
                for k in CHANNEL_KINDS}
        assert wait_for(lambda: all(p.matching_status.matching for p in pubs.values()), 10.0)
        for i in range(n):
            for k in CHANNEL_KINDS:
                pubs[k].put(zl.encode_json(sent[k][i]))
            time.sleep(0.005)
        for p in pubs.values():
            p.undeclare()

    try:
        assert bridge.url == f"ws://127.0.0.1:{bridge.port}" and bridge.port > 0
        channels, got = asyncio.run(_client(bridge.url, keys, publish, n))
    finally:
        bridge.close()
    by_topic = {c["topic"]: c for c in channels.values()}
    assert set(by_topic) == {f"{keys.prefix}/{k}" for k in CHANNEL_KINDS}
    for k in CHANNEL_KINDS:
        ch = by_topic[f"{keys.prefix}/{k}"]
        assert ch["encoding"] == "json" and ch["schemaEncoding"] == "jsonschema"
        assert ch["schemaName"] == SCHEMAS[k]["title"]
        assert json.loads(ch["schema"]) == SCHEMAS[k]
        assert [d for _, d in got[k]] == sent[k], k                       # every sample, in order, unchanged
        assert [t for t, _ in got[k]] == [int(d["t_s"] * 1e9) for d in sent[k]]   # log time = t_s
    assert bridge.forwarded == {k: n for k in CHANNEL_KINDS} and bridge.errors == 0


def test_dashboard_foxglove_process(router, sessions, tmp_path):
    """``hil dashboard --foxglove`` serves both and says where."""
    from simulated_bus.proc import python_cmd, run_process

    keys = zl.Keys(f"fox{next(_ids)}")
    fport, hport = zl.free_tcp_port(), zl.free_tcp_port()
    cmd = python_cmd("-m", "hil", "dashboard", "--port", str(hport), "--foxglove", "--foxglove-port", str(fport),
                     "--rig-name", keys.rig, "--zenoh-port", str(router))
    pub_s = sessions()
    t0 = time.time()
    sent = [sample("state", i, t0) for i in range(10)]

    def publish() -> None:
        p = pub_s.declare_publisher(keys.state, encoding=zenoh.Encoding.APPLICATION_JSON,
                                             congestion_control=zenoh.CongestionControl.BLOCK)
        assert wait_for(lambda: p.matching_status.matching, 10.0)
        for d in sent:
            p.put(zl.encode_json(d))
            time.sleep(0.01)
        p.undeclare()

    async def client() -> list:
        async with websockets.connect(f"ws://127.0.0.1:{fport}", subprotocols=[SUBPROTOCOL], open_timeout=10) as ws:
            cid = None
            while cid is None:
                msg = json.loads(await asyncio.wait_for(ws.recv(), 10))
                if msg["op"] == "advertise":
                    cid = next((c["id"] for c in msg["channels"] if c["topic"] == keys.state), None)
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cid}]}))
            await asyncio.sleep(0.5)
            await asyncio.get_running_loop().run_in_executor(None, publish)
            out = []
            end = time.monotonic() + 10
            while len(out) < len(sent) and time.monotonic() < end:
                with_timeout = await asyncio.wait_for(ws.recv(), 5)
                if isinstance(with_timeout, bytes) and with_timeout[0] == 0x01:
                    assert struct.unpack_from("<I", with_timeout, 1)[0] == 7
                    out.append(json.loads(with_timeout[13:]))
            return out

    with run_process(cmd, r"foxglove ws://127\.0\.0\.1:\d+", 30.0) as proc:
        assert any(f"http://127.0.0.1:{hport}/" in line for line in proc.lines)
        assert asyncio.run(client()) == sent
