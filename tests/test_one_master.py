"""Issue 16: one master per rig.

CANopen allows one NMT master and one SYNC producer per network, and CAN has no sender
address: the gateway watches for its own COB-ids (SYNC, its heartbeat, NMT 0x000, its
valves' RPDOs, its SDO requests) coming from someone else.

- in one process, on a python-can ``virtual`` channel (the simulated nodes, the device
  set, an injector): the listen before start-up refuses a bus that carries another
  master and sends nothing; a foreign frame while running is a fault naming it, latched
  until reset; an echo of our own frames (``receive_own_messages``) is not foreign;
  a heartbeat of a node not in the rig file is reported;
- the virtual bus never sends a client its own frames (what makes "foreign" decidable);
- the real CLI in a subprocess: a bus that cannot be opened is one line and exit 2;
- the whole system as processes (simulated_bus.system): a second ``hil run`` exits 2
  naming the other master while the first stays compensating with no fault; frames with
  the gateway's COB-ids from a foreign python-can client put it in the safe state with a
  fault naming them; the start-up summary lists the nodes and an unknown one.

No timing assertions: waits are bounded polls (the timing figures are bench/one_master.py's).
"""

from __future__ import annotations

import concurrent.futures
import contextlib
import math
import re
import subprocess
import sys
import threading
import time

import can
import pytest

from devices.deviceset import AnotherMasterError, DeviceSet
from devices.socketcand import SocketcandBus
from devices.valve import STATE_HOLD, ValveDriver
from hil.core.faults import FaultKind
from hil.core.params import default_config
from hil.link import zenoh_link as zl
from simulated_bus.proc import ROOT
from simulated_bus.rig_runner import RigRunner
from simulated_bus.system import System, wait_for
from simulated_bus.vbus import VirtualBusServer
from tests.helpers import cycle, new_channel, rig_file, virtual_rig

RIG = "onemaster"
SYNC, GW_HB, NMT, RPDO1 = 0x080, 0x701, 0x000, 0x215


def _msg(cob: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def stock_socketcand(port: int, tries: int = 5) -> can.BusABC:
    """python-can's own socketcand client on the virtual bus. Its handshake compares each
    reply read whole, so on a loaded machine frames that follow the server's last ``< ok >``
    (held only 50 ms) make it fail: try again (DESIGN.md, python-can 4.6's client)."""
    for i in range(tries):
        try:
            return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0")
        except can.CanError:
            if i == tries - 1:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def _hold_rpdo(rig) -> bytes:
    """valve1's RPDO as the gateway writes it in HOLD (neutral): the content does not matter."""
    return ValveDriver(rig.device("valve1")).encode_command(STATE_HOLD, 0.0)


class _Repeater:
    """Sends frames on a bus every ``period_s`` from a thread until closed."""

    def __init__(self, bus: can.BusABC, frames: list[can.Message], period_s: float) -> None:
        self._stop = threading.Event()

        def run() -> None:
            while not self._stop.is_set():
                for m in frames:
                    with contextlib.suppress(can.CanError, OSError):
                        bus.send(m)
                self._stop.wait(period_s)

        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)


@pytest.fixture
def injector(rig_and_gateway):
    """(rig, runner, ds, a foreign python-can client on the same virtual channel)."""
    rig, runner, ds, ch = rig_and_gateway
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        yield rig, runner, ds, bus
    finally:
        bus.shutdown()


# --------------------------------------------------------------------------- in one process
def test_listen_refuses_a_bus_with_another_master_and_sends_nothing():
    ch = new_channel("listen")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch))
    inj, obs = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    buses = [runner._bus, ds._bus, inj, obs]
    seen: list[int] = []
    notifier = can.Notifier(obs, [lambda m: seen.append(m.arbitration_id)])
    other = None
    try:
        runner.start()
        other = _Repeater(inj, [_msg(SYNC), _msg(RPDO1, _hold_rpdo(rig))], 0.002)
        with pytest.raises(AnotherMasterError) as err:
            ds.open()
        ds.close()
        time.sleep(0.1)
    finally:
        if other is not None:
            other.close()
        notifier.stop()
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()
    msg = str(err.value)
    assert msg.startswith(f"another master on bus {ch}: ") and "\n" not in msg, msg
    assert "SYNC 0x080 x" in msg and "valve1 RPDO 0x215 x" in msg and "not starting" in msg, msg
    assert SYNC in seen and RPDO1 in seen                        # the observer heard the other master...
    assert NMT not in seen and not [c for c in seen if 0x600 <= c <= 0x67F]   # ...and nothing of ours
    assert all(not n.operational for n in runner.nodes)          # no device was started


def test_own_cob_ids_from_someone_else_are_named_faults_latched_until_reset(injector):
    rig, runner, ds, inj = injector
    ds.start_up()
    assert cycle(ds).faults == () and ds.pending_events() == []
    t0 = time.time()
    inj.send(_msg(RPDO1, _hold_rpdo(rig)))
    assert wait_for(lambda: ds.stats.foreign_frames == 1)
    text = "another master on the bus: valve1 RPDO 0x215 written by someone else"
    first = cycle(ds).faults[0]
    assert (first.kind, first.source, first.text) == (FaultKind.FOREIGN_MASTER, "0x215", text)
    assert cycle(ds).faults[0] == first                          # latched in the device set until reset
    ev = ds.pending_events()
    assert [(e["event"], e["cob_id"], e["count"], e["fault"], e["fault_kind"], e["fault_source"]) for e in ev] == \
        [("foreign_frames", "0x215", 1, text, "foreign_master", "0x215")]
    assert ev[0]["first_t_s"] >= t0 and ev[0]["t_s"] >= ev[0]["first_t_s"]
    assert ds.stats.as_dict()["foreign"] == {"0x215": 1}
    ds.reset_faults()
    assert cycle(ds).faults == ()
    for cob, data, text in (
            (SYNC, b"", "another master on the bus: SYNC 0x080 from someone else"),
            (GW_HB, b"\x05", "another master on the bus: heartbeat of node 1 (the gateway's, 0x701) from someone else"),
            (0x60B, b"\x40\x18\x10\x01\x00\x00\x00\x00",
             "another master on the bus: encoder1 SDO request 0x60B from someone else")):
        n = ds.stats.foreign_frames
        inj.send(_msg(cob, data))
        assert wait_for(lambda n=n: ds.stats.foreign_frames == n + 1)
        first = cycle(ds).faults[0]
        assert (first.kind, first.source, first.text) == (FaultKind.FOREIGN_MASTER, f"0x{cob:03X}", text)
        assert [e["cob_id"] for e in ds.pending_events()] == [f"0x{cob:03X}"]
        ds.reset_faults()
        assert cycle(ds).faults == ()
    # a foreign NMT command, naming the device: pot3 stops (no TPDO any more), so no full cycle
    inj.send(_msg(NMT, bytes((0x02, 13))))
    assert wait_for(lambda: ds.stats.foreign.get("0x000") == 1)
    ds.sync()
    ds.wait(0.1)
    faults = ds.read().faults
    assert faults[0].kind is FaultKind.FOREIGN_MASTER, faults
    assert faults[0].text == "another master on the bus: NMT stop to pot3 (node 13) from someone else", faults
    assert ds.stats.foreign_frames == 5


def test_an_echo_of_our_own_frames_is_not_someone_else():
    """receive_own_messages: python-can hands our own frames back with is_rx False."""
    ch = new_channel("echo")
    rig = virtual_rig(ch)
    runner = RigRunner(rig, default_config(), bus=can.Bus(interface="virtual", channel=ch))
    ds = DeviceSet(rig, bus=can.Bus(interface="virtual", channel=ch, receive_own_messages=True))
    buses = [runner._bus, ds._bus]
    try:
        runner.start()
        ds.open()
        ds.start_up()                       # its own NMT, SDO and SYNC come back: not another master
        for _ in range(5):
            assert cycle(ds).faults == ()
        assert ds.stats.foreign_frames == 0 and ds.stats.frames > 0
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()


def test_a_heartbeat_from_a_node_not_in_the_rig_file_is_reported(injector):
    rig, runner, ds, inj = injector
    stranger = _Repeater(inj, [_msg(0x72A, b"\x7f")], 0.05)       # node 42, PRE-OPERATIONAL
    try:
        ds.start_up()
        assert wait_for(lambda: 42 in ds.stats.unknown_nodes)
    finally:
        stranger.close()
    found = ds.nodes_found()
    assert [n["name"] for n in found if n["known"]] == [d.name for d in rig.devices]
    assert all(n["state"] == "OPERATIONAL" for n in found if n["known"])
    assert [(n["node_id"], n["state"]) for n in found if not n["known"]] == [(42, "PRE-OPERATIONAL")]
    ev = [e for e in ds.pending_events() if e["event"] == "unknown_node"]
    assert [(e["node_id"], e["state"]) for e in ev] == [(42, "PRE-OPERATIONAL")]
    assert cycle(ds).faults == ()                                 # reported, not a fault


def test_the_virtual_bus_never_sends_a_client_its_own_frames():
    """Both clients (the project's and python-can's stock socketcand) get every other
    client's frames and never their own: a frame on our COB-id is someone else's."""
    with VirtualBusServer(port=0) as srv:
        ours = SocketcandBus(port=srv.port)
        stock = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="vcan0")
        try:
            time.sleep(0.1)                                       # past the server's hold after rawmode
            ours.send(_msg(SYNC))
            stock.send(_msg(RPDO1, b"\x01\x02\x03\x04"))
            got_ours, got_stock = [], []
            end = time.monotonic() + 2.0
            while time.monotonic() < end and not (got_ours and got_stock):
                for bus, got in ((ours, got_ours), (stock, got_stock)):
                    m = bus.recv(0.05)
                    if m is not None:
                        got.append(m.arbitration_id)
            for bus, got in ((ours, got_ours), (stock, got_stock)):   # anything more within 0.3 s
                m = bus.recv(0.3)
                while m is not None:
                    got.append(m.arbitration_id)
                    m = bus.recv(0.05)
            assert got_ours == [RPDO1] and got_stock == [SYNC], (got_ours, got_stock)
        finally:
            ours.shutdown()
            stock.shutdown()


# --------------------------------------------------------------------------- the CLI: a bus that cannot be opened
def _hil(*args: str, timeout_s: float = 180.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "hil", *args], capture_output=True, text=True, timeout=timeout_s,
                          cwd=ROOT, env={"PYTHONPATH": ROOT, "PATH": "/usr/bin:/bin"})


def _edit(path, old: str, new: str) -> None:
    text = path.read_text(encoding="utf-8")
    assert old in text
    path.write_text(text.replace(old, new), encoding="utf-8")


@pytest.mark.parametrize("interface", ["socketcand", "socketcan", "kvaser", "nosuch"])
def test_a_bus_that_cannot_be_opened_is_one_line_and_exit_2(tmp_path, interface):
    port = zl.free_tcp_port()                                     # nothing listens there
    rig = rig_file(tmp_path, port=port, interface="socketcan" if interface == "socketcan" else None)
    if interface in ("kvaser", "nosuch"):
        _edit(rig, 'interface = "socketcand"', f'interface = "{interface}"')
        rig.write_text(re.sub(r"^(host|port|tcp_tune) = .*\n", "", rig.read_text(encoding="utf-8"), flags=re.M),
                       encoding="utf-8")                          # the socketcand options, which kvaser refuses
    commands = [("run", "--rig", str(rig), "--zenoh-port", str(zl.free_tcp_port()))]
    if interface == "socketcand":
        commands.append(("rig", "--rig", str(rig), "--zenoh-port", str(zl.free_tcp_port())))
    for cmd in commands:
        r = _hil(*cmd)
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2, (cmd, r.returncode, r.stderr[-2000:])
        assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr[-2000:]
        line = lines[0]
        assert line.startswith(f"hil {cmd[0]}: bus {interface} vcan0: cannot open (") and "check: " in line, line
        hint = {"socketcand": f"`hil bus` (or a socketcand daemon) running on 127.0.0.1:{port}",
                "socketcan": "`ip link show vcan0`"}.get(interface, f"the {interface} adapter connected")
        assert hint in line, line
    if interface == "socketcand":
        assert "Connection refused" in line or "cannot connect" in line, line


# --------------------------------------------------------------------------- the whole system
def _slow_heartbeats(text: str) -> str:
    """Device heartbeats every 300 ms and the gateway at 100 Hz: what these tests show does not
    depend on the rate, and a fifth of the product's 500 Hz leaves the processes (and the second
    gateways starting next to them) a fifth of the work (bench/one_master.py runs 500 Hz)."""
    assert "heartbeat_ms = 100" in text
    text = text.replace("heartbeat_ms = 100", "heartbeat_ms = 300")
    text, n = re.subn(r"(?m)^rate_hz = [0-9.]+", "rate_hz = 100.0", text, count=1)
    assert n == 1, "rig file: no gateway.rate_hz"
    return text


@pytest.fixture(scope="module")
def system(tmp_path_factory):
    # function, not timing: thresholds further above this shared VM's stalls than hil demo's
    # (a device silent after 400 cycles, device heartbeats every 300 ms: silent after 900 ms)
    s = System(tmp_path_factory.mktemp("one_master"), RIG, tolerant=True, record_frames=False,
               control={"loop": {"missing_cycles_fault": 400, "late_share_fault": 0.9}, "mru": {"stale_s": 0.8}},
               rig_edit=_slow_heartbeats)
    with s:
        yield s
    for name, p in s.procs.items():
        assert not p.alive(), f"{name} still running"


def _compensating(s: System) -> float:
    """Compensating, not safe, and no fault for 200 cycles; returns time.time()."""
    for _ in range(3):
        assert s.compensate(30.0), s.operator.last_state().get("faults")
        t = time.time()
        c0 = s.operator.last_state()["loop"]["cycles"]
        assert wait_for(lambda c0=c0: s.operator.last_state()["loop"]["cycles"] > c0 + 200, 60.0)
        if not s.operator.health_since(t, "safe_state") and not s.operator.last_state().get("safe"):
            return time.time()
    raise AssertionError(f"no stable compensation: {s.operator.health_since(t)}")


def _error_mm(d: dict) -> float:
    e = d.get("error_earth_m") or [None, None]
    return 1e3 * math.hypot(e[0], e[1]) if None not in e else math.nan


def _second_gateway(s: System, rig_path, rig_name: str) -> subprocess.CompletedProcess:
    return _hil("run", "--rig", str(rig_path), "--config", str(s.config_path), "--rig-name", rig_name,
                "--zenoh-port", str(s.zenoh_port), "--duration", "5")


def test_a_second_gateway_refuses_and_the_first_is_undisturbed(system, tmp_path):
    s = system
    t0 = _compensating(s)
    time.sleep(0.5)
    t1 = time.time()
    with VirtualBusServer(port=0) as empty:                        # an empty bus, the same rig name on Zenoh
        rig2 = tmp_path / "rig2.toml"
        rig2.write_text(s.rig_path.read_text(encoding="utf-8").replace(f"port = {s.bus_port}", f"port = {empty.port}"),
                        encoding="utf-8")
        # the three at once (each refuses before it sends anything: none can disturb another)
        with concurrent.futures.ThreadPoolExecutor(3) as pool:
            runs = [pool.submit(_second_gateway, s, s.rig_path, RIG),          # same bus, same rig name
                    pool.submit(_second_gateway, s, s.rig_path, "another"),    # same bus, another rig name
                    pool.submit(_second_gateway, s, rig2, RIG)]                # the empty bus, the same rig name
            same, other_name, zenoh_only = (f.result() for f in runs)
        assert empty.stats()["channels"].get("vcan0", {}).get("frames", 0) == 0  # it refused before its first frame
    time.sleep(0.5)
    t2 = time.time()
    for r in (same, other_name):
        lines = r.stderr.strip().splitlines()
        assert r.returncode == 2 and len(lines) == 1, r.stderr[-2000:]
        assert lines[0].startswith("hil run: another master on bus vcan0: SYNC 0x080 x"), lines
        assert "heartbeat of node 1" in lines[0] and "valve1 RPDO 0x215 x" in lines[0], lines
    lines = zenoh_only.stderr.strip().splitlines()
    assert zenoh_only.returncode == 2 and len(lines) == 1, zenoh_only.stderr[-2000:]
    assert lines[0].startswith(f"hil run: another gateway is alive on Zenoh for rig {RIG!r}"), lines
    # the first: compensating throughout, cycling, no fault, no foreign frame (how small its
    # error stayed while three more Python processes started depends on how the machine
    # shared its cores: not judged; bench/one_master.py times the second gateway's refusal)
    with s.operator.lock:
        before = [d for d in s.operator.states if t0 <= d["_rx_s"] < t1]
        during = [d for d in s.operator.states if t1 <= d["_rx_s"] <= t2]
    assert len(during) >= 2 and during[-1]["loop"]["cycles"] > during[0]["loop"]["cycles"], len(during)
    bad = [d for d in during if d["mode"] != "compensate" or d["safe"] or d["faults"]]
    assert not bad, (bad[0]["mode"], bad[0]["faults"])
    assert all(math.isfinite(_error_mm(d)) for d in during)           # compensating: an error computed
    f0 = before[-1]["bus"]["foreign_frames"] if before else during[0]["bus"]["foreign_frames"]
    assert all(d["bus"]["foreign_frames"] == f0 for d in during)        # none added (an earlier test's stay)
    assert not s.operator.health_since(t0, "safe_state") and not s.operator.health_since(t0, "foreign_frames")


def _state_after(s: System, t_s: float, timeout_s: float = 30.0) -> dict:
    """The first state sample the gateway published after ``t_s`` by its own clock (its
    telemetry may reach this process seconds late on a loaded machine: a bounded wait)."""
    op = s.operator

    def find() -> dict | None:
        with op.lock:
            return next((d for d in op.states if d.get("t_s", 0.0) > t_s), None)

    assert wait_for(lambda: find() is not None, timeout_s), f"no state published after {t_s}"
    return find()


def _assert_foreign_fault(s: System, t0: float, text: str, cob: str) -> None:
    op = s.operator
    assert wait_for(lambda: op.health_since(t0, "safe_state"), 30.0), op.health_since(t0)
    safe = op.health_since(t0, "safe_state")[0]
    assert (safe["fault"], safe["fault_kind"], safe["fault_source"]) == (text, "foreign_master", cob), safe
    ev = op.health_since(t0, "foreign_frames")
    assert ev and ev[0]["cob_id"] == cob and ev[0]["count"] >= 1 and ev[0]["fault"] == text, ev
    assert wait_for(lambda: op.last_state().get("bus", {}).get("foreign", {}).get(cob, 0) >= 1, 30.0)
    assert wait_for(lambda: op.health_since(t0, "safe_state_confirmed"), 30.0)
    confirmed = op.health_since(t0, "safe_state_confirmed")[0]
    st = _state_after(s, confirmed["t_s"] + 0.2)
    assert st["safe"] and text in st["faults"], st.get("faults")                   # latched
    assert {"kind": "foreign_master", "source": cob, "text": text}.items() <= \
        next(r for r in st["fault_records"] if r["text"] == text).items(), st.get("fault_records")
    assert op.command("mode", mode="compensate")["accepted"] is False
    assert s.compensate(30.0), op.last_state().get("faults")                       # the operator's reset


def test_sync_from_a_foreign_python_can_client_is_a_named_fault(system):
    s = system
    t0 = _compensating(s)
    bus = stock_socketcand(s.bus_port)
    try:
        time.sleep(0.1)
        for _ in range(5):
            bus.send(_msg(SYNC))
            time.sleep(0.002)
    finally:
        bus.shutdown()
    _assert_foreign_fault(s, t0, "another master on the bus: SYNC 0x080 from someone else", "0x080")


def test_valve_rpdos_from_a_foreign_client_are_a_named_fault(system):
    from devices.config import load_rig_config

    s = system
    t0 = _compensating(s)
    data = _hold_rpdo(load_rig_config(s.rig_path))
    bus = SocketcandBus(port=s.bus_port)
    try:
        time.sleep(0.1)
        bus.send_many([(RPDO1, data)] * 5)
    finally:
        bus.shutdown()
    _assert_foreign_fault(s, t0, "another master on the bus: valve1 RPDO 0x215 written by someone else", "0x215")


def test_the_start_up_summary_lists_the_nodes_and_an_unknown_one(system):
    s = system
    bus = SocketcandBus(port=s.bus_port)
    stranger = _Repeater(bus, [_msg(0x72A, b"\x7f")], 0.05)        # node 42, not in the rig file
    try:
        t0 = time.time()
        s.restart("gateway")
        assert wait_for(lambda: s.operator.health_since(t0, "unknown_node"), 30.0)
        lines = s.lines["gateway"][-1]
    finally:
        stranger.close()
        bus.shutdown()
    ev = s.operator.health_since(t0, "unknown_node")[0]
    assert ev["node_id"] == 42 and ev["state"] == "PRE-OPERATIONAL", ev
    assert any(ln.startswith("hil run: node 42 is not in the rig file but produces a heartbeat (PRE-OPERATIONAL)")
               for ln in lines), lines
    for name, node in (("encoder1", 11), ("pot3", 13), ("valve1", 21)):
        assert any(ln.startswith(f"hil run: node {node} {name} (") and ln.endswith("identity checked): OPERATIONAL")
                   for ln in lines), (name, lines)
    assert s.compensate(30.0), s.operator.last_state().get("faults")
