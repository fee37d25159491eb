"""The simulated nodes' SYNC answer (simulated_bus.sync_responder.SyncResponder): sent frame by frame
with a bounded wait for the transmit queue; an answer the bus refuses is counted per node
that had a frame in it, never raised into the bus's notifier (where canopen would only log
it and the loss would go unseen)."""

from __future__ import annotations

import threading

import can

from simulated_bus.sync_responder import SYNC_SEND_TIMEOUT_S, SyncResponder


class _Bus(can.BusABC):
    def __init__(self, refuse: bool) -> None:
        self.refuse = refuse
        self.sent: list[tuple[int, float | None]] = []
        super().__init__(channel="fake")

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.refuse:
            raise can.CanOperationError("Transmit buffer full")
        self.sent.append((msg.arbitration_id, timeout))

    def _recv_internal(self, timeout):
        return None, False


class _Network:
    def __init__(self, bus: can.BusABC) -> None:
        self.bus = bus
        self.send_lock = threading.Lock()
        self.subscribed: dict[int, object] = {}

    def subscribe(self, cob_id: int, cb) -> None:
        self.subscribed[cob_id] = cb


class _Node:
    def __init__(self, cobs: tuple[int, ...]) -> None:
        self.cobs = cobs
        self.send_errors = 0

    def on_sync(self, out: list[tuple[int, bytes]]) -> None:
        out.extend((c, b"\x01\x02") for c in self.cobs)


def _answer(refuse: bool) -> tuple[_Bus, list[_Node]]:
    bus = _Bus(refuse)
    net = _Network(bus)
    nodes = [_Node((0x18B,)), _Node(()), _Node((0x18E, 0x28E))]   # the middle one silent
    SyncResponder(net, nodes, 0x080)
    net.subscribed[0x080](0x080, b"", 0.0)
    bus.shutdown()
    return bus, nodes


def test_every_frame_waits_at_most_the_bounded_time_for_the_queue():
    bus, nodes = _answer(refuse=False)
    assert bus.sent == [(0x18B, SYNC_SEND_TIMEOUT_S), (0x18E, SYNC_SEND_TIMEOUT_S), (0x28E, SYNC_SEND_TIMEOUT_S)]
    assert [n.send_errors for n in nodes] == [0, 0, 0]


def test_a_refused_answer_is_counted_per_node_that_had_a_frame_in_it_and_not_raised():
    bus, nodes = _answer(refuse=True)
    assert bus.sent == []
    assert [n.send_errors for n in nodes] == [1, 0, 1]


def test_answering_is_flagged_while_the_answer_is_packed_and_sent_even_when_it_is_refused():
    seen: list[bool] = []
    for refuse in (False, True):
        bus = _Bus(refuse)
        net = _Network(bus)
        responder = SyncResponder(net, [_Node((0x18B,))], 0x080)
        bus.send = lambda msg, timeout=None, r=responder, b=bus: (seen.append(r.answering),     # noqa: E731
                                                                  _Bus.send(b, msg, timeout))
        assert responder.answering is False
        net.subscribed[0x080](0x080, b"", 0.0)
        assert responder.answering is False                  # cleared after, also after a refusal
        bus.shutdown()
    assert seen == [True, True]


def test_the_rig_model_does_not_step_while_a_sync_answer_is_being_sent():
    """RigRunner's model thread yields the interpreter to a SYNC answer (MODEL_SLICE_S): while
    ``answering`` is set it takes no step; once it is cleared the model catches up."""
    import dataclasses
    import time

    from devices.config import default_rig_config
    from hil.core.params import default_config
    from simulated_bus.rig_runner import RigRunner

    rig = default_rig_config()
    rig = dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, interface="virtual", channel="yield-test",
                                                           options={}))
    bus = can.Bus(interface="virtual", channel="yield-test")
    runner = RigRunner(rig, default_config(), bus=bus)
    try:
        runner.start()
        deadline = time.monotonic() + 5.0
        while runner.steps < 20 and time.monotonic() < deadline:     # running: bounded wait, no timing assertion
            time.sleep(0.01)
        assert runner.steps >= 20
        runner.responder.answering = True
        time.sleep(0.02)                                  # the step in progress, if any, ends
        frozen = runner.steps
        time.sleep(0.1)                                   # 200 steps of model time at 0.5 ms
        held = runner.steps
        runner.responder.answering = False
        deadline = time.monotonic() + 5.0
        while runner.steps <= held and time.monotonic() < deadline:
            time.sleep(0.01)
        assert held == frozen and runner.steps > held
    finally:
        runner.responder.answering = False
        runner.stop()
        bus.shutdown()


def test_the_ledger_counts_handled_answered_and_refused_syncs_with_their_stamps():
    """SyncLedger: one record per SYNC, replaced whole; an answer the bus took sets
    ``last_answer_s`` after its send; a refused one and an empty one (every node silent)
    do not."""
    import time

    stamps: list[float] = []
    bus = _Bus(refuse=False)
    bus.send = lambda msg, timeout=None: stamps.append(time.time())              # noqa: E731
    net = _Network(bus)
    node = _Node((0x18B,))
    responder = SyncResponder(net, [node], 0x080)
    assert responder.ledger.syncs == 0 and responder.ledger.last_answer_s is None
    net.subscribed[0x080](0x080, b"", 12.5)
    first = responder.ledger
    assert (first.syncs, first.answers, first.refused, first.last_sync_stamp_s) == (1, 1, 0, 12.5)
    assert first.last_answer_s >= stamps[-1]
    node.cobs = ()                                                              # nothing to send
    net.subscribed[0x080](0x080, b"", 12.6)
    bus.refuse = True
    bus.send = lambda msg, timeout=None: _Bus.send(bus, msg, timeout)            # noqa: E731
    node.cobs = (0x18B,)
    net.subscribed[0x080](0x080, b"", 12.7)
    last = responder.ledger
    assert (last.syncs, last.answers, last.refused, last.last_sync_stamp_s) == (3, 1, 1, 12.7)
    assert last.last_answer_s == first.last_answer_s
    assert first.syncs == 1                                                     # a record is never changed in place
    bus.shutdown()
