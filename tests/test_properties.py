"""Property tests: every decoder and validator on the input paths gives a value or a
counted rejection for any input, never an exception that would escape into the loop."""

from __future__ import annotations

import math

from hypothesis import given
from hypothesis import strategies as st

from devices.cia301 import HB_STATES, FrameError, decode_emcy, decode_heartbeat
from devices.config import default_rig_config
from devices.deviceset import DeviceSet
from devices.pdo import PdoCodec
from hil.core.params import default_config
from hil.gateway.loop import ControlLoop
from hil.gateway.mru import FIELDS, MruFilter
from hil.link import zenoh_link as zl
from simulated_bus.mock_hardware import SimHardware

RIG = default_rig_config()
CODECS = [PdoCodec(p) for d in RIG.devices for p in (*d.tpdos, *d.rpdos)]
CFG = default_config()

json_scalars = st.one_of(st.none(), st.booleans(), st.integers(), st.floats(allow_nan=True), st.text(max_size=8))
json_values = st.recursive(json_scalars, lambda c: st.one_of(st.lists(c, max_size=3),
                                                             st.dictionaries(st.text(max_size=6), c, max_size=3)),
                           max_leaves=8)


@given(st.integers(0, len(CODECS) - 1), st.binary(max_size=12))
def test_pdo_decode_gives_values_or_frame_error(i, data):
    codec = CODECS[i]
    try:
        vals = codec.decode(data)
    except FrameError:
        assert len(data) != codec.dlc
        return
    assert len(data) == codec.dlc and len(vals) == len(codec.names)
    assert all(math.isfinite(v) for v in vals)


@given(st.integers(0, len(CODECS) - 1), st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1,
                                                  max_size=4))
def test_pdo_encode_always_gives_a_frame(i, values):
    codec = CODECS[i]
    values = (values * 4)[: len(codec.names)]
    assert len(codec.encode(values)) == codec.dlc


@given(st.binary(max_size=10))
def test_emcy_and_heartbeat_decoders(data):
    try:
        e = decode_emcy(data)
        assert len(data) == 8 and 0 <= e.code <= 0xFFFF and e.text.startswith("EMCY 0x")
    except FrameError:
        assert len(data) != 8
    try:
        state = decode_heartbeat(data)
        assert len(data) == 1 and state in HB_STATES
    except FrameError:
        assert len(data) != 1 or (data[0] & 0x7F) not in HB_STATES


@given(st.one_of(json_values, st.fixed_dictionaries({f: json_scalars for f in FIELDS})))
def test_mru_offer_accepts_or_counts(d):
    f = MruFilter(CFG.mru)
    ok, why = f.offer(d, 0.0)
    assert isinstance(ok, bool) and isinstance(why, str)
    assert f.accepted + sum(f.rejected.values()) == 1
    if ok:
        assert all(math.isfinite(getattr(f.last, k)) for k in ("heave_m", "heave_rate_m_s", "pitch_rad",
                                                                "pitch_rate_rad_s"))


_LOOP = ControlLoop(CFG, SimHardware(CFG), MruFilter(CFG.mru))


@given(st.text(max_size=12), json_values)
def test_commands_always_get_a_reply(name, args):
    r = _LOOP.command(name, args)
    assert isinstance(r.get("accepted"), bool)
    if not r["accepted"]:
        assert isinstance(r.get("reason"), str) and r["reason"]


@given(st.binary(max_size=300), st.sampled_from(["application/json", "text/plain", "zenoh/bytes", ""]))
def test_json_payloads_decode_or_raise_value_error(payload, encoding):
    try:
        d = zl.decode_json(payload, encoding)
    except ValueError:
        return
    assert isinstance(d, dict)


_DS = DeviceSet(RIG)   # never opened: the receive callbacks are exercised directly
_NMT_STATES = (0x00, 0x04, 0x05, 0x7F)   # CiA 301 heartbeat: boot-up, stopped, operational, pre-operational


def _frame_length(cob: int) -> int:
    """The DLC a well-formed frame on ``cob`` has: heartbeat 1, EMCY 8, a TPDO its mapping's."""
    return 1 if cob >= 0x700 else 8 if cob < 0x100 else _DS._slots[cob].codec.dlc


@given(st.sampled_from(sorted(_DS._slots) + [0x70B, 0x715, 0x08B, 0x095]), st.data())
def test_device_set_receive_path_counts_bad_frames(cob, draw):
    n = _frame_length(cob)
    data = draw.draw(st.one_of(st.binary(max_size=10), st.binary(min_size=n, max_size=n)), label="data")
    bad = len(data) != n or (cob >= 0x700 and data[0] & 0x7F not in _NMT_STATES)   # the expected verdict
    s = _DS.stats
    s.last_bad = ""
    before = (s.bad_frames, s.emcy, s.implausible)
    if cob >= 0x700:
        _DS._on_heartbeat(cob, bytearray(data), 0.0)
    elif cob < 0x100:
        _DS._on_emcy(cob, bytearray(data), 0.0)
    else:
        _DS._on_tpdo(cob, bytearray(data), 0.0)
    assert s.bad_frames == before[0] + bad, (hex(cob), data.hex())
    if bad:
        assert s.last_bad and (s.emcy, s.implausible) == before[1:]      # the reason kept, nothing else counted
    elif cob < 0x100:
        assert s.emcy == before[1] + 1                     # a well-formed EMCY is counted as one
