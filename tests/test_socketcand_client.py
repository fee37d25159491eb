"""devices.socketcand: the project's socketcand client against the virtual bus (in
this process, a background thread) and against a fake server that misbehaves."""

from __future__ import annotations

import socket
import threading

import can
import pytest
from hypothesis import given
from hypothesis import strategies as st

from devices.socketcand import SocketcandBus, format_send
from simulated_bus.vbus import VirtualBusServer


@pytest.fixture
def server():
    srv = VirtualBusServer(hold_s=0.0, wire_time=False).start()   # the client, not the wire
    yield srv
    srv.stop()


def _pair(server):
    a = SocketcandBus("vcan0", port=server.port)
    b = SocketcandBus("vcan0", port=server.port)
    return a, b


def _recv_all(bus: SocketcandBus, n: int, timeout_s: float = 5.0) -> list[can.Message]:
    out = []
    while len(out) < n:
        m = bus.recv(timeout_s)
        if m is None:
            break
        out.append(m)
    return out


def test_frames_round_trip_standard_extended_and_empty(server):
    a, b = _pair(server)
    try:
        a.send(can.Message(arbitration_id=0x181, data=bytes([1, 0xAB, 0, 255]), is_extended_id=False))
        a.send(can.Message(arbitration_id=0x1ABCDE, data=b"\x07", is_extended_id=True))
        a.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
        got = _recv_all(b, 3)
        assert [(m.arbitration_id, m.is_extended_id, bytes(m.data)) for m in got] == [
            (0x181, False, bytes([1, 0xAB, 0, 255])), (0x1ABCDE, True, b"\x07"), (0x080, False, b"")]
        assert all(m.timestamp > 0 for m in got)
    finally:
        a.shutdown()
        b.shutdown()


def test_send_many_arrives_in_order(server):
    a, b = _pair(server)
    try:
        frames = [(0x200 + i, bytes([i, i + 1])) for i in range(12)]
        a.send_many(frames)
        got = _recv_all(b, 12)
        assert [(m.arbitration_id, bytes(m.data)) for m in got] == frames
    finally:
        a.shutdown()
        b.shutdown()


def test_recv_times_out_with_none(server):
    a = SocketcandBus("vcan0", port=server.port)
    try:
        assert a.recv(0.01) is None
    finally:
        a.shutdown()


def test_server_gone_is_an_error_not_silence():
    srv = VirtualBusServer(hold_s=0.0, wire_time=False).start()   # the client, not the wire
    a = SocketcandBus("vcan0", port=srv.port)
    try:
        srv.stop()
        with pytest.raises(can.CanOperationError, match="closed by the server|receive failed"):
            for _ in range(100):                  # bounded: the close arrives within a few reads
                a.recv(0.1)
        with pytest.raises(can.CanOperationError, match="send failed"):
            for _ in range(100):                  # the first write after a reset may still be buffered
                a.send(can.Message(arbitration_id=0x80, data=b"", is_extended_id=False))
    finally:
        a.shutdown()


def test_nothing_listening_fails_at_once_naming_the_address():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]                 # bound, not listening: refused
    with pytest.raises(can.CanInitializationError, match=f"127.0.0.1:{port}"):
        SocketcandBus("vcan0", port=port, connect_timeout_s=1.0)


def _fake_server(replies: list[bytes]) -> tuple[socket.socket, threading.Thread]:
    """A one-client server: sends replies[0] on connect, each next one after a client line,
    then reads until the client closes."""
    ls = socket.socket()
    ls.bind(("127.0.0.1", 0))
    ls.listen(1)

    def run():
        c, _ = ls.accept()
        with c:
            c.sendall(replies[0])
            for r in replies[1:]:
                c.recv(100)
                c.sendall(r)
            c.recv(100)                           # until the client closes

    t = threading.Thread(target=run, daemon=True)
    t.start()
    return ls, t


def test_bytes_after_the_last_ok_are_frames_and_garbage_is_counted():
    script = b"< frame 181 1.000000 0102 >< error bad >< frame ZZZ 1.0 00 >< frame 182 2.000000  >"
    ls, t = _fake_server([b"< hi >", b"< ok >", b"< ok >" + script])
    try:
        bus = SocketcandBus("vcan0", port=ls.getsockname()[1])
        try:
            got = _recv_all(bus, 2, timeout_s=2.0)
            assert [(m.arbitration_id, bytes(m.data)) for m in got] == [(0x181, b"\x01\x02"), (0x182, b"")]
            assert bus.other_lines == 2
        finally:
            bus.shutdown()
    finally:
        t.join(5.0)
        ls.close()


def test_a_wrong_handshake_reply_names_what_came():
    ls, t = _fake_server([b"< hello >"])
    try:
        with pytest.raises(can.CanInitializationError, match="hello"):
            SocketcandBus("vcan0", port=ls.getsockname()[1])
    finally:
        t.join(5.0)
        ls.close()


@given(st.binary(max_size=600))
def test_any_bytes_from_the_server_parse_to_frames_or_counted_lines(data):
    bus = SocketcandBus.__new__(SocketcandBus)     # the parser alone, no socket
    bus.channel, bus.other_lines, bus._buf = "vcan0", 0, data
    import collections

    bus._frames = collections.deque()
    bus._parse()
    closed = data[:len(data) - len(bus._buf)].count(b">")
    assert len(bus._frames) + bus.other_lines >= closed
    assert all(isinstance(m, can.Message) for m in bus._frames)


def test_format_send_matches_the_protocol():
    assert format_send(0x181, bytes([0, 10, 255])) == b"< send 181 3 0 a ff >"
    assert format_send(0x80, b"") == b"< send 080 0 >"
    assert format_send(0x1ABCDE, b"\x01", extended=True) == b"< send 001ABCDE 1 1 >"
