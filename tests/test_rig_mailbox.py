"""The simulated rig on the machine's clock answers SYNC from the virtual bus's transmit mailbox
(simulated_bus.rig_runner): once the valves have their commands the next answer is armed, the
bus sends it at the SYNC's end (the TPDOs back to back behind the SYNC on the wire), a SYNC
without its answer armed is answered live, and the rig says when it falls behind real time.
Judged by counts and by the bus's own stamps; no assertion bounds a duration."""

from __future__ import annotations

import time

import pytest

from devices.busload import frame_bits
from devices.deviceset import DeviceSet
from devices.socketcand import SocketcandBus
from hil.core.params import default_config
from simulated_bus.rig_runner import RigRunner
from simulated_bus.system import wait_for
from simulated_bus.vbus import VirtualBusServer


def _rig_on(port: int):
    import tomllib

    from devices.config import parse_rig_config
    from simulated_bus.demo_config import demo_rig_text

    return parse_rig_config(tomllib.loads(demo_rig_text(port)))


@pytest.fixture
def system():
    with VirtualBusServer(port=0, hold_s=0.0) as srv:
        rig = _rig_on(srv.port)
        runner = RigRunner(rig, default_config())
        runner.start()
        ds = DeviceSet(rig)
        try:
            ds.open(listen_s=0.0)
            ds.start_up()
            ds.receive_inline()
            yield srv, rig, runner, ds
        finally:
            ds.close()
            runner.stop()


def _cycles(ds: DeviceSet, n: int, period_s: float = 0.004) -> int:
    """``n`` cycles at a slow period (a loaded machine keeps up); returns the complete ones. After
    a stall the next SYNC comes at once and the rest a period apart again, never bunched (as the
    loop skips deadlines): the rig's prediction of the next SYNC holds again one cycle later."""
    complete = 0
    t = time.monotonic()
    for _ in range(n):
        t = max(t + period_s, time.monotonic())
        time.sleep(max(0.0, t - time.monotonic()))
        ds.sync()
        complete += ds.wait(2.0)
        ds.read()
        ds.write((0.0, 0.0, 0.0), "HOLD")
    return complete


def test_the_bus_sends_the_armed_answer_at_the_sync_s_end(system) -> None:
    srv, rig, runner, ds = system
    runner.period_s = 0.02                          # the rig predicts the next SYNC from the master's period:
    #                                                 valid half a period either side, far beyond a loaded machine's stalls
    n = 1 + sum(c["state"] == "raw" for c in srv.stats()["clients"])
    listener = SocketcandBus("vcan0", port=srv.port)
    try:
        assert wait_for(lambda: sum(c["state"] == "raw" for c in srv.stats()["clients"]) >= n, 10.0)
        assert _cycles(ds, 60, runner.period_s) == 60      # every TPDO of every cycle, armed or live
        st = runner.fault_status()
        assert st["mailbox"]["arming"] and st["mailbox"]["fired"] > 0
        assert st["mailbox"]["fired"] + st["mailbox"]["live"] == st["sync"]["syncs"]        # start-up's SYNC: live
        assert st["sync"]["answers"] == st["sync"]["syncs"]
        frames = []                                  # what it heard: the 60 SYNCs and the frame after the last
        syncs, end = 0, time.monotonic() + 60.0      # (heartbeats go on: read by count, bounded in time)
        while time.monotonic() < end and (m := listener.recv(1.0)) is not None:
            frames.append(m)
            if syncs >= 60:
                break
            syncs += m.arbitration_id == rig.gateway.sync_cob_id
        assert syncs >= 60, f"the listener heard {syncs} of the 60 SYNCs"
    finally:
        listener.shutdown()
    tpdo_ids = sorted(p.cob_id for d in rig.devices for p in d.tpdos)
    back_to_back = 0
    for i, m in enumerate(frames[:-1]):
        nxt = frames[i + 1]
        if m.arbitration_id == rig.gateway.sync_cob_id and nxt.arbitration_id == tpdo_ids[0]:
            gap = nxt.timestamp - m.timestamp - frame_bits(len(nxt.data)) / rig.bus.bitrate
            back_to_back += abs(gap) < 2e-6          # the first TPDO starts the instant the SYNC ends
    assert back_to_back >= st["mailbox"]["fired"] // 2


def test_a_rig_without_a_mailbox_answers_every_sync_live() -> None:
    import can

    from tests.helpers import new_channel, virtual_rig

    ch = new_channel("nomb")
    rig = virtual_rig(ch)
    buses = [can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)]
    runner = RigRunner(rig, default_config(), bus=buses[0])
    ds = DeviceSet(rig, bus=buses[1])
    try:
        runner.start()
        ds.open(listen_s=0.0)
        ds.start_up()
        ds.receive_inline()
        assert _cycles(ds, 20) == 20
        st = runner.fault_status()
        assert not st["mailbox"]["arming"] and st["mailbox"]["fired"] == 0 and st["mailbox"]["armed"] == 0
    finally:
        ds.close()
        runner.stop()
        for b in buses:
            b.shutdown()


def test_the_rig_says_once_when_it_falls_behind_real_time_and_again_when_twice_as_far() -> None:
    import can

    from tests.helpers import new_channel, virtual_rig

    said: list[str] = []
    rig = virtual_rig(new_channel("behind"))
    bus = can.Bus(interface="virtual", channel=rig.bus.channel)
    runner = RigRunner(rig, default_config(), bus=bus, report=said.append)
    try:
        for _ in range(1000):
            runner.note_delay(0.0001)                # on time: nothing said
        assert said == []
        for _ in range(300):
            runner.note_delay(0.12)
        assert said == ["simulated rig 120 ms behind real time: the machine is too slow for 500 Hz; use --rate"]
        for _ in range(300):
            runner.note_delay(0.15)                  # worse, but not twice as far
        assert len(said) == 1
        for _ in range(300):
            runner.note_delay(0.3)
        assert len(said) == 2 and said[1].startswith("simulated rig 300 ms behind real time")
        assert runner.fault_status()["behind_ms"] == 300.0
    finally:
        bus.shutdown()


class _AheadRig:
    """What AnswerAhead needs of the rig, on a clock stepped by hand: each SYNC's answer is set
    by the test (the responder's ledger), and what the rig says is recorded."""

    def __init__(self) -> None:
        import threading
        from types import SimpleNamespace

        from hil.core.clock import SimClock
        from simulated_bus.sync_responder import SyncLedger

        self.clock = SimClock()
        self.lock = threading.Lock()
        self.period_s = 0.002
        self.sync_id = 0x080
        self.responder = SimpleNamespace(answered_by_mailbox=False, ledger=SyncLedger(), pack=lambda: ((), ()))
        self.valve_nodes = ()
        self.bus = None
        self.said: list[tuple[float, int]] = []

    def advance_model(self, now: float) -> None: ...

    def mono(self, stamp_s: float) -> float:
        return stamp_s

    def mono_of(self, stamp_s: float) -> float:
        return stamp_s

    def sample_sensors(self) -> None: ...

    def note_delay(self, delay_s: float) -> None: ...

    def answers_missed(self, share: float, syncs: int) -> None:
        self.said.append((share, syncs))


def _syncs(ahead, rig, outcomes: str) -> None:
    """One SYNC per letter, through the rig's listeners (Front, the responder, Back): f its armed
    answer sent by the bus at its end, l armed after it ended (the bus sends it late), q answered
    live 0.4 ms after it, s answered live 1.2 ms after it (over half the 2 ms period), x nothing
    to answer."""
    import can

    from devices.socketcand import FiredFrame
    from simulated_bus.rig_answer_ahead import Back, Front

    front, back = Front(ahead, rig.sync_id), Back(ahead, rig.sync_id)
    for o in outcomes:
        stamp = rig.clock.now_s = rig.clock.now_s + rig.period_s
        ahead.armed_for = stamp if o in "fl" else None
        cls = FiredFrame if o == "f" else can.Message
        msg = cls(timestamp=stamp, arbitration_id=rig.sync_id, is_extended_id=False, data=b"")
        front.on_message_received(msg)
        led = rig.responder.ledger._replace(syncs=rig.responder.ledger.syncs + 1, last_sync_stamp_s=stamp)
        if o != "x":                                          # the responder: answered (by the mailbox, or live)
            lag = {"q": 0.0004, "s": 0.0012}.get(o, 0.0)
            led = led._replace(answers=led.answers + 1, last_answer_s=stamp + lag)
        rig.responder.ledger = led
        rig.responder.answered_by_mailbox = False
        back.on_message_received(msg)


def test_the_rig_says_when_its_answers_miss_their_syncs_over_a_window() -> None:
    from simulated_bus.rig_answer_ahead import MISSED_SHARE_TOO_SLOW, MISSED_WINDOW, AnswerAhead

    w = MISSED_WINDOW
    bound = round(MISSED_SHARE_TOO_SLOW * w)                 # 300 of 1000
    rig = _AheadRig()
    ahead = AnswerAhead(rig)
    ahead.arming = True
    _syncs(ahead, rig, "x" * 400)                            # nothing answered: nothing judged
    half = bound // 2
    _syncs(ahead, rig, "f" * (w - bound - 100) + "q" * 100 + "l" * half + "s" * half)   # at the bound: not above
    assert rig.said == []
    assert ahead.status()["late"] == half
    _syncs(ahead, rig, "fq" * ((w - bound - 2) // 2) + "ls" * (half + 1))               # two more: above it
    assert rig.said == [((bound + 2) / w, w)]
    _syncs(ahead, rig, "s" * (w - 1))                        # a window not yet full: nothing
    assert len(rig.said) == 1


def test_the_rig_says_once_that_its_answers_miss_their_syncs() -> None:
    import can

    from tests.helpers import new_channel, virtual_rig

    said: list[str] = []
    rig = virtual_rig(new_channel("missed"))
    bus = can.Bus(interface="virtual", channel=rig.bus.channel)
    runner = RigRunner(rig, default_config(), bus=bus, report=said.append)
    try:
        runner.answers_missed(0.62, 1000)
        runner.answers_missed(0.89, 1000)
        assert said == ["simulated rig behind real time: its answers missed 62 % of the last 1000 SYNCs: the machine "
                        "is too slow for 500 Hz; use --rate"]
        assert runner.reports == said
    finally:
        bus.shutdown()
