"""The MRU bridge's core and its inputs, in one process: the paper's frame (heave up at the base
frame over the lever arm, phi_b by the crane's x1 direction, the sign of (32)), rates from the
stream or differentiated, sender or receive time, bad input counted by reason and never
published, the health event at most once a second, the [mru_bridge] table's errors, and the
UDP and serial readers on loopback and a pseudo-terminal.
"""

from __future__ import annotations

import dataclasses
import math
import os
import socket
import sys
import threading
from functools import reduce

import numpy as np
import pytest

from hil.core.errors import ConfigError
from hil.core.mru_bridge_config import MruBridgeSettings
from hil.core.params import default_config, load_config
from hil.link.mru_bridge import MruBridge
from hil.link.mru_formats import FORMATS, VesselMotion
from hil.link.mru_formats.paper_frame import BaseMotion, at_monitoring_point, to_base
from hil.link.mru_formats.rates import RateEstimator
from hil.link.mru_input import SerialReader, UdpReader, free_udp_port, parse_udp_endpoint
from simulated_bus.mru_udp import MruUdpSender
from simulated_bus.platform import PlatformMotion

CFG = default_config()
T0 = 1_700_000_000.0


def nmea(body: str) -> bytes:
    return f"${body}*{reduce(lambda a, c: a ^ c, body.encode(), 0):02X}\r\n".encode()


DEFAULT = MruBridgeSettings()


def bridge(name: str, settings: MruBridgeSettings = DEFAULT, events=None):
    out: list[dict] = []
    b = MruBridge(FORMATS[name], settings, CFG.mru, out.append, source="test-mru",
                  on_event=None if events is None else events.append)
    return b, out


# --------------------------------------------------------------------------- the paper's frame
def test_pitch_bow_up_is_phi_b_and_raises_the_x1_side_as_in_32():
    """x_A = [-e cos phi, h - e sin phi] (32): joint 1, behind the base origin on -x1, goes down for
    phi > 0; with x1 toward the bow that is the bow going up."""
    b = to_base(VesselMotion(roll_deg=0.0, pitch_deg=2.0, heave_m=0.0), MruBridgeSettings(x1_toward="bow"))
    assert b.pitch_rad == pytest.approx(math.radians(2.0))
    e = CFG.manipulator.base_offset_m
    assert -e * math.sin(b.pitch_rad) < 0.0                                  # joint 1 (stern side) down
    for x1, roll, pitch, phi in [("stern", 0.0, 2.0, -2.0), ("port", 3.0, 1.0, 3.0), ("starboard", 3.0, 1.0, -3.0)]:
        got = to_base(VesselMotion(roll_deg=roll, pitch_deg=pitch, heave_m=0.0), MruBridgeSettings(x1_toward=x1))
        assert got.pitch_rad == pytest.approx(math.radians(phi)), x1


def test_lever_arm_moves_heave_by_the_rotated_offset():
    s = MruBridgeSettings(lever_forward_m=2.0, lever_starboard_m=0.5, lever_down_m=1.0)
    # bow up 5 deg: the base origin 2 m forward rises by 2 sin(5 deg), and being 1 m below the MRU it
    # swings up by 1 - cos(5 deg)
    b = to_base(VesselMotion(roll_deg=0.0, pitch_deg=5.0, heave_m=0.1), s)
    p = math.radians(5.0)
    assert b.heave_m == pytest.approx(0.1 + 2.0 * math.sin(p) + 1.0 * (1.0 - math.cos(p)), abs=1e-12)
    # port up 4 deg: a point 0.5 m to starboard goes down by 0.5 sin(4 deg) (and 1 m below shifts with cos)
    r = math.radians(4.0)
    b = to_base(VesselMotion(roll_deg=4.0, pitch_deg=0.0, heave_m=0.0), s)
    assert b.heave_m == pytest.approx(-0.5 * math.sin(r) - 1.0 * (math.cos(r) - 1.0), abs=1e-12)


def test_lever_arm_rates_are_the_derivative_of_the_heave():
    s = MruBridgeSettings(lever_forward_m=1.5, lever_starboard_m=-0.8, lever_down_m=0.6, x1_toward="port")

    def motion(t: float) -> VesselMotion:
        return VesselMotion(roll_deg=3.0 * math.sin(t), pitch_deg=2.0 * math.cos(0.7 * t), heave_m=0.2 * math.sin(0.5 * t),
                            roll_rate_deg_s=3.0 * math.cos(t), pitch_rate_deg_s=-1.4 * math.sin(0.7 * t),
                            heave_rate_m_s=0.1 * math.cos(0.5 * t))

    for t in (0.3, 1.7, 4.2):
        h = 1e-5
        fd = (to_base(motion(t + h), s).heave_m - to_base(motion(t - h), s).heave_m) / (2 * h)
        b = to_base(motion(t), s)
        assert b.heave_rate_m_s == pytest.approx(fd, abs=1e-7)
        assert b.pitch_rate_rad_s == pytest.approx(math.radians(3.0 * math.cos(t)))


@pytest.mark.parametrize("x1", ["bow", "stern", "port", "starboard"])
def test_at_monitoring_point_is_the_inverse_of_to_base(x1):
    s = MruBridgeSettings(lever_forward_m=-1.2, lever_starboard_m=0.4, lever_down_m=-0.3, x1_toward=x1)
    b0 = BaseMotion(0.07, -0.03, 0.05, 0.02)
    b1 = to_base(at_monitoring_point(b0, s), s)
    for f in ("heave_m", "pitch_rad", "heave_rate_m_s", "pitch_rate_rad_s"):
        assert getattr(b1, f) == pytest.approx(getattr(b0, f), abs=1e-12), f


# --------------------------------------------------------------------------- rates and time
def test_differentiated_rate_follows_a_sine_with_the_documented_lag():
    est = RateEstimator(5.0, 0.5)
    w, dt = 2 * math.pi / 8.0, 0.01
    t = np.arange(0.0, 40.0, dt)
    rate = np.array([est.update(tk, 0.1 * math.sin(w * tk)) for tk in t])
    assert est.lag_s == pytest.approx(1 / (2 * math.pi * 5.0))
    want = 0.1 * w * np.cos(w * (t - est.lag_s))
    assert np.max(np.abs(rate[500:] - want[500:])) < 1e-3 * 0.1 * w          # the lag is what it says
    assert np.max(np.abs(rate[500:] - 0.1 * w * np.cos(w * t[500:]))) > 0.02 * 0.1 * w   # and it is there


def test_rate_restarts_after_a_gap_and_ignores_samples_at_one_time():
    est = RateEstimator(5.0, 0.5)
    assert est.update(0.0, 0.0) == 0.0
    assert est.update(0.01, 0.001) == pytest.approx(0.1)
    assert est.update(0.0102, 0.5) == pytest.approx(0.1)       # 0.2 ms later: not used
    assert est.update(2.0, 0.3) == 0.0 and est.restarts == 1    # after a gap: afresh


def test_kmb_rates_and_sender_time_come_from_the_stream():
    from tests.test_mru_formats import kmb_datagram

    b, out = bridge("kmb")
    b.feed(kmb_datagram(sec=1_700_000_000, nsec=500_000_000, pitch_rate=1.5, v_down=-0.2), T0 + 7.0, datagram=True)
    s = out[0]
    assert s["t_s"] == pytest.approx(1_700_000_000.5) and s["source"] == "test-mru" and s["seq"] == 1
    assert s["pitch_rate_rad_s"] == pytest.approx(math.radians(1.5)) and s["heave_rate_m_s"] == pytest.approx(0.2)
    b.feed(kmb_datagram(sec=1_700_000_000, nsec=500_000_000), T0 + 7.01, datagram=True)   # the same time again
    assert len(out) == 1 and b.rejected == {"time": 1}


def test_other_formats_take_the_receive_time_and_never_repeat_it():
    b, out = bridge("psxn23")
    b.feed(nmea("PSXN,23,0,1,0,0") + nmea("PSXN,23,0,1.1,0,0"), T0, datagram=True)   # two in one datagram
    assert [s["t_s"] for s in out] == [T0, pytest.approx(T0 + 1e-6)]
    assert [s["seq"] for s in out] == [1, 2]
    assert out[0]["heave_rate_m_s"] == 0.0                       # nothing to differentiate yet


def test_serial_frames_are_dated_back_to_their_first_byte():
    b, out = bridge("tss1")
    line = b":000000  0010F 0100  0200\r\n"
    byte_s = 10.0 / 115200
    b.feed(line + line + line[:5], T0, byte_s)                     # the read ends 5 bytes into a third line
    assert out[0]["t_s"] == pytest.approx(T0 - (len(line) + 5 + len(line)) * byte_s)
    assert out[1]["t_s"] == pytest.approx(T0 - (5 + len(line)) * byte_s)


# --------------------------------------------------------------------------- bad input
def good_and_bad_psxn23() -> tuple[list[bytes], list[bytes]]:
    """Six good $PSXN,23 sentences (heave 0, 1, ... 5 cm up) and five bad ones: a bad checksum,
    a truncated and an unknown sentence, two values out of the gateway's [mru] range."""
    good = [nmea(f"PSXN,23,0.{i},1.0,10.0,-0.0{i}") for i in range(6)]
    bad = [good[0].replace(b"0.0,1.0", b"0.9,1.0"),                 # checksum
           good[1][:14] + b"\r\n",                                  # truncated
           nmea("GPZDA,1,2,3"),                                     # unknown
           nmea("PSXN,23,0,89.0,0,0"),                              # range: beyond mru.pitch_max_rad
           nmea("PSXN,23,0,1.0,0,-9.5")]                            # range: beyond mru.heave_max_m
    return good, bad


def test_a_stream_with_bad_input_publishes_exactly_the_good_samples():
    b, out = bridge("psxn23")
    good, bad = good_and_bad_psxn23()
    t = T0
    for g, x in zip(good, bad + [b""]):
        for chunk in (g, x):
            if chunk:
                t += 0.01
                b.feed(chunk, t, datagram=True)
    assert b.published == len(out) == len(good)
    assert dict(b.rejected) == {"checksum": 1, "truncated": 1, "unknown": 1, "range": 2}
    assert [s["seq"] for s in out] == list(range(1, 7))
    assert [s["heave_m"] for s in out] == [pytest.approx(i / 100) for i in range(6)]       # heave up


def test_health_event_at_most_once_a_second():
    events: list[dict] = []
    b, out = bridge("tss1", events=events)
    for k in range(250):                                            # 2.5 s of garbage at 100 Hz
        b.feed(b":garbage-garbage-garbage!\r\n", T0 + 0.01 * k, datagram=True)
    assert b.rejected["malformed"] == 250 and not out
    assert len(events) == 3                                         # at 0, 1 and 2 s
    assert all(e["event"] == "mru_bridge_rejecting" and e["reason"] == "malformed" and e["source"] == "test-mru"
               for e in events)
    assert events[-1]["rejected"] == {"malformed": 201}


def test_nothing_raises_out_of_the_bridge():
    b, out = bridge("kmb")
    rng = np.random.default_rng(7)
    from tests.test_mru_formats import kmb_datagram

    d = kmb_datagram()
    for k in range(300):
        junk = rng.bytes(int(rng.integers(1, 300)))
        b.feed(junk[: k % 50] + d + junk, T0 + k * 0.01, datagram=bool(k % 2))
    b._publish = lambda s: 1 / 0                                    # a failing publisher is counted too
    b.feed(kmb_datagram(sec=1_800_000_000), T0 + 10, datagram=True)
    assert b.publish_errors == 1 and sum(b.rejected.values()) > 0


# --------------------------------------------------------------------------- the whole path, platform to bridge
@pytest.mark.parametrize("name", list(FORMATS))
def test_platform_motion_through_each_format_and_back(name):
    """The simulated platform's motion, sent as the format (its encoder, over a lever arm) and read by
    the bridge, is the motion again within the format's resolution."""
    s = MruBridgeSettings(lever_forward_m=1.5, lever_starboard_m=-0.7, lever_down_m=0.4)
    b, out = bridge(name, s)
    sender = MruUdpSender(FORMATS[name], "127.0.0.1", 9, s)
    try:
        motion = PlatformMotion(CFG.sea, CFG.manipulator.base_offset_m, 3)
        t = np.arange(10.0, 20.0, 0.01)
        p = motion.sample(t)
        for i, tk in enumerate(t):
            sample = {"t_s": T0 + tk, "heave_m": p.heave_m[i], "heave_rate_m_s": p.heave_rate_m_s[i],
                      "pitch_rad": p.pitch_rad[i], "pitch_rate_rad_s": p.pitch_rate_rad_s[i]}
            b.feed(sender.encode(sample), T0 + tk, datagram=True)
    finally:
        sender.close()
    assert len(out) == len(t) and not b.rejected
    coarse = FORMATS[name].coarse
    h = np.array([o["heave_m"] for o in out])
    assert np.max(np.abs(h - p.heave_m)) < (0.006 if coarse else 1e-4)
    phi = np.array([o["pitch_rad"] for o in out])
    assert np.max(np.abs(phi - p.pitch_rad)) < (1e-4 if coarse else 1e-6)
    hr = np.array([o["heave_rate_m_s"] for o in out])[100:]
    rms = float(np.sqrt(np.mean(p.heave_rate_m_s[100:] ** 2)))
    assert float(np.sqrt(np.mean((hr - p.heave_rate_m_s[100:]) ** 2))) < (0.6 if coarse else 0.1) * rms


# --------------------------------------------------------------------------- configuration
@pytest.mark.parametrize("table,field", [
    ({"lever_forward_m": 500.0}, "mru_bridge.lever_forward_m"),
    ({"lever_down_m": math.nan}, "mru_bridge.lever_down_m"),
    ({"x1_toward": "aft"}, "mru_bridge.x1_toward"),
    ({"rate_filter_hz": 0.0}, "mru_bridge.rate_filter_hz"),
    ({"rate_filter_coarse_hz": -1.0}, "mru_bridge.rate_filter_coarse_hz"),
    ({"rate_max_gap_s": 0.0}, "mru_bridge.rate_max_gap_s"),
    ({"lever_forward_m": "1 m"}, "mru_bridge.lever_forward_m"),
    ({"lever_fwd_m": 1.0}, "mru_bridge.lever_fwd_m"),
])
def test_config_errors_name_the_field(table, field):
    with pytest.raises(ConfigError) as exc:
        load_config(overrides={"mru_bridge": table})
    assert str(exc.value).startswith(field) and "\n" not in str(exc.value)


def test_config_table_reaches_the_settings(tmp_path):
    p = tmp_path / "c.toml"
    p.write_text('[mru_bridge]\nlever_forward_m = 1.25\nx1_toward = "starboard"\n')
    s = load_config(p).mru_bridge
    assert s == dataclasses.replace(MruBridgeSettings(), lever_forward_m=1.25, x1_toward="starboard")


@pytest.mark.parametrize("text,ok", [("127.0.0.1:5602", ("127.0.0.1", 5602)), (":5602", ("127.0.0.1", 5602)),
                                     ("[::1]:5602", ("::1", 5602)), ("localhost:7", ("127.0.0.1", 7))])
def test_udp_endpoints(text, ok):
    assert parse_udp_endpoint(text) == ok


@pytest.mark.parametrize("text,needle", [("10.0.0.5:5602", "--allow-non-loopback"), ("0.0.0.0:5602", "loopback"),
                                         ("127.0.0.1:x", "not a number"), ("127.0.0.1:70000", "1..65535"),
                                         ("mru.local:5602", "not an IP address")])
def test_bad_udp_endpoints_are_config_errors(text, needle):
    with pytest.raises(ConfigError) as exc:
        parse_udp_endpoint(text)
    assert str(exc.value).startswith("--udp") and needle in str(exc.value)
    assert parse_udp_endpoint("0.0.0.0:5602", allow_non_loopback=True) == ("0.0.0.0", 5602)


# --------------------------------------------------------------------------- the readers
def test_udp_reader_on_loopback_hands_whole_datagrams_with_their_arrival_time():
    port = free_udp_port()
    r = UdpReader("127.0.0.1", port)
    got: list[tuple[bytes, float, bool]] = []
    stop = threading.Event()

    def on_bytes(data: bytes, t: float, byte_s: float, datagram: bool) -> None:
        got.append((data, t, datagram))
        if len(got) == 3:
            stop.set()

    th = threading.Thread(target=r.run, args=(on_bytes, stop), daemon=True)
    th.start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for k in range(3):
                tx.sendto(b"datagram %d" % k, ("127.0.0.1", port))
        th.join(10.0)
    finally:
        stop.set()
        th.join(5.0)
        r.close()
    assert not th.is_alive()
    assert [g[0] for g in got] == [b"datagram 0", b"datagram 1", b"datagram 2"] and all(g[2] for g in got)
    assert all(g[1] > 1e9 for g in got)                                  # UNIX seconds
    if sys.platform.startswith("linux"):
        assert r.kernel_stamps and r.stamped == 3                        # the kernel's arrival stamps


def test_udp_reader_refuses_a_taken_port():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        with pytest.raises(ConfigError) as exc:
            UdpReader("127.0.0.1", s.getsockname()[1])
    assert str(exc.value).startswith("--udp: cannot bind")


def test_serial_without_pyserial_is_a_config_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "serial", None)           # import serial -> ImportError
    with pytest.raises(ConfigError) as exc:
        SerialReader("/dev/ttyUSB0", 115200)
    assert str(exc.value).startswith("--serial: needs pyserial")


def test_serial_reader_on_a_pseudo_terminal():
    pytest.importorskip("serial")
    master, slave = os.openpty()
    r = SerialReader(os.ttyname(slave), 115200)
    b, out = bridge("tss1")
    stop = threading.Event()
    th = threading.Thread(target=r.run, args=(lambda d, t, bs, dg: b.feed(d, t, bs, datagram=dg), stop), daemon=True)
    th.start()
    try:
        line = b":000000  0012F-0150  0230\r\n"
        os.write(master, b"0F 0100\r\n" + line * 5)            # opened in the middle of a line
        for _ in range(100):
            if len(out) == 5:
                break
            stop.wait(0.05)
    finally:
        stop.set()
        th.join(5.0)
        r.close()
        os.close(master)
        os.close(slave)
    assert not th.is_alive()
    assert len(out) == 5 and b.rejected == {"truncated": 1}
    assert out[0]["heave_m"] == pytest.approx(0.12) and out[0]["pitch_rad"] == pytest.approx(math.radians(2.30))


def test_serial_reader_refuses_a_port_that_is_not_there():
    pytest.importorskip("serial")
    with pytest.raises(ConfigError) as exc:
        SerialReader("/dev/hil-no-such-tty", 115200)
    assert str(exc.value).startswith("--serial: cannot open /dev/hil-no-such-tty")
    with pytest.raises(ConfigError):
        SerialReader("/dev/hil-no-such-tty", 0)

