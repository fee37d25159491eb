"""Wire time on the virtual bus: frames serialised at the bitrate, in arbitration order.

The model (simulated_bus/wire.py) is tested in virtual time, exactly. The server is tested
through raw sockets, using the stamps the bus puts on each frame. The bus stamps each
frame with the end of its time on the wire, so the stamps are exact whatever the machine's
load. Only the order and the completeness of delivery depend on the server's loop. Bitrates
are low here (50 kbit/s) so that a burst lasts long compared with a stall of this machine.
No assertion bounds a duration.
"""

from __future__ import annotations

import contextlib
import socket
import time

import pytest

from devices.busload import frame_bits
from simulated_bus.vbus import VirtualBusServer
from simulated_bus.wire import Wire, arbitration_key


# --------------------------------------------------------------------------- the model, virtual time
def drain(w: Wire, t_s: float) -> list[tuple[float, object]]:
    out = []
    while (due := w.next_due_s()) is not None:
        t_s = max(t_s, due)
        out += w.advance(t_s)
    return out


def test_arbitration_key_orders_ids_and_standard_before_extended_of_the_same_base() -> None:
    assert arbitration_key(0x080, False) < arbitration_key(0x181, False) < arbitration_key(0x7FF, False)
    base = 0x123
    ext_same_base = (base << 18) | 0x00001
    assert arbitration_key(base, False) < arbitration_key(ext_same_base, True)
    assert arbitration_key(ext_same_base, True) < arbitration_key(base + 1, False)
    assert arbitration_key(base << 18, True) < arbitration_key((base << 18) | 1, True)


def test_frames_waiting_together_leave_in_id_order_at_the_bit_time_spacing() -> None:
    bitrate = 1_000_000
    w = Wire(bitrate, max_queue=100)
    ids = [0x7FF, 0x181, 0x080, 0x281, 0x000, 0x1A0]
    for cid in ids:
        w.offer(0.0, arbitration_key(cid, False), frame_bits(8), cid)
    out = drain(w, 0.0)
    assert [cid for _t, cid in out] == sorted(ids)
    t_frame = frame_bits(8) / bitrate
    assert [t for t, _ in out] == pytest.approx([t_frame * (k + 1) for k in range(len(ids))], abs=1e-12)
    assert w.queued == len(ids) - 1 and w.max_wait_s == pytest.approx(t_frame * (len(ids) - 1))


def test_a_started_frame_is_not_pre_empted_but_waiting_ones_are() -> None:
    w = Wire(1_000_000, max_queue=100)
    t8 = frame_bits(8) * 1e-6
    w.offer(0.0, arbitration_key(0x700, False), frame_bits(8), "a1")
    w.offer(0.0, arbitration_key(0x701, False), frame_bits(8), "a2")
    assert w.advance(0.0) == []                      # a1 on the wire, a2 waiting
    w.offer(0.5 * t8, arbitration_key(0x080, False), frame_bits(0), "sync")
    out = drain(w, 0.5 * t8)
    assert [x for _t, x in out] == ["a1", "sync", "a2"]
    assert out[1][0] == pytest.approx(t8 + frame_bits(0) * 1e-6)


def test_a_channel_carries_no_more_than_its_bitrate_and_the_excess_waits_or_is_counted() -> None:
    bitrate, bits = 125_000, frame_bits(8)
    w = Wire(bitrate, max_queue=500)
    offered = 2000                                  # 2000 frames/s for 1 s: far above 125e3 / 135 = 926/s
    for k in range(offered):
        w.offer(k / offered, arbitration_key(0x200, False), bits, k)
    got = w.advance(1.0)
    assert len(got) <= int(1.0 * bitrate / bits) + 1
    assert len(got) + len(w.pending) + len(w.inflight) + w.drops == offered
    assert w.drops > 0 and w.queued > 0
    assert [k for _t, k in got] == sorted(k for _t, k in got)      # one id: first come, first served


def _random_offers(seed: int, n: int = 300) -> list[tuple[float, int, int, int]]:
    """(arrival s, id, bits, item) in arrival order: bursts of a few frames, gaps, ties."""
    import random

    rng = random.Random(seed)
    t, out = 0.0, []
    for k in range(n):
        t += rng.choice((0.0, 0.0, 20e-6, 60e-6, 400e-6))
        out.append((t, rng.randrange(0x000, 0x800), frame_bits(rng.randrange(9)), k))
    return out


@pytest.mark.parametrize("seed", range(6))
def test_advancing_late_starts_every_frame_when_advancing_at_every_boundary_would(seed: int) -> None:
    offers = _random_offers(seed)
    exact = Wire(1_000_000, max_queue=10_000)       # advanced at every arrival and every boundary
    late = Wire(1_000_000, max_queue=10_000)        # advanced only now and then
    got_exact, got_late = [], []
    import random

    rng = random.Random(seed + 100)
    for k, (t_arr, cid, bits, item) in enumerate(offers):
        while (due := exact.next_due_s()) is not None and due < t_arr:   # a frame arriving at a boundary competes there
            got_exact += exact.advance(due)
        exact.offer(t_arr, arbitration_key(cid, False), bits, item)
        late.offer(t_arr, arbitration_key(cid, False), bits, item)
        if k + 1 == len(offers) or offers[k + 1][0] > t_arr:             # frames arriving together compete together
            got_exact += exact.advance(t_arr)
            if rng.random() < 0.1:
                got_late += late.advance(t_arr)
    got_exact += drain(exact, offers[-1][0])
    got_late += drain(late, offers[-1][0])
    assert got_late == got_exact and len(got_exact) == len(offers)


def test_a_frame_ending_can_make_frames_arrive_that_compete_at_that_instant() -> None:
    w = Wire(1_000_000, max_queue=100)
    fired = []

    def on_end(t_end: float, item: object) -> None:
        if item == "sync":
            fired.append(t_end)
            w.offer(t_end, arbitration_key(0x181, False), frame_bits(8), "tpdo")

    w.on_end = on_end
    w.offer(0.0, arbitration_key(0x080, False), frame_bits(0), "sync")
    w.offer(0.0, arbitration_key(0x701, False), frame_bits(1), "heartbeat")
    out = drain(w, 0.0)                                  # one late call: the mailbox still wins at the SYNC's end
    t_sync = frame_bits(0) * 1e-6
    assert fired == [pytest.approx(t_sync)]
    assert [x for _t, x in out] == ["sync", "tpdo", "heartbeat"]
    assert out[1][0] == pytest.approx(t_sync + frame_bits(8) * 1e-6)
    assert w.idle_at_s() is None


def test_the_wire_says_when_it_falls_idle() -> None:
    w = Wire(1_000_000, max_queue=100)
    for cid in (0x181, 0x182, 0x183):
        w.offer(1.0, arbitration_key(cid, False), frame_bits(8), cid)
    assert w.idle_at_s() == pytest.approx(1.0 + 3 * frame_bits(8) * 1e-6)
    w.advance(1.0)
    assert w.idle_at_s() == pytest.approx(1.0 + 3 * frame_bits(8) * 1e-6)


# --------------------------------------------------------------------------- the server
def raw_client(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=10)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    assert s.recv(256) == b"< hi >"
    s.sendall(b"< open vcan0 >")
    assert s.recv(256) == b"< ok >"
    s.sendall(b"< rawmode >")
    assert s.recv(256) == b"< ok >"
    return s


def read_frames(s: socket.socket, n: int, timeout_s: float = 60.0) -> list[tuple[int, float, str]]:
    """(id, stamp s, hex data) of the next ``n`` frames; fails (does not hang) after ``timeout_s``."""
    buf, out = b"", []
    deadline = time.monotonic() + timeout_s
    while len(out) < n:
        s.settimeout(max(0.01, deadline - time.monotonic()))
        try:
            chunk = s.recv(65536)
        except TimeoutError:
            raise AssertionError(f"{len(out)} of {n} frames within {timeout_s} s") from None
        assert chunk, "the bus closed the connection"
        buf += chunk
        *lines, buf = buf.split(b">")
        for ln in lines:
            tok = ln.split()
            if tok[:2] == [b"<", b"frame"]:
                out.append((int(tok[2], 16), float(tok[3]), tok[4].decode() if len(tok) > 4 else ""))
    return out


@pytest.fixture
def wire_bus():
    """A bus with wire time at 50 kbit/s (a 8-byte frame: 2.7 ms on the wire) and its sockets."""
    socks: list[socket.socket] = []
    with VirtualBusServer(port=0, bitrate=50_000, hold_s=0.0, wire_time=True) as srv:
        def connect() -> socket.socket:
            socks.append(raw_client(srv.port))
            return socks[-1]
        try:
            yield srv, connect
        finally:
            for s in socks:
                with contextlib.suppress(OSError):
                    s.close()


def send_line(s: socket.socket, frames: list[tuple[int, int]]) -> None:
    """(id, dlc) frames in one write."""
    s.sendall(b"".join(b"< send %03X %d %s >" % (cid, n, b" ".join([b"aa"] * n)) for cid, n in frames))


def test_two_senders_bursts_arrive_in_id_order_spaced_by_their_bits(wire_bus) -> None:
    srv, connect = wire_bus
    rx, a, b = connect(), connect(), connect()
    time.sleep(0.05)       # the rawmode hold (0 here) and the registration of all three
    burst_a = [(0x700 + k, 8) for k in range(40)]          # 40 x 2.7 ms = 108 ms on the wire
    burst_b = [(0x100 + k, 8) for k in (4, 2, 0, 3, 1)]     # sent second, in no particular order
    send_line(a, burst_a)
    send_line(b, burst_b)
    got = read_frames(rx, len(burst_a) + len(burst_b))
    ids = [cid for cid, _t, _d in got]
    assert sorted(ids) == sorted(c for c, _ in burst_a + burst_b)                # nothing lost
    pos_b = [ids.index(0x100 + k) for k in range(5)]
    assert pos_b == sorted(pos_b)                                                  # b's in id order
    assert max(pos_b) < ids.index(0x700 + 39)          # b's overtook a's frames that were still waiting
    assert [c for c in ids if c >= 0x700] == [c for c, _ in burst_a]
    t_frame = frame_bits(8) / srv.bitrate
    gaps = [t2 - t1 for (_a, t1, _x), (_b, t2, _y) in zip(got, got[1:])]
    assert min(gaps) >= t_frame - 2e-6                  # stamps: end of each frame on the wire (1 us rounding)
    st = srv.stats()["channels"]["vcan0"]
    assert st["frames"] == 45 and st["wire"]["queued"] >= 40 and st["wire"]["drops"] == 0


def test_excess_over_the_bitrate_queues_and_is_counted_never_dropped_silently(wire_bus) -> None:
    srv, connect = wire_bus
    rx, tx = connect(), connect()
    time.sleep(0.05)
    n = 60                                             # 60 x 2.7 ms = 162 ms of wire for one write
    send_line(tx, [(0x300, 8)] * n)
    got = read_frames(rx, n)
    stamps = [t for _c, t, _d in got]
    t_frame = frame_bits(8) / srv.bitrate
    assert stamps[-1] - stamps[0] >= (n - 1) * t_frame - 2e-6      # no faster than the wire allows
    w = srv.stats()["channels"]["vcan0"]["wire"]
    assert w["queued"] == n - 1 and w["max_waiting"] >= n - 1 and w["drops"] == 0
    assert w["busy_s"] == pytest.approx(n * t_frame, rel=1e-6)


def test_a_full_wire_queue_drops_and_counts() -> None:
    with VirtualBusServer(port=0, bitrate=50_000, hold_s=0.0, queue_frames=10) as srv:
        rx, tx = raw_client(srv.port), raw_client(srv.port)
        try:
            time.sleep(0.05)
            send_line(tx, [(0x300, 8)] * 30)
            got = read_frames(rx, 10)
            st = srv.stats()
            assert len(got) == 10 and st["channels"]["vcan0"]["wire"]["drops"] == 20
            assert st["drops"] >= 20                               # in the bus totals too
        finally:
            rx.close()
            tx.close()


def test_wire_time_is_on_by_default_and_can_be_turned_off() -> None:
    from simulated_bus import vbus

    assert vbus._parser().parse_args([]).wire_time is True
    assert vbus._parser().parse_args(["--no-wire-time"]).wire_time is False
    with VirtualBusServer(port=0) as srv:
        assert srv.stats()["wire_time"] is True and "wire" in srv.stats()["channels"]["vcan0"]
    with VirtualBusServer(port=0, wire_time=False) as srv:
        assert srv.stats()["wire_time"] is False and "wire" not in srv.stats()["channels"]["vcan0"]


# --------------------------------------------------------------------------- SYNC -> RPDO, the floor
def test_sync_to_rpdo_takes_the_first_rpdo_of_each_cycle_from_the_start_of_sync() -> None:
    from devices.busload import SyncToRpdo

    p = SyncToRpdo(0x080, (0x215, 0x216), sync_duration_s=55e-6)
    frames = [(0x080, 1.000), (0x18B, 1.0003), (0x215, 1.0010), (0x216, 1.0011),    # cycle 1: 1.055 ms
              (0x080, 1.002), (0x18B, 1.0025),                                     # cycle 2: no RPDO
              (0x080, 1.004), (0x216, 1.0052), (0x215, 1.0053)]                    # cycle 3: first is 0x216
    for cob, t in frames:
        p.feed(cob, t)
    assert list(p.latencies_s) == pytest.approx([1.055e-3, 1.255e-3])
    got = p.percentiles_us()
    assert got["sync_to_rpdo_cycles"] == 2 and got["sync_unanswered"] == 1
    assert got["sync_to_rpdo_p50_us"] == pytest.approx(1255.0) and got["sync_to_rpdo_p99_us"] == pytest.approx(1255.0)


def test_an_answer_queued_behind_the_next_sync_is_its_own_cycles_late_answer() -> None:
    from devices.busload import SyncToRpdo

    p = SyncToRpdo(0x080, (0x215,), sync_duration_s=55e-6, durations_s={0x215: 95e-6, 0x18B: 135e-6})
    frames = [(0x080, 1.000), (0x18B, 1.0009), (0x215, 1.0012),                    # cycle 1: 1.255 ms
              (0x080, 1.002), (0x18B, 1.0039),                                     # cycle 2: its RPDO waits...
              (0x080, 1.004055), (0x215, 1.00415),                                 # ...behind SYNC 3: 2.205 ms
              (0x18B, 1.0049), (0x215, 1.0051)]                                    # cycle 3: 1.1 ms
    for cob, t in frames:
        p.feed(cob, t)
    assert list(p.latencies_s) == pytest.approx([1.255e-3, 2.205e-3, 1.1e-3])
    got = p.percentiles_us()
    assert got["sync_unanswered"] == 0 and got["sync_late_answers"] == 1 and got["sync_to_rpdo_cycles"] == 3


def test_rpdos_back_to_back_behind_a_sync_are_the_cycle_befores_answer_or_its_rest() -> None:
    from devices.busload import SyncToRpdo

    rig_frames = {0x18B: 135e-6, 0x197: 95e-6, 0x215: 95e-6, 0x216: 95e-6, 0x217: 95e-6}
    p = SyncToRpdo(0x080, (0x215,), sync_duration_s=55e-6, durations_s=rig_frames)
    for cob, t in [(0x080, 1.000), (0x215, 1.0012), (0x080, 1.002), (0x215, 1.0035)]:   # a silent rig
        p.feed(cob, t)
    assert list(p.latencies_s) == pytest.approx([1.255e-3, 1.555e-3])
    assert p.late_answers == 0 and p.unanswered == 0
    r = SyncToRpdo(0x080, (0x215, 0x216, 0x217), sync_duration_s=55e-6, durations_s=rig_frames)
    for cob, t in [(0x080, 1.000), (0x18B, 1.0009), (0x215, 1.0019),        # cycle 1 answered by 0x215...
                   (0x080, 1.002), (0x216, 1.002095), (0x217, 1.00219),      # ...its 0x216, 0x217 behind SYNC 2
                   (0x18B, 1.0029), (0x215, 1.0035), (0x216, 1.0036)]:      # cycle 2's answer
        r.feed(cob, t)
    assert list(r.latencies_s) == pytest.approx([1.955e-3, 1.555e-3]) and r.late_answers == 0
    assert r.unanswered == 0
    r = SyncToRpdo(0x080, (0x215,), sync_duration_s=55e-6, durations_s=rig_frames)
    for cob, t in [(0x080, 1.000), (0x18B, 1.0009),                           # a slow rig: cycle 1's...
                   (0x080, 1.002), (0x197, 1.002095), (0x215, 1.00219),      # ...last TPDO and RPDO behind SYNC 2
                   (0x18B, 1.0029), (0x215, 1.0035)]:
        r.feed(cob, t)
    assert list(r.latencies_s) == pytest.approx([2.245e-3, 1.555e-3]) and r.late_answers == 1
    q = SyncToRpdo(0x080, (0x215,), sync_duration_s=55e-6, durations_s=rig_frames)
    for cob, t in [(0x080, 1.000), (0x080, 1.002), (0x215, 1.0032)]:    # cycle 1 unanswered, 2 answered late
        q.feed(cob, t)
    assert list(q.latencies_s) == pytest.approx([1.255e-3]) and q.late_answers == 0 and q.unanswered == 1


def test_the_wire_floor_of_the_shipped_rig_is_sync_every_tpdo_and_one_rpdo() -> None:
    from devices.busload import cycle_budget
    from devices.config import load_rig_config

    rig = load_rig_config(None)
    b = cycle_budget(rig)
    tpdo = [f for f in b.frames if f.kind == "tpdo"]
    rpdo = [f for f in b.frames if f.kind == "rpdo"]
    assert b.frames[0].name == "SYNC" and len(tpdo) == sum(len(d.tpdos) for d in rig.devices) > 0
    assert [f.cob_id for f in rpdo] == [p.cob_id for d in rig.devices for p in d.rpdos]
    assert b.wire_floor_s == pytest.approx((frame_bits(0) + sum(f.bits for f in tpdo) + rpdo[0].bits) / b.bitrate)
    assert b.as_dict()["wire_floor_us"] == pytest.approx(b.wire_floor_s * 1e6, abs=0.1)
