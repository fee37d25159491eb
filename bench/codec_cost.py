"""Cost of the drivers' per-cycle frame work for the whole device set: decode every
TPDO of one cycle into SI values and encode the three valve RPDOs (issue 3 target:
<= 50 us), with this project's struct codecs (devices.pdo.PdoCodec) and, as the
comparison that decided it, with the canopen package's PDO maps (canopen.pdo.Map:
on_message + reading every mapped variable's .phys, and .data set + transmit
encoding of the RPDO variables).

    python bench/codec_cost.py [--cycles 20000] [--repeats 7]
"""

from __future__ import annotations

import argparse
import statistics
import time

import canopen

from devices.config import default_rig_config
from devices.deviceset import eds_path, make_driver
from devices.valve import STATE_ACTIVE


def frames(rig):
    """One cycle's TPDO payloads, as the simulated devices send them."""
    out = []
    for d in rig.devices:
        for p in d.tpdos:
            out.append((p, bytes(range(1, p.dlc + 1))))
    return out


def bench_struct(rig, n: int) -> float:
    drivers = [make_driver(d) for d in rig.devices]
    codec = {c.pdo.cob_id: c for drv in drivers for c in drv.tpdo_codecs}
    valves = [d for d in drivers if d.profile == "cia408"]
    cyc = [(codec[p.cob_id], data) for p, data in frames(rig)]
    u = (0.1, -0.2, 0.3)
    t0 = time.perf_counter()
    for _ in range(n):
        for c, data in cyc:
            c.decode(data)
        for v, ui in zip(valves, u):
            v.encode_command(STATE_ACTIVE, ui)
    return (time.perf_counter() - t0) / n


def bench_canopen(rig, n: int) -> float:
    net = canopen.Network()
    maps, rmaps = [], []
    for d in rig.devices:
        node = canopen.RemoteNode(d.node_id, eds_path(d.profile))
        net.add_node(node)
        for p in d.tpdos:
            m = node.tpdo[p.number]
            m.clear()
            for s in p.signals:
                m.add_variable(s.index, s.subindex)
            m.cob_id = p.cob_id
            maps.append((m, bytes(range(1, p.dlc + 1))))
        for p in d.rpdos:
            m = node.rpdo[p.number]
            m.clear()
            for s in p.signals:
                m.add_variable(s.index, s.subindex)
            m.cob_id = p.cob_id
            rmaps.append(m)
    u = (0.1, -0.2, 0.3)
    t0 = time.perf_counter()
    for _ in range(n):
        for m, data in maps:
            m.on_message(m.cob_id, data, 0.0)
            for var in m.map:
                _ = var.phys
        for m, ui in zip(rmaps, u):
            m.map[0].raw = 7
            m.map[1].raw = int(ui * 16384)
            bytes(m.data)
    return (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=20000)
    ap.add_argument("--repeats", type=int, default=7)
    a = ap.parse_args()
    rig = default_rig_config()
    n_t = sum(len(d.tpdos) for d in rig.devices)
    n_r = sum(len(d.rpdos) for d in rig.devices)
    s = [bench_struct(rig, a.cycles) for _ in range(a.repeats)]
    c = [bench_canopen(rig, max(1000, a.cycles // 10)) for _ in range(a.repeats)]
    sm, cm = statistics.median(s), statistics.median(c)
    print(f"one cycle = decode {n_t} TPDOs + encode {n_r} RPDOs")
    print(f"struct codecs (devices.pdo):  median {1e6 * sm:6.2f} us  (min {1e6 * min(s):.2f}, max {1e6 * max(s):.2f})")
    print(f"canopen.pdo maps:             median {1e6 * cm:6.2f} us  (min {1e6 * min(c):.2f}, max {1e6 * max(c):.2f})")
    print(f"struct is {cm / sm:.1f}x faster; target <= 50 us: {'PASS' if sm <= 50e-6 else 'FAIL'}")


if __name__ == "__main__":
    main()
