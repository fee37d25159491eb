"""Fault injection, CAN side: the fault layer of the virtual bus (simulated_bus.faults) and
the simulated rig (simulated_bus.rig_faults), and what of the gateway's designed reaction
(docs/faults.md) needs real processes to be shown.

The reaction to each CAN-side fault (a silent sensor, all TPDOs of an id dropped, a share
dropped, late TPDOs, a wrong DLC, garbage of the wrong length, an unknown-id flood, a valve
EMCY, a valve reset, another master, the gateway's bus lost, a silent valve, recovery by
reset and compensate) is judged exactly, cycle by cycle, in virtual time in
tests/test_sim_faults.py: the whole product on one simulated clock, nothing there depends
on this machine's speed. Its timing figures on real processes are bench/faults.py's.

Here, first the fault layer itself, in-process (validation, seeded drops, delays, DLC
rewrites, injections through a real server). Then one whole system (simulated_bus.system:
router, bus, rig, platform, gateway as processes) shared by the module, for what only real
processes show: the fault channels refuse bad commands, the passive listener and the
gateway count every frame injected and nothing is lost unaccounted, the gateway's frame
recording holds every frame it received, the bus process killed and restarted (the rig
reconnects by itself, the gateway reopens the bus, the safe state stays latched until
``reset``), the gateway SIGKILLed (the valves go neutral by their own watchdogs).

Each test asserts only what no machine speed changes: it started, connected, frames and
commands went through and were counted, and it ended in the designed state (the safe
state entered and confirmed, the valves in FAULT_HOLD, compensating again after
``reset``), never how fast, at what rate or in what share of cycles. Waits are bounded
polls with generous timeouts. The system's input checks are set far above any stall of
a loaded machine (none of these tests is about an input going silent), so that a stall
does not put the system in the safe state under a test.

No test relies on another's leftovers (they pass in any order: ``pytest --reverse``):
each one first brings the system back to "every process running, no bus rule, no silent
device" (:func:`_ready`, and compensating where the test needs it: :func:`_compensating`)
and compares counters as before/after differences.
"""

from __future__ import annotations

import contextlib
import math
import re
import time

import can
import pytest

from devices.socketcand import SocketcandBus
from simulated_bus.faults import BusFaults, send_bus_fault
from simulated_bus.proc import local_ports
from simulated_bus.system import PROCESS_ORDER, System, wait_for
from simulated_bus.vbus import VirtualBusServer

RIG = "fcan"
START_S = 120.0          # a bound on one process's start-up (a loaded machine starts them slowly)
ENC1, PRESS1 = 0x18B, 0x18E
POT3 = 0x18D
EMCY_SETPOINT, EMCY_HEARTBEAT = 0x8250, 0x8130

#: the module's system: input checks far above any stall of a loaded machine (a device
#: silent after 200 cycles, 2 s at RATE_HZ, no late-share check, the MRU stale after 0.8 s)
CONTROL = {"loop": {"missing_cycles_fault": 200, "late_share_fault": 1.0}, "mru": {"stale_s": 0.8}}
#: the SYNC and control rate of the module's system: what these tests show does not depend on it,
#: and a fifth of the product's 500 Hz leaves the processes a fifth of the work (the product's
#: rate is the virtual-time tests' and bench/faults.py's)
RATE_HZ = 100.0


# --------------------------------------------------------------------------- the fault layer in-process
def test_bus_fault_commands_are_validated_naming_the_field():
    f = BusFaults()
    ch = ("vcan0",)
    for cmd, field in (({"op": "explode"}, "op"), ({"op": "drop"}, "cob_id"),
                       ({"op": "drop", "cob_id": 0x800}, "cob_id"), ({"op": "drop", "cob_id": 1, "share": 2}, "share"),
                       ({"op": "delay", "cob_id": 1, "delay_ms": -1}, "delay_ms"),
                       ({"op": "dlc", "cob_id": 1, "dlc": 9}, "dlc"), ({"op": "dlc", "cob_id": True, "dlc": 1}, "cob_id"),
                       ({"op": "flood", "id_min": 5, "id_max": 4}, "id_max"),
                       ({"op": "drop", "cob_id": 1, "junk": 1}, "junk"), ({"op": "list", "channel": "can9"}, "channel"),
                       ([1, 2], "command")):
        ans = f.command(cmd, ch, 0.0)
        assert ans["ok"] is False and ans["error"].startswith(field), (cmd, ans)
    assert f.refused == 11 and not f.active
    assert f.command({"op": "drop", "cob_id": 0x18B, "share": 0.25, "seed": 3}, ch, 0.0)["ok"]
    assert f.active and f.filter("vcan0", 0x18C, b"00", 0.0) == (0.0, b"00")     # other ids untouched


def test_seeded_drops_delays_and_dlc_rewrites_are_deterministic():
    def run() -> list:
        f = BusFaults()
        f.command({"op": "drop", "cob_id": 0x18B, "share": 0.3, "seed": 7}, ("vcan0",), 0.0)
        return [f.filter("vcan0", 0x18B, b"01020304", 1.0) is None for _ in range(1000)]
    a, b = run(), run()
    assert a == b and 250 < sum(a) < 350
    f = BusFaults()
    f.command({"op": "dlc", "cob_id": 0x18B, "dlc": 2}, ("vcan0",), 0.0)
    f.command({"op": "delay", "cob_id": 0x18B, "delay_ms": 5.0}, ("vcan0",), 0.0)
    assert f.filter("vcan0", 0x18B, b"01020304", 10.0) == (10.005, b"0102")
    f.command({"op": "dlc", "cob_id": 0x18D, "dlc": 4}, ("vcan0",), 0.0)
    assert f.filter("vcan0", 0x18D, b"AB", 0.0) == (0.0, b"AB000000")
    assert f.command({"op": "clear"}, ("vcan0",), 0.0)["ok"] and not f.active


def test_a_delay_before_the_next_sync_follows_the_sync_period():
    """before_sync_ms: each frame is held until that long before the SYNC after it (predicted
    from the SYNCs the bus carried), whenever in the cycle it came; plain delay_ms until two
    SYNCs were seen; a skipped cycle (an interval over 1.5 periods) does not stretch the period."""
    f = BusFaults()
    ch = ("vcan0",)
    assert not f.command({"op": "delay", "cob_id": POT3, "sync_cob_id": 0x80}, ch, 0.0)["ok"]      # only with before_sync_ms
    assert not f.command({"op": "delay", "cob_id": 0x80, "before_sync_ms": 0.1}, ch, 0.0)["ok"]    # the SYNC itself
    assert f.command({"op": "delay", "cob_id": POT3, "before_sync_ms": 0.15, "delay_ms": 1.0}, ch, 0.0)["ok"]
    assert f.filter("vcan0", POT3, b"01", 5.0) == pytest.approx((5.001, b"01"))        # no SYNC seen yet
    for k in range(5):
        assert f.filter("vcan0", 0x080, b"", 10.0 + 0.002 * k) == (0.0, b"")            # SYNCs pass untouched
    last = 10.008
    for after_s in (0.0003, 0.0011, 0.0018):                    # early, mid-cycle, just before the SYNC is due
        due, data = f.filter("vcan0", POT3, b"01", last + after_s)
        assert data == b"01" and due == pytest.approx(last + 0.002 - 0.00015)
    due, _ = f.filter("vcan0", POT3, b"01", last + 0.00190)     # inside the last 0.15 ms: before the one after
    assert due == pytest.approx(last + 0.004 - 0.00015)
    f.filter("vcan0", 0x080, b"", last + 0.006)                 # two cycles skipped: the period stays 2 ms
    due, _ = f.filter("vcan0", POT3, b"01", last + 0.0065)
    assert due == pytest.approx(last + 0.008 - 0.00015)
    rule = f.command({"op": "list"}, ch, 0.0)["rules"][0]
    assert rule["before_sync_ms"] == pytest.approx(0.15) and rule["delayed"] == 6



def test_a_late_sync_does_not_push_the_held_frames_past_the_next_one():
    """before_sync_ms predicts the next SYNC on the master's deadline grid: a SYNC that reached
    the bus 0.8 ms late (a stalled loop or hop, 40 % of this 2 ms period) leaves the held frame
    due 0.15 ms before the next grid point, not 0.15 ms before the late SYNC plus a period,
    which would be after the next SYNC (the frame then that cycle's input: no fault)."""
    f = BusFaults()
    ch = ("vcan0",)
    assert f.command({"op": "delay", "cob_id": POT3, "before_sync_ms": 0.15}, ch, 0.0)["ok"]
    for k in range(20):
        f.filter("vcan0", 0x080, b"", 10.0 + 0.002 * k)                  # on the grid, up to 10.038
    f.filter("vcan0", 0x080, b"", 10.040 + 0.0008)                      # 0.8 ms late
    due, _ = f.filter("vcan0", POT3, b"01", 10.040 + 0.0011)
    assert due < 10.042 and due == pytest.approx(10.042 - 0.00015, abs=1e-4), due

def test_injections_through_a_running_server():
    """Drop, delay, DLC, garbage and flood as a receiver on the real server sees them."""
    with VirtualBusServer(port=0) as srv:
        tx = SocketcandBus(port=srv.port)
        rx = SocketcandBus(port=srv.port)
        try:
            time.sleep(0.1)                                    # past the server's hold after rawmode
            assert send_bus_fault("127.0.0.1", srv.port, {"op": "drop", "cob_id": 0x101})["ok"]
            assert send_bus_fault("127.0.0.1", srv.port, {"op": "dlc", "cob_id": 0x102, "dlc": 1})["ok"]
            assert send_bus_fault("127.0.0.1", srv.port, {"op": "delay", "cob_id": 0x103, "delay_ms": 20})["ok"]
            for cob in (0x101, 0x102, 0x103, 0x104):
                tx.send(can.Message(arbitration_id=cob, data=b"\x11\x22\x33", is_extended_id=False))
            got = {}
            end = time.monotonic() + 5.0
            while len(got) < 3 and time.monotonic() < end:
                m = rx.recv(0.2)
                if m is not None:
                    got[m.arbitration_id] = bytes(m.data)
            assert got == {0x102: b"\x11", 0x103: b"\x11\x22\x33", 0x104: b"\x11\x22\x33"}
            ans = send_bus_fault("127.0.0.1", srv.port, {"op": "garbage", "cob_id": 0x105, "count": 20,
                                                          "rate_hz": 1000, "dlc": "random", "seed": 1})
            assert ans["ok"]
            assert send_bus_fault("127.0.0.1", srv.port, {"op": "flood", "rate_hz": 2000, "duration_s": 0.1})["ok"]
            ids: list[int] = []
            end = time.monotonic() + 30.0

            def running() -> bool:            # an injection still sending, or its frames not all here
                return any(srv.faults.injections.values()) or len(ids) < srv.faults.injected

            while time.monotonic() < end and running():
                m = rx.recv(0.2)
                if m is not None:
                    ids.append(m.arbitration_id)
            assert ids.count(0x105) == 20
            flood = [i for i in ids if i != 0x105]
            assert len(flood) >= 150 and all(0x480 <= i <= 0x4FF for i in flood)
            bad = send_bus_fault("127.0.0.1", srv.port, {"op": "drop", "cob_id": "0x18B"})
            assert bad["ok"] is False and bad["error"].startswith("cob_id")
            st = srv.stats()
            assert st["faults"]["injected"] == 20 + len(flood) and st["faults"]["refused"] == 1
            assert srv.running
        finally:
            tx.shutdown()
            rx.shutdown()


# --------------------------------------------------------------------------- the whole system
def _rig_text(text: str) -> str:
    """The rig file of the module's system. valve3 watches only the master heartbeat (no
    setpoint watchdog): a killed gateway proves the consumer alone. valve1 and valve2
    consume it after 5 s, their setpoint watchdog after 1 s comes first by far (which
    watchdog fired is told by the EMCY code). The devices' heartbeats every 500 ms (the
    gateway calls one silent after three periods): watchdogs far above a loaded machine's
    stalls, which are not what these tests are about. The gateway at RATE_HZ."""
    head, _, tail = text.partition("[devices.valve3]")
    n_hb = head.count("consumer_heartbeat_ms = 600")
    assert n_hb == 2, f"rig file: {n_hb} valves before valve3 with consumer_heartbeat_ms = 600, not 2"
    n_sp = head.count("setpoint_timeout_ms = 400")
    assert n_sp == 2, f"rig file: {n_sp} valves before valve3 with setpoint_timeout_ms = 400, not 2"
    head = head.replace("consumer_heartbeat_ms = 600", "consumer_heartbeat_ms = 5000")
    head = head.replace("setpoint_timeout_ms = 400", "setpoint_timeout_ms = 1000")
    assert "setpoint_timeout_ms = 400" in tail and "consumer_heartbeat_ms = 600" in tail, "rig file: valve3"
    tail = tail.replace("setpoint_timeout_ms = 400", "setpoint_timeout_ms = 0", 1)
    tail = tail.replace("consumer_heartbeat_ms = 600", "consumer_heartbeat_ms = 1500", 1)
    text, n = re.subn(r"(?m)^heartbeat_ms = 100\b", "heartbeat_ms = 500", head + "[devices.valve3]" + tail)
    assert n == 7, f"rig file: {n} device heartbeats at 100 ms, not 7"
    text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {RATE_HZ!r}", text, count=1)
    assert n == 1, "rig file: no gateway.rate_hz"
    return text


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    s = System(tmp_path_factory.mktemp("faults_can"), RIG, tolerant=True, control=CONTROL, rig_edit=_rig_text)
    with s:
        yield s
    for name, p in s.procs.items():
        assert not p.alive(), f"{name} still running"


def _ready(s: System) -> None:
    """Every process running (a test that failed half-way may have left one stopped), no bus
    rule or injection, no silent device in the rig, a state from the gateway running now."""
    for name in PROCESS_ORDER:
        if not s.alive(name):
            s.start_process(name, START_S)
    assert s.bus_fault({"op": "clear"})["ok"]
    st: dict = {}

    def link_up() -> bool:
        nonlocal st
        with contextlib.suppress(TimeoutError):
            st = s.rig_fault({"op": "status"})
        return bool(st.get("link_up"))

    assert wait_for(link_up, 30.0, 0.2), st
    for dev, node in st["nodes"].items():
        if node["silent"] or node["silent_heartbeat"]:
            assert s.rig_fault({"op": "resume", "device": dev})["ok"]
    assert s.wait_state(lambda st: True, time.time(), 30.0), "no state from the gateway"


def _compensating(s: System) -> float:
    """The system ready (:func:`_ready`), compensating, not safe, no safe state for 100
    cycles; returns time.time() (a precondition, not a judgement: tried three times)."""
    _ready(s)
    for _ in range(3):
        assert s.compensate(30.0), s.operator.last_state().get("faults")
        t = time.time()
        _run_cycles(s, 100)
        if _no_safe_since(s, t):  # the state as well: its sample can come before the event
            return time.time()
    raise AssertionError(f"no stable compensation: {s.operator.health_since(t)}")


def _safe_event(s: System, t0: float, timeout_s: float = 30.0) -> dict:
    assert wait_for(lambda: s.operator.health_since(t0, "safe_state"), timeout_s), s.operator.health_since(t0)
    return s.operator.health_since(t0, "safe_state")[0]


def _cycles(s: System) -> int:
    return s.operator.last_state().get("loop", {}).get("cycles", 0)


def _run_cycles(s: System, n: int, timeout_s: float = 60.0) -> int:
    """Wait until the gateway ran ``n`` more cycles; returns the cycles done meanwhile."""
    c0 = _cycles(s)
    assert wait_for(lambda: _cycles(s) >= c0 + n, timeout_s), (c0, _cycles(s))
    return _cycles(s) - c0


def _no_safe_since(s: System, t0: float) -> bool:
    return not s.operator.health_since(t0, "safe_state") and not s.operator.last_state().get("safe")


def _gateway_bus(s: System) -> dict:
    """The gateway's receive counters as its telemetry last published them (hil.gateway.process)."""
    return s.operator.last_state().get("bus") or {}


def _gateway_port(s: System) -> int:
    """The local port of the running gateway's bus connection (it changes when the bus is reopened)."""
    ports = local_ports(s.procs["gateway"].pid, s.bus_port)
    assert ports, "the gateway has no connection to the bus"
    return ports[0]


def _gateway_client(st: dict, port: int) -> dict:
    """The bus server's record of the gateway's connection (open or closed) on local ``port``."""
    rows = [c for c in (*st["closed_clients"], *st["clients"]) if c["peer"].endswith(f":{port}")]
    assert rows, (port, st["clients"], st["closed_clients"])
    return rows[-1]


def _injections_done(s: System, timeout_s: float = 30.0) -> None:
    assert wait_for(lambda: not s.bus_fault({"op": "list"})["injections"], timeout_s)


def test_fault_channels_refuse_bad_commands(system):
    s = system
    _ready(s)
    ans = s.bus_fault({"op": "delay", "cob_id": ENC1})
    assert ans == {"ok": False, "error": "delay_ms: required"}
    for cmd, field in (({"op": "silent", "device": "encoder9"}, "device"), ({"op": "launch"}, "op"),
                       ({"op": "silent", "device": "encoder1", "what": "some"}, "what"),
                       ({"op": "emcy", "device": "valve1", "code": 70000}, "code")):
        ans = s.rig_fault(cmd)
        assert ans["ok"] is False and ans["error"].startswith(field), (cmd, ans)
    st = s.rig_fault({"op": "status"})
    assert st["ok"] and st["link_up"] and all(n["nmt"] == "OPERATIONAL" for n in st["nodes"].values())
    assert not any(n["silent"] or n["silent_heartbeat"] for n in st["nodes"].values())   # nothing was applied
    assert s.bus_fault({"op": "list"})["rules"] == []              # the refused commands left nothing


def test_counts_and_nothing_lost(system):
    """The gateway's counters against the bus's for frames this test injects (garbage on a
    known id, a flood of unknown ids), telemetry received against the gateway's cycle count
    and its own count of lost samples, the passive listener against the bus server. Every
    frame is either received and counted or counted as dropped by the bus (how many the bus
    has to drop for a slow reader depends on the machine; that they are counted does not)."""
    s = system
    op, w = s.operator, s.watch
    _ready(s)
    port = _gateway_port(s)
    st0 = s.bus_stats()
    gw0, inj0, drops0 = _gateway_bus(s), st0["faults"]["injected"], _gateway_client(st0, port)["drops"]
    assert s.bus_fault({"op": "garbage", "cob_id": PRESS1, "count": 100, "rate_hz": 500, "dlc": 3, "seed": 9})["ok"]
    assert s.bus_fault({"op": "flood", "rate_hz": 1000, "duration_s": 0.5, "seed": 4})["ok"]
    _injections_done(s)
    flood = s.bus_stats()["faults"]["injected"] - inj0 - 100
    assert flood > 0
    _run_cycles(s, 50)
    st = s.bus_stats()
    me = next(c for c in st["clients"] if c["peer"].endswith(f":{w.local_port}"))
    assert wait_for(lambda: w.frames >= me["frames_out"], 30.0), (w.frames, me)   # all queued for it arrived
    assert w.malformed == 0
    try:
        assert s.stop_process("gateway") == 0
        dropped = _gateway_client(s.bus_stats(), port)["drops"] - drops0   # frames the bus could not queue for it
        bus = s.gateway_summary()["bus"]
        bad, unknown = bus["bad_frames"] - gw0["bad_frames"], bus["unknown_ids"] - gw0["unknown_ids"]
        # the garbage (DLC 3 on a DLC 8 TPDO) and the flood: every one counted, less what the bus dropped
        assert 100 - dropped <= bad <= 100, (bad, dropped)
        assert flood - dropped <= unknown <= flood, (unknown, flood, dropped)
        assert bad + unknown >= 100 + flood - dropped, (bad, unknown, flood, dropped)
        with op.lock:
            states = [d for d in op.states if d.get("loop")]
        runs, cur = [], []
        for d in states:                                                  # split at a gateway restart
            if cur and d["loop"]["cycles"] < cur[-1]["loop"]["cycles"]:
                runs.append(cur)
                cur = []
            cur.append(d)
        runs.append(cur)
        last = runs[-1]
        assert len(last) >= 2, len(last)
        decim = min(b["loop"]["cycles"] - a["loop"]["cycles"] for a, b in zip(last, last[1:]))   # loop / telemetry rate
        published = (last[-1]["loop"]["cycles"] - last[0]["loop"]["cycles"]) // decim + 1
        lost = s.gateway_summary()["telemetry_lost"]["state"]
        # every sample missing here is one the gateway counted as lost (dropped or not sent)
        assert published - len(last) <= lost["dropped"] + lost["errors"], (len(last), published, lost)
    finally:
        if not s.alive("gateway"):
            s.start_process("gateway", START_S)


def test_the_frame_recording_holds_every_frame_the_gateway_received(system):
    """The gateway's .blf against its own receive count and what the bus queued for it, for
    a gateway run of this test's own (one bus connection, one recording): every frame the
    gateway counted as received up to its exit summary is in the recording, and the
    recording holds no frame the bus did not queue for it. (Frames the bus queued after
    the gateway's last read were in flight when it stopped: how many is the machine's.)"""
    s = system
    _ready(s)
    s.restart("gateway")
    _ready(s)
    _run_cycles(s, 100)
    try:
        assert s.stop_process("gateway") == 0
        port, path = s.gateway_bus_ports[-1], s.recordings[-1]       # its client port, updated at the stop
        gw = _gateway_client(s.bus_stats(), port)
        counted = s.gateway_summary()["bus"]["frames"]                 # every frame it received, at its summary
        own = {0x000, 0x080, 0x701, 0x215, 0x216, 0x217, *range(0x600, 0x680)}
        received = sum(1 for m in can.BLFReader(str(path)) if m.arbitration_id not in own)
        assert counted > 100, counted                                    # frames of the 100 cycles at least
        assert counted <= received <= gw["frames_out"], (counted, received, gw["frames_out"])
    finally:
        if not s.alive("gateway"):
            s.start_process("gateway", START_S)


def test_the_bus_killed_and_restarted(system):
    """The loop survives the bus; the rig reconnects by itself, the gateway reopens the bus;
    the safe state stays latched until ``reset``. Then compensation resumes: the valves'
    FAULT_HOLD (setpoint timeout while the bus was down) is reset by the gateway's
    fault-reset edge on the operator's reset."""
    s = system
    t0 = _compensating(s)
    reconnects0 = s.rig_fault({"op": "status"})["reconnects"]
    connections0 = s.watch.connections
    t_kill = s.kill("bus")
    ev = _safe_event(s, t0)
    assert (ev["fault_kind"], ev["fault_source"]) == ("bus_lost", "vcan0"), ev
    assert ev["fault"].startswith("bus vcan0: connection lost"), ev
    assert wait_for(lambda: s.operator.health_since(t_kill, "bus_lost"), 30.0)
    n = _cycles(s)
    assert wait_for(lambda: _cycles(s) > n + 100, 30.0)              # the loop and its Zenoh side go on
    s.start_process("bus", START_S)                                            # same port
    assert wait_for(lambda: s.rig_fault({"op": "status"})["reconnects"] > reconnects0, 30.0)   # the rig by itself
    assert wait_for(lambda: s.operator.health_since(t_kill, "bus_back"), 30.0)
    assert wait_for(lambda: s.watch.connections > connections0, 30.0)
    st = s.rig_fault({"op": "status"})
    assert st["link_up"] and all(n["nmt"] == "OPERATIONAL" for n in st["nodes"].values())
    assert s.operator.last_state().get("safe") is True                # latched until reset
    assert s.operator.command("mode", mode="hold")["accepted"] is False
    assert s.compensate(30.0), s.operator.last_state().get("faults")


def test_gateway_sigkill_valves_go_neutral_by_their_own_watchdogs(system):
    """valve1/2: setpoint watchdog (EMCY 0x8250, far shorter than their consumer heartbeat
    time); valve3 (no setpoint watchdog here): the master heartbeat consumer (EMCY 0x8130).
    Then the restarted gateway's start-up resets the valves' FAULT_HOLD and compensation
    resumes."""
    s = system
    _compensating(s)                       # valves ACTIVE: their setpoint watchdog armed
    t_kill = s.kill("gateway")
    try:
        assert wait_for(lambda: s.watch.emcy_since(t_kill, EMCY_HEARTBEAT), 30.0)
        assert wait_for(lambda: len({f.cob_id for f in s.watch.emcy_since(t_kill, EMCY_SETPOINT)}) == 2, 30.0)
        st = s.rig_fault({"op": "status"})["nodes"]
        assert [st[v]["state"] for v in ("valve1", "valve2", "valve3")] == ["FAULT_HOLD"] * 3
        assert st["valve3"]["hb_lost"] is True and st["valve3"]["emcy_sent"][-1] == EMCY_HEARTBEAT
        assert st["valve1"]["emcy_sent"][-1] == EMCY_SETPOINT and st["valve2"]["emcy_sent"][-1] == EMCY_SETPOINT
        assert {f.cob_id for f in s.watch.emcy_since(t_kill, EMCY_HEARTBEAT)} == {0x97}
        assert {f.cob_id for f in s.watch.emcy_since(t_kill, EMCY_SETPOINT)} == {0x95, 0x96}
        t = time.time()
        assert wait_for(lambda: [d for d in s.operator.tracker_between(t, math.inf)
                                 if all(abs(u) < 0.01 for u in d["spool"])], 30.0)       # spools neutral in the rig
    finally:
        s.start_process("gateway", START_S)
    assert s.compensate(30.0), s.operator.last_state().get("faults")
