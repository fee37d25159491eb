"""Frame bytes, exactly, in the manner of canopen's test_pdo: PDO codecs
(devices/pdo.py) for every PDO of the default configuration, raw <-> SI at the ends
of every type, clipping and NaN accounting, DLC checks; EMCY, heartbeat and NMT
frames (devices/cia301.py); CiA 408 control and status words (devices/valve.py).

Expected bytes are written out by hand; canopen's own PDO map (built from the
shipped EDS files) is a second, independent encoder of the same mappings.
"""

from __future__ import annotations

import itertools
import math
import struct

import canopen
import pytest

from devices.cia301 import (
    EMCY_TEXT,
    HB_BOOTUP,
    HB_OPERATIONAL,
    HB_PRE_OPERATIONAL,
    HB_STOPPED,
    NMT_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    NMT_START,
    NMT_STOP,
    FrameError,
    cob_emcy,
    cob_heartbeat,
    cob_sdo_rx,
    cob_sdo_tx,
    decode_emcy,
    decode_heartbeat,
    encode_emcy,
    nmt_frame,
)
from devices.config import Pdo, Signal, default_rig_config
from devices.deviceset import eds_path, make_driver
from devices.pdo import PdoCodec
from devices.valve import (
    STATE_ACTIVE,
    STATE_DISABLED,
    STATE_FAULT_HOLD,
    STATE_HOLD,
    ValveDriver,
    ValveStatus,
    control_word,
    state_from_status,
    status_word,
)

RIG = default_rig_config()
RAD_PER_COUNT = 2 * math.pi / 65536       # 16-bit single-turn encoder
M_PER_COUNT = 0.2 / 32767                 # 0 .. 0.2 m over INT16 0 .. 32767
PA_PER_COUNT = 25e6 / 32767               # 0 .. 250 bar over INT16 0 .. 32767
SPOOL_PER_COUNT = 1 / 16384               # CiA 408: 16384 = 100 % stroke


def _pdo(device: str, kind: str, number: int) -> Pdo:
    d = RIG.device(device)
    return next(p for p in (d.tpdos if kind == "tpdo" else d.rpdos) if p.number == number)


def _all_pdos():
    for d in RIG.devices:
        for kind, pdos in (("tpdo", d.tpdos), ("rpdo", d.rpdos)):
            for p in pdos:
                yield d.name, kind, p.number


# (device, kind, number) -> (SI values, raw values, frame bytes as hex)
EXACT = {
    ("encoder1", "tpdo", 1): ([math.pi / 2], [16384], "00400000"),
    ("encoder2", "tpdo", 1): ([math.pi], [32768], "00800000"),
    ("pot3", "tpdo", 1): ([0.05], [8192], "0020"),
    ("pressure", "tpdo", 1): ([0.0, 1e7, 2.5e7, -1e5], [0, 13107, 32767, -131], "00003333ff7f7dff"),
    ("pressure", "tpdo", 2): ([2e7, 5e6, 2.1e7], [26214, 6553, 27524], "66669919846b"),
    ("valve1", "tpdo", 1): ([0x8007, -0.25], [0x8007, -4096], "078000f0"),
    ("valve2", "tpdo", 1): ([0x0003, 0.0], [3, 0], "03000000"),
    ("valve3", "tpdo", 1): ([0x0018, 1.0], [0x18, 16384], "18000040"),
    ("valve1", "rpdo", 1): ([0x0007, 0.5], [7, 8192], "07000020"),
    ("valve2", "rpdo", 1): ([0x0003, -1.0], [3, -16384], "030000c0"),
    ("valve3", "rpdo", 1): ([0x000B, 0.125], [0x0B, 2048], "0b000008"),
}
# half a count of each signal, for decoding back to the chosen SI values
COUNT = {"q1_rad": RAD_PER_COUNT, "q2_rad": RAD_PER_COUNT, "q3_m": M_PER_COUNT}


def _count(name: str) -> float:
    if name in COUNT:
        return COUNT[name]
    if name.endswith("_pa"):
        return PA_PER_COUNT
    if name.startswith(("spool", "u")):
        return SPOOL_PER_COUNT
    return 1.0


def test_exact_table_covers_every_pdo_of_the_default_configuration():
    assert sorted(_all_pdos()) == sorted(EXACT)


@pytest.mark.parametrize("key", sorted(EXACT), ids=lambda k: f"{k[0]}-{k[1]}{k[2]}")
def test_pdo_exact_bytes(key):
    si, raws, hexbytes = EXACT[key]
    pdo = _pdo(*key)
    codec = PdoCodec(pdo)
    frame = bytes.fromhex(hexbytes)
    assert codec.dlc == len(frame)
    assert codec.encode(si) == frame
    assert codec.clipped == 0
    assert codec.encode_raw(raws) == frame
    assert codec.decode_raw(frame) == tuple(raws)
    got = codec.decode(frame)
    assert len(got) == len(si)
    for name, g, want in zip(codec.names, got, si):
        assert abs(g - want) <= 0.5 * _count(name) * (1 + 1e-9), name
    assert codec.decode(bytearray(frame)) == got


@pytest.mark.parametrize("key", sorted(EXACT), ids=lambda k: f"{k[0]}-{k[1]}{k[2]}")
def test_pdo_bytes_agree_with_canopen_pdo_map(key):
    """canopen's PDO map, built from the device's EDS with the configured mapping, packs the same bytes."""
    _, raws, hexbytes = EXACT[key]
    d = RIG.device(key[0])
    pdo = _pdo(*key)
    node = canopen.RemoteNode(d.node_id, eds_path(d.profile))
    m = (node.tpdo if key[1] == "tpdo" else node.rpdo)[pdo.number]
    m.clear()
    for s in pdo.signals:
        m.add_variable(s.index, s.subindex)
    for var, r in zip(m.map, raws):
        var.raw = r
    assert bytes(m.data) == bytes.fromhex(hexbytes)
    m.data = bytearray(bytes.fromhex(hexbytes))
    assert [v.raw for v in m.map] == raws


def test_valve_rpdo_active_half_stroke():
    """The example of the design: ACTIVE + spool 0.5 = control word 0x0007, setpoint 8192."""
    drv = make_driver(RIG.device("valve1"))
    assert isinstance(drv, ValveDriver)
    assert drv.encode_command(STATE_ACTIVE, 0.5) == bytes([0x07, 0x00, 0x00, 0x20])


@pytest.mark.parametrize("state,spool,reset,hexbytes", [
    (STATE_ACTIVE, 0.5, False, "07000020"),
    (STATE_ACTIVE, -1.0, False, "070000c0"),
    (STATE_ACTIVE, 1.0, False, "07000040"),
    (STATE_ACTIVE, -0.25, False, "070000f0"),
    (STATE_HOLD, 0.5, False, "03000000"),          # setpoint 0 unless ACTIVE
    (STATE_DISABLED, -0.7, False, "00000000"),
    (STATE_HOLD, 0.0, True, "0b000000"),
    (STATE_DISABLED, 0.0, True, "08000000"),
    (STATE_ACTIVE, 0.3, True, "0f003313"),         # 0.3 * 16384 = 4915.2 -> 4915
])
def test_valve_encode_command(state, spool, reset, hexbytes):
    drv = ValveDriver(RIG.device("valve2"))
    assert drv.encode_command(state, spool, reset) == bytes.fromhex(hexbytes)
    assert drv.rpdo_codecs[0].clipped == 0


def test_valve_encode_command_clips_and_counts():
    drv = ValveDriver(RIG.device("valve3"))
    assert drv.encode_command(STATE_ACTIVE, 2.0) == bytes.fromhex("0700ff7f")
    assert drv.encode_command(STATE_ACTIVE, -2.0) == bytes.fromhex("07000080")   # -32768: the end, no clip
    assert drv.encode_command(STATE_ACTIVE, -3.0) == bytes.fromhex("07000080")
    assert drv.encode_command(STATE_ACTIVE, math.nan) == bytes.fromhex("07000000")
    assert drv.rpdo_codecs[0].clipped == 3
    assert drv.encode_command(STATE_HOLD, math.nan) == bytes.fromhex("03000000")
    assert drv.rpdo_codecs[0].clipped == 3


# --------------------------------------------------------------------------- range ends of every type

RANGES = [("u8", 0, 255, "B"), ("i8", -128, 127, "b"), ("u16", 0, 65535, "H"), ("i16", -32768, 32767, "h"),
          ("u32", 0, 4294967295, "I"), ("i32", -2147483648, 2147483647, "i")]


def _one(typ: str, scale: float = 1.0, offset: float = 0.0, n: int = 1) -> Pdo:
    return Pdo(1, 0x181, tuple(Signal(0x2000, i + 1, typ, f"x{i}", scale, offset) for i in range(n)))


@pytest.mark.parametrize("typ,lo,hi,code", RANGES)
def test_raw_range_and_format_of_each_type(typ, lo, hi, code):
    sig = Signal(0x2000, 1, typ, "x", 1.0, 0.0)
    assert sig.raw_range == (lo, hi)
    assert sig.bits == 8 * struct.calcsize(code)
    assert _one(typ, n=2).struct_format == "<" + code * 2


@pytest.mark.parametrize("scale,offset", [(1.0, 0.0), (0.001, 5.0), (-2.5e-4, -1.0), (762.9627369609058, 0.0)])
@pytest.mark.parametrize("typ,lo,hi,code", RANGES)
def test_round_trip_at_the_range_ends(typ, lo, hi, code, scale, offset):
    codec = PdoCodec(_one(typ, scale, offset, n=2))
    frame = struct.pack("<" + code * 2, lo, hi)
    si = codec.decode(frame)
    assert si == [offset + scale * lo, offset + scale * hi]
    assert codec.encode(si) == frame
    assert codec.clipped == 0


@pytest.mark.parametrize("key", sorted(EXACT), ids=lambda k: f"{k[0]}-{k[1]}{k[2]}")
def test_default_signals_round_trip_at_their_range_ends(key):
    codec = PdoCodec(_pdo(*key))
    for end in (0, 1):
        raws = [s.raw_range[end] for s in codec.pdo.signals]
        frame = codec.encode_raw(raws)
        assert codec.encode(codec.decode(frame)) == frame
        assert codec.decode_raw(frame) == tuple(raws)
    assert codec.clipped == 0


@pytest.mark.parametrize("typ,lo,hi,code", RANGES)
def test_clipping_at_encode_is_counted(typ, lo, hi, code):
    codec = PdoCodec(_one(typ, 1.0, 0.0, n=2))
    assert codec.encode([lo - 1, hi + 1]) == struct.pack("<" + code * 2, lo, hi)
    assert codec.clipped == 2
    assert codec.encode([lo - 1e6, hi]) == struct.pack("<" + code * 2, lo, hi)
    assert codec.clipped == 3
    assert codec.encode([lo, hi]) == struct.pack("<" + code * 2, lo, hi)     # the ends themselves: no clip
    assert codec.clipped == 3


def test_clipping_with_scale_and_offset():
    codec = PdoCodec(_pdo("pot3", "tpdo", 1))
    assert codec.encode([0.3]) == bytes.fromhex("ff7f")         # 0.3 m > 0.2 m full scale
    assert codec.encode([-0.3]) == bytes.fromhex("0080")
    assert codec.clipped == 2
    codec = PdoCodec(_one("u16", 0.5, 100.0))
    assert codec.encode([99.0]) == bytes.fromhex("0000")         # (99 - 100) / 0.5 = -2 < 0
    assert codec.encode([100.0 + 0.5 * 65535]) == bytes.fromhex("ffff")
    assert codec.encode([100.0 + 0.5 * 65536]) == bytes.fromhex("ffff")
    assert codec.clipped == 2


def test_encode_rounds_to_the_nearest_count():
    codec = PdoCodec(_one("i16", 0.1, 0.0, n=4))
    assert codec.decode_raw(codec.encode([1.04, 1.06, -1.04, -1.06])) == (10, 11, -10, -11)
    assert codec.clipped == 0


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_encodes_as_raw_zero_and_is_counted(bad):
    codec = PdoCodec(_pdo("pressure", "tpdo", 1))
    assert codec.encode([1e7, bad, 2.5e7, bad]) == bytes.fromhex("33330000ff7f0000")
    assert codec.clipped == 2
    offset = PdoCodec(_one("i16", 0.01, 5.0))
    assert offset.encode([bad]) == bytes.fromhex("0000")        # raw 0, not round((0 - 5) / 0.01)
    assert offset.clipped == 1


def test_huge_finite_value_clips_instead_of_raising():
    codec = PdoCodec(_pdo("valve1", "rpdo", 1))
    assert codec.encode([7, 1.7e308]) == bytes.fromhex("0700ff7f")
    assert codec.clipped == 1


@pytest.mark.parametrize("key", sorted(EXACT), ids=lambda k: f"{k[0]}-{k[1]}{k[2]}")
def test_wrong_dlc_raises_frame_error(key):
    pdo = _pdo(*key)
    codec = PdoCodec(pdo)
    for n in sorted({0, pdo.dlc - 1, pdo.dlc + 1, 8 if pdo.dlc != 8 else 7}):
        data = bytes(n)
        with pytest.raises(FrameError) as exc:
            codec.decode(data)
        assert f"0x{pdo.cob_id:03X}" in str(exc.value) and f"DLC {n} != {pdo.dlc}" in str(exc.value)
        with pytest.raises(FrameError):
            codec.decode_raw(data)
    assert issubclass(FrameError, ValueError)


# =========================================================================== EMCY

@pytest.mark.parametrize("hexbytes,code,register,data,desc", [
    ("3081110000000000", 0x8130, 0x11, "0000000000", "life guard or heartbeat error"),
    ("5082110102030405", 0x8250, 0x11, "0102030405", "RPDO timeout"),
    ("0000000000000000", 0x0000, 0x00, "0000000000", "error reset or no error"),
    ("1081110000000000", 0x8110, 0x11, "0000000000", "CAN overrun (objects lost)"),
    ("1181010000000000", 0x8111, 0x01, "0000000000", "communication"),          # falls back to 0x81xx
    ("1042050000000000", 0x4210, 0x05, "0000000000", "temperature"),            # falls back to 0x4xxx
    ("17ff81aabbccddee", 0xFF17, 0x81, "aabbccddee", "device specific"),
    ("23a1010000000000", 0xA123, 0x01, "0000000000", "unknown"),
])
def test_emcy_decode_and_encode(hexbytes, code, register, data, desc):
    frame = bytes.fromhex(hexbytes)
    e = decode_emcy(frame)
    assert (e.code, e.register, e.data) == (code, register, bytes.fromhex(data))
    assert f"0x{code:04X}" in e.text and f"({desc})" in e.text
    assert f"error register 0x{register:02X}" in e.text and data in e.text
    assert encode_emcy(code, register, bytes.fromhex(data)) == frame


def test_emcy_encode_pads_and_truncates_manufacturer_bytes():
    assert encode_emcy(0x8130, 0x11) == bytes.fromhex("3081110000000000")
    assert encode_emcy(0x8250, 0x01, b"\x01\x02") == bytes.fromhex("5082010102000000")
    assert encode_emcy(0x1000, 0x01, bytes(range(1, 9))) == bytes.fromhex("0010010102030405")


def test_emcy_every_known_code_round_trips():
    for code, desc in EMCY_TEXT.items():
        e = decode_emcy(encode_emcy(code, 0x11))
        assert e.code == code and e.register == 0x11 and desc in e.text


@pytest.mark.parametrize("n", [0, 1, 3, 7, 9])
def test_emcy_wrong_dlc(n):
    with pytest.raises(FrameError) as exc:
        decode_emcy(bytes(n))
    assert f"DLC {n} != 8" in str(exc.value)


# =========================================================================== heartbeat, NMT, COB-ids

@pytest.mark.parametrize("byte,state", [
    (0x00, HB_BOOTUP), (0x04, HB_STOPPED), (0x05, HB_OPERATIONAL), (0x7F, HB_PRE_OPERATIONAL),
    (0x84, HB_STOPPED), (0x85, HB_OPERATIONAL), (0xFF, HB_PRE_OPERATIONAL),        # toggle bit 7 ignored
])
def test_heartbeat_decode(byte, state):
    assert decode_heartbeat(bytes([byte])) == state


def test_heartbeat_state_values():
    assert (HB_BOOTUP, HB_STOPPED, HB_OPERATIONAL, HB_PRE_OPERATIONAL) == (0x00, 0x04, 0x05, 0x7F)


@pytest.mark.parametrize("byte", [0x01, 0x02, 0x03, 0x06, 0x7E, 0x81, 0x86])
def test_heartbeat_bad_state(byte):
    with pytest.raises(FrameError) as exc:
        decode_heartbeat(bytes([byte]))
    assert f"0x{byte & 0x7F:02X}" in str(exc.value)


@pytest.mark.parametrize("data", [b"", b"\x05\x00", b"\x7f" * 8])
def test_heartbeat_bad_dlc(data):
    with pytest.raises(FrameError) as exc:
        decode_heartbeat(data)
    assert f"DLC {len(data)} != 1" in str(exc.value)


@pytest.mark.parametrize("command,node,hexbytes", [
    (NMT_START, 0, "0100"), (NMT_STOP, 11, "020b"), (NMT_PRE_OPERATIONAL, 0, "8000"),
    (NMT_RESET_NODE, 21, "8115"), (NMT_RESET_COMMUNICATION, 127, "827f"),
])
def test_nmt_frame(command, node, hexbytes):
    assert nmt_frame(command, node) == bytes.fromhex(hexbytes)


def test_nmt_frame_addresses_every_node_by_default():
    assert nmt_frame(NMT_START) == b"\x01\x00"


def test_cob_ids():
    assert (cob_emcy(11), cob_heartbeat(11), cob_sdo_tx(11), cob_sdo_rx(11)) == (0x08B, 0x70B, 0x58B, 0x60B)
    assert (cob_emcy(127), cob_heartbeat(127), cob_sdo_tx(127), cob_sdo_rx(127)) == (0x0FF, 0x77F, 0x5FF, 0x67F)


# =========================================================================== CiA 408 words

def test_control_words():
    assert [control_word(s) for s in (STATE_DISABLED, STATE_HOLD, STATE_ACTIVE)] == [0x0000, 0x0003, 0x0007]
    assert [control_word(s, reset=True) for s in (STATE_DISABLED, STATE_HOLD, STATE_ACTIVE)] == [0x8, 0xB, 0xF]
    with pytest.raises(KeyError):
        control_word(STATE_FAULT_HOLD)         # a fault is reported, never requested


def test_status_words():
    assert [status_word(s) for s in (STATE_DISABLED, STATE_HOLD, STATE_ACTIVE, STATE_FAULT_HOLD)] == \
        [0x0000, 0x0003, 0x8007, 0x0008]
    assert status_word(STATE_FAULT_HOLD, hb_lost=True) == 0x0018
    assert status_word(STATE_FAULT_HOLD, setpoint_timeout=True) == 0x0028
    assert status_word(STATE_FAULT_HOLD, hb_lost=True, setpoint_timeout=True) == 0x0038


@pytest.mark.parametrize("state", [STATE_DISABLED, STATE_HOLD, STATE_ACTIVE, STATE_FAULT_HOLD])
def test_state_from_status_round_trip(state):
    for hb, sp in itertools.product((False, True), repeat=2):
        assert state_from_status(status_word(state, hb, sp)) == state


def test_state_from_control_words_the_valve_echoes():
    """A valve reports the D/H/M bits it reached: the requested control word read back as a status word."""
    for s in (STATE_DISABLED, STATE_HOLD, STATE_ACTIVE):
        assert state_from_status(control_word(s)) == s
    assert state_from_status(0x8007 | 0x0008) == STATE_FAULT_HOLD     # fault dominates
    assert state_from_status(0x8000) == STATE_DISABLED


def test_valve_status_text():
    assert ValveStatus(0x8007).text == "ACTIVE"
    assert ValveStatus(0x0038).text == "FAULT_HOLD (master heartbeat lost, setpoint timeout)"
    assert ValveStatus(0x0018).text == "FAULT_HOLD (master heartbeat lost)"
    assert ValveStatus(0x0018).fault and not ValveStatus(0x0003).fault
    assert ValveStatus(0x0003).state == STATE_HOLD


def test_valve_tpdo_decodes_status_and_actual():
    codec = ValveDriver(RIG.device("valve1")).tpdo_codecs[0]
    status, actual = codec.decode(bytes.fromhex("078000f0"))
    assert ValveStatus(int(status)).state == STATE_ACTIVE
    assert actual == -0.25
