"""The six MRU formats, each decoded from bytes written here by hand from its manual's layout
(docs/mru.md), never from the project's encoders: fields, units, signs (heave up, roll port
up, pitch bow up) and what each of them makes of bad input (a bad checksum, a truncated or unknown
sentence, a value out of range, a status that says invalid). Published examples are used where
a vendor prints one (NovAtel's $PASHR and TSS1 lines, SBG's TSS1 line, a POS MV TSS1 log line).
Then each encoder is checked against its decoder (the round trip the simulated platform and the
bridge make), and the stream framers against streams cut anywhere.
"""

from __future__ import annotations

import math
import struct
from functools import reduce

import pytest

from hil.link.mru_formats import FORMATS, BadInput, Ignored, VesselMotion, em3000, kmb, pashr, phtro, psxn23, tss1
from hil.link.mru_formats.framing import Em3000Framer, KmbFramer, LineFramer


def nmea(body: str) -> bytes:
    """A sentence with its checksum, computed here (XOR of the bytes between $ and *)."""
    return f"${body}*{reduce(lambda a, c: a ^ c, body.encode(), 0):02X}".encode()


def reason(fn, *args) -> str:
    with pytest.raises(BadInput) as exc:
        fn(*args)
    return exc.value.reason


# --------------------------------------------------------------------------- $PSXN,23
def test_psxn23_fields_units_and_signs():
    m = psxn23.decode(nmea("PSXN,23,1.25,-2.50,123.45,0.12"))
    assert (m.roll_deg, m.pitch_deg, m.heading_deg) == (1.25, -2.50, 123.45)
    assert m.heave_m == pytest.approx(-0.12)              # heave positive down in the sentence
    assert m.sender_time_s is None and not m.has_rates
    assert math.isnan(psxn23.decode(nmea("PSXN,23,0.1,0.2,,-0.05")).heading_deg)   # heading may be empty


def test_psxn23_bad_input():
    good = nmea("PSXN,23,1.25,-2.50,123.45,0.12")
    assert reason(psxn23.decode, good.replace(b"1.25", b"1.26")) == "checksum"
    assert reason(psxn23.decode, good.split(b"*")[0]) == "truncated"              # no *hh
    assert reason(psxn23.decode, nmea("PSXN,23,1.25,-2.50")) == "truncated"
    assert reason(psxn23.decode, nmea("PSXN,23,1,2,3,4,5")) == "malformed"
    assert reason(psxn23.decode, nmea("PSXN,23,1.2x,-2.50,123.45,0.12")) == "malformed"
    assert reason(psxn23.decode, nmea("PSXN,23,,-2.50,123.45,0.12")) == "invalid"   # the unit has no value
    assert reason(psxn23.decode, nmea("GPGGA,123519,4807.038,N")) == "unknown"
    assert reason(psxn23.decode, nmea("PSXN,99,1")) == "unknown"
    assert reason(psxn23.decode, nmea("PSXN,23,1.25,95.0,123.45,0.12")) == "range"
    assert reason(psxn23.decode, nmea("PSXN,23,1.25,2.0,123.45,120.0")) == "range"
    with pytest.raises(Ignored):
        psxn23.decode(nmea("PSXN,20,0,0,0,0"))              # quality: the unit's, not used


# --------------------------------------------------------------------------- $PHTRO + $PHLIN
def test_phtro_phlin_pair_signs_from_the_letters():
    p = phtro.PhtroPairing()
    assert p.decode(nmea("PHTRO,2.50,P,1.25,T")) is None     # waits for its $PHLIN
    m = p.decode(nmea("PHLIN,0.010,-0.020,0.120"))
    assert (m.pitch_deg, m.roll_deg, m.heave_m) == (-2.50, 1.25, 0.120)   # P bow down, T port up, heave up
    m = p.decode(nmea("PHLIN,0.0,0.0,-0.050"))
    assert m is None
    m = p.decode(nmea("PHTRO,0.75,M,3.00,B"))                # the other order, M bow up, B port down
    assert (m.pitch_deg, m.roll_deg, m.heave_m) == (0.75, -3.00, -0.050)


def test_phtro_bad_input_and_unpaired():
    p = phtro.PhtroPairing()
    assert reason(p.decode, nmea("PHTRO,2.50,X,1.25,T")) == "malformed"
    assert reason(p.decode, nmea("PHTRO,2.50,P")) == "truncated"
    assert reason(p.decode, nmea("PHLIN,0.0,0.0")) == "truncated"
    assert reason(p.decode, nmea("PHTRO,200.0,M,1.0,T")) == "range"
    assert reason(p.decode, nmea("PXYZ,1")) == "unknown"
    assert reason(p.decode, nmea("PHLIN,0,0,1.0").replace(b"1.0", b"1.1")) == "checksum"
    with pytest.raises(Ignored):
        p.decode(nmea("HEHDT,123.4,T"))
    assert p.decode(nmea("PHTRO,1.0,M,1.0,T")) is None
    assert reason(p.decode, nmea("PHTRO,2.0,M,2.0,T")) == "unpaired"      # the first never got its $PHLIN
    m = p.decode(nmea("PHLIN,0,0,0.3"))
    assert (m.pitch_deg, m.heave_m) == (2.0, 0.3)                           # the newer one is paired


# --------------------------------------------------------------------------- $PASHR
def test_pashr_novatel_example():
    # NovAtel OEM7 PASHR log example, with its own checksum
    m = pashr.decode(b"$PASHR,163029.000,158.09,T,-0.30,+0.31,+0.01,0.029,0.029,0.059,1,1*3B")
    assert (m.heading_deg, m.roll_deg, m.pitch_deg, m.heave_m) == (158.09, -0.30, 0.31, 0.01)
    m = pashr.decode(nmea("PASHR,195124.00,305.30,T,+2.05,-1.13,-0.12,0.180,0.185,4.986,1"))   # no IMU flag
    assert (m.roll_deg, m.pitch_deg, m.heave_m) == (2.05, -1.13, -0.12)
    assert m.sender_time_s is None                          # a time of day only: the receive time is used


def test_pashr_bad_input():
    assert reason(pashr.decode, b"$PASHR,163029.000,158.09,T,-0.30,+0.31,+0.01,0.029,0.029,0.059,1,1*3C") == "checksum"
    assert reason(pashr.decode, nmea("PASHR,163029.000,158.09,T,-0.30,+0.31")) == "truncated"
    assert reason(pashr.decode, nmea("PASHR,163029.000,158.09,T,-0.30,+0.31,,0.029,0.029,0.059,1,1")) == "invalid"
    assert reason(pashr.decode, nmea("PASHR,163029.000,158.09,T,-0.30,+95.0,0.0,0.029,0.029,0.059,1,1")) == "range"
    assert reason(pashr.decode, nmea("PASHX,1,2")) == "unknown"


# --------------------------------------------------------------------------- EM Attitude 3000
def test_em3000_bytes_little_endian_signs():
    # status 0x90, sync 0x90, roll +1.23 deg = 123 = 0x007B, pitch -2.50 deg = -250 = 0xFF06,
    # heave +12 cm = 0x000C, heading 123.45 deg = 12345 = 0x3039; each LSB first
    m = em3000.decode(bytes.fromhex("90 90 7B 00 06 FF 0C 00 39 30"))
    assert (m.roll_deg, m.pitch_deg, m.heave_m, m.heading_deg) == (1.23, -2.50, 0.12, 123.45)
    assert not m.degraded
    m = em3000.decode(bytes.fromhex("00 90 85 FF 00 00 F4 FF 00 00"))   # EM 1000 layout, roll -1.23, heave -12 cm
    assert (m.roll_deg, m.heave_m) == (-1.23, -0.12)
    assert em3000.decode(bytes.fromhex("93 90 00 00 00 00 00 00 00 00")).degraded   # reduced accuracy


def test_em3000_bad_input():
    assert reason(em3000.decode, bytes.fromhex("9A 90 00 00 00 00 00 00 00 00")) == "invalid"   # not valid
    assert reason(em3000.decode, bytes.fromhex("A3 90 00 00 00 00 00 00 00 00")) == "invalid"   # sensor error
    assert reason(em3000.decode, bytes.fromhex("90 91 00 00 00 00 00 00 00 00")) == "unknown"
    assert reason(em3000.decode, bytes.fromhex("90 90 00 00 00 00 00 00 00")) == "truncated"
    assert reason(em3000.decode, bytes.fromhex("90 90 00 00 00 00 E8 03 00 00")) == "range"     # heave 10.00 m
    assert reason(em3000.decode, bytes.fromhex("90 90 00 00 00 00 00 00 A0 8C")) == "range"     # heading 360.00


# --------------------------------------------------------------------------- KM Binary
def kmb_datagram(*, sec=1_700_000_000, nsec=250_000_000, status=0, roll=1.5, pitch=-2.25, heave_down=0.125,
                 roll_rate=0.5, pitch_rate=-0.75, v_down=-0.0625, length=132) -> bytes:
    """A version 1 #KMB datagram laid out field by field at the manual's offsets."""
    b = bytearray(length)
    b[0:4] = b"#KMB"
    struct.pack_into("<HH", b, 4, length, 1)
    struct.pack_into("<III", b, 8, sec, nsec, status)
    struct.pack_into("<dd", b, 20, 58.9, 5.7)                 # latitude, longitude
    struct.pack_into("<f", b, 36, 40.0)                       # ellipsoid height
    struct.pack_into("<ffff", b, 40, roll, pitch, 271.0, heave_down)
    struct.pack_into("<fff", b, 56, roll_rate, pitch_rate, 0.1)
    struct.pack_into("<fff", b, 68, 0.2, -0.1, v_down)
    struct.pack_into("<III", b, 120, sec, nsec, 0)
    return bytes(b)


def test_kmb_sender_time_rates_and_heave_down():
    m = kmb.decode(kmb_datagram())
    assert m.sender_time_s == pytest.approx(1_700_000_000.25, abs=1e-6)
    assert (m.roll_deg, m.pitch_deg, m.heading_deg) == (1.5, -2.25, 271.0)
    assert m.heave_m == -0.125                                # heave positive down in the datagram
    assert (m.roll_rate_deg_s, m.pitch_rate_deg_s) == (0.5, -0.75)
    assert m.heave_rate_m_s == 0.0625                         # minus the down velocity
    assert kmb.decode(kmb_datagram(status=1 << 17)).degraded  # roll and pitch: reduced performance
    assert not kmb.decode(kmb_datagram(status=1 << 0)).degraded   # position invalid: not what is used


def test_kmb_bad_input():
    assert reason(kmb.decode, kmb_datagram(status=1 << 1)) == "invalid"    # roll and pitch not valid
    assert reason(kmb.decode, kmb_datagram(status=1 << 3)) == "invalid"    # heave not valid
    assert reason(kmb.decode, kmb_datagram()[:100]) == "truncated"
    assert reason(kmb.decode, kmb_datagram(nsec=1_000_000_000)) == "range"
    assert reason(kmb.decode, kmb_datagram(pitch=float("nan"))) == "range"
    assert reason(kmb.decode, kmb_datagram(pitch=120.0)) == "range"
    d = bytearray(kmb_datagram())
    d[4:6] = struct.pack("<H", 140)
    assert reason(kmb.decode, bytes(d)) == "malformed"       # its length field is not its length


# --------------------------------------------------------------------------- TSS1
@pytest.mark.parametrize("line,heave_m,roll_deg,pitch_deg", [
    (b":1A4770 -0016H 0429 -0680", -0.16, 4.29, -6.80),        # SBG's example
    (b":00FFCA -0003F-0325  0319", -0.03, -3.25, 3.19),         # NovAtel's example
    (b":090048  0013F-0067  0035", 0.13, -0.67, 0.35),         # a POS MV log line (its spaces restored)
])
def test_tss1_published_examples(line, heave_m, roll_deg, pitch_deg):
    m = tss1.decode(line)
    assert (m.heave_m, m.roll_deg, m.pitch_deg) == (heave_m, roll_deg, pitch_deg)


def test_tss1_bad_input():
    assert reason(tss1.decode, b":1A4770 -0016h 0429 -0680") == "invalid"     # settling
    assert reason(tss1.decode, b":1A4770 -0016X 0429 -0680") == "malformed"
    assert reason(tss1.decode, b":1A4770 -0016H 0429 -068") == "truncated"
    assert reason(tss1.decode, b":1A4770 -0016H 0429 -06800") == "malformed"
    assert reason(tss1.decode, b":1A4770 +0016H 0429 -0680") == "malformed"   # the sign is space or minus
    assert reason(tss1.decode, b":1A4770 -0016H 9429 -0680") == "range"


# --------------------------------------------------------------------------- encoders against decoders
MOTION = VesselMotion(roll_deg=-1.37, pitch_deg=2.91, heave_m=-0.083, heading_deg=12.5, roll_rate_deg_s=0.4,
                      pitch_rate_deg_s=-1.1, heave_rate_m_s=0.05, sender_time_s=1_700_000_123.456)


@pytest.mark.parametrize("name", list(FORMATS))
def test_each_encoder_is_read_back_by_its_decoder(name):
    f = FORMATS[name]
    framer, decoder = f.make_framer(), f.make_decoder()
    items = framer.feed(f.encode(MOTION)) + framer.flush()
    got = [decoder.decode(frame) for frame, _ in items]
    assert all(isinstance(frame, bytes) for frame, _ in items), items
    m = got[-1]
    step_m, step_deg = (0.01, 0.01) if f.coarse else (1e-4, 1e-4)     # the format's resolution
    assert m.heave_m == pytest.approx(MOTION.heave_m, abs=step_m / 2 + 1e-9)
    assert m.roll_deg == pytest.approx(MOTION.roll_deg, abs=step_deg / 2 + 1e-9)
    assert m.pitch_deg == pytest.approx(MOTION.pitch_deg, abs=step_deg / 2 + 1e-6)
    if f.carries_rates:
        assert m.heave_rate_m_s == pytest.approx(0.05, abs=1e-6)
        assert m.pitch_rate_deg_s == pytest.approx(-1.1, abs=1e-6)
    if f.carries_time:
        assert m.sender_time_s == pytest.approx(MOTION.sender_time_s, abs=1e-6)


# --------------------------------------------------------------------------- framing
def _frames(framer, chunks, flush=True):
    out = []
    for c in chunks:
        out += framer.feed(c)
    if flush:
        out += framer.flush()
    return [(f if isinstance(f, bytes) else f.reason) for f, _ in out]


def test_line_framer_any_chunking_tail_and_cut_sentence():
    a, b = nmea("PSXN,23,1,2,3,4") + b"\r\n", nmea("PSXN,23,5,6,7,8") + b"\r\n"
    stream = b"3,4*5B\r\n" + a + a[:12] + b + b          # opened mid-sentence; one sentence cut short
    want = ["truncated", a.strip(), "truncated", b.strip(), b.strip()]
    assert _frames(LineFramer(b"$"), [stream]) == want
    assert _frames(LineFramer(b"$"), [stream[i:i + 1] for i in range(len(stream))]) == want
    assert _frames(LineFramer(b"$"), [a[:-2]]) == [a.strip()]          # a datagram without CR LF
    assert _frames(LineFramer(b"$", max_bytes=50), [b"$" + b"x" * 60]) == ["truncated"]


def test_line_framer_dates_frames_by_the_bytes_after_them():
    a = nmea("PSXN,23,1,2,3,4") + b"\r\n"
    items = LineFramer(b"$").feed(a + a + b"$PSX")
    assert [after for _, after in items] == [len(a) + 4, 4]


def test_em3000_framer_resyncs_after_junk():
    f1, f2 = bytes.fromhex("90 90 7B 00 06 FF 0C 00 39 30"), bytes.fromhex("91 90 01 00 02 00 03 00 04 00")
    stream = b"\x12\x34\x56" + f1 + f2 + f1[:6]
    want = ["unknown", f1, f2, "truncated"]
    assert _frames(Em3000Framer(), [stream]) == want
    assert _frames(Em3000Framer(), [stream[i:i + 3] for i in range(0, len(stream), 3)]) == want
    # in step, data bytes that look like a frame start do not break it (roll 0x9090)
    f3 = bytes.fromhex("90 90 90 90 00 00 00 00 00 00")
    assert _frames(Em3000Framer(), [f3 + f1]) == [f3, f1]


def test_kmb_framer_junk_cut_datagram_and_chunks():
    d = kmb_datagram()
    stream = b"junk" + d + d[:60] + d + d
    want = ["unknown", d, "truncated", d, d]
    assert _frames(KmbFramer(), [stream]) == want
    assert _frames(KmbFramer(), [stream[i:i + 7] for i in range(0, len(stream), 7)]) == want
    bad = bytearray(d)
    bad[4:6] = struct.pack("<H", 20)
    assert _frames(KmbFramer(), [bytes(bad)]) == ["malformed", "unknown"]
    assert _frames(KmbFramer(), [d[:50]]) == ["truncated"]
