"""SDO start-up of the drivers (devices/node.py, encoder.py, analog.py, valve.py), exactly.

(1) Against a recording fake SDO object: the ordered list of (index, subindex, bytes)
    each driver writes, the identity check and the encoder's 0x6001 check.
(2) On the wire: a canopen.Network with RemoteNodes (the gateway side) and one with
    the simulated devices (simulated_bus.nodes, canopen LocalNodes), each on its own
    python-can ``virtual`` bus of one channel, and a third bus on that channel that
    captures every frame: the exact SDO requests and responses, what the devices'
    object dictionaries hold afterwards, and that the devices then use it.

Expected bytes are written out by hand from CiA 301 (expedited download
0x23/0x27/0x2B/0x2F by size, upload 0x40 -> 0x43.., response 0x60, abort 0x80).
Waits are bounded polls on a condition; no assertion depends on timing.
"""

from __future__ import annotations

import math
import struct
import time
import tomllib
import uuid
from importlib import resources

import can
import canopen
import pytest

from devices.analog import AnalogDriver
from devices.cia301 import NMT_START, nmt_frame
from devices.config import parse_rig_config
from devices.deviceset import eds_path, make_driver
from devices.encoder import EncoderDriver
from devices.node import DeviceError
from devices.valve import STATE_ACTIVE, ValveDriver
from simulated_bus.nodes import SimulatedSensor, SimulatedValve
from simulated_bus.sync_responder import SyncResponder

RIG_TOML = resources.files("devices").joinpath("data", "rig.toml")
MASTER_ID = 1


def _raw() -> dict:
    """The shipped rig file with the timing values these tests spell out in bytes."""
    raw = tomllib.loads(RIG_TOML.read_text(encoding="utf-8"))
    for d in raw["devices"].values():
        d["heartbeat_ms"] = 100                       # 0x1017 = 0x0064
    for v in ("valve1", "valve2", "valve3"):
        raw["devices"][v]["consumer_heartbeat_ms"] = 60   # 0x1016:1 = 0x0001_003C
        raw["devices"][v]["setpoint_timeout_ms"] = 20     # 0x2000 = 0x0014
    return raw


RIG = parse_rig_config(_raw())


def _rig_with(path_value: dict) -> object:
    raw = _raw()
    for path, value in path_value.items():
        node = raw
        keys = path.split(".")
        for k in keys[:-1]:
            node = node[int(k)] if k.isdigit() else node[k]
        node[keys[-1]] = value
    return parse_rig_config(raw)


def W(spec: str) -> tuple[int, int, bytes]:
    """'1A00:1=20000460' -> (0x1A00, 1, b'\\x20\\x00\\x04\\x60')."""
    obj, data = spec.split("=")
    index, sub = obj.split(":")
    return int(index, 16), int(sub), bytes.fromhex(data)


# =========================================================================== (1) recording fake SDO

class FakeSdo:
    """upload/download like canopen's SdoClient; answers 0x1018 and 0x6001, records everything."""

    def __init__(self, identity=(0x4D2, 0x406, 0x10000, 0), cpr=65536, fail_upload=None, fail_download=None,
                 short=None):
        self.od = {(0x1018, i + 1): struct.pack("<I", v) for i, v in enumerate(identity)}
        self.od[(0x6001, 0)] = struct.pack("<I", cpr)
        self.log: list[tuple] = []
        self.fail_upload = fail_upload
        self.fail_download = fail_download
        self.short = short

    def upload(self, index: int, subindex: int) -> bytes:
        self.log.append(("read", index, subindex))
        if (index, subindex) == self.fail_upload or (index, subindex) not in self.od:
            raise canopen.SdoAbortedError(0x06020000)
        if (index, subindex) == self.short:
            return self.od[(index, subindex)][:2]
        return self.od[(index, subindex)]

    def download(self, index: int, subindex: int, data: bytes) -> None:
        self.log.append(("write", index, subindex, bytes(data)))
        if (index, subindex) == self.fail_download:
            raise canopen.SdoCommunicationError("No SDO response received")
        self.od[(index, subindex)] = bytes(data)

    @property
    def writes(self) -> list[tuple[int, int, bytes]]:
        return [e[1:] for e in self.log if e[0] == "write"]

    @property
    def reads(self) -> list[tuple[int, int]]:
        return [e[1:] for e in self.log if e[0] == "read"]


def _fake_for(dev, **kw) -> FakeSdo:
    i = dev.identity
    return FakeSdo((i.vendor_id, i.product_code, i.revision, i.serial or 0), **kw)


EXPECTED_WRITES = {
    "encoder1": ["1017:0=6400", "1800:1=8b010080", "1800:2=01", "1A00:0=00", "1A00:1=20000460", "1A00:0=01",
                 "1800:1=8b010000"],
    "encoder2": ["1017:0=6400", "1800:1=8c010080", "1800:2=01", "1A00:0=00", "1A00:1=20000460", "1A00:0=01",
                 "1800:1=8c010000"],
    "pot3": ["1017:0=6400", "1800:1=8d010080", "1800:2=01", "1A00:0=00", "1A00:1=10013071", "1A00:0=01",
             "1800:1=8d010000"],
    "pressure": ["1017:0=6400",
                 "1800:1=8e010080", "1800:2=01", "1A00:0=00", "1A00:1=10013071", "1A00:2=10023071",
                 "1A00:3=10033071", "1A00:4=10043071", "1A00:0=04", "1800:1=8e010000",
                 "1801:1=8e020080", "1801:2=01", "1A01:0=00", "1A01:1=10053071", "1A01:2=10063071",
                 "1A01:3=10073071", "1A01:0=03", "1801:1=8e020000"],
    "valve1": ["1017:0=6400",
               "1800:1=95010080", "1800:2=01", "1A00:0=00", "1A00:1=10004160", "1A00:2=10010163", "1A00:0=02",
               "1800:1=95010000",
               "6300:1=0000", "6040:0=0300", "6042:0=01", "6043:0=01", "2000:0=1400", "1016:1=3c000100",
               "1400:1=15020080", "1400:2=ff", "1600:0=00", "1600:1=10004060", "1600:2=10010063", "1600:0=02",
               "1400:1=15020000"],
    "valve2": ["1017:0=6400",
               "1800:1=96010080", "1800:2=01", "1A00:0=00", "1A00:1=10004160", "1A00:2=10010163", "1A00:0=02",
               "1800:1=96010000",
               "6300:1=0000", "6040:0=0300", "6042:0=01", "6043:0=01", "2000:0=1400", "1016:1=3c000100",
               "1400:1=16020080", "1400:2=ff", "1600:0=00", "1600:1=10004060", "1600:2=10010063", "1600:0=02",
               "1400:1=16020000"],
    "valve3": ["1017:0=6400",
               "1800:1=97010080", "1800:2=01", "1A00:0=00", "1A00:1=10004160", "1A00:2=10010163", "1A00:0=02",
               "1800:1=97010000",
               "6300:1=0000", "6040:0=0300", "6042:0=01", "6043:0=01", "2000:0=1400", "1016:1=3c000100",
               "1400:1=17020080", "1400:2=ff", "1600:0=00", "1600:1=10004060", "1600:2=10010063", "1600:0=02",
               "1400:1=17020000"],
}
IDENTITY_READS = [(0x1018, 1), (0x1018, 2), (0x1018, 3)]


def test_expected_table_covers_every_device():
    assert sorted(EXPECTED_WRITES) == sorted(d.name for d in RIG.devices)


@pytest.mark.parametrize("name", list(EXPECTED_WRITES))
def test_configure_writes_the_exact_sequence(name):
    dev = RIG.device(name)
    drv = make_driver(dev)
    sdo = _fake_for(dev)
    drv.configure(sdo, MASTER_ID)
    assert sdo.writes == [W(s) for s in EXPECTED_WRITES[name]]
    if dev.profile == "cia406":
        assert sdo.reads == IDENTITY_READS + [(0x6001, 0)]
        assert sdo.log[3] == ("read", 0x6001, 0)            # checked before anything is written
    else:
        assert sdo.reads == IDENTITY_READS
    assert sdo.log[:3] == [("read", i, s) for i, s in IDENTITY_READS]     # identity first, before any write


def test_make_driver_picks_the_profile_driver():
    kinds = {d.name: type(make_driver(d)) for d in RIG.devices}
    assert kinds == {"encoder1": EncoderDriver, "encoder2": EncoderDriver, "pot3": AnalogDriver,
                     "pressure": AnalogDriver, "valve1": ValveDriver, "valve2": ValveDriver, "valve3": ValveDriver}
    with pytest.raises(ValueError, match=r"devices\.valve1: profile cia408 is not cia406"):
        EncoderDriver(RIG.device("valve1"))


def test_valve_consumer_heartbeat_names_the_master():
    sdo = _fake_for(RIG.device("valve2"))
    ValveDriver(RIG.device("valve2")).configure(sdo, 0x7F)
    assert W("1016:1=3c007f00") in sdo.writes
    rig = _rig_with({"devices.valve2.consumer_heartbeat_ms": 250, "devices.valve2.setpoint_timeout_ms": 300})
    sdo = _fake_for(rig.device("valve2"))
    ValveDriver(rig.device("valve2")).configure(sdo, 5)
    assert W("1016:1=fa000500") in sdo.writes and W("2000:0=2c01") in sdo.writes


@pytest.mark.parametrize("sub,field", [(1, "vendor_id"), (2, "product_code"), (3, "revision")])
def test_wrong_identity_is_refused_naming_the_field(sub, field):
    dev = RIG.device("encoder1")
    ident = [0x4D2, 0x406, 0x10000, 0]
    want = ident[sub - 1]
    ident[sub - 1] = 0xBAD
    sdo = FakeSdo(tuple(ident))
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(sdo, MASTER_ID)
    assert str(exc.value).startswith(
        f"devices.encoder1.identity.{field}: node 11 reports 0x00000BAD, configured 0x{want:08X}")
    assert sdo.writes == []                               # nothing written to a wrong device
    assert sdo.reads == IDENTITY_READS[:sub]


def test_wrong_valve_identity():
    sdo = FakeSdo((0x4D2, 0x406, 0x10000, 0))              # an encoder answering on a valve's node id
    with pytest.raises(DeviceError) as exc:
        make_driver(RIG.device("valve3")).configure(sdo, MASTER_ID)
    assert str(exc.value).startswith("devices.valve3.identity.product_code: node 23 reports 0x00000406, "
                                     "configured 0x00000408")
    assert sdo.writes == []


def test_serial_is_checked_when_configured():
    rig = _rig_with({"devices.pot3.identity.serial": 0x00C0FFEE})
    dev = rig.device("pot3")
    sdo = FakeSdo((0x4D2, 0x404, 0x10000, 0x00C0FFEE))
    make_driver(dev).configure(sdo, MASTER_ID)
    assert sdo.reads == IDENTITY_READS + [(0x1018, 4)]
    assert sdo.writes == [W(s) for s in EXPECTED_WRITES["pot3"]]
    sdo = FakeSdo((0x4D2, 0x404, 0x10000, 0x00C0FFEF))
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(sdo, MASTER_ID)
    assert str(exc.value).startswith("devices.pot3.identity.serial: node 13 reports 0x00C0FFEF, "
                                     "configured 0x00C0FFEE")
    assert sdo.writes == []


@pytest.mark.parametrize("cpr", [4096, 65535, 65537, 1 << 20])
def test_encoder_whose_resolution_disagrees_is_refused(cpr):
    sdo = FakeSdo(cpr=cpr)
    with pytest.raises(DeviceError) as exc:
        make_driver(RIG.device("encoder1")).configure(sdo, MASTER_ID)
    msg = str(exc.value)
    assert msg.startswith("devices.encoder1.tpdo[0].signals[0].scale: ")
    assert f"reports {cpr} counts/rev (0x6001)" in msg


def test_encoder_with_zero_resolution_is_refused():
    with pytest.raises(DeviceError) as exc:
        make_driver(RIG.device("encoder2")).configure(FakeSdo(cpr=0), MASTER_ID)
    assert str(exc.value) == "devices.encoder2: 0x6001 measuring units per revolution is 0"


def test_encoder_scale_tolerance_and_other_resolutions():
    k = 2 * math.pi / 16384
    for scale, ok in ((k, True), (k * (1 + 1e-10), True), (k * (1 + 1e-8), False), (k * (1 - 1e-8), False)):
        rig = _rig_with({"devices.encoder1.tpdo.0.signals.0.scale": scale})
        drv = make_driver(rig.device("encoder1"))
        if ok:
            drv.configure(FakeSdo(cpr=16384), MASTER_ID)
        else:
            with pytest.raises(DeviceError, match=r"^devices\.encoder1\.tpdo\[0\]\.signals\[0\]\.scale: "):
                drv.configure(FakeSdo(cpr=16384), MASTER_ID)


def test_sdo_failures_name_the_device_and_object():
    dev = RIG.device("valve1")
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(_fake_for(dev, fail_upload=(0x1018, 1)), MASTER_ID)
    assert str(exc.value).startswith("devices.valve1 (node 21): SDO read 0x1018:1 failed: ")
    assert "0x06020000" in str(exc.value)
    sdo = _fake_for(dev, fail_download=(0x2000, 0))
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(sdo, MASTER_ID)
    assert str(exc.value).startswith("devices.valve1 (node 21): SDO write 0x2000:0 = 0x14 failed: No SDO response")
    assert sdo.writes[-1] == W("2000:0=1400")            # stopped at the failing write
    with pytest.raises(DeviceError) as exc:
        make_driver(RIG.device("encoder1")).configure(FakeSdo(short=(0x1018, 2)), MASTER_ID)
    assert str(exc.value).startswith("devices.encoder1: SDO read 0x1018:2 gave 2 bytes, expected 4")


def test_encoder_resolution_read_fails_cleanly():
    sdo = FakeSdo()
    del sdo.od[(0x6001, 0)]
    with pytest.raises(DeviceError, match=r"^devices\.encoder1 \(node 11\): SDO read 0x6001:0 failed"):
        make_driver(RIG.device("encoder1")).configure(sdo, MASTER_ID)


# =========================================================================== (2) on the wire

def _sdo_frames(log: list[tuple], node_id: int) -> list[tuple[int, str]]:
    """The expedited SDO exchange CiA 301 prescribes for a recorded upload/download log."""
    out = []
    for e in log:
        if e[0] == "read":
            _, index, sub, answer = e
            out.append((0x600 + node_id, struct.pack("<BHB", 0x40, index, sub).hex() + "00000000"))
            cmd = 0x43 | ((4 - len(answer)) << 2)
            out.append((0x580 + node_id, struct.pack("<BHB", cmd, index, sub).hex() + answer.ljust(4, b"\0").hex()))
        else:
            _, index, sub, data = e
            cmd = 0x23 | ((4 - len(data)) << 2)
            out.append((0x600 + node_id, struct.pack("<BHB", cmd, index, sub).hex() + data.ljust(4, b"\0").hex()))
            out.append((0x580 + node_id, struct.pack("<BHB", 0x60, index, sub).hex() + "00000000"))
    return out


class Wire:
    """Gateway network, device network and a capturing bus on one python-can virtual channel."""

    def __init__(self) -> None:
        self.channel = f"sdo-test-{uuid.uuid4().hex}"
        self.buses: list[can.BusABC] = []
        # the capture first: python-can's virtual channel hands a frame to its receivers in the
        # order they were created, so the capture has every frame before the master can answer it
        # (created last, it once saw the master's next SDO request before the device's response)
        self.capture = self._bus()
        self.master = canopen.Network(self._bus())
        self.device = canopen.Network(self._bus())
        for net in (self.master, self.device):
            net.NOTIFIER_CYCLE = 0.01           # notifier threads stop promptly at teardown
        self.sims: list = []
        SyncResponder(self.device, self.sims, 0x080)   # answers SYNC for every node added below
        self.remotes: dict[int, canopen.RemoteNode] = {}
        self._connected = False
        self.raw = (16384, 32768, 8192, 100, 200, 300, 400, 500, 600, 700)
        self.spool = [0.25, -0.5, 1.0]

    def _bus(self) -> can.BusABC:
        bus = can.Bus(interface="virtual", channel=self.channel, receive_own_messages=False)
        self.buses.append(bus)
        return bus

    def add(self, dev):
        if dev.profile == "cia408":
            i = sum(isinstance(s, SimulatedValve) for s in self.sims)
            sim = SimulatedValve(dev, self.device, lambda i=i: self.spool[i])
        else:
            sim = SimulatedSensor(dev, self.device, lambda: self.raw)
        self.sims.append(sim)
        node = canopen.RemoteNode(dev.node_id, eds_path(dev.profile))
        node.sdo.RESPONSE_TIMEOUT = 5.0        # bounds a failure only
        self.master.add_node(node)
        self.remotes[dev.node_id] = node
        return sim, node

    def connect(self) -> None:
        self.device.connect()
        self.master.connect()
        self._connected = True

    def frames(self, want, count: int, timeout_s: float = 5.0) -> tuple[list[can.Message], list[can.Message]]:
        """Captured frames whose id satisfies ``want`` (until ``count`` of them), and the others seen."""
        hit, other = [], []
        deadline = time.monotonic() + timeout_s
        while len(hit) < count and time.monotonic() < deadline:
            m = self.capture.recv(timeout=0.05)
            if m is not None:
                (hit if want(m.arbitration_id) else other).append(m)
        while (m := self.capture.recv(timeout=0)) is not None:
            (hit if want(m.arbitration_id) else other).append(m)
        return hit, other

    def close(self) -> None:
        errors = []
        for sim in self.sims:
            sim.node.nmt.stop_heartbeat()
        for net in (self.master, self.device):
            try:
                if self._connected:
                    net.disconnect()           # stops the notifier, shuts the bus down, re-raises callback errors
            except Exception as exc:  # noqa: BLE001 - collected, re-raised below
                errors.append(exc)
        for bus in self.buses:
            bus.shutdown()
        if errors:
            raise errors[0]


@pytest.fixture
def wire():
    w = Wire()
    try:
        yield w
    finally:
        w.close()


def _hexframes(msgs) -> list[tuple[int, str]]:
    return [(m.arbitration_id, bytes(m.data).hex()) for m in msgs]


def _sdo_of(*node_ids):
    ids = {0x600 + n for n in node_ids} | {0x580 + n for n in node_ids}
    return lambda cob: cob in ids


ENCODER1_WIRE = [
    (0x60B, "4018100100000000"), (0x58B, "43181001d2040000"),        # 0x1018:1 vendor-ID 0x4D2
    (0x60B, "4018100200000000"), (0x58B, "4318100206040000"),        # 0x1018:2 product code 0x406
    (0x60B, "4018100300000000"), (0x58B, "4318100300000100"),        # 0x1018:3 revision 0x00010000
    (0x60B, "4001600000000000"), (0x58B, "4301600000000100"),        # 0x6001 = 65536 counts/rev, before any write
    (0x60B, "2b17100064000000"), (0x58B, "6017100000000000"),        # 0x1017 = 100 ms
    (0x60B, "230018018b010080"), (0x58B, "6000180100000000"),        # TPDO1 off, COB-id 0x18B
    (0x60B, "2f00180201000000"), (0x58B, "6000180200000000"),        # transmission type 1 (every SYNC)
    (0x60B, "2f001a0000000000"), (0x58B, "60001a0000000000"),        # mapping count 0
    (0x60B, "23001a0120000460"), (0x58B, "60001a0100000000"),        # 0x6004:0, 32 bits
    (0x60B, "2f001a0001000000"), (0x58B, "60001a0000000000"),        # mapping count 1
    (0x60B, "230018018b010000"), (0x58B, "6000180100000000"),        # TPDO1 on
]

VALVE1_WIRE = [
    (0x615, "4018100100000000"), (0x595, "43181001d2040000"),
    (0x615, "4018100200000000"), (0x595, "4318100208040000"),
    (0x615, "4018100300000000"), (0x595, "4318100300000100"),
    (0x615, "2b17100064000000"), (0x595, "6017100000000000"),
    (0x615, "2300180195010080"), (0x595, "6000180100000000"),
    (0x615, "2f00180201000000"), (0x595, "6000180200000000"),
    (0x615, "2f001a0000000000"), (0x595, "60001a0000000000"),
    (0x615, "23001a0110004160"), (0x595, "60001a0100000000"),        # 0x6041:0 status word, 16 bits
    (0x615, "23001a0210010163"), (0x595, "60001a0200000000"),        # 0x6301:1 actual value, 16 bits
    (0x615, "2f001a0002000000"), (0x595, "60001a0000000000"),
    (0x615, "2300180195010000"), (0x595, "6000180100000000"),
    (0x615, "2b00630100000000"), (0x595, "6000630100000000"),        # setpoint 0
    (0x615, "2b40600003000000"), (0x595, "6040600000000000"),        # control word: HOLD
    (0x615, "2f42600001000000"), (0x595, "6042600000000000"),        # device mode 1
    (0x615, "2f43600001000000"), (0x595, "6043600000000000"),        # control mode 1 (spool position)
    (0x615, "2b00200014000000"), (0x595, "6000200000000000"),        # setpoint timeout 20 ms
    (0x615, "231610013c000100"), (0x595, "6016100100000000"),        # consumer heartbeat: node 1, 60 ms
    (0x615, "2300140115020080"), (0x595, "6000140100000000"),        # RPDO1 off, COB-id 0x215
    (0x615, "2f001402ff000000"), (0x595, "6000140200000000"),        # transmission type 255
    (0x615, "2f00160000000000"), (0x595, "6000160000000000"),
    (0x615, "2300160110004060"), (0x595, "6000160100000000"),        # 0x6040:0 control word
    (0x615, "2300160210010063"), (0x595, "6000160200000000"),        # 0x6300:1 setpoint
    (0x615, "2f00160002000000"), (0x595, "6000160000000000"),
    (0x615, "2300140115020000"), (0x595, "6000140100000000"),        # RPDO1 on
]


def test_encoder_start_up_on_the_wire(wire):
    dev = RIG.device("encoder1")
    sim, node = wire.add(dev)
    wire.connect()
    make_driver(dev).configure(node.sdo, MASTER_ID)
    sdo, other = wire.frames(_sdo_of(11), len(ENCODER1_WIRE))
    assert _hexframes(sdo) == ENCODER1_WIRE
    assert all(m.arbitration_id == 0x70B and len(m.data) == 1 for m in other)   # its heartbeat, once 0x1017 is set
    od = sim.node
    assert od.get_data(0x1017, 0) == bytes.fromhex("6400")
    assert od.get_data(0x1800, 1) == bytes.fromhex("8b010000")
    assert od.get_data(0x1800, 2) == b"\x01"
    assert od.get_data(0x1A00, 0) == b"\x01"
    assert od.get_data(0x1A00, 1) == bytes.fromhex("20000460")
    assert od.get_data(0x1801, 1) == bytes.fromhex("80020080")        # TPDO2 untouched: EDS default, disabled


def test_valve_start_up_on_the_wire(wire):
    dev = RIG.device("valve1")
    sim, node = wire.add(dev)
    wire.connect()
    make_driver(dev).configure(node.sdo, MASTER_ID)
    sdo, other = wire.frames(_sdo_of(21), len(VALVE1_WIRE))
    assert _hexframes(sdo) == VALVE1_WIRE
    assert all(m.arbitration_id == 0x715 and len(m.data) == 1 for m in other)
    od = sim.node
    expect = {(0x1017, 0): "6400", (0x1800, 1): "95010000", (0x1800, 2): "01", (0x1A00, 0): "02",
              (0x1A00, 1): "10004160", (0x1A00, 2): "10010163", (0x6042, 0): "01", (0x6043, 0): "01",
              (0x2000, 0): "1400", (0x1016, 1): "3c000100", (0x1400, 1): "15020000", (0x1400, 2): "ff",
              (0x1600, 0): "02", (0x1600, 1): "10004060", (0x1600, 2): "10010063"}
    assert {k: od.get_data(*k).hex() for k in expect} == expect
    # the device reads its own dictionary back as configured
    assert node.sdo.upload(0x1400, 1) == bytes.fromhex("15020000")
    assert node.sdo.upload(0x1016, 1) == bytes.fromhex("3c000100")


def test_every_device_on_the_wire_matches_the_recorded_exchange(wire):
    """All seven simulated devices on one bus: the wire carries exactly the fake-recorded sequence."""
    sims = {}
    for dev in RIG.devices:
        sims[dev.name] = wire.add(dev)
    wire.connect()
    for dev in RIG.devices:
        make_driver(dev).configure(wire.remotes[dev.node_id].sdo, MASTER_ID)
    total = sum(2 * (len(EXPECTED_WRITES[d.name]) + 3 + (d.profile == "cia406")) for d in RIG.devices)
    ids = [d.node_id for d in RIG.devices]
    sdo, other = wire.frames(_sdo_of(*ids), total)
    assert {m.arbitration_id for m in other} <= {0x700 + n for n in ids}
    got = _hexframes(sdo)
    i = 0
    for dev in RIG.devices:
        fake = _fake_for(dev)
        make_driver(dev).configure(fake, MASTER_ID)
        log = [e + (fake.od[e[1:]],) if e[0] == "read" else e for e in fake.log]
        want = [(cob, h) for cob, h in _sdo_frames(log, dev.node_id)]
        assert got[i:i + len(want)] == want, dev.name
        i += len(want)
    assert i == len(got)
    # and every dictionary holds its PDO configuration
    for dev in RIG.devices:
        od = sims[dev.name][0].node
        assert od.get_data(0x1017, 0) == struct.pack("<H", 100)
        for p in dev.tpdos:
            k = p.number - 1
            assert od.get_data(0x1800 + k, 1) == struct.pack("<I", p.cob_id)
            assert od.get_data(0x1800 + k, 2) == b"\x01"
            assert od.get_data(0x1A00 + k, 0) == bytes([len(p.signals)])
            for j, s in enumerate(p.signals, 1):
                assert od.get_data(0x1A00 + k, j) == struct.pack("<I", (s.index << 16) | (s.subindex << 8) | s.bits)
        for p in dev.rpdos:
            assert od.get_data(0x1400, 1) == struct.pack("<I", p.cob_id)
            assert od.get_data(0x1400, 2) == b"\xff"
            assert od.get_data(0x1600, 0) == b"\x02"
            assert od.get_data(0x1016, 1) == struct.pack("<I", (MASTER_ID << 16) | 60)


def test_wrong_identity_on_the_wire_stops_after_one_exchange(wire):
    dev = RIG.device("encoder1")
    sim, node = wire.add(dev)
    sim.node.set_data(0x1018, 1, struct.pack("<I", 0x1234))
    wire.connect()
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(node.sdo, MASTER_ID)
    assert str(exc.value).startswith("devices.encoder1.identity.vendor_id: node 11 reports 0x00001234, "
                                     "configured 0x000004D2")
    sdo, other = wire.frames(_sdo_of(11), 2)
    assert _hexframes(sdo) == [(0x60B, "4018100100000000"), (0x58B, "4318100134120000")]
    assert other == []                                   # 0x1017 never written: no heartbeat
    assert sim.node.get_data(0x1800, 1) == bytes.fromhex("80010080")   # EDS default untouched


def test_sdo_abort_on_the_wire_names_device_and_object(wire):
    """A TPDO number the device's EDS does not have: the device aborts 0x06020000 and start-up fails."""
    rig = _rig_with({"devices.encoder1.tpdo.0.number": 3})
    dev = rig.device("encoder1")
    sim, node = wire.add(dev)
    wire.connect()
    with pytest.raises(DeviceError) as exc:
        make_driver(dev).configure(node.sdo, MASTER_ID)
    msg = str(exc.value)
    assert msg.startswith("devices.encoder1 (node 11): SDO write 0x1802:1 = 0x8000018b failed: ")
    assert "0x06020000" in msg
    sdo, _ = wire.frames(_sdo_of(11), 10)
    assert _hexframes(sdo)[-2:] == [(0x60B, "230218018b010080"), (0x58B, "8002180100000206")]


def test_devices_use_the_configuration_after_start_up(wire):
    """NMT start, SYNC: the sensors send the mapped raw readings, the valve follows the driver's RPDO."""
    enc, pres, valve = RIG.device("encoder2"), RIG.device("pressure"), RIG.device("valve1")
    sims = {d.name: wire.add(d)[0] for d in (enc, pres, valve)}
    wire.connect()
    drivers = {d.name: make_driver(d) for d in (enc, pres, valve)}
    for d in (enc, pres, valve):
        drivers[d.name].configure(wire.remotes[d.node_id].sdo, MASTER_ID)
    wire.frames(lambda cob: False, 0)                  # drop the start-up traffic
    wire.master.send_message(0x000, nmt_frame(NMT_START, 0))
    deadline = time.monotonic() + 5.0
    while not all(s.operational for s in sims.values()) and time.monotonic() < deadline:
        time.sleep(0.002)
    assert all(s.operational for s in sims.values())

    tpdo_ids = {0x18C, 0x18E, 0x28E, 0x195}
    wire.master.send_message(0x080, b"")
    got, _ = wire.frames(lambda cob: cob in tpdo_ids, 4)
    frames = dict(_hexframes(got))
    assert len(got) == 4
    assert frames[0x18C] == "00800000"                          # encoder2 counts 32768
    assert frames[0x18E] == "6400c8002c019001"                  # pA1, pB1, pA2, pB2 = 100, 200, 300, 400
    assert frames[0x28E] == "f4015802bc02"                      # pA3, pB3, ps = 500, 600, 700
    assert frames[0x195] == "03000010"                          # HOLD (start-up's control word), actual 4096
    assert drivers["encoder2"].tpdo_codecs[0].decode(bytes.fromhex(frames[0x18C])) == [math.pi]

    wire.master.send_message(0x215, drivers["valve1"].encode_command(STATE_ACTIVE, 0.5))
    v = sims["valve1"]
    deadline = time.monotonic() + 5.0
    while not (v.state == STATE_ACTIVE and v.setpoint_frac == 0.5) and time.monotonic() < deadline:
        time.sleep(0.002)
    assert v.state == STATE_ACTIVE and v.command == 0.5
    wire.master.send_message(0x080, b"")
    got, _ = wire.frames(lambda cob: cob == 0x195, 1)
    assert _hexframes(got) == [(0x195, "07800010")]              # status 0x8007 (ACTIVE, ready)
    status, actual = drivers["valve1"].tpdo_codecs[0].decode(bytes(got[0].data))
    assert (status, actual) == (0x8007, 0.25)
