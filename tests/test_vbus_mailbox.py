"""The virtual bus's transmit mailboxes and burst delivery (simulated_bus.vbus_wire): frames a
client arms for a SYNC go on the wire at the SYNC's end, without a round trip to the client,
and that client hears the SYNC as ``fired``; a window that has passed sends nothing; frames back
to back on the wire keep their own end stamps when they are delivered together. Judged by the
stamps the bus puts on the frames (exact whatever the machine's load); no assertion bounds a
duration."""

from __future__ import annotations

import time

import can
import pytest

from devices.busload import frame_bits
from devices.socketcand import FiredFrame, SocketcandBus
from simulated_bus.system import wait_for
from simulated_bus.vbus import VirtualBusServer
from simulated_bus.vbus_client import raw_session

BITRATE = 1_000_000


def raw_clients(srv: VirtualBusServer, n: int) -> None:
    """Wait (bounded) until ``n`` clients are in raw mode on the bus: their frames are heard."""
    assert wait_for(lambda: sum(c["state"] == "raw" for c in srv.stats()["clients"]) >= n, 10.0), \
        srv.stats()["clients"]


def waiting(srv: VirtualBusServer, n: int) -> None:
    """Wait (bounded) until the bus holds ``n`` armed frames on vcan0: an arm is in before what follows."""
    assert wait_for(lambda: srv.stats()["mailboxes"].get("vcan0", {}).get("waiting", 0) == n, 10.0), \
        srv.stats()["mailboxes"]


@pytest.fixture
def bus_and_clients():
    with VirtualBusServer(port=0, hold_s=0.0, bitrate=BITRATE) as srv:
        buses = [SocketcandBus("vcan0", port=srv.port) for _ in range(3)]     # master, rig, listener
        raw_clients(srv, 3)
        try:
            yield srv, buses
        finally:
            for b in buses:
                b.shutdown()


def recv_n(bus: can.BusABC, n: int, timeout_s: float = 10.0) -> list[can.Message]:
    out, end = [], time.monotonic() + timeout_s
    while len(out) < n and time.monotonic() < end:
        m = bus.recv(0.2)
        if m is not None:
            out.append(m)
    assert len(out) == n, f"{len(out)} of {n} frames in {timeout_s} s: {out}"
    return out


def test_armed_frames_leave_at_the_sync_s_end_and_the_armer_hears_it_fired(bus_and_clients) -> None:
    srv, (master, rig, listener) = bus_and_clients
    now = time.time()
    tpdos = [(0x18B, bytes(range(8))), (0x18C, b"\x01\x02"), (0x28B, b"")]
    rig.arm(0x080, now - 1.0, now + 30.0, tpdos)
    waiting(srv, 3)                                   # the arm is in before the SYNC
    master.send_many([(0x080, b"")])
    got = recv_n(listener, 4)
    assert [m.arbitration_id for m in got] == [0x080, 0x18B, 0x18C, 0x28B]
    assert [bytes(m.data) for m in got[1:]] == [d for _c, d in tpdos]
    t = got[0].timestamp
    for m, (_c, d) in zip(got[1:], tpdos):            # back to back from the SYNC's end: no round trip
        t += frame_bits(len(d)) / BITRATE
        assert m.timestamp == pytest.approx(t, abs=2e-6)
    assert [m.arbitration_id for m in recv_n(master, 3)] == [0x18B, 0x18C, 0x28B]
    sync = recv_n(rig, 1)[0]
    assert isinstance(sync, FiredFrame) and sync.arbitration_id == 0x080 and sync.timestamp == got[0].timestamp
    assert not isinstance(got[0], FiredFrame)
    master.send_many([(0x080, b"")])                  # the mailbox is empty again: a plain SYNC
    assert [m.arbitration_id for m in recv_n(listener, 1)] == [0x080]
    again = recv_n(rig, 1)[0]
    assert again.arbitration_id == 0x080 and not isinstance(again, FiredFrame)
    mb = srv.stats()["mailboxes"]["vcan0"]
    assert (mb["sent"], mb["expired"], mb["waiting"]) == (3, 0, 0)


def test_a_window_that_has_passed_sends_nothing_and_one_ahead_waits(bus_and_clients) -> None:
    srv, (master, rig, listener) = bus_and_clients
    now = time.time()
    rig.arm(0x080, now - 2.0, now - 1.0, [(0x18B, b"\x01")])          # passed
    rig.arm(0x080, now + 3600.0, now + 3601.0, [(0x18C, b"\x02")])    # an hour ahead
    waiting(srv, 2)
    master.send_many([(0x080, b""), (0x215, b"\x0f\x00\x00\x00")])
    got = recv_n(listener, 2)
    assert [m.arbitration_id for m in got] == [0x080, 0x215]
    assert listener.recv(0.2) is None
    plain = recv_n(rig, 2)
    assert not any(isinstance(m, FiredFrame) for m in plain)
    mb = srv.stats()["mailboxes"]["vcan0"]
    assert (mb["sent"], mb["expired"], mb["waiting"]) == (0, 1, 1)
    rig.disarm(0x080)
    waiting(srv, 0)


def test_a_burst_delivered_together_keeps_each_frame_s_own_end_stamp(bus_and_clients) -> None:
    _srv, (master, rig, listener) = bus_and_clients
    burst = [(0x180 + k, bytes(8)) for k in range(8)]
    rig.send_many(burst)
    got = recv_n(listener, 8)
    assert [m.arbitration_id for m in got] == [c for c, _ in burst]
    gaps = [b.timestamp - a.timestamp for a, b in zip(got, got[1:])]
    assert gaps == pytest.approx([frame_bits(8) / BITRATE] * 7, abs=2e-6)


def test_malformed_arm_lines_are_counted_and_python_can_clients_never_see_fired(bus_and_clients) -> None:
    srv, (master, rig, _listener) = bus_and_clients
    raw = raw_session("127.0.0.1", srv.port, "vcan0")
    try:
        raw.sendall(b"< arm 080 1 2 18B 0 >< arm 080 2 1 18B 00 >< arm 88888 1 2 18B 00 >< arm 080 x 2 18B 00 >")

        def malformed() -> list[int]:
            return [c["malformed"] for c in srv.stats()["clients"] if c["state"] == "raw" and c["malformed"]]

        wait_for(lambda: sum(malformed()) >= 4, 10.0)
        assert malformed() == [4]
    finally:
        raw.close()
    pc = can.Bus(interface="socketcand", host="127.0.0.1", port=srv.port, channel="vcan0")
    try:
        raw_clients(srv, 4)
        now = time.time()
        rig.arm(0x080, now - 1.0, now + 30.0, [(0x18B, b"\x01")])
        waiting(srv, 1)
        master.send_many([(0x080, b"")])
        seen = []
        end = time.monotonic() + 5.0
        while len(seen) < 2 and time.monotonic() < end:
            m = pc.recv(0.2)
            if m is not None:
                seen.append(m.arbitration_id)
        assert seen == [0x080, 0x18B]
    finally:
        pc.shutdown()


def test_the_bus_measures_sync_to_first_rpdo_from_its_own_stamps(bus_and_clients) -> None:
    from devices.busload import SyncToRpdo
    from simulated_bus.vbus_client import query_stats, start_probe

    srv, (master, rig, listener) = bus_and_clients
    sync_s = frame_bits(0) / BITRATE
    probe = SyncToRpdo(0x080, (0x215,), sync_s, durations_s={0x18B: frame_bits(8) / BITRATE,
                                                              0x215: frame_bits(4) / BITRATE})
    assert start_probe("127.0.0.1", srv.port, "vcan0", probe)["ok"]
    master.send_many([(0x080, b"")])
    sync = recv_n(rig, 1)[0]
    rig.send_many([(0x18B, bytes(8))])
    recv_n(master, 1)
    time.sleep(0.01)                                 # a gap on the wire after it (a slower machine only widens it)
    master.send_many([(0x215, b"\x0f\x00\x00\x00")])
    got = recv_n(listener, 3)
    assert [m.arbitration_id for m in got] == [0x080, 0x18B, 0x215]
    figs = query_stats("127.0.0.1", srv.port)["probes"]["vcan0"]
    assert figs["sync_to_rpdo_cycles"] == 1 and figs["sync_unanswered"] == 0
    assert figs["sync_to_rpdo_p50_us"] == pytest.approx((got[2].timestamp - sync.timestamp + sync_s) * 1e6, abs=2.0)


@pytest.mark.parametrize("split", [False, True])
def test_a_burst_is_delivered_whole_or_in_two_parts_with_the_same_stamps(split: bool) -> None:
    with VirtualBusServer(port=0, hold_s=0.0, bitrate=BITRATE, burst_split=split) as srv:
        a, rx = SocketcandBus("vcan0", port=srv.port), SocketcandBus("vcan0", port=srv.port)
        try:
            raw_clients(srv, 2)
            a.send_many([(0x215 + k, bytes(4)) for k in range(3)])
            got = recv_n(rx, 3)
            assert [m.arbitration_id for m in got] == [0x215, 0x216, 0x217]
            gaps = [q.timestamp - p.timestamp for p, q in zip(got, got[1:])]
            assert gaps == pytest.approx([frame_bits(4) / BITRATE] * 2, abs=2e-6)
            assert srv.stats()["burst_split"] is split
        finally:
            a.shutdown()
            rx.shutdown()


def test_an_answer_armed_after_its_sync_ended_goes_out_at_once(bus_and_clients) -> None:
    srv, (master, rig, listener) = bus_and_clients
    rig.arm(0x080, time.time() + 3600.0, time.time() + 3601.0, [(0x1FF, b"\x00")])   # the SYNC triggers watching
    master.send_many([(0x080, b"")])
    sync = recv_n(rig, 1)[0]                          # plain: nothing armed for this one
    assert not isinstance(sync, FiredFrame)
    rig.arm(0x080, sync.timestamp - 0.001, sync.timestamp + 0.001, [(0x18B, b"\x01\x02")])    # late, for it
    got = recv_n(listener, 2)
    assert [m.arbitration_id for m in got] == [0x080, 0x18B] and got[1].timestamp > sync.timestamp
    mb = srv.stats()["mailboxes"]["vcan0"]
    assert (mb["sent"], mb["late"]) == (1, 1)
    rig.arm(0x080, sync.timestamp - 0.001, sync.timestamp + 0.001, [(0x18C, b"\x03")])       # more of it, later still
    assert [m.arbitration_id for m in recv_n(listener, 1)] == [0x18C]
    assert srv.stats()["mailboxes"]["vcan0"]["late"] == 2
