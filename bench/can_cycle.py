"""SYNC -> every TPDO of the cycle received by the gateway (issue 3 target: p99 <= 1 ms
through the virtual bus between processes), with the python-can `virtual` bus in
one process as the baseline.

Cross-process: `hil bus` (socketcand server) and `hil rig` (the simulated rig and
its CANopen devices) as child processes, the gateway's DeviceSet in this one
receiving inline in the cycle's thread as `hil run` does,
--cycles SYNC cycles at --rate Hz with absolute deadlines. Latency of a cycle =
arrival of its last TPDO (sensors and valves, 8 frames) - SYNC sent, both
time.monotonic() in this process. Prints median, p99 and max over all cycles of
each repeat, and the median of the repeats' p99.

The cross-process case runs twice: at normal priority, and as deployed (bus and
rig at SCHED_FIFO 40 as hil demo runs them, the cycle at loop.rt_priority as hil
run does); the target is judged on the second.

    python bench/can_cycle.py [--cycles 2500] [--repeats 3] [--rate 500]

``--compare-kernel`` (where the kernel has vcan0: the QEMU guest of ../shared/vcan-vm)
runs the same measurement, the same rig file and the same two processes (the rig and
this one), once on kernel SocketCAN vcan0 (python-can ``socketcan`` at both ends) and
once on the socketcand bus (``hil bus`` as a third process), one after the other, at
normal priority, and prints both and their ratio. In the emulated guest that compares
the two paths on one slow machine; it is not a figure for a rig PC:

    ../shared/vcan-vm/run -- sh -c 'sysctl -w net.core.rmem_default=8388608; \
        /work/venv/bin/python bench/can_cycle.py --compare-kernel --rate 20 --cycles 400'
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import math
import statistics
import tempfile
import time
from importlib import resources
from pathlib import Path

import can
import numpy as np

from devices.config import default_rig_config, load_rig_config
from devices.deviceset import DeviceSet
from devices.valve import STATE_HOLD
from hil.core.params import default_config
from hil.core.rt import SIM_PRIORITY, sched_fifo
from simulated_bus.demo_config import demo_rig_text
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.rig_runner import RigRunner
from simulated_bus.vbus_client import run_server_process


def run_cycles(ds: DeviceSet, n: int, rate_hz: float) -> tuple[np.ndarray, int]:
    period = 1.0 / rate_hz
    lat, missing = [], 0
    next_t = time.monotonic() + period
    for _ in range(n):
        while True:
            d = next_t - time.monotonic()
            if d <= 0:
                break
            time.sleep(d - 0.0003 if d > 0.0004 else 0)
        t0 = ds.sync()
        ok = ds.wait(period * 0.9)
        inp = ds.read()
        ds.write((0.0, 0.0, 0.0), STATE_HOLD)
        if ok:
            lat.append(max(inp.arrival_s) - t0)
        else:
            missing += 1
        next_t += period
        if next_t < time.monotonic():
            next_t = time.monotonic() + period
    return np.array(lat), missing


def report(label: str, runs: list[tuple[np.ndarray, int]]) -> float:
    p99s = []
    for i, (lat, miss) in enumerate(runs):
        us = lat * 1e6
        p99 = float(np.percentile(us, 99))
        p99s.append(p99)
        print(f"  {label} run {i + 1}: median {np.median(us):6.0f} us, p99 {p99:6.0f} us, max {us.max():7.0f} us, "
              f"{miss} of {len(lat) + miss} cycles incomplete at 0.9 period")
    med = statistics.median(p99s)
    print(f"  {label}: p99 median over runs {med:.0f} us (min {min(p99s):.0f}, max {max(p99s):.0f})")
    return med


def cross_process(cycles: int, repeats: int, rate: float, rt: bool) -> float:
    """With ``rt`` as deployed: the bus and the rig at SCHED_FIFO SIM_PRIORITY (hil demo),
    this cycle at loop.rt_priority (hil run); without, everything at normal priority."""
    runs = []
    text = resources.files("devices").joinpath("data", "rig.toml").read_text(encoding="utf-8")
    prio = ["--rt-priority", str(SIM_PRIORITY)] if rt else []
    loop_prio = default_config().loop.rt_priority if rt else 0
    with run_server_process(channels=("vcan0",), extra_args=prio) as srv, tempfile.TemporaryDirectory() as tmp:
        rig_file = Path(tmp) / "rig.toml"
        rig_file.write_text(text.replace("port = 29536", f"port = {srv.port}"), encoding="utf-8")
        rig = load_rig_config(rig_file)
        with run_process(python_cmd("-m", "hil", "rig", "--rig", str(rig_file), *prio), r"hil rig: \d+ simulated"):
            for _ in range(repeats):
                ds = DeviceSet(rig)
                try:
                    ds.open()
                    ds.start_up()
                    ds.receive_inline()          # as hil run does: the cycle's thread owns the bus
                    note = sched_fifo(loop_prio)
                    runs.append(run_cycles(ds, cycles, rate))
                finally:
                    sched_fifo(0)
                    ds.neutral()
                    ds.close()
    label = "socketcand, 3 processes" + (f", SCHED_FIFO {SIM_PRIORITY}/{loop_prio}" if rt else ", normal priority")
    return report(label + (f" ({note})" if rt and note else ""), runs)


def one_path(cycles: int, repeats: int, rate: float, interface: str) -> tuple[float, float]:
    """The rig process and this one on ``interface`` (socketcan: kernel vcan0; socketcand:
    through ``hil bus``), normal priority, the demo's rig file at ``rate``. Returns the
    median over runs of the median and of the p99 (us)."""
    with contextlib.ExitStack() as stack:
        port = 29536
        if interface == "socketcand":
            port = stack.enter_context(run_server_process(channels=("vcan0",))).port
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        rig_file = Path(tmp) / "rig.toml"
        rig_file.write_text(demo_rig_text(port, True, interface, "vcan0", rate), encoding="utf-8")
        rig = load_rig_config(rig_file)
        stack.enter_context(run_process(python_cmd("-m", "hil", "rig", "--rig", str(rig_file)),
                                        r"hil rig: \d+ simulated", start_timeout=300.0))
        runs = []
        for _ in range(repeats):
            ds = DeviceSet(rig)
            try:
                ds.open()
                ds.start_up()
                ds.receive_inline()
                runs.append(run_cycles(ds, cycles, rate))
            finally:
                ds.neutral()
                ds.close()
    report(f"{interface} vcan0, 2 processes" + (" + hil bus" if interface == "socketcand" else " (kernel)"), runs)
    return (statistics.median(float(np.median(lat)) * 1e6 for lat, _ in runs),
            statistics.median(float(np.percentile(lat, 99)) * 1e6 for lat, _ in runs))


def compare_kernel(cycles: int, repeats: int, rate: float) -> None:
    kernel = one_path(cycles, repeats, rate, "socketcan")
    tcp = one_path(cycles, repeats, rate, "socketcand")
    print(f"\nSYNC -> last TPDO at {rate:g} Hz: kernel vcan0 median {kernel[0]:.0f} us, p99 {kernel[1]:.0f} us; "
          f"socketcand median {tcp[0]:.0f} us, p99 {tcp[1]:.0f} us; socketcand / kernel: median "
          f"{tcp[0] / kernel[0]:.2f}x, p99 {tcp[1] / kernel[1]:.2f}x")
    print("(two paths compared on one machine, here a software-emulated QEMU guest 20-30x slower than its "
          "host: not a figure for a rig PC)")


def in_process(cycles: int, repeats: int, rate: float) -> float:
    runs = []
    for k in range(repeats):
        ch = f"bench{k}"
        rig = default_rig_config()
        rig = dataclasses.replace(rig, bus=dataclasses.replace(rig.bus, interface="virtual", channel=ch, options={}))
        runner_bus, ds_bus = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
        runner = RigRunner(rig, default_config(), bus=runner_bus)
        ds = DeviceSet(rig, bus=ds_bus)
        try:
            runner.start()
            ds.open()
            ds.start_up()
            ds.receive_inline()
            runs.append(run_cycles(ds, cycles, rate))
        finally:
            ds.close()
            runner.stop()
            for b in (runner_bus, ds_bus):
                b.shutdown()
    return report("python-can virtual, 1 process", runs)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=2500)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--compare-kernel", action="store_true",
                    help="kernel vcan0 vs the socketcand bus, same rig, one after the other (needs vcan0)")
    a = ap.parse_args()
    if a.compare_kernel:
        if not Path("/sys/class/net/vcan0").exists():
            raise SystemExit("can_cycle: --compare-kernel needs vcan0 (run it in ../shared/vcan-vm/run)")
        print(f"SYNC -> last TPDO, {a.cycles} cycles at {a.rate:g} Hz, {a.repeats} runs per path")
        compare_kernel(a.cycles, a.repeats, a.rate)
        return
    print(f"SYNC -> last TPDO, {a.cycles} cycles at {a.rate:g} Hz, {a.repeats} runs each")
    base = in_process(a.cycles, a.repeats, a.rate)
    plain = cross_process(a.cycles, a.repeats, a.rate, rt=False)
    cross = cross_process(a.cycles, a.repeats, a.rate, rt=True)
    print(f"\ncross-process p99, as deployed (real-time priorities) {cross:.0f} us, at normal priority "
          f"{plain:.0f} us, vs in-process baseline {base:.0f} us "
          f"(ratio {cross / base if base and not math.isnan(base) else float('nan'):.2f}); "
          f"target p99 <= 1000 us: {'PASS' if cross <= 1000 else 'FAIL'}")


if __name__ == "__main__":
    main()
