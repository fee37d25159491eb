"""The cross-process virtual CAN bus (simulated_bus/vbus.py) against python-can's socketcand client.

Clients run in their own processes (tests/vbus_client.py, the stock python-can
client driven over stdin/stdout). No assertion depends on timing: every wait is
bounded and only bounds a failure. Servers, clients and subprocesses are stopped
by fixture finalizers, also when a test fails.
"""

from __future__ import annotations

import inspect
import json
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import can
import pytest

from simulated_bus import vbus
from simulated_bus.vbus import VirtualBusServer, frame_bits
from simulated_bus.vbus_client import query_stats, run_server_process

HELPER = Path(__file__).with_name("vbus_client.py")
ROOT = Path(__file__).resolve().parents[1]
vbus.quiet_socketcand_logger()


# --------------------------------------------------------------------------- harness
class Client:
    """One python-can socketcand client process (tests/vbus_client.py)."""

    def __init__(self, port: int, channel: str) -> None:
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self.proc = subprocess.Popen([sys.executable, str(HELPER), str(port), channel],
                                     stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                     text=True, bufsize=1, env=env)
        self.lines: queue.Queue[str] = queue.Queue()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self.sockname: tuple[str, int] | None = None

    def _read(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put("")

    def reply(self, timeout: float = 20.0) -> dict:
        try:
            line = self.lines.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"client {self.proc.pid}: no reply within {timeout} s") from None
        if not line:
            err = self.proc.stderr.read() if self.proc.poll() is not None else ""
            raise AssertionError(f"client {self.proc.pid} exited ({self.proc.poll()}): {err[-2000:]}")
        return json.loads(line)

    def ready(self, timeout: float = 20.0) -> Client:
        r = self.reply(timeout)
        assert r.get("ready"), r
        self.sockname = tuple(r["sockname"])
        return self

    def send_cmd(self, op: str, **kw) -> None:
        self.proc.stdin.write(json.dumps({"op": op, **kw}) + "\n")
        self.proc.stdin.flush()

    def cmd(self, op: str, timeout: float = 20.0, **kw) -> dict:
        self.send_cmd(op, **kw)
        return self.reply(timeout + 5.0 if "timeout" in kw else timeout)

    @property
    def peer(self) -> str:
        return f"{self.sockname[0]}:{self.sockname[1]}"

    def ask_exit(self) -> None:
        if self.proc.poll() is None:
            try:
                self.proc.stdin.write(json.dumps({"op": "exit"}) + "\n")
                self.proc.stdin.flush()
            except (OSError, ValueError):
                pass

    def stop(self) -> None:
        p = self.proc
        if p.poll() is None:
            self.ask_exit()
            try:
                p.wait(3.0)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(3.0)
        for f in (p.stdin, p.stdout, p.stderr):
            try:
                f.close()
            except (OSError, ValueError):
                pass


@pytest.fixture
def clients():
    """Factory: clients(port, *channels) -> list of ready Client; all stopped at teardown."""
    made: list[Client] = []

    def spawn(port: int, *channels: str) -> list[Client]:
        new = [Client(port, ch) for ch in channels]
        made.extend(new)
        return [c.ready() for c in new]

    yield spawn
    for c in made:          # all at once, then reap each (SIGKILL after 3 s)
        c.ask_exit()
    for c in made:
        c.stop()


@pytest.fixture
def make_server():
    """Factory of in-process servers; these tests are of the transport, so the wire time is
    off unless a test asks for it (it is tested in tests/test_wire.py)."""
    made: list[VirtualBusServer] = []

    def make(**kw) -> VirtualBusServer:
        kw.setdefault("wire_time", False)
        s = VirtualBusServer(**kw)
        made.append(s)
        return s.start()

    yield make
    for s in made:
        s.stop()


@pytest.fixture
def raw_sockets():
    made: list[socket.socket] = []

    def connect(port: int, rcvbuf: int | None = None) -> socket.socket:
        s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        made.append(s)
        if rcvbuf:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        s.settimeout(10.0)
        s.connect(("127.0.0.1", port))
        return s

    yield connect
    for s in made:
        s.close()


def wait_until(pred, timeout: float = 20.0, what: str = "condition"):
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout} s waiting for {what}")
        time.sleep(0.02)


def client_stats(server: VirtualBusServer, peer: str) -> dict:
    for c in server.stats()["clients"]:
        if c["peer"] == peer:
            return c
    raise AssertionError(f"no client {peer} on the server")


def raw_handshake(s: socket.socket, channel: str = "vcan0") -> None:
    assert s.recv(256) == b"< hi >"
    s.sendall(f"< open {channel} >".encode())
    assert s.recv(256) == b"< ok >"
    s.sendall(b"< rawmode >")
    assert s.recv(256) == b"< ok >"


def peer_of(s: socket.socket) -> str:
    h, p = s.getsockname()[:2]
    return f"{h}:{p}"


# --------------------------------------------------------------------------- tests
def test_frame_bits_worst_case_stuffing():
    assert frame_bits(0) == 47 + (34 - 1) // 4 == 55
    assert frame_bits(8) == 135
    assert frame_bits(0, extended=True) == 80
    assert frame_bits(8, extended=True) == 160
    assert [frame_bits(n) for n in range(9)] == [47 + 8 * n + (33 + 8 * n) // 4 for n in range(9)]


def test_binds_loopback_by_default(make_server):
    assert inspect.signature(VirtualBusServer).parameters["host"].default == "127.0.0.1"
    assert vbus._parser().parse_args([]).host == "127.0.0.1"
    srv = make_server()
    assert srv._lsock.getsockname()[0] == "127.0.0.1"
    assert srv.port > 0


def test_standard_and_extended_ids_all_lengths(make_server, clients):
    srv = make_server()
    tx, rx = clients(srv.port, "vcan0", "vcan0")
    sent = []
    for i, (cid, ext) in enumerate([(0x000, False), (0x001, False), (0x123, False), (0x7FF, False),
                                    (0x000, True), (0x7FF, True), (0x800, True), (0x12345678, True),
                                    (0x1FFFFFFF, True)]):
        for n in range(9):
            data = bytes((0x00, 0xFF, 0x0A, 0xA0, 0x01, 0x10, 0x7F, 0x80)[(i + k) % 8] for k in range(n))
            sent.append([cid, ext, data.hex()])
    assert tx.cmd("send", frames=sent) == {"sent": len(sent)}
    got = rx.cmd("wait", count=len(sent), timeout=15)
    assert [list(f) for f in got["frames"]] == sent
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] == len(sent), what="frames counted")
    assert client_stats(srv, tx.peer)["frames_out"] == 0          # never echoed to its sender
    assert client_stats(srv, rx.peer)["frames_out"] == len(sent)
    assert srv.stats()["malformed"] == 0


def test_channels_do_not_cross(make_server, clients):
    srv = make_server(channels=("vcan0", "vcan1", "bus_b"))
    a0, b0, a1, b1, c2 = clients(srv.port, "vcan0", "vcan0", "vcan1", "vcan1", "bus_b")
    f0 = [[0x100 + i, False, bytes([i]).hex()] for i in range(50)]
    f1 = [[0x10000 + i, True, bytes([i, i]).hex()] for i in range(70)]
    a0.send_cmd("send", frames=f0)
    a1.send_cmd("send", frames=f1)
    assert a0.reply() == {"sent": 50} and a1.reply() == {"sent": 70}
    wait_until(lambda: (srv.stats()["channels"]["vcan0"]["frames"],
                        srv.stats()["channels"]["vcan1"]["frames"]) == (50, 70), what="both channels counted")
    assert [list(f) for f in b0.cmd("wait", count=50, timeout=15)["frames"]] == f0
    assert [list(f) for f in b1.cmd("wait", count=70, timeout=15)["frames"]] == f1
    st = srv.stats()
    assert client_stats(srv, b0.peer)["frames_out"] == 50
    assert client_stats(srv, b1.peer)["frames_out"] == 70
    assert client_stats(srv, c2.peer)["frames_out"] == 0
    assert st["channels"]["bus_b"]["frames"] == 0
    assert {k: v["clients"] for k, v in st["channels"].items()} == {"vcan0": 2, "vcan1": 2, "bus_b": 1}
    with pytest.raises(can.CanError):            # an unknown channel fails the handshake cleanly
        can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="vcan9")


def test_fan_out_to_three_clients_not_to_the_sender(make_server, clients):
    srv = make_server()
    cs = clients(srv.port, "vcan0", "vcan0", "vcan0")
    k = 300
    for i, c in enumerate(cs):
        c.send_cmd("send", frames=[[0x10 + i, False, s.to_bytes(4, "big").hex()] for s in range(k)])
    for c in cs:
        assert c.reply() == {"sent": k}
    for i, c in enumerate(cs):
        r = c.cmd("wait", count=2 * k, timeout=15, summary=True)
        assert r["count"] == 2 * k
        others = {str(0x10 + j) for j in range(3) if j != i}
        assert set(r["seq"]) == others                 # the other two, not its own
        for d in r["seq"].values():
            assert (d["n"], d["first"], d["last"], d["gaps"], d["backwards"]) == (k, 0, k - 1, 0, 0)
    wait_until(lambda: all(client_stats(srv, c.peer)["frames_out"] == 2 * k for c in cs), what="fan-out counts")


def test_client_joining_during_traffic_gets_a_clean_handshake(make_server, clients):
    srv = make_server(queue_frames=2_000_000)
    tx, steady = clients(srv.port, "vcan0", "vcan0")
    assert tx.cmd("stream_start", id=0x321, rate=50000) == {"started": True}   # dense traffic
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] > 2000, what="traffic")
    joiners = clients(srv.port, *["vcan0"] * 4)     # would raise on a dirty handshake
    for j in joiners:
        r = j.cmd("wait", count=200, timeout=20, summary=True)
        assert r["count"] >= 200 and r["error"] is None
        d = r["seq"][str(0x321)]
        assert d["gaps"] == 0 and d["backwards"] == 0 and d["first"] > 0
    sent = tx.cmd("stream_stop")["sent"]
    r = steady.cmd("wait", count=sent, timeout=30, summary=True)
    assert r["count"] == sent
    assert r["seq"][str(0x321)] == {"n": sent, "first": 0, "last": sent - 1, "gaps": 0, "backwards": 0}
    assert srv.stats()["malformed"] == 0


def test_frames_for_a_new_client_wait_until_after_its_rawmode_ok(make_server, clients, raw_sockets):
    """python-can reads each handshake answer with one recv: nothing may follow the '< ok >'."""
    srv = make_server(hold_s=1.0)      # long hold, so the 0.1 s pause below is well inside it
    tx, = clients(srv.port, "vcan0")
    tx.cmd("stream_start", id=0x44, rate=5000)
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] > 500, what="traffic")
    s = raw_sockets(srv.port)
    assert s.recv(256) == b"< hi >"
    s.sendall(b"< open vcan0 >")
    assert s.recv(256) == b"< ok >"
    s.sendall(b"< rawmode >")
    time.sleep(0.1)                    # a slow client: the frames must still wait
    assert s.recv(256) == b"< ok >"
    buf = b""
    while buf.count(b">") < 20:        # then the held frames and the live ones, whole
        chunk = s.recv(4096)
        assert chunk
        buf += chunk
    lines = [ln.strip() + b" >" for ln in buf.split(b">")[:20]]
    seqs = [int(ln.split()[4][:8], 16) for ln in lines]
    assert all(ln.startswith(b"< frame 044 ") for ln in lines), lines[:3]
    assert seqs == list(range(seqs[0], seqs[0] + 20)) and seqs[0] > 0
    tx.cmd("stream_stop")


def test_killed_client_does_not_disturb_the_others(make_server, clients):
    srv = make_server()
    tx, good, victim = clients(srv.port, "vcan0", "vcan0", "vcan0")
    tx.cmd("stream_start", id=0x55, rate=20000)
    assert victim.cmd("wait", count=1000, timeout=20, summary=True)["count"] >= 1000
    victim.proc.send_signal(signal.SIGKILL)
    victim.proc.wait(10)
    wait_until(lambda: srv.stats()["disconnects"] == 1, what="the disconnect")
    at_kill = srv.stats()["channels"]["vcan0"]["frames"]
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] > at_kill + 3000, what="traffic after the kill")
    sent = tx.cmd("stream_stop")["sent"]
    r = good.cmd("wait", count=sent, timeout=30, summary=True)
    assert r["seq"][str(0x55)] == {"n": sent, "first": 0, "last": sent - 1, "gaps": 0, "backwards": 0}
    st = srv.stats()
    assert len(st["clients"]) == 2 and st["drops"] == 0
    late, = clients(srv.port, "vcan0")                # and the bus still takes new clients
    tx.cmd("send", frames=[[0x66, False, "aa"]])
    assert [list(f) for f in late.cmd("wait", count=1, timeout=15)["frames"]] == [[0x66, False, "aa"]]


def test_stalled_client_drops_are_counted_and_nobody_else_loses(make_server, clients, raw_sockets):
    # With SO_SNDBUF pinned (else the kernel grows it to MBs) the stalled client's kernel
    # buffers take ~2000 frames, then its queue fills. The good client may lag by up to a
    # queue (1.5 s at 10 kframes/s) without a loss.
    q = 15000
    srv = make_server(queue_frames=q, sndbuf=32768)
    stalled = raw_sockets(srv.port, rcvbuf=4096)
    raw_handshake(stalled)                            # then never reads again
    tx, good = clients(srv.port, "vcan0", "vcan0")
    tx.cmd("stream_start", id=0x77, rate=10000)
    wait_until(lambda: client_stats(srv, peer_of(stalled))["drops"] > 0, timeout=60, what="drops at the stalled client")
    at_drop = srv.stats()["channels"]["vcan0"]["frames"]
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] > at_drop + 2000, timeout=30, what="more traffic")
    sent = tx.cmd("stream_stop")["sent"]
    r = good.cmd("wait", count=sent, timeout=30, summary=True)
    assert r["seq"][str(0x77)] == {"n": sent, "first": 0, "last": sent - 1, "gaps": 0, "backwards": 0}
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] == sent, what="all frames counted")
    s, g = client_stats(srv, peer_of(stalled)), client_stats(srv, good.peer)
    assert g["drops"] == 0 and g["frames_out"] == sent
    assert s["drops"] > 2000 and s["frames_out"] + s["drops"] == sent and s["queued"] <= q
    assert srv.stats()["drops"] == s["drops"]


BAD_LINES = [
    b"< send 12G 1 00 >",            # not hex
    b"< send 800 0 >",               # 3 digits but > 0x7FF
    b"< send 123 9 0 0 0 0 0 0 0 0 0 >",   # dlc 9
    b"< send 123 2 11 >",            # dlc and bytes disagree
    b"< send 123 1 100 >",           # a byte of 3 digits
    b"< send 123 1 zz >",
    b"< send 123 >",                 # no dlc
    b"< send 123456789 0 >",         # 9-digit id
    b"< send 20000000 0 >",          # > 0x1FFFFFFF
    b"< send 0x1 0 >",
    b"< send 1_2 0 >",
    b"< bogus >",
    b"<  >",
    b"hello >",                      # no '<'
    b"< " + b"A" * 3000 + b" >",     # overlong: discarded up to its '>'
    b"< open vcan0 >",               # not in raw mode
]


def test_malformed_lines_are_counted_and_rejected(make_server, clients, raw_sockets):
    srv = make_server()
    rx, = clients(srv.port, "vcan0")
    s = raw_sockets(srv.port)
    raw_handshake(s)
    good = [b"< send 001 1 aa >", b"\n< send 002 0 >\n", b"< send 003 2 A 0b >", b"< send 1ABCDEF0 3 1 2 3 >"]
    blob = b"".join(BAD_LINES[:8]) + good[0] + b"".join(BAD_LINES[8:]) + good[1] + good[2]
    s.sendall(blob)
    s.sendall(b"\xff\xfe" + good[3])   # garbage before a good line: counted, the line still goes
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    for b in b"< send 004 1 ff >":        # a line that arrives a byte at a time
        s.send(bytes([b]))
    expect = [[1, False, "aa"], [2, False, ""], [3, False, "0a0b"], [0x1ABCDEF0, True, "010203"], [4, False, "ff"]]
    assert [list(f) for f in rx.cmd("wait", count=len(expect), timeout=15)["frames"]] == expect
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] == len(expect), what="good frames")
    assert client_stats(srv, peer_of(s))["malformed"] == len(BAD_LINES) + 1
    # malformed handshake lines get an error answer; the connection stays usable
    h = raw_sockets(srv.port)
    assert h.recv(256) == b"< hi >"
    h.sendall(b"< bogus >")
    assert h.recv(256).startswith(b"< error")
    h.sendall(b"< open nosuch >")
    assert h.recv(256).startswith(b"< error")
    raw_handshake_tail(h)
    h.sendall(b"< send 005 0 >")
    assert list(rx.cmd("wait", count=len(expect) + 1, timeout=15)["frames"][-1]) == [5, False, ""]
    assert srv.stats()["malformed"] == len(BAD_LINES) + 1 + 2
    assert rx.cmd("wait", count=0)["error"] is None     # the python-can client never saw garbage


def raw_handshake_tail(s: socket.socket) -> None:
    s.sendall(b"< open vcan0 >")
    assert s.recv(256) == b"< ok >"
    s.sendall(b"< rawmode >")
    assert s.recv(256) == b"< ok >"


def test_stats_count_frames_bits_and_load(make_server, clients):
    srv = make_server(channels="vcan0,vcan1", bitrate=500_000)
    tx, rx, tx1 = clients(srv.port, "vcan0", "vcan0", "vcan1")
    frames = ([[0x100, False, "0011223344556677"]] * 10 + [[0x1234567, True, ""]] * 5
              + [[0x7FF, False, ""]] * 3)
    tx.cmd("send", frames=frames)
    tx1.cmd("send", frames=[[0x1, False, "01"]] * 2)
    wait_until(lambda: srv.stats()["channels"]["vcan0"]["frames"] == 18, what="18 frames")
    wait_until(lambda: srv.stats()["channels"]["vcan1"]["frames"] == 2, what="2 frames")
    st = srv.stats()
    c0, c1 = st["channels"]["vcan0"], st["channels"]["vcan1"]
    assert c0["bits"] == 10 * 135 + 5 * 80 + 3 * 55 and c0["frames_ext"] == 5
    assert c1["bits"] == 2 * frame_bits(1)
    assert st["bitrate"] == 500_000
    for c in (c0, c1):
        assert c["frames_s"] >= 0 and c["bits_s"] >= 0 and c["mean_frames_s"] > 0
        assert c["load_pct"] == pytest.approx(100 * c["bits_s"] / 500_000, abs=0.01)
        assert c["mean_load_pct"] == pytest.approx(100 * c["bits"] / 500_000 * c["mean_frames_s"] / c["frames"],
                                                   rel=0.01, abs=0.01)
    assert client_stats(srv, tx.peer)["frames_in"] == 18
    assert client_stats(srv, rx.peer)["frames_out"] == 18
    assert query_stats(port=srv.port)["channels"]["vcan0"]["frames"] == 18     # over TCP, too


def test_stop_closes_every_client(clients, raw_sockets):
    srv = VirtualBusServer().start()
    try:
        s = raw_sockets(srv.port)
        raw_handshake(s)
        c, = clients(srv.port, "vcan0")
    finally:
        srv.stop(timeout=5.0)
    assert not srv.running
    assert s.recv(256) == b""                          # EOF
    # python-can's client does not notice EOF in recv (it returns None), but a send fails
    for _ in range(50):
        r = c.cmd("send", frames=[[1, False, ""]])
        if "error" in r:
            break
        time.sleep(0.05)
    assert "error" in r
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", srv.port), timeout=2).close()


def test_server_process_command_line_and_python_can_tools(clients, tmp_path):
    with run_server_process(channels=("vcan0", "vcan1"), extra_args=["--stats-interval", "0.2"]) as srv:
        q = subprocess.run([sys.executable, "-m", "simulated_bus.vbus", "--query", "--port", str(srv.port)],
                           capture_output=True, text=True, timeout=30, cwd=ROOT)
        assert q.returncode == 0, q.stderr
        assert set(json.loads(q.stdout)["channels"]) == {"vcan0", "vcan1"}
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        logger = subprocess.Popen([sys.executable, "-m", "can.logger", "-i", "socketcand", "-c", "vcan1",
                                   "--bus-kwargs", "host=127.0.0.1", f"port={srv.port}"],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        out: list[str] = []
        reader = threading.Thread(target=lambda: out.extend(iter(logger.stdout.readline, "")), daemon=True)
        reader.start()

        def logged() -> str:
            return "".join(out).lower()

        try:
            wait_until(lambda: srv.stats()["channels"]["vcan1"]["clients"] == 1, timeout=30, what="can.logger")
            tx, = clients(srv.port, "vcan1")
            tx.cmd("send", frames=[[0x2A5, False, "deadbeef"], [0x1234ABC, True, "01"]])
            wait_until(lambda: "1234abc" in logged(), timeout=30, what="can.logger printing the frames")
        finally:
            logger.send_signal(signal.SIGINT)
            try:
                logger.wait(15)
            except subprocess.TimeoutExpired:
                logger.kill()
                logger.wait(5)
            reader.join(5)
            logger.stdout.close()
        assert "2a5" in logged() and "de ad be ef" in logged(), logged()
        log = tmp_path / "run.asc"                  # can.player replays a log onto the bus
        w = can.ASCWriter(str(log))
        played = [[0x10, False, ""], [0x1ABCDE, True, "0102"], [0x7FF, False, "ffffffffffffffff"]]
        for i, (cid, ext, hexdata) in enumerate(played):
            w.on_message_received(can.Message(timestamp=i * 0.001, arbitration_id=cid, is_extended_id=ext,
                                              data=bytes.fromhex(hexdata)))
        w.stop()
        rx, = clients(srv.port, "vcan0")
        pl = subprocess.run([sys.executable, "-m", "can.player", "-i", "socketcand", "--bus-kwargs",
                             "host=127.0.0.1", f"port={srv.port}", "-c", "vcan0", str(log)],
                            capture_output=True, text=True, timeout=30)
        assert pl.returncode == 0, pl.stderr
        assert [list(f) for f in rx.cmd("wait", count=3, timeout=15)["frames"]] == played
        wait_until(lambda: any("frames/s" in line for line in list(srv.lines)), what="a stats line")
        rc = srv.stop()
        assert rc == 0
        assert any("stopped" in line for line in srv.lines), srv.lines


def test_raw_session_is_in_rawmode_and_names_a_refused_reply(make_server):
    """simulated_bus.vbus_client.raw_session (the benches' and BusWatch's handshake): a
    session that receives the frames of its channel, and a ConnectionError naming the
    server's reply when it refuses a step (an unknown channel here)."""
    from simulated_bus.vbus_client import raw_session

    srv = make_server(port=0, hold_s=0.0)
    rx = raw_session("127.0.0.1", srv.port, "vcan0", timeout_s=5.0)
    tx = raw_session("127.0.0.1", srv.port, "vcan0", timeout_s=5.0)
    try:
        tx.sendall(b"< send 123 2 AB CD >")
        got = b""
        while b">" not in got:
            got += rx.recv(256)
        assert got.startswith(b"< frame 123 ") and got.rstrip().endswith(b" ABCD >"), got
        with pytest.raises(ConnectionError, match="unknown channel"):
            raw_session("127.0.0.1", srv.port, "nosuch0", timeout_s=5.0)
    finally:
        rx.close()
        tx.close()


def test_buswatch_keeps_its_newest_frames_when_its_ring_is_full(make_server):
    """simulated_bus.buswatch.BusWatch: a full ring lets its oldest kept frames go, never its
    newest (a module-long listener at 500 Hz fills 200,000 frames in about 2 minutes), and
    counts them; frames it does not keep (a PDO here) are counted but not kept."""
    from simulated_bus.buswatch import BusWatch
    from simulated_bus.vbus_client import raw_session

    srv = make_server(port=0, hold_s=0.0)
    tx = raw_session("127.0.0.1", srv.port, "vcan0", timeout_s=5.0)
    with BusWatch("127.0.0.1", srv.port, "vcan0", keep_max=5) as w:
        try:
            for k in range(8):                                  # EMCY of node 1, error codes 0x1000 + k
                tx.sendall(f"< send 81 8 {k:02X} 10 00 00 00 00 00 00 >".encode())
            tx.sendall(b"< send 181 2 01 02 >")                 # a TPDO of no valve: not kept
            deadline = time.monotonic() + 10.0
            while w.count(0x181) == 0 and time.monotonic() < deadline:
                time.sleep(0.01)
        finally:
            tx.close()
        assert w.count(0x81) == 8 and w.count(0x181) == 1
        codes = [int.from_bytes(f.data[:2], "little") for f in w.emcy_since(0.0)]
        assert codes == [0x1000 + k for k in range(3, 8)] and w.evicted == 3
        assert w.emcy_since(0.0, 0x1007) and not w.emcy_since(0.0, 0x1000)
