"""Issue 5, fault injection, the MRU / Zenoh / operator-command half.

Three layers, each proving the designed reaction of docs/faults-zenoh.md:

1. in-process, no Zenoh: the platform simulator's fault injector
   (simulated_bus.mru_faults) feeds what the gateway's subscriber does with a sample
   (hil.link.zenoh_link.decode_json, then hil.gateway.mru.MruFilter): which samples are refused and
   by which reason, and whether the feed recovers;
2. the control loop in virtual time (simulated_bus.mock_hardware.SimHardware, cycles stepped by hand) fed
   through the injector: a stale or rejected feed in compensate puts the loop in the
   safe state, latched until reset;
3. the command queryable in-process on a loopback router (hil.link.commands.CommandServer
   in front of a real ControlLoop.command): malformed commands refused with a reason and
   never reaching the loop, a flood answered one reply per query.

The whole-system tests (router, bus, rig, platform, gateway as processes) share one
started system; see the second half of this file.

Nothing here asserts on timing; every wait is a bounded poll.
"""

from __future__ import annotations

import json
import math
import re
import time
from collections import Counter
from collections.abc import Iterator
from pathlib import Path

import pytest
import zenoh

from hil.core.faults import FaultKind
from hil.core.params import default_config, load_config
from hil.gateway.loop import COMPENSATE, HOLD, IDLE, ControlLoop
from hil.gateway.mru import MruFilter, MruLimits
from hil.link import zenoh_link as zl
from hil.link.commands import CommandServer, send_command
from simulated_bus.mock_hardware import SimHardware
from simulated_bus.mru_faults import FAULT_MODES, Emit, MruFaultInjector, parse_fault
from simulated_bus.platform import PlatformMotion
from simulated_bus.stewart import mru_sample

CFG = default_config()
RATE_HZ = 100.0
EPOCH_S = 1.0e9          # any fixed UNIX time: samples are a pure function of it


# --------------------------------------------------------------------------- layer 1: injector -> decode -> filter
class Feed:
    """Normal MRU samples at 100 Hz from the default sea state (seed 4), sample time = receive time."""

    def __init__(self, t0_s: float = 20.0) -> None:
        self.motion = PlatformMotion(CFG.sea, CFG.manipulator.base_offset_m, seed=4)
        self.t_s = t0_s
        self.seq = 0

    def now(self) -> float:
        """The UNIX time of the last sample (s)."""
        return EPOCH_S + self.t_s

    def next(self) -> dict:
        self.seq += 1
        self.t_s += 1.0 / RATE_HZ
        return mru_sample(self.motion, self.t_s, EPOCH_S, self.seq)


class Gateway:
    """What the gateway does with each message on the MRU key: Subscriber's decode, then MruFilter."""

    def __init__(self, limits: MruLimits = CFG.mru) -> None:
        self.events: list[dict] = []
        self.filter = MruFilter(limits, on_event=self.events.append)
        self.undecodable: Counter[str] = Counter()
        self.log: list[tuple[int, str]] = []     # (publisher, "accepted" | reason)

    def take(self, emits: list[Emit], rx_s: float) -> None:
        for e in emits:
            try:
                d = zl.decode_json(e.payload, e.encoding)
            except ValueError as exc:
                self.undecodable["encoding" if "encoding" in str(exc) else "json"] += 1
                self.log.append((e.publisher, "undecodable"))
                continue
            before = Counter(self.filter.rejected)
            ok, _ = self.filter.offer(d, rx_s)
            reason = "accepted" if ok else next(iter(Counter(self.filter.rejected) - before))
            self.log.append((e.publisher, reason))


def run_feed(gw: Gateway, inj: MruFaultInjector, feed: Feed, n: int) -> list[tuple[int, str]]:
    """Offer ``n`` samples through the injector; returns what the gateway made of them."""
    start = len(gw.log)
    for _ in range(n):
        s = feed.next()
        gw.take(inj.apply(s), rx_s=feed.now())          # received when sent, whatever t_s says
    return gw.log[start:]


def setup(n_ok: int = 100) -> tuple[Gateway, MruFaultInjector, Feed]:
    gw, inj, feed = Gateway(), MruFaultInjector(RATE_HZ), Feed()
    assert all(r == "accepted" for _, r in run_feed(gw, inj, feed, n_ok))
    return gw, inj, feed


def fault(inj: MruFaultInjector, feed: Feed, **req) -> None:
    inj.set(parse_fault(req), feed.now())


def test_no_fault_passes_every_sample_unchanged() -> None:
    inj, feed = MruFaultInjector(RATE_HZ), Feed()
    s = feed.next()
    (e,) = inj.apply(s)
    assert e.encoding == "application/json" and e.publisher == 0 and json.loads(e.payload) == s


@pytest.mark.parametrize("req, field", [
    ({"mode": "bogus"}, "mode"), ({}, "mode"), ({"mode": "jump", "offset": "x"}, "offset"),
    ({"mode": "jump", "offset": math.inf}, "offset"), ({"mode": "nan", "field": "t_s"}, "field"),
    ({"mode": "repeat", "count": -1}, "count"), ({"mode": "repeat", "count": True}, "count"),
    ({"mode": "stall", "duration_s": 1e9}, "duration_s"), ({"mode": "second", "source": ""}, "source"),
    ({"mode": "stop", "evil": "__import__('os')"}, "unknown field"), ([1, 2], "not an object"),
])
def test_fault_requests_are_validated_naming_the_field(req: object, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        parse_fault(req)


def test_every_mode_has_a_valid_minimal_request() -> None:
    for mode in FAULT_MODES:
        assert parse_fault({"mode": mode}).mode == mode


def test_nan_is_refused_before_the_filter_and_the_feed_recovers() -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="nan", count=3)
    out = run_feed(gw, inj, feed, 6)
    assert [r for _, r in out] == ["undecodable"] * 3 + ["accepted"] * 3
    assert gw.undecodable == {"json": 3} and not gw.filter.rejected


def test_inf_as_valid_json_is_rejected_as_nonfinite() -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="inf", field="pitch_rate_rad_s", count=2)
    out = run_feed(gw, inj, feed, 4)
    assert [r for _, r in out] == ["nonfinite", "nonfinite", "accepted", "accepted"]


def test_a_spike_is_rejected_as_a_jump_and_the_next_sample_accepted() -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="jump", offset=0.05)
    assert [r for _, r in run_feed(gw, inj, feed, 3)] == ["jump", "accepted", "accepted"]


def test_a_step_is_rejected_until_a_second_after_the_last_good_sample_then_accepted_afresh() -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="jump", offset=0.05, count=0)
    out = [r for _, r in run_feed(gw, inj, feed, 150)]
    first_ok = out.index("accepted")
    assert set(out[:first_ok]) == {"jump"} and 95 <= first_ok <= 100      # 1 s of samples at 100 Hz
    assert set(out[first_ok:]) == {"accepted"}                          # the stepped feed, accepted afresh


@pytest.mark.parametrize("mode, reasons", [("repeat", ["accepted", "sequence"]),
                                           ("backwards", ["accepted", "sequence"])])
def test_repeated_and_backwards_samples_are_rejected_as_sequence(mode: str, reasons: list[str]) -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode=mode, count=5)
    out = [r for _, r in run_feed(gw, inj, feed, 7)]
    assert out == reasons * 5 + ["accepted", "accepted"]
    assert gw.filter.rejected == {"sequence": 5}


@pytest.mark.parametrize("mode, kind", [("not_json", "json"), ("wrong_encoding", "encoding")])
def test_a_wrong_encoding_is_refused_before_the_filter(mode: str, kind: str) -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode=mode, count=4)
    out = [r for _, r in run_feed(gw, inj, feed, 6)]
    assert out == ["undecodable"] * 4 + ["accepted"] * 2 and gw.undecodable == {kind: 4}


def test_stop_makes_the_feed_stale_and_stall_resumes_it() -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="stall", duration_s=0.3)
    assert run_feed(gw, inj, feed, 29) == []                    # 0.29 s: nothing on the key
    now = feed.now()
    assert gw.filter.stale(now, now) and gw.filter.age(now, now) > CFG.mru.stale_s
    out = [r for _, r in run_feed(gw, inj, feed, 10)]
    assert out[-9:] == ["accepted"] * 9                         # resumed, accepted at once (no jump)
    assert not gw.filter.stale(feed.now(), feed.now())
    assert inj.stats()["suppressed"] == 30


@pytest.mark.parametrize("seq_start, offset", [(1, 0.0), (10_000, 0.01)], ids=["behind", "ahead-1cm-off"])
def test_a_second_publisher_is_rejected_as_another_source_and_the_first_keeps_the_feed(seq_start: int,
                                                                                       offset: float) -> None:
    gw, inj, feed = setup()
    fault(inj, feed, mode="second", seq_start=seq_start, offset=offset)   # ahead: would take over without the lock
    out = run_feed(gw, inj, feed, 50)
    assert Counter(r for p, r in out if p == 0) == {"accepted": 50}
    assert Counter(r for p, r in out if p == 1) == {"source": 50}
    assert gw.filter.intruders == {"intruder": 50}
    assert [e["other"] for e in gw.events if e["event"] == "mru_second_source"] == ["intruder"]


@pytest.mark.parametrize("req, reason", [({"mode": "seq_reset"}, "sequence"),
                                         ({"mode": "future", "offset": 3600.0}, "time")])
def test_a_restarted_sequence_or_one_bad_timestamp_locks_the_feed_out_for_resync_s_only(req: dict,
                                                                                     reason: str) -> None:
    gw, inj, feed = setup(n_ok=300)
    fault(inj, feed, **req)
    out = [r for _, r in run_feed(gw, inj, feed, 300)]
    first_ok = out.index("accepted", 1)                         # ("future": its one sample is taken, then the lock)
    assert set(out[1:first_ok]) == {reason} and 95 <= first_ok <= 102        # about resync_s = 1 s at 100 Hz
    assert set(out[first_ok:]) == {"accepted"}
    assert gw.filter.resyncs == 1 and [e["event"] for e in gw.events].count("mru_resync") == 1


# --------------------------------------------------------------------------- layer 2: the loop, virtual time
class LoopRig:
    """ControlLoop on SimHardware in virtual time, MRU samples through the injector at 100 Hz."""

    def __init__(self) -> None:
        self.cfg = load_config(overrides={"sim": {"seed": 4}})
        self.hw = SimHardware(self.cfg)
        self.mru = MruFilter(self.cfg.mru)
        self.health: list[dict] = []
        self.loop = ControlLoop(self.cfg, self.hw, self.mru, publish_health=self.health.append, clock=self.hw.clock)
        self.inj = MruFaultInjector(RATE_HZ)
        self.gw = Gateway(self.cfg.mru)
        self.gw.filter = self.mru
        self.seq = 0

    def _sample(self) -> dict:
        (h, hd, ph, phd), _ = self.hw.motion(self.hw.t_s)
        self.seq += 1
        return {"t_s": self.hw.t_s, "seq": self.seq, "heave_m": h, "heave_rate_m_s": hd, "pitch_rad": ph,
                "pitch_rate_rad_s": phd}

    def run(self, seconds: float) -> None:
        decim = round(self.cfg.controller.rate_hz / RATE_HZ)
        for k in range(round(seconds * self.cfg.controller.rate_hz)):
            if k % decim == 0:
                self.gw.take(self.inj.apply(self._sample()), self.hw.clock.monotonic())
            self.loop.cycle()

    def fault(self, **req) -> None:
        self.inj.set(parse_fault(req), self.hw.t_s)


@pytest.fixture
def compensating() -> LoopRig:
    r = LoopRig()
    r.run(0.5)
    assert r.loop.command("mode", {"mode": COMPENSATE}) == {"accepted": True}
    r.run(1.0)
    assert r.loop.mode == COMPENSATE and not r.loop.safe
    return r


@pytest.mark.parametrize("req", [{"mode": "stop"}, {"mode": "nan", "count": 0}, {"mode": "not_json", "count": 0},
                                 {"mode": "jump", "offset": 0.05, "count": 0}])
def test_a_dead_or_rejected_feed_in_compensate_is_the_safe_state_latched_until_reset(compensating: LoopRig,
                                                                                     req: dict) -> None:
    r = compensating
    r.fault(**req)
    r.run(0.3)
    assert r.loop.safe and r.loop.mode == IDLE and r.loop.last_u == (0.0, 0.0, 0.0) and r.hw.active is False
    assert r.health[-1]["event"] in ("safe_state", "safe_state_confirmed")
    assert any(h["event"] == "safe_state" and h["fault_kind"] == "mru_stale" for h in r.health)
    assert r.loop.faults[0].kind is FaultKind.MRU_STALE and r.loop.faults[0].text.startswith("mru: feed stale (")
    r.fault(mode="none")
    r.run(1.5)                                         # feed back (a step fault: accepted afresh after 1 s)
    assert r.loop.safe, "the safe state latches"
    assert r.loop.command("mode", {"mode": COMPENSATE})["accepted"] is False
    assert r.loop.command("reset", {}) == {"accepted": True}
    r.run(0.1)
    assert not r.loop.safe
    assert r.loop.command("mode", {"mode": COMPENSATE}) == {"accepted": True}
    r.run(0.1)
    assert r.loop.mode == COMPENSATE


def test_isolated_bad_samples_do_not_disturb_compensation(compensating: LoopRig) -> None:
    r = compensating
    for req in ({"mode": "nan", "count": 2}, {"mode": "jump", "offset": 0.05}, {"mode": "repeat", "count": 3},
                {"mode": "backwards", "count": 3}, {"mode": "wrong_encoding", "count": 2},
                {"mode": "inf", "count": 2}, {"mode": "stall", "duration_s": 0.03}):
        r.fault(**req)
        r.run(0.2)
        assert r.loop.mode == COMPENSATE and not r.loop.safe, req
    assert {"sequence", "jump", "nonfinite"} <= set(r.mru.rejected)


def test_a_stale_feed_in_hold_changes_nothing() -> None:
    r = LoopRig()
    r.run(0.2)
    assert r.loop.command("mode", {"mode": HOLD}) == {"accepted": True}
    r.fault(mode="stop")
    r.run(0.5)
    assert r.loop.mode == HOLD and not r.loop.safe
    assert r.loop.command("mode", {"mode": COMPENSATE})["reason"] == "no fresh MRU sample: compensation needs the feed"


def test_a_repeated_mode_command_does_not_restart_compensation() -> None:
    r = LoopRig()
    r.run(0.2)
    assert r.loop.command("mode", {"mode": COMPENSATE}) == {"accepted": True}
    r.run(r.cfg.loop.ramp_s + 0.5)
    assert r.loop.law.blend == 1.0
    target = r.loop.law.target
    assert r.loop.command("mode", {"mode": COMPENSATE})["accepted"] is True     # a double click, a retry, a flood
    r.run(0.01)
    assert r.loop.law.blend == 1.0 and r.loop.law.target == target


# --------------------------------------------------------------------------- layer 3: commands, in-process Zenoh
class NullHardware:
    """Hardware that is never cycled: the command tests only use ControlLoop.command."""

    def start_cycle(self) -> None: ...
    def wait_inputs(self, timeout_s: float) -> bool: return True
    def read(self): raise AssertionError("not cycled")
    def write(self, u, active) -> None: ...
    def reset_faults(self) -> str: return "no device reset"


@pytest.fixture(scope="module")
def cmd_zenoh() -> Iterator[tuple[zenoh.Session, zl.Keys, ControlLoop, CommandServer]]:
    port = zl.free_tcp_port()
    router = zenoh.open(zl.make_config("router", port=port))
    server_s = client = srv = None
    try:
        server_s = zenoh.open(zl.make_config("client", port=port))
        client = zenoh.open(zl.make_config("client", port=port))
        keys = zl.Keys("cmdfaults")
        loop = ControlLoop(CFG, NullHardware(), MruFilter(CFG.mru))
        srv = CommandServer(server_s, keys, loop.command)
        querier = client.declare_querier(keys.cmd("mode"))
        end = time.monotonic() + 10.0
        while not querier.matching_status.matching and time.monotonic() < end:
            time.sleep(0.01)
        querier.undeclare()
        yield client, keys, loop, srv
    finally:
        if srv is not None:
            srv.close()
        for s in (client, server_s, router):
            if s is not None:
                s.close()


def raw_query(session: zenoh.Session, key: str, payload: bytes | None, encoding: str | None) -> dict:
    """One query with exactly these bytes and encoding; the one JSON reply."""
    kw: dict = {}
    if payload is not None:
        kw["payload"] = payload
    if encoding is not None:
        kw["encoding"] = zenoh.Encoding(encoding)
    replies = [r for r in session.get(key, timeout=5.0, **kw)]
    assert len(replies) == 1 and replies[0].ok is not None
    return zl.decode_json(replies[0].ok.payload.to_bytes(), str(replies[0].ok.encoding))


def drain(loop: ControlLoop) -> list:
    out = []
    while not loop._commands.empty():
        out.append(loop._commands.get_nowait())
    return out


MALFORMED = [
    ("bad JSON", "mode", b'{"mode": "hold"', "application/json", "Expecting"),
    ("not UTF-8", "mode", b"\xff\xfe", "application/json", "utf-8"),
    ("NaN token", "mode", b'{"mode": NaN}', "application/json", "NaN is not JSON"),
    ("a list, not an object", "mode", b'["hold"]', "application/json", "not an object"),
    ("wrong encoding", "mode", b'{"mode": "hold"}', "application/cbor", "encoding"),
    ("deep nesting", "mode", b"[" * 100_000 + b"]" * 100_000, "application/json", "exceeds"),
    ("deep but small", "mode", b'{"a":' * 5000 + b"1" + b"}" * 5000, "application/json", "Recursion"),
    ("huge", "mode", json.dumps({"mode": "hold", "pad": "x" * 70_000}).encode(), "application/json", "exceeds"),
]


@pytest.mark.parametrize("what, name, payload, encoding, reason", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformed_commands_are_refused_with_a_reason_and_never_reach_the_loop(cmd_zenoh, what, name, payload,
                                                                              encoding, reason) -> None:
    client, keys, loop, srv = cmd_zenoh
    drain(loop)
    handled, malformed = srv.handled, srv.malformed
    r = raw_query(client, keys.cmd(name), payload, encoding)
    assert r["accepted"] is False and reason.lower() in r["reason"].lower(), r
    assert srv.malformed == malformed + 1 and srv.handled == handled     # refused before the handler
    assert drain(loop) == []


WRONG = [
    ("unknown command", "launch", {"mode": "hold"}, "unknown command 'launch'"),
    ("code as a name", "__import__", {}, "unknown command"),
    ("mode missing", "mode", {}, "None is not one of"),
    ("mode a number", "mode", {"mode": 3}, "3 is not one of"),
    ("mode a list", "mode", {"mode": ["hold"]}, "is not one of"),
    ("mode an object", "mode", {"mode": {"hold": True}}, "is not one of"),
    ("mode null", "mode", {"mode": None}, "None is not one of"),
    ("code as a value", "mode", {"mode": "__import__('pathlib').Path('PWNED').touch()"}, "is not one of"),
    ("format string", "mode", {"mode": "{0.__class__}"}, "is not one of"),
    ("a field outside the schema", "mode", {"mode": "hold", "junk": 1}, "unknown field 'junk'"),
]


@pytest.mark.parametrize("what, name, args, reason", WRONG, ids=[w[0] for w in WRONG])
def test_wrong_commands_are_refused_by_the_loop_with_a_reason_and_nothing_is_evaluated(
        cmd_zenoh, what, name, args, reason, tmp_path: Path, monkeypatch) -> None:
    client, keys, loop, srv = cmd_zenoh
    monkeypatch.chdir(tmp_path)
    drain(loop)
    r = send_command(client, keys, name, args, timeout_s=5.0)
    assert r["accepted"] is False and reason in r["reason"], r
    assert drain(loop) == [] and not (tmp_path / "PWNED").exists()


def test_a_bad_command_name_in_the_key_is_refused(cmd_zenoh) -> None:
    client, keys, loop, srv = cmd_zenoh
    r = raw_query(client, f"{keys.cmd_prefix}/mode/extra", b'{"mode": "hold"}', "application/json")
    assert r["accepted"] is False and "command name" in r["reason"] and drain(loop) == []


def test_a_command_flood_is_answered_one_reply_per_query(cmd_zenoh) -> None:
    client, keys, loop, srv = cmd_zenoh
    drain(loop)
    n = 400
    bodies = [({"mode": "hold"} if i % 4 == 0 else {"mode": "bad"}) if i % 2 == 0 else None for i in range(n)]
    pending = []
    for i, b in enumerate(bodies):           # all in flight at once: get() does not wait for the reply
        name = "mode" if b is not None else "stop"
        pending.append(client.get(keys.cmd(name), payload=zl.encode_json(b or {}), encoding=zl.JSON_ENCODING,
                                  timeout=20.0))
        if i % 50 == 0:
            drain(loop)
    replies = []
    for h in pending:
        rs = [r for r in h]
        assert len(rs) == 1 and rs[0].ok is not None
        replies.append(zl.decode_json(rs[0].ok.payload.to_bytes(), str(rs[0].ok.encoding)))
    assert len(replies) == n and all(isinstance(r.get("accepted"), bool) for r in replies)
    refused = Counter(r.get("reason", "")[:20] for r in replies if not r["accepted"])
    assert set(refused) <= {"busy", "mode: 'bad' is not o"}, refused
    assert all(r["accepted"] or r.get("reason") for r in replies)
    drain(loop)


# --------------------------------------------------------------------------- the whole system, one per module
# Tests below share one system (router, bus, rig, platform, gateway as processes), but none relies
# on another's leftovers (they pass in any order: pytest --reverse): each starts with ready() or
# ensure_compensating() and compares counters as before/after differences of what it injected.
from simulated_bus.mru_faults import fault_key  # noqa: E402
from simulated_bus.proc import python_cmd, run_process  # noqa: E402
from simulated_bus.system import PROCESS_ORDER, System, wait_for  # noqa: E402

START_S = 120.0          # a bound on one process's start-up (a loaded machine starts them slowly)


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
def system(tmp_path_factory) -> Iterator[System]:
    # the CAN-side input checks far above a loaded machine's stalls (a device silent after 200
    # cycles, no late-share check, device heartbeats every 500 ms): none of these tests is about
    # them (other_fault() below)
    s = System(tmp_path_factory.mktemp("faults_zenoh"), rig_name="fz", record_frames=False, watch_bus=False,
               control={"loop": {"missing_cycles_fault": 200, "late_share_fault": 1.0}}, rig_edit=_slow_heartbeats)
    with s:
        yield s


def mru_fault(s: System, **req) -> dict:
    """Set a fault on the platform simulator (``{}``: status) and return its reply."""
    r = s.operator.query(fault_key(s.keys.prefix), req)
    assert r.get("accepted") is True, r
    return r


def wait_fault_done(s: System, timeout_s: float = 30.0) -> None:
    """Bounded wait until a counted fault has run its course (the simulator is back to mode none)."""
    assert wait_for(lambda: mru_fault(s)["fault"]["mode"] == "none", timeout_s, 0.05)


def mru_safe_events(s: System, t_s: float) -> list[dict]:
    """safe_state events since ``t_s`` caused by the MRU feed (those the Zenoh faults may cause)."""
    return [h for h in s.operator.health_since(t_s, "safe_state") if h.get("fault_source") == "mru"]


def other_fault(s: System, t_s: float) -> bool:
    """True if a safe state since ``t_s`` had a cause outside this file's faults: a CAN-side
    check tripped by this shared VM's stalls (tests/test_faults_can.py's business)."""
    return any(h.get("fault_source") != "mru" for h in s.operator.health_since(t_s, "safe_state"))


def ready(s: System) -> None:
    """Every process running (a test that failed half-way may have left one stopped), no MRU
    fault set, and a state sample of the gateway running now received (not an earlier one's)."""
    for name in PROCESS_ORDER:
        if not s.alive(name):
            s.start_process(name, START_S)
    mru_fault(s, mode="none")
    state_now(s)


def ensure_compensating(s: System) -> None:
    ready(s)
    st = s.operator.last_state()
    if st.get("mode") != "compensate" or st.get("safe"):
        assert s.compensate()


def state_now(s: System, timeout_s: float = 30.0) -> dict:
    """A state sample the gateway published after this call by its own clock (time.time() on
    this machine): whatever it counted before the call is in it, however late its telemetry
    reaches this process on a loaded machine (a bounded wait)."""
    t, op = time.time(), s.operator

    def find() -> dict | None:
        with op.lock:
            return next((d for d in reversed(op.states) if d.get("t_s", 0.0) > t), None)

    assert wait_for(lambda: find() is not None, timeout_s), "no state from the gateway"
    return find()


def fresh(s: System, after_t_s: float = 0.0) -> bool:
    """The gateway's last state, published after ``after_t_s`` (its clock), has an MRU sample
    that is not stale (the feed is back: how young the sample is depends on the machine)."""
    st = s.operator.last_state()
    age = st.get("mru_age_s")
    return st.get("t_s", 0.0) > after_t_s and age is not None and age < s.control["mru"]["stale_s"]


def states_since(s: System, t_s: float) -> list[dict]:
    with s.operator.lock:
        return [d for d in s.operator.states if d["_rx_s"] >= t_s]


def test_sys_fault_channel_validates_requests(system: System) -> None:
    ready(system)
    r = system.operator.query(fault_key(system.keys.prefix), {"mode": "melt"})
    assert r["accepted"] is False and "mru_fault.mode" in r["reason"]
    r = system.operator.query(fault_key(system.keys.prefix), {"mode": "jump", "offset": "1; rm -rf /"})
    assert r["accepted"] is False and "mru_fault.offset" in r["reason"]
    st = mru_fault(system)
    assert st["fault"]["mode"] == "none" and st["stats"]["emitted"] > 0 and st["source"].startswith("stewart-")


def counters(st: dict) -> Counter:
    """The gateway's MRU counters from a state sample: rejections by reason, plus undecodable."""
    c = Counter(st["mru_filter"]["rejected"])
    c["undecodable"] = st["mru_undecodable"]
    return c


def test_sys_isolated_bad_samples_leave_compensation_running(system: System) -> None:
    s = system
    ready(s)
    assert s.compensate()
    t0 = time.time()
    before = counters(state_now(s))
    for req in ({"mode": "nan", "count": 3}, {"mode": "inf", "count": 3}, {"mode": "jump", "offset": 0.05},
                {"mode": "repeat", "count": 5}, {"mode": "backwards", "count": 5}, {"mode": "not_json", "count": 3},
                {"mode": "wrong_encoding", "count": 3}, {"mode": "stall", "duration_s": 0.05}):
        mru_fault(s, **req)
        wait_fault_done(s)
    expected = Counter({"nonfinite": 3, "jump": 1, "sequence": 10, "undecodable": 9})   # NaN token, garbage, text/plain
    assert wait_for(lambda: counters(s.operator.last_state()) - before == expected, 30.0), \
        counters(s.operator.last_state()) - before
    st = s.operator.last_state()
    assert mru_safe_events(s, t0) == []
    assert other_fault(s, t0) or (st["mode"] == "compensate" and not st["safe"]), st.get("faults")
    seen = states_since(s, t0)
    assert len(seen) > 10
    assert all(d["mru"]["heave_m"] is not None and None not in d["u_cmd"] for d in seen)   # no NaN got through


def test_sys_a_stalled_feed_in_compensate_is_the_safe_state_latched_until_reset(system: System) -> None:
    s = system
    ensure_compensating(s)
    t0 = time.time()
    mru_fault(s, mode="stall", duration_s=1.0)
    assert wait_for(lambda: mru_safe_events(s, t0) or other_fault(s, t0), 30.0)
    if not other_fault(s, t0):
        ev = s.operator.health_since(t0, "safe_state")[0]
        assert ev["fault_kind"] == "mru_stale" and ev["fault"].startswith("mru: feed stale"), ev
    assert wait_for(lambda: s.operator.health_since(t0, "safe_state_confirmed"), 30.0)   # valves neutral on the bus
    confirmed = s.operator.health_since(t0, "safe_state_confirmed")[0]
    wait_fault_done(s)                                                # the feed resumes by itself
    assert wait_for(lambda: fresh(s, confirmed["t_s"]), 30.0)
    st = s.operator.last_state()
    assert st["safe"] is True and st["mode"] == "idle"               # latched although the feed is back
    assert s.operator.command("mode", mode="compensate")["accepted"] is False
    assert s.compensate()                                             # reset, then compensation resumes


def test_sys_a_stopped_feed_refuses_compensate_and_hold_carries_on(system: System) -> None:
    s = system
    ensure_compensating(s)                                  # not latched: hold is accepted
    assert s.operator.command("mode", mode="hold")["accepted"]
    assert wait_for(lambda: s.operator.last_state().get("mode") == "hold")
    t0 = time.time()
    mru_fault(s, mode="stop")
    try:
        assert wait_for(lambda: (s.operator.last_state().get("mru_age_s") or 0.0) > 0.5, 30.0)
        r = s.operator.command("mode", mode="compensate")
        assert r["accepted"] is False
        assert r["reason"] == "no fresh MRU sample: compensation needs the feed" or other_fault(s, t0), r
        st = s.operator.last_state()
        assert mru_safe_events(s, t0) == []
        assert other_fault(s, t0) or (st["mode"] == "hold" and not st["safe"]), st.get("faults")
    finally:
        mru_fault(s, mode="none")
    assert s.compensate()


def test_sys_a_second_platform_process_on_the_key_does_not_disturb_compensation(system: System) -> None:
    s = system
    ensure_compensating(s)
    t0 = time.time()
    cmd = python_cmd("-m", "hil", "platform", "--epoch", repr(s.epoch - 100.0), "--config", str(s.config_path),
                     "--zenoh-port", str(s.zenoh_port), "--rig-name", s.rig_name)
    locked = s.operator.last_state()["mru_filter"]["source"]
    with run_process(cmd, r"hil platform: publishing", 60.0) as second:
        other = f"stewart-{second.pid}"
        assert wait_for(lambda: s.operator.last_state()["mru_filter"]["intruders"].get(other, 0) > 50, 30.0)
        assert second.alive()
    st = s.operator.last_state()
    assert other_fault(s, t0) or (st["mode"] == "compensate" and not st["safe"]), st.get("faults")
    assert st["mru_filter"]["source"] == locked and locked.startswith("stewart-")
    assert mru_safe_events(s, t0) == []
    assert wait_for(lambda: s.operator.health_since(t0, "mru_second_source"), 30.0)   # its own publisher
    ev = s.operator.health_since(t0, "mru_second_source")
    assert [(e["locked"], e["other"]) for e in ev] == [(locked, other)]


def test_sys_zenoh_router_restart_pauses_telemetry_not_the_loop(system: System) -> None:
    s = system
    op = s.operator
    ensure_compensating(s)                                  # not latched: hold is accepted
    assert op.command("mode", mode="hold")["accepted"]
    assert wait_for(lambda: op.last_state().get("mode") == "hold")
    before = op.last_state()
    s.kill("router")
    t_kill = time.time()
    time.sleep(1.0)                                      # Zenoh is gone: no telemetry, no MRU, no commands
    gap = [d for d in states_since(s, t_kill) if d["t_s"] > t_kill]   # published after the router died
    s.start_process("router", START_S)
    t_back = time.time()
    def published_since_back() -> list[dict]:
        return [d for d in states_since(s, t_back) if d["t_s"] > t_back]

    assert wait_for(lambda: len(published_since_back()) > 5, 30.0), "telemetry did not resume"
    after = published_since_back()[-1]
    assert gap == []                                     # telemetry paused while the router was away
    assert not any(r["source"] == "mru" for r in after["fault_records"]), after["faults"]     # hold needs no MRU
    # a CAN-side safe state while Zenoh was away: its health event went nowhere, its record is in the state
    other = other_fault(s, before["t_s"]) or any(r["source"] != "mru" for r in after["fault_records"])
    assert other or (after["mode"] == "hold" and not after["safe"]), after["faults"]
    dc = after["loop"]["cycles"] - before["loop"]["cycles"]
    assert dc > 0, dc                                    # the loop kept cycling through the outage
    assert wait_for(lambda: fresh(s, t_back), 30.0)   # the MRU session is back
    assert wait_for(lambda: op.tracker and op.tracker[-1]["_rx_s"] > t_back, 30.0)   # the rig's too
    assert wait_for(lambda: op.alive and op.alive[-1] is True, 30.0)
    assert wait_for(lambda: op.accepts("reset"), 30.0, 0.2)   # commands answered again
    assert s.compensate()


def test_sys_a_command_flood_is_answered_and_the_loop_keeps_its_state(system: System) -> None:
    s = system
    op = s.operator
    ensure_compensating(s)
    t0 = time.time()
    assert wait_for(lambda: op.last_state().get("t_s", 0.0) > t0 + 0.1, 30.0)   # counts after every earlier command
    c0 = op.last_state()["cmd"]
    n = 300
    pending = []
    for i in range(n):
        body = {"mode": "compensate"} if i % 3 == 0 else ({"mode": "bad"} if i % 3 == 1 else {"mode": 7})
        pending.append(op.session.get(op.keys.cmd("mode"), payload=zl.encode_json(body), encoding=zl.JSON_ENCODING,
                                      timeout=30.0))
    replies = []
    for h in pending:
        rs = [r for r in h]
        assert len(rs) == 1 and rs[0].ok is not None
        replies.append(zl.decode_json(rs[0].ok.payload.to_bytes(), str(rs[0].ok.encoding)))
    assert len(replies) == n
    assert all(r["accepted"] is True or r["reason"] == "busy" or "is not one of" in r["reason"] for r in replies)
    st = op.last_state()
    assert other_fault(s, t0) or (st["mode"] == "compensate" and not st["safe"]), st.get("faults")
    assert mru_safe_events(s, t0) == []
    busy = sum(r.get("reason") == "busy" for r in replies)

    def counted() -> dict:
        c = op.last_state()["cmd"]
        return {k: c[k] - c0[k] for k in ("received", "busy", "handled", "reply_errors")}

    want = {"received": n, "busy": busy, "handled": n - busy, "reply_errors": 0}
    assert wait_for(lambda: counted() == want, 30.0), (counted(), want)   # one state sample holds them all


@pytest.mark.parametrize("what, name, payload, encoding, reason", MALFORMED[:5] + MALFORMED[6:],
                         ids=[m[0] for m in MALFORMED[:5] + MALFORMED[6:]])
def test_sys_malformed_commands_to_the_gateway_are_refused(system: System, what, name, payload, encoding,
                                                           reason) -> None:
    ready(system)
    op = system.operator
    c0 = op.last_state()["cmd"]
    r = raw_query(op.session, op.keys.cmd(name), payload, encoding)
    assert r["accepted"] is False and reason.lower() in r["reason"].lower(), r
    assert wait_for(lambda: op.last_state()["cmd"]["malformed"] == c0["malformed"] + 1, 30.0)
    assert op.last_state()["cmd"]["handled"] == c0["handled"]          # it never reached the loop


def test_sys_a_restarted_mru_sequence_is_taken_afresh_after_resync_s(system: System) -> None:
    s = system
    ensure_compensating(s)                                  # not latched: hold is accepted
    assert s.operator.command("mode", mode="hold")["accepted"]
    t0 = time.time()
    st0 = state_now(s)
    resyncs = st0["mru_filter"]["resyncs"]
    seq0 = st0["mru_filter"]["rejected"].get("sequence", 0)
    mru_fault(s, mode="seq_reset")                          # the MRU "reboots": seq counts from 1 again
    assert wait_for(lambda: s.operator.health_since(t0, "mru_resync"), 30.0)
    assert s.operator.health_since(t0, "mru_resync")[0]["detail"].startswith("nothing accepted for")
    assert wait_for(lambda: s.operator.last_state()["mru_filter"]["resyncs"] == resyncs + 1, 30.0)
    assert wait_for(lambda: fresh(s, t0), 30.0)
    assert s.operator.last_state()["mru_filter"]["rejected"].get("sequence", 0) > seq0   # the lockout's samples


def test_sys_the_gateway_counted_every_rejection_by_reason(system: System) -> None:
    """The gateway's exit summary against what this test injected: MRU samples rejected by
    reason and undecodable ones, malformed commands, each as a difference from its counters
    before; then the gateway is started again for the next test."""
    s = system
    op = s.operator
    ensure_compensating(s)
    before = state_now(s)
    for req in ({"mode": "inf", "count": 3}, {"mode": "jump", "offset": 0.05}, {"mode": "not_json", "count": 2}):
        mru_fault(s, **req)
        wait_fault_done(s)
    for name, payload in (("mode", b"{not json"), ("mode", b'["hold"]')):
        assert raw_query(op.session, op.keys.cmd(name), payload, "application/json")["accepted"] is False
    expected = Counter({"nonfinite": 3, "jump": 1, "undecodable": 2})    # inf as valid JSON; garbage bytes
    assert wait_for(lambda: counters(op.last_state()) - counters(before) == expected, 30.0), \
        counters(op.last_state()) - counters(before)
    assert wait_for(lambda: op.last_state()["cmd"]["malformed"] - before["cmd"]["malformed"] == 2, 30.0)
    try:
        assert s.stop_process("gateway") == 0
        summary = s.gateway_summary()
        assert summary is not None
        got = Counter(summary["mru_rejected"])
        got["undecodable"] = summary["mru_undecodable"]
        assert got - counters(before) == expected, got - counters(before)
        assert summary["mru_accepted"] > before["mru_filter"]["accepted"], summary["mru_accepted"]
        assert summary["cmd"]["malformed"] - before["cmd"]["malformed"] == 2, summary["cmd"]
        assert summary["cmd"]["received"] > before["cmd"]["received"] and summary["cycles"] > before["loop"]["cycles"]
    finally:
        if not s.alive("gateway"):
            s.start_process("gateway", START_S)
