"""What only a kernel interface has, asserted on vcan0 with python-can's ``socketcan``
(no simulated rig: this test's own socket plays the devices, so every frame is known):

- kernel receive timestamps drive the rule "a TPDO stamped before this cycle's SYNC is
  not this cycle's input": both frames below are *received* after the SYNC (one thread
  owns the socket and reads it only after sending SYNC), only their kernel stamps differ;
- ``can_filters`` in the kernel (devices.deviceset.gateway_filters): the gateway's
  socket receives only its COB-ids plus NMT, SYNC/EMCY and heartbeats;
- ``receive_own_messages`` off: the gateway never reads back its own SYNC.
"""

from __future__ import annotations

import struct
import time

import can
import pytest
from can.interfaces.socketcan import constants
from vcan_support import CHANNEL

from devices.config import default_rig_config
from devices.deviceset import DeviceSet, gateway_filters
from simulated_bus.demo_config import demo_rig_text

pytestmark = pytest.mark.vcan


def _rig():
    import tomllib

    from devices.config import parse_rig_config

    return parse_rig_config(tomllib.loads(demo_rig_text(29536, True, "socketcan", CHANNEL, 20.0)))


@pytest.fixture
def gateway_and_peer():
    """A device set on vcan0 (opened, receiving in the caller's thread as the loop does), a
    plain socket to play the devices, and a plain listener that sees everything."""
    ds = DeviceSet(_rig())
    peer = can.Bus(interface="socketcan", channel=CHANNEL)
    listener = can.Bus(interface="socketcan", channel=CHANNEL)
    try:
        ds.open()
        ds.receive_inline()
        yield ds, peer, listener
    finally:
        ds.close()
        peer.shutdown()
        listener.shutdown()


def _drain(bus: can.BusABC, quiet_s: float = 0.3) -> list[can.Message]:
    out = []
    while (m := bus.recv(quiet_s)) is not None:
        out.append(m)
    return out


def _send(bus: can.BusABC, cob: int, data: bytes, extended: bool = False) -> None:
    bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=extended))


def test_the_kernel_stamp_not_the_receive_time_decides_this_cycles_input(gateway_and_peer):
    ds, peer, _ = gateway_and_peer
    rig = ds.rig
    enc = rig.device("encoder1").tpdos[0]
    pres = rig.device("pressure").tpdos[0]
    raw_p = struct.pack(pres.struct_format, *([1000] * len(pres.signals)))
    _send(peer, pres.cob_id, raw_p)                      # the answer to an earlier SYNC, still queued
    time.sleep(0.2)
    ds.sync()                                            # this cycle's SYNC (nothing received yet)
    _send(peer, enc.cob_id, struct.pack(enc.struct_format, 20000))
    ds.wait(0.5)
    inp = ds.read()
    assert "pressure TPDO1" in inp.missing, inp.missing  # received after the SYNC, stamped before it
    assert "encoder1 TPDO1" not in inp.missing
    assert ds.stats.late_tpdos == 1
    assert ds.stats.frames == 2                          # both were received, in this cycle
    scale = pres.signals[0].scale
    assert inp.values[pres.signals[0].name] == pytest.approx(pres.signals[0].offset + 1000 * scale)


def test_kernel_filters_pass_only_the_gateways_ids(gateway_and_peer):
    ds, peer, listener = gateway_and_peer
    flt = gateway_filters(ds.rig)
    raw = ds._bus.socket.getsockopt(constants.SOL_CAN_RAW, constants.CAN_RAW_FILTER, 8 * 64)
    assert len(raw) == 8 * len(flt)                      # the kernel holds our filter list
    wanted = [(0x18B, b"\x00\x00\x00\x00"), (0x70B, b"\x05"), (0x08B, bytes(8)), (0x58B, bytes(8))]
    others = [(0x7FF, bytes(8)), (0x123, bytes(8)), (0x480, bytes(8)), (0x1ABCDE, b"")]
    for cob, data in wanted + others:
        _send(peer, cob, data, extended=cob > 0x7FF)
    seen = {m.arbitration_id for m in _drain(listener)}
    assert seen == {c for c, _ in wanted + others}       # all six were on the bus
    ds.wait(0.3)
    assert ds.stats.frames == len(wanted)                # ... but the gateway's socket got only its own
    assert ds.stats.unknown_ids == 0


def test_the_gateway_never_receives_its_own_frames(gateway_and_peer):
    ds, _, listener = gateway_and_peer
    assert ds._bus.socket.getsockopt(constants.SOL_CAN_RAW, constants.CAN_RAW_RECV_OWN_MSGS) == 0
    ds.sync()                                            # SYNC 0x080 passes the SYNC/EMCY filter
    ds.neutral()                                         # three RPDOs pass their exact filters
    ds.wait(0.3)
    sent = [m.arbitration_id for m in _drain(listener)]        # SYNC, the master heartbeat (due), 3 RPDOs
    hb = 0x700 + ds.rig.gateway.node_id
    assert sent.count(ds.rig.gateway.sync_cob_id) == 1 and sent.count(hb) == 1 and len(sent) == 2 + len(ds.valves)
    assert ds.stats.frames == 0 and ds.stats.foreign_frames == 0


def test_default_rig_file_stays_on_socketcand():
    assert default_rig_config().bus.interface == "socketcand"    # the tier edits a copy, not the shipped file
