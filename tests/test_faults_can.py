"""Issue 5, CAN side: every fault injected into the simulated rig or the virtual bus
(simulated_bus.faults), and the gateway's designed reaction (docs/faults.md).

First the fault layer itself, in-process (validation, seeded drops, delays, DLC
rewrites, injections through a real server). Then one whole system (simulated_bus.
system: router, bus, rig, platform, gateway as processes) shared by the module. No
test relies on another's leftovers (they pass in any order: ``pytest --reverse``):
each one first brings the system back to "every process running, no bus rule, no
silent device, compensating, no fault" (:func:`_compensating`), injects the frames it
counts and compares counters as before/after differences. No timing assertions: waits
are bounded polls, and rates and counts are compared with what the test measures (the
bus's load, its per-client drops, the cycles that ran); the timing figures are
bench/faults.py's.

Recovery is checked where it is designed: after the fault ends, ``reset`` and compensation
resumes (for a latched valve the gateway sends the CiA 408 fault-reset edge; for a node
reset it re-initialises the device set).
"""

from __future__ import annotations

import contextlib
import math
import re
import time

import can
import pytest

from devices.busload import frame_bits
from devices.socketcand import SocketcandBus
from simulated_bus.faults import BusFaults, send_bus_fault
from simulated_bus.system import PROCESS_ORDER, TOLERANT_CONTROL, System, local_ports, wait_for
from simulated_bus.vbus import VirtualBusServer

RIG = "fcan"
ENC1, ENC2, POT3, PRESS1, PRESS2 = 0x18B, 0x18C, 0x18D, 0x18E, 0x28E
VALVE_TPDO = (0x195, 0x196, 0x197)
EMCY_SETPOINT, EMCY_HEARTBEAT = 0x8250, 0x8130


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
            end = time.monotonic() + 5.0
            while time.monotonic() < end and (ids.count(0x105) < 20 or srv.faults.active):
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
def _valve3_without_setpoint_watchdog(text: str) -> str:
    """valve3 watches only the master heartbeat: a killed gateway proves the consumer alone.
    valve1 and valve2 consume it after 3 s instead of 600 ms, so that their setpoint
    watchdog (400 ms) comes first by far more than a stall of the rig process (at 200 ms
    apart, a stall across both made them report 0x8130, and the test can tell which)."""
    head, _, tail = text.partition("[devices.valve3]")
    n_hb = head.count("consumer_heartbeat_ms = 600")
    assert n_hb == 2, f"rig file: {n_hb} valves before valve3 with consumer_heartbeat_ms = 600, not 2"
    head = head.replace("consumer_heartbeat_ms = 600", "consumer_heartbeat_ms = 3000")
    return head + "[devices.valve3]" + tail.replace("setpoint_timeout_ms = 400", "setpoint_timeout_ms = 0", 1)


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    s = System(tmp_path_factory.mktemp("faults_can"), RIG, tolerant=True, rig_edit=_valve3_without_setpoint_watchdog)
    with s:
        yield s
    for name, p in s.procs.items():
        assert not p.alive(), f"{name} still running"


def _ready(s: System) -> None:
    """Every process running (a test that failed half-way may have left one stopped), no bus
    rule or injection, no silent device in the rig."""
    for name in PROCESS_ORDER:
        if not s.alive(name):
            s.start_process(name)
    assert s.bus_fault({"op": "clear"})["ok"]
    st: dict = {}

    def link_up() -> bool:
        nonlocal st
        with contextlib.suppress(TimeoutError):
            st = s.rig_fault({"op": "status"})
        return bool(st.get("link_up"))

    assert wait_for(link_up, 15.0, 0.2), st
    for dev, node in st["nodes"].items():
        if node["silent"] or node["silent_heartbeat"]:
            assert s.rig_fault({"op": "resume", "device": dev})["ok"]


def _compensating(s: System) -> float:
    """The system ready (:func:`_ready`), compensating, not safe; returns time.time()."""
    _ready(s)
    for _ in range(3):
        assert s.compensate(15.0), s.operator.last_state().get("faults")
        t = time.time()
        _run_cycles(s, 300)       # settled: no fault for 300 cycles
        if _no_safe_since(s, t):  # the state as well: its sample can come before the event
            return time.time()
    raise AssertionError(f"no stable compensation: {s.operator.health_since(t)}")


def _safe_event(s: System, t0: float, timeout_s: float = 10.0) -> dict:
    assert wait_for(lambda: s.operator.health_since(t0, "safe_state"), timeout_s), s.operator.health_since(t0)
    return s.operator.health_since(t0, "safe_state")[0]


def _confirmed(s: System, t0: float, timeout_s: float = 10.0) -> bool:
    return wait_for(lambda: s.operator.health_since(t0, "safe_state_confirmed"), timeout_s)


def _cycles(s: System) -> int:
    return s.operator.last_state().get("loop", {}).get("cycles", 0)


def _run_cycles(s: System, n: int, timeout_s: float = 20.0) -> tuple[int, int]:
    """Wait until the gateway ran ``n`` more cycles; returns (cycles, incomplete) done meanwhile."""
    st0 = s.operator.last_state()["loop"]
    assert wait_for(lambda: _cycles(s) >= st0["cycles"] + n, timeout_s)
    st1 = s.operator.last_state()["loop"]
    return st1["cycles"] - st0["cycles"], st1["incomplete"] - st0["incomplete"]


def _no_safe_since(s: System, t0: float) -> bool:
    return not s.operator.health_since(t0, "safe_state") and not s.operator.last_state().get("safe")


def _assert_flood_counted(unknown: int, injected: int, dropped: int) -> None:
    """The gateway counted every flood frame the bus queued for it as an unknown id.
    ``dropped`` is every frame the bus could not queue for the gateway's client, its TPDOs
    included: exact when nothing was dropped, else between the flood less all drops and
    the whole flood."""
    if dropped == 0:
        assert unknown == injected, (unknown, injected)
    else:
        assert injected - dropped <= unknown <= injected, (unknown, injected, dropped)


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


def _injections_done(s: System, timeout_s: float = 10.0) -> None:
    assert wait_for(lambda: not s.bus_fault({"op": "list"})["injections"], timeout_s)


def test_fault_channels_refuse_bad_commands(system):
    s = system
    _compensating(s)
    ans = s.bus_fault({"op": "delay", "cob_id": ENC1})
    assert ans == {"ok": False, "error": "delay_ms: required"}
    for cmd, field in (({"op": "silent", "device": "encoder9"}, "device"), ({"op": "launch"}, "op"),
                       ({"op": "silent", "device": "encoder1", "what": "some"}, "what"),
                       ({"op": "emcy", "device": "valve1", "code": 70000}, "code")):
        ans = s.rig_fault(cmd)
        assert ans["ok"] is False and ans["error"].startswith(field), (cmd, ans)
    st = s.rig_fault({"op": "status"})
    assert st["ok"] and st["link_up"] and all(n["nmt"] == "OPERATIONAL" for n in st["nodes"].values())
    assert s.bus_fault({"op": "list"})["rules"] == []              # the refused commands left nothing


def test_a_silent_sensor_enters_the_safe_state_and_recovers(system):
    s = system
    t0 = _compensating(s)
    assert s.rig_fault({"op": "silent", "device": "encoder2"})["ok"]
    try:
        ev = _safe_event(s, t0)
        # its TPDO (silent / late or missing) or its heartbeat
        assert ev["fault_kind"] in ("input_silent", "input_late", "heartbeat_lost"), ev
        assert ev["fault_source"] in ("encoder2", "encoder2 TPDO1") and "encoder2" in ev["fault"], ev
        assert _confirmed(s, t0)                                         # valves report neutral on the bus
        assert s.operator.command("mode", mode="hold")["accepted"] is False    # latched
    finally:
        assert s.rig_fault({"op": "resume", "device": "encoder2"})["ok"]
    assert s.compensate(15.0), s.operator.last_state().get("faults")


def test_a_share_of_dropped_tpdos_is_held_not_a_fault(system):
    """10 % of PRESS2's TPDOs dropped: the loop holds the last value, no fault, as long as the
    machine's own late reads leave room for 10 % more below loop.late_share_fault. That room is
    measured here (the share of cycles with an input missing at the read, just before the
    drop): on a machine too loaded for it, the designed reaction is PRESS2's late-share
    fault, and then only the rule's counters are checked. (bench/faults.py tpdo_drop_30pct
    measures it.)"""
    s = system
    t0 = _compensating(s)
    limit = TOLERANT_CONTROL["loop"]["late_share_fault"]
    cycles0, incomplete0 = _run_cycles(s, 500)
    own_share = incomplete0 / cycles0                                 # an upper bound of PRESS2's own
    assert s.bus_fault({"op": "drop", "cob_id": PRESS2, "share": 0.1, "seed": 5})["ok"]
    try:
        cycles, _ = _run_cycles(s, 500)
        rule = s.bus_fault({"op": "list"})["rules"][0]
    finally:
        assert s.bus_fault({"op": "clear"})["ok"]
    assert rule["matched"] >= 0.8 * cycles, (rule, cycles)           # one PRESS2 TPDO per SYNC the rig answered
    assert 0.05 < rule["dropped"] / rule["matched"] < 0.15, rule
    if own_share + 0.1 < limit - 0.15:                                # room for the drop, with a margin
        # no fault of PRESS2's (a stall of this shared machine may trip another input's check:
        # not this test's fault, tests/test_faults_zenoh.py's other_fault does the same)
        mine = [ev for ev in s.operator.health_since(t0, "safe_state") if ev["fault_source"] == "pressure TPDO2"]
        assert mine == [], (own_share, mine)


def _at_rate(rate_hz: float):
    """System(rig_edit=...): the rig file with the gateway at ``rate_hz``."""
    def edit(text: str) -> str:
        text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", f"rate_hz = {rate_hz!r}", text, count=1)
        assert n == 1, "rig.toml: no gateway.rate_hz"
        return text
    return edit


def test_late_tpdos_enter_the_safe_state(tmp_path):
    """pot3's TPDO held by the bus until 2.5 ms before the next SYNC: at 50 Hz (its own
    system) 17.5 ms after its own, after that cycle's 15 ms read (loop.collect_frac 0.75) and
    on the bus before the next SYNC, with 2.5 ms to spare on either side whatever the devices'
    answer time and the loop's lateness on this machine: missing at every read -> the
    missing-cycles (or late-share) fault. (At 100 Hz and 1.2 ms, the margin was one
    millisecond: the bus predicts the next SYNC from when the last one reached it, and in a
    slow phase that hop plus the bus's own wake-up passed it often enough that the held
    frame landed after the next SYNC, as that cycle's input, in more than a quarter of the
    cycles: no fault in 20 s, once in CI. At 500 Hz the window between the read and the next
    SYNC is 0.5 ms, as wide as a loaded machine's jitter. A fixed delay lands wherever the
    machine's answer time puts it: inside a later cycle's collect window it looks like a slow
    answer to that cycle's SYNC; no PDO without a SYNC counter tells them apart;
    bench/faults.py's tpdo_late_5ms.)"""
    with System(tmp_path, "flate", tolerant=True, rig_edit=_at_rate(50.0),
                control={"loop": {"telemetry_hz": 50.0}}) as s:     # at most the loop rate
        t0 = _compensating(s)
        assert s.bus_fault({"op": "delay", "cob_id": POT3, "before_sync_ms": 2.5})["ok"]
        try:
            assert wait_for(lambda: s.operator.health_since(t0, "safe_state"), 30.0), (
                "late TPDOs never entered the safe state: " + repr(s.operator.health_since(t0)))
            ev = s.operator.health_since(t0, "safe_state")[0]
            rule = s.bus_fault({"op": "list"})["rules"][0]
            assert rule["delayed"] > 0 and rule["delayed"] >= rule["matched"] - 2, rule     # every pot3 frame, late
        finally:
            assert s.bus_fault({"op": "clear"})["ok"]
        assert (ev["fault_kind"], ev["fault_source"]) in (("input_late", "pot3 TPDO1"), ("input_silent", "pot3 TPDO1")), ev
        assert s.compensate(15.0), s.operator.last_state().get("faults")      # cleared: back to compensating


def test_wrong_dlc_frames_are_dropped_then_the_device_is_silent(system):
    s = system
    t0 = _compensating(s)
    bad0 = _gateway_bus(s)["bad_frames"]
    assert s.bus_fault({"op": "dlc", "cob_id": ENC1, "dlc": 2})["ok"]
    try:
        ev = _safe_event(s, t0)
        assert (ev["fault_kind"], ev["fault_source"]) in (("input_silent", "encoder1 TPDO1"),   # silent / late or missing
                                                          ("input_late", "encoder1 TPDO1")), ev
        assert _confirmed(s, t0)
        rewritten = s.bus_fault({"op": "list"})["rules"][0]["rewritten"]
        assert rewritten > 0
        assert wait_for(lambda: _gateway_bus(s)["bad_frames"] - bad0 >= rewritten)   # each one refused, counted
    finally:
        assert s.bus_fault({"op": "clear"})["ok"]
    assert s.compensate(15.0)


def test_garbage_of_the_wrong_length_on_known_ids_is_counted_not_used(system):
    s = system
    t0 = _compensating(s)
    bad0, inj0 = _gateway_bus(s)["bad_frames"], s.bus_stats()["faults"]["injected"]
    for cob in (ENC1, PRESS1, VALVE_TPDO[0]):
        assert s.bus_fault({"op": "garbage", "cob_id": cob, "count": 100, "rate_hz": 500, "dlc": 3, "seed": cob})["ok"]
    _injections_done(s)
    assert s.bus_stats()["faults"]["injected"] - inj0 == 300
    assert wait_for(lambda: _gateway_bus(s)["bad_frames"] - bad0 >= 300)
    _run_cycles(s, 50)
    assert _gateway_bus(s)["bad_frames"] - bad0 == 300                  # every one refused, nothing else
    assert _no_safe_since(s, t0), s.operator.health_since(t0)


def test_a_flood_of_unknown_ids_at_bus_capacity_is_counted(system):
    """Every flood frame reaches the gateway and is counted as an unknown id; the loop keeps
    cycling. Whether the extra receive work (~4000 frames/s) costs it enough reads to trip the
    missing-input checks depends on the machine: bench/faults.py's unknown_id_flood measures it;
    if it does, the fault names an input frame, a TPDO or a heartbeat (never an error)."""
    s = system
    t0 = _compensating(s)
    port = _gateway_port(s)
    st0 = s.bus_stats()
    unknown0, drops0, inj0 = _gateway_bus(s)["unknown_ids"], _gateway_client(st0, port)["drops"], st0["faults"]["injected"]
    ans = s.bus_fault({"op": "flood", "rate_hz": "capacity", "duration_s": 1.5, "seed": 2})
    assert ans["ok"], ans
    # "capacity": what the nominal bitrate leaves over the load of the last second, as this
    # test measured it just before (the load moves in between, with the SYNCs a loaded machine
    # skips: up to 15 % of the bitrate; a flood at the full bitrate would be off by the load, 48 %)
    per_frame = frame_bits(8, False)
    free_hz = (st0["bitrate"] - st0["channels"]["vcan0"]["bits_s"]) / per_frame
    assert abs(ans["injection"]["rate_hz"] - free_hz) < 0.15 * st0["bitrate"] / per_frame, (ans, free_hz)
    _injections_done(s)
    st1 = s.bus_stats()
    injected = st1["faults"]["injected"] - inj0
    dropped = _gateway_client(st1, port)["drops"] - drops0           # frames the bus could not queue for it
    assert injected > 0
    assert wait_for(lambda: _gateway_bus(s)["unknown_ids"] - unknown0 >= injected - dropped)
    _run_cycles(s, 50)
    _assert_flood_counted(_gateway_bus(s)["unknown_ids"] - unknown0, injected, dropped)
    for ev in s.operator.health_since(t0, "safe_state"):             # an input missing: a TPDO or a heartbeat
        assert ev["fault_kind"] in ("input_silent", "input_late", "heartbeat_lost"), ev
    assert s.alive("gateway")


def test_counts_and_nothing_lost(system):
    """The gateway's counters against the bus's for frames this test injects (garbage on a
    known id, a flood of unknown ids), telemetry received against the gateway's cycle count,
    the passive listener against the bus server."""
    s = system
    op, w = s.operator, s.watch
    _compensating(s)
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
    assert me["drops"] == 0
    assert wait_for(lambda: w.frames >= me["frames_out"], 5.0)      # everything queued for it arrived
    assert w.malformed == 0
    try:
        assert s.stop_process("gateway") == 0
        dropped = _gateway_client(s.bus_stats(), port)["drops"] - drops0
        bus = s.gateway_summary()["bus"]
        assert bus["bad_frames"] - gw0["bad_frames"] == 100                # the garbage (dlc 3 on a dlc 8 TPDO)
        _assert_flood_counted(bus["unknown_ids"] - gw0["unknown_ids"], flood, dropped)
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
        decim = min(b["loop"]["cycles"] - a["loop"]["cycles"] for a, b in zip(last, last[1:]))   # 5: 500 / 100 Hz
        published = (last[-1]["loop"]["cycles"] - last[0]["loop"]["cycles"]) // decim + 1
        lost = s.gateway_summary()["telemetry_lost"]["state"]
        assert published - len(last) <= lost["dropped"] + lost["errors"], (len(last), published, lost)
        assert len(last) >= 0.9 * published, (len(last), published, lost)  # every sample missing is a counted loss
    finally:
        if not s.alive("gateway"):
            s.start_process("gateway")


def test_the_frame_recording_holds_every_frame_the_gateway_received(system):
    """The gateway's .blf against what the bus queued for it, for a gateway run of this test's
    own (one bus connection, one recording). Frames queued after its last read are in flight
    when it stops: at most the bus's frames of the time its stop took."""
    s = system
    _ready(s)
    s.restart("gateway")
    _compensating(s)
    _run_cycles(s, 100)
    rate_s = s.bus_stats()["channels"]["vcan0"]["frames_s"]
    t = time.monotonic()
    try:
        assert s.stop_process("gateway") == 0
        stop_s = time.monotonic() - t
        port, path = s.gateway_bus_ports[-1], s.recordings[-1]       # its client port, updated at the stop
        gw = _gateway_client(s.bus_stats(), port)
        own = {0x000, 0x080, 0x701, 0x215, 0x216, 0x217, *range(0x600, 0x680)}
        received = sum(1 for m in can.BLFReader(str(path)) if m.arbitration_id not in own)
        in_flight = rate_s * stop_s + 20                                  # + one cycle's frames
        assert gw["frames_out"] - in_flight <= received <= gw["frames_out"], (received, gw["frames_out"], in_flight)
    finally:
        if not s.alive("gateway"):
            s.start_process("gateway")


def test_a_valve_reset_mid_run_enters_the_safe_state(system):
    s = system
    t0 = _compensating(s)
    resets0 = s.rig_fault({"op": "status"})["nodes"]["valve1"]["resets"]
    assert s.rig_fault({"op": "reset", "device": "valve1"})["nmt"] == "PRE-OPERATIONAL"
    ev = _safe_event(s, t0)
    assert (ev["fault_kind"], ev["fault_source"]) == ("nmt_state", "valve1"), ev
    assert ev["fault"] == "devices.valve1: reset (boot-up message) mid-run", ev          # the published text
    v1 = s.rig_fault({"op": "status"})["nodes"]["valve1"]
    assert v1["state"] == "DISABLED" and v1["resets"] == resets0 + 1            # its outputs off, as after power-on
    assert w_boot(s, t0)
    assert wait_for(lambda: abs(s.operator.tracker[-1]["spool"][0]) < 0.01, 5.0)   # valve 1 neutral in the rig
    assert s.operator.command("mode", mode="hold")["accepted"] is False
    assert s.compensate(15.0), s.operator.last_state().get("faults")


def w_boot(s: System, t0: float) -> bool:
    """The passive listener saw valve1's boot-up message (0x715, [0])."""
    return wait_for(lambda: any(f.data == b"\x00" for f in s.watch.kept_since(t0, (0x715,))), 5.0)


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
    assert wait_for(lambda: s.operator.health_since(t_kill, "bus_lost"), 5.0)
    n = _cycles(s)
    assert wait_for(lambda: _cycles(s) > n + 100, 5.0)               # the loop and its Zenoh side go on
    s.start_process("bus")                                            # same port
    assert wait_for(lambda: s.rig_fault({"op": "status"})["reconnects"] > reconnects0, 10.0)   # the rig by itself
    assert wait_for(lambda: s.operator.health_since(t_kill, "bus_back"), 15.0)
    assert wait_for(lambda: s.watch.connections > connections0, 5.0)
    st = s.rig_fault({"op": "status"})
    assert st["link_up"] and all(n["nmt"] == "OPERATIONAL" for n in st["nodes"].values())
    assert s.operator.last_state().get("safe") is True                # latched until reset
    assert s.compensate(15.0), s.operator.last_state().get("faults")


def test_gateway_sigkill_valves_go_neutral_by_their_own_watchdogs(system):
    """valve1/2: setpoint watchdog (EMCY 0x8250, shorter than the consumer heartbeat time);
    valve3 (no setpoint watchdog here): the master heartbeat consumer (EMCY 0x8130). Then
    the restarted gateway's start-up resets the valves' FAULT_HOLD and compensation resumes."""
    s = system
    _compensating(s)                       # valves ACTIVE: their setpoint watchdog armed
    t_kill = s.kill("gateway")
    try:
        assert wait_for(lambda: s.watch.emcy_since(t_kill, EMCY_HEARTBEAT), 10.0)
        assert wait_for(lambda: s.watch.emcy_since(t_kill, EMCY_SETPOINT), 10.0)
        st = s.rig_fault({"op": "status"})["nodes"]
        assert [st[v]["state"] for v in ("valve1", "valve2", "valve3")] == ["FAULT_HOLD"] * 3
        assert st["valve3"]["hb_lost"] is True and st["valve3"]["emcy_sent"][-1] == EMCY_HEARTBEAT
        assert st["valve1"]["emcy_sent"][-1] == EMCY_SETPOINT
        assert {f.cob_id for f in s.watch.emcy_since(t_kill, EMCY_HEARTBEAT)} == {0x97}
        t = time.time()
        assert wait_for(lambda: [d for d in s.operator.tracker_between(t, math.inf)
                                 if all(abs(u) < 0.01 for u in d["spool"])], 5.0)       # spools neutral in the rig
    finally:
        s.start_process("gateway")
    assert s.compensate(15.0), s.operator.last_state().get("faults")


def test_a_valve_emcy_enters_the_safe_state(system):
    s = system
    t0 = _compensating(s)
    assert s.rig_fault({"op": "emcy", "device": "valve2", "code": 0x5000})["state"] == "FAULT_HOLD"
    ev = _safe_event(s, t0)
    assert (ev["fault_kind"], ev["fault_source"]) == ("emcy", "valve2"), ev
    assert ev["fault"].startswith("devices.valve2: EMCY 0x5000"), ev
    assert _confirmed(s, t0)
    assert wait_for(lambda: s.watch.emcy_since(t0, 0x5000), 5.0)          # the passive listener, its own socket
    assert s.compensate(15.0), s.operator.last_state().get("faults")     # the fault-reset edge clears it
