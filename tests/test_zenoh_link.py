"""The Zenoh layer (hil/link/zenoh_link.py) on loopback: one router session and clients.

Every session is closed by a fixture finalizer, also when a test fails. No assertion
depends on timing: every wait is bounded and the bound only turns a hang into a
failure. Multicast scouting is off and every endpoint is tcp/127.0.0.1.
"""

from __future__ import annotations

import itertools
import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator

import pytest
import zenoh

from hil.link.commands import CommandServer, send_command
from hil.link.zenoh_link import (
    MAX_PAYLOAD_BYTES,
    Keys,
    Publisher,
    Subscriber,
    check_config,
    declare_alive,
    decode_json,
    encode_json,
    free_tcp_port,
    make_config,
    watch_alive,
)
from simulated_bus.proc import python_cmd, run_process

WAIT_S = 10.0
_rig_ids = itertools.count()


def wait_until(pred: Callable[[], bool], what: str | Callable[[], str], timeout_s: float = WAIT_S) -> None:
    """Poll ``pred`` until true; fail after ``timeout_s`` naming ``what`` (a str or a callable)."""
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"not within {timeout_s} s: {what() if callable(what) else what}")
        time.sleep(0.002)


def mru(seq: int) -> dict:
    return {"t_s": 0.01 * seq, "seq": seq, "heave_m": 0.1 * seq, "heave_rate_m_s": -0.5 + seq,
            "pitch_rad": 0.001 * seq, "pitch_rate_rad_s": 0.02}


class Collect:
    """A subscriber callback keeping what it got."""

    def __init__(self) -> None:
        self.items: list[tuple[dict, object]] = []

    def __call__(self, payload: dict, info: object) -> None:
        self.items.append((payload, info))


# --------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def router() -> Iterator[int]:
    """A router session on a free loopback port, shared by the module; yields the port."""
    port = free_tcp_port()
    session = zenoh.open(make_config("router", port=port))
    try:
        yield port
    finally:
        session.close()


@pytest.fixture
def clients(router: int) -> Iterator[Callable[[], zenoh.Session]]:
    """Factory of client sessions connected to the router; all closed at teardown."""
    opened: list[zenoh.Session] = []

    def open_client() -> zenoh.Session:
        s = zenoh.open(make_config("client", port=router))
        opened.append(s)
        return s

    try:
        yield open_client
    finally:
        for s in opened:
            s.close()


@pytest.fixture
def keys() -> Keys:
    """A rig name of its own per test, so tests sharing the router never cross."""
    return Keys(f"t{next(_rig_ids)}")


@pytest.fixture
def closer() -> Iterator[Callable]:
    """Register Publisher/Subscriber/CommandServer/... objects to close at teardown."""
    objs: list = []
    try:
        yield lambda o: objs.append(o) or o
    finally:
        for o in reversed(objs):
            o.close()


def wait_matching(session: zenoh.Session, key: str) -> None:
    """Bounded wait until the router routes queries on ``key`` to a queryable."""
    querier = session.declare_querier(key)
    try:
        wait_until(lambda: querier.matching_status.matching, f"a queryable on {key}")
    finally:
        querier.undeclare()


# --------------------------------------------------------------------------- keys
def test_keys() -> None:
    k = Keys("lab-1")
    assert (k.mru, k.state, k.health, k.alive) == (
        "hil/lab-1/mru", "hil/lab-1/state", "hil/lab-1/health", "hil/lab-1/alive/gateway")
    assert k.cmd("stop") == "hil/lab-1/cmd/stop" and k.cmd_all == "hil/lab-1/cmd/**"
    with pytest.raises(ValueError, match="command name"):
        k.cmd("a/b")


@pytest.mark.parametrize("rig", ["", "a/b", "r*", "**", "a$b", "a#b", "a?b", "a b", "@x", None])
def test_keys_refuses_bad_rig_names(rig: object) -> None:
    with pytest.raises(ValueError, match="rig name"):
        Keys(rig)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- config
@pytest.mark.parametrize("mode", [None, "client", "peer", "router"])
def test_default_configs_are_loopback_only_without_multicast(mode: str | None) -> None:
    cfg = make_config(mode)
    text = str(cfg)  # the whole config as JSON
    whole = json.loads(text)
    assert whole["scouting"]["multicast"]["enabled"] is False
    assert "0.0.0.0" not in text and "[::]" not in text
    listen, connect = whole["listen"]["endpoints"], whole["connect"]["endpoints"]
    assert isinstance(listen, list)  # not the per-mode default that holds tcp/[::]
    assert all(ep.startswith("tcp/127.0.0.1:") for ep in listen + connect)
    assert whole["mode"] == (mode or "client")
    if mode == "router":
        assert listen == ["tcp/127.0.0.1:7447"] and connect == []
    else:
        assert connect == ["tcp/127.0.0.1:7447"]
    if mode in (None, "client"):
        assert listen == []


def test_make_config_refuses_non_loopback_listen_unless_allowed() -> None:
    for eps in (["tcp/0.0.0.0:7447"], ["tcp/[::]:7447"], ["tcp/192.168.1.5:7447"], ["tcp/example.org:7447"]):
        with pytest.raises(ValueError, match="listen/endpoints"):
            make_config("router", listen=eps)
        cfg = make_config("router", listen=eps, allow_non_loopback=True)  # built, never opened
        assert json.loads(cfg.get_json("listen/endpoints")) == eps
    make_config("peer", listen=["tcp/[::1]:0", "tcp/localhost:0", "tcp/127.0.0.2:0#iface=lo"])
    with pytest.raises(ValueError, match="a client does not listen"):
        make_config("client", listen=["tcp/127.0.0.1:0"])
    with pytest.raises(ValueError, match="mode"):
        make_config("server")


def test_config_file_used_as_is_but_checked(tmp_path) -> None:
    good = tmp_path / "lab.json5"
    good.write_text("""{ // a lab client: a remote router, no multicast
      mode: "client",
      connect: { endpoints: ["tcp/10.0.0.5:7447"] },
      scouting: { multicast: { enabled: false } },
      transport: { link: { tx: { lease: 3000 } } },
    }""")
    cfg = make_config(config_file=good)
    assert json.loads(cfg.get_json("connect/endpoints")) == ["tcp/10.0.0.5:7447"]
    assert json.loads(cfg.get_json("transport/link/tx/lease")) == 3000
    with pytest.raises(ValueError, match="either config_file or"):
        make_config("client", config_file=good)

    multicast_on = tmp_path / "multicast.json5"
    multicast_on.write_text('{mode: "client", scouting: {multicast: {enabled: true}}}')
    unset = tmp_path / "unset.json5"  # Zenoh's default is multicast on
    unset.write_text('{mode: "client"}')
    for f in (multicast_on, unset):
        with pytest.raises(ValueError, match="scouting/multicast/enabled"):
            make_config(config_file=f)
        make_config(config_file=f, allow_non_loopback=True)

    wildcard = tmp_path / "wildcard.json5"  # listen left at the default: tcp/[::]:7447
    wildcard.write_text('{mode: "router", scouting: {multicast: {enabled: false}}}')
    with pytest.raises(ValueError, match=r"listen/endpoints: 'tcp/\[::\]:7447'"):
        make_config(config_file=wildcard)
    ipv4_any = tmp_path / "any.json5"
    ipv4_any.write_text('{mode: "peer", listen: {endpoints: ["tcp/0.0.0.0:0"]},'
                        ' scouting: {multicast: {enabled: false}}}')
    with pytest.raises(ValueError, match="listen/endpoints: 'tcp/0.0.0.0:0'"):
        make_config(config_file=ipv4_any)
    broken = tmp_path / "broken.json5"
    broken.write_text("{mode: ")
    with pytest.raises(ValueError, match="not a valid Zenoh config"):
        make_config(config_file=broken)
    check_config(make_config("router"))


# --------------------------------------------------------------------------- payloads
def test_encode_decode_roundtrip() -> None:
    sample = mru(3)
    data = encode_json(sample)
    assert decode_json(data, "application/json") == sample
    assert decode_json(data, "application/json;utf8") == sample
    with pytest.raises(ValueError, match="JSON"):
        encode_json({"heave_m": float("nan")})
    with pytest.raises(ValueError, match="JSON"):
        encode_json({"x": object()})


@pytest.mark.parametrize("payload, encoding, reason", [
    (b'{"a": 1}', "text/plain", "encoding"),
    (b'{"a": 1}', "zenoh/bytes", "encoding"),
    (b'{"a": 1}', "", "encoding"),
    (b'{"a": ', "application/json", "Expecting"),
    (b"\xff\xfe", "application/json", "utf-8"),
    (b"[1, 2]", "application/json", "not an object"),
    (b"3", "application/json", "not an object"),
    (b'{"a": NaN}', "application/json", "NaN"),
    (b"[" * 30_000 + b"]" * 30_000, "application/json", "RecursionError"),
    (b'{"a": "' + b"x" * MAX_PAYLOAD_BYTES + b'"}', "application/json", "exceeds"),
], ids=["text-plain", "zenoh-bytes", "unset", "truncated", "not-utf8", "array", "number", "nan", "deep", "oversized"])
def test_decode_json_raises_only_value_error(payload: bytes, encoding: str, reason: str) -> None:
    with pytest.raises(ValueError, match=reason):
        decode_json(payload, encoding)


# --------------------------------------------------------------------------- pub/sub
def test_mru_samples_flow_in_order_with_json_encoding(clients, keys, closer) -> None:
    a, b = clients(), clients()
    got = Collect()
    sub = closer(Subscriber(b, keys.mru, got))
    pub = closer(Publisher(a, keys.mru))
    wait_until(lambda: pub.matching, "subscriber known to the publisher")
    for seq in range(50):
        pub.put(mru(seq))
    wait_until(lambda: len(got.items) == 50 and pub.sent == 50, lambda: f"50 MRU samples, got {len(got.items)}")
    assert [p for p, _ in got.items] == [mru(seq) for seq in range(50)]
    info = got.items[0][1]
    assert info.key == keys.mru and info.encoding == "application/json"
    assert info.size_bytes == len(encode_json(mru(0)))
    assert (sub.received, sub.rejected, pub.sent, pub.dropped, pub.errors) == (50, 0, 50, 0, 0)


def test_subscriber_counts_and_survives_bad_samples(clients, keys, closer) -> None:
    a, b = clients(), clients()
    got = Collect()
    sub = closer(Subscriber(b, keys.health, got))

    def boom(payload: dict, info: object) -> None:
        raise RuntimeError("callback bug")

    sub_boom = closer(Subscriber(b, keys.health, boom))
    # BLOCK: the transport may otherwise drop the small sample queued behind the big one.
    pub = a.declare_publisher(keys.health, congestion_control=zenoh.CongestionControl.BLOCK)
    wait_until(lambda: pub.matching_status.matching, "subscribers known")
    json_enc = zenoh.Encoding.APPLICATION_JSON
    pub.put(b'{"ok": true}', encoding="text/plain")                   # wrong encoding
    pub.put(b'{"ok": tru', encoding=json_enc)                          # invalid JSON
    pub.put(b"[1]", encoding=json_enc)                                 # not an object
    pub.put(b"{}")                                                     # no encoding: zenoh/bytes
    pub.put(b'{"pad": "' + b"x" * 70_000 + b'"}', encoding=json_enc)  # > 64 KiB
    pub.put(b'{"ok": true}', encoding=json_enc)                        # valid, sent last
    pub.undeclare()
    # Samples from one publisher arrive in order: once the valid one is in, all are.
    wait_until(lambda: sub.received == 1 and sub_boom.callback_errors == 1,
               lambda: f"the valid sample: {vars(sub)} {vars(sub_boom)}")
    assert got.items[0][0] == {"ok": True}
    assert sub.rejected == 5 and "exceeds" in sub.last_reject_reason
    assert sub_boom.rejected == 5 and sub_boom.last_callback_error == "RuntimeError: callback bug"


def test_publisher_put_never_blocks_and_drops_oldest(clients, keys, closer) -> None:
    a, b = clients(), clients()
    got = Collect()
    closer(Subscriber(b, keys.state, got))
    # 1. The thread not started: the queue of 4 fills, older items are dropped.
    pub = closer(Publisher(a, keys.state, queue_size=4, start=False))
    wait_until(lambda: pub.matching, "subscriber known")
    for seq in range(10):
        pub.put({"seq": seq})
    assert (pub.pending, pub.dropped) == (4, 6)
    pub.start()
    wait_until(lambda: len(got.items) == 4, "the 4 newest items")
    assert [p["seq"] for p, _ in got.items] == [6, 7, 8, 9]

    # 2. A session that blocks inside publish: put() from another thread still returns.
    class StuckPublisher(Publisher):
        entered = threading.Event()
        release = threading.Event()

        def _send(self, payload: bytes) -> None:
            self.entered.set()
            self.release.wait(WAIT_S)
            super()._send(payload)

    stuck = closer(StuckPublisher(a, keys.state, queue_size=4))
    try:
        stuck.put({"seq": 100})
        assert StuckPublisher.entered.wait(WAIT_S), "the publishing thread never ran"
        producer = threading.Thread(target=lambda: [stuck.put({"seq": 101 + i}) for i in range(20)])
        producer.start()
        producer.join(WAIT_S)
        assert not producer.is_alive(), "put() blocked"
        assert (stuck.pending, stuck.dropped) == (4, 16)
    finally:
        StuckPublisher.release.set()
    wait_until(lambda: stuck.sent == 5, "the stuck publisher to drain")
    stuck.put({"bad": float("nan")})  # cannot be encoded: counted, the thread goes on
    stuck.put({"seq": 999})
    wait_until(lambda: stuck.sent == 6, "publishing after a bad item")
    assert stuck.errors == 1 and "JSON" in stuck.last_error
    wait_until(lambda: got.items and got.items[-1][0] == {"seq": 999}, "the last item")
    assert [p["seq"] for p, _ in got.items[4:]] == [100, 117, 118, 119, 120, 999]


def test_publisher_sends_pre_encoded_bytes_as_they_are(clients, keys, closer) -> None:
    a, b = clients(), clients()
    got = Collect()
    closer(Subscriber(b, keys.state, got))
    pub = closer(Publisher(a, keys.state))
    wait_until(lambda: pub.matching, "subscriber known")
    pub.put(encode_json({"seq": 5, "q": [0.1, None]}))
    pub.put({"seq": 6})
    wait_until(lambda: len(got.items) == 2, "both samples")
    assert [p for p, _ in got.items] == [{"seq": 5, "q": [0.1, None]}, {"seq": 6}]
    assert got.items[0][1].encoding.startswith("application/json") and pub.errors == 0


# --------------------------------------------------------------------------- commands
def gateway_handler(name: str, args: dict) -> dict:
    if name == "stop":
        return {"accepted": True}
    if name == "mode":
        if args.get("mode") in ("hold", "compensate"):
            return {"accepted": True, "mode": args["mode"]}
        return {"accepted": False, "reason": f"unknown mode {args.get('mode')!r}"}
    if name == "crash":
        raise RuntimeError("handler bug")
    if name == "sloppy":
        return "yes"  # type: ignore[return-value]
    return {"accepted": False, "reason": f"unknown command {name!r}"}


def raw_query(session: zenoh.Session, key: str, payload: bytes | None, encoding) -> list[dict]:
    replies = session.get(key, payload=payload, encoding=encoding, timeout=WAIT_S)
    return [decode_json(r.ok.payload.to_bytes(), str(r.ok.encoding)) for r in replies]


def test_commands_get_one_reply_each(clients, keys, closer) -> None:
    gw, op = clients(), clients()
    server = closer(CommandServer(gw, keys, gateway_handler))
    wait_matching(op, keys.cmd("stop"))
    assert send_command(op, keys, "stop", {}) == {"accepted": True}
    assert send_command(op, keys, "mode", {"mode": "hold"}) == {"accepted": True, "mode": "hold"}
    assert send_command(op, keys, "mode", {"mode": "dance"}) == {
        "accepted": False, "reason": "unknown mode 'dance'"}
    r = send_command(op, keys, "crash", {})
    assert r["accepted"] is False and "handler bug" in r["reason"]
    r = send_command(op, keys, "sloppy", {})
    assert r["accepted"] is False and "handler returned" in r["reason"]

    json_enc = zenoh.Encoding.APPLICATION_JSON
    cases = [(b"{not json", json_enc, "Expecting"), (b"[1]", json_enc, "not an object"),
             (b'{"a": 1}', "application/cbor", "encoding"), (b'{"a": 1}', "text/csv", "encoding"),
             (b'{not json', None, "Expecting"), (b'{"a": "' + b"x" * 70_000 + b'"}', json_enc, "exceeds")]
    for payload, enc, reason in cases:
        replies = raw_query(op, keys.cmd("stop"), payload, enc)
        assert len(replies) == 1 and replies[0]["accepted"] is False and reason in replies[0]["reason"]
    assert raw_query(op, keys.cmd("stop"), None, None) == [{"accepted": True}]  # no payload: no args
    # be liberal: a JSON object with the encoding unset (a plain session.get) or text/plain is a command
    assert raw_query(op, keys.cmd("mode"), b'{"mode": "compensate"}', None) == [{"accepted": True, "mode": "compensate"}]
    assert raw_query(op, keys.cmd("mode"), b'{"mode": "hold"}', "text/plain") == [{"accepted": True, "mode": "hold"}]
    replies = raw_query(op, keys.cmd_prefix + "/*", b"{}", json_enc)  # a wildcard is no command name
    assert len(replies) == 1 and "command name" in replies[0]["reason"]
    assert server.malformed == 7 and server.handled == 8 and server.handler_errors == 2

    with pytest.raises(TimeoutError):
        send_command(op, Keys("nobody-" + keys.rig), "stop", {}, timeout_s=0.5)


def test_command_flood_each_gets_a_reply_or_busy(clients, keys, closer) -> None:
    gw, op = clients(), clients()
    gate = threading.Event()
    seen: list[int] = []

    def slow_handler(name: str, args: dict) -> dict:
        gate.wait(WAIT_S)
        seen.append(args["i"])
        return {"accepted": True, "i": args["i"]}

    server = CommandServer(gw, keys, slow_handler, max_pending=8)
    closer(server)
    try:
        wait_matching(op, keys.cmd("go"))
        n = 500
        handlers = [op.get(keys.cmd("go"), payload=encode_json({"i": i}),
                           encoding=zenoh.Encoding.APPLICATION_JSON, timeout=3 * WAIT_S) for i in range(n)]
        # The first command holds the worker, so exactly max_pending are taken.
        wait_until(lambda: server.received == n, f"{n} queries at the server")
    finally:
        gate.set()
    replies = [[decode_json(r.ok.payload.to_bytes(), str(r.ok.encoding)) for r in h] for h in handlers]
    assert all(len(r) == 1 for r in replies), "every query gets exactly one reply"
    accepted = [r[0]["i"] for r in replies if r[0]["accepted"]]
    busy = [r[0] for r in replies if not r[0]["accepted"]]
    assert len(accepted) == 8 and accepted == sorted(accepted) == seen
    assert len(busy) == n - 8 and all(b == {"accepted": False, "reason": "busy"} for b in busy)
    assert (server.busy, server.handled, server.pending) == (n - 8, 8, 0)
    assert send_command(op, keys, "go", {"i": -1}) == {"accepted": True, "i": -1}  # still serving


# --------------------------------------------------------------------------- liveliness
class AliveLog:
    def __init__(self) -> None:
        self.events: list[bool] = []

    def __call__(self, alive: bool) -> None:
        self.events.append(alive)


def test_liveliness_follows_gateway_session(clients, keys, closer) -> None:
    monitor, gw = clients(), clients()
    early = AliveLog()
    closer(watch_alive(monitor, keys, early))      # before the token
    token = declare_alive(gw, keys)
    wait_until(lambda: early.events == [True], "alive=True")
    late = AliveLog()
    closer(watch_alive(monitor, keys, late))       # after it: history reports it
    wait_until(lambda: late.events == [True], "alive=True from history")
    token.undeclare()
    wait_until(lambda: early.events == late.events == [True, False], "alive=False after undeclare")
    token = declare_alive(gw, keys)  # keep a reference: a dropped token is undeclared
    wait_until(lambda: early.events == late.events == [True, False, True], "alive=True again")
    gw.close()
    for log in (early, late):
        wait_until(lambda: log.events == [True, False, True, False],  # noqa: B023 - called at once
                   lambda: f"alive=False after close: {log.events}")  # noqa: B023
    assert early.events == late.events == [True, False, True, False]


CHILD = """
import sys, time, zenoh
from hil.link.zenoh_link import Keys, declare_alive, make_config
session = zenoh.open(make_config("client", port=int(sys.argv[1])))
token = declare_alive(session, Keys(sys.argv[2]))
print("READY", flush=True)
time.sleep(60)
"""


def test_liveliness_sees_a_killed_gateway_process(router, clients, keys, closer) -> None:
    monitor = clients()
    log = AliveLog()
    watch = closer(watch_alive(monitor, keys, log))
    with run_process(python_cmd("-c", CHILD, str(router), keys.rig), ready="READY") as child:
        wait_until(lambda: log.events == [True], "the child's token")
        os.kill(child.pid, signal.SIGKILL)
        wait_until(lambda: log.events == [True, False], "alive=False after SIGKILL")
        assert child.proc.wait(WAIT_S) == -signal.SIGKILL
    assert watch.alive is False
