"""The floor of SYNC -> first valve RPDO on this machine: the demo's path with no work in it.

    python bench/sync_path_floor.py [--cycles 3000] [--repeats 3] [--rate 500]

The demo's latency from sensor to valve (``hil demo --json``: ``sync_to_rpdo_p50_us``,
from the bus's own stamps) crosses the virtual bus (``hil bus``, wire time on) four
times: SYNC to the rig, the rig's TPDOs on the wire, the TPDOs to the gateway, the
gateway's RPDO on the wire. Each crossing is a loopback TCP hop, a process wake-up
and, for the wire, a timer wake-up at the end of the frame's time on the wire. This
bench runs that path with the same processes and priorities as ``hil demo`` (bus and
rig at SCHED_FIFO 40, the master at ``loop.rt_priority``) and the same frames (the
demo's rig file: SYNC, every TPDO, every valve RPDO) but with no application in
it: the "rig" answers each SYNC with prebuilt TPDO bytes, the "master" sends SYNC
at absolute deadlines and answers the cycle's last TPDO with prebuilt RPDO bytes.
A passive listener takes SYNC -> first RPDO from the bus stamps exactly as the demo
does (:class:`devices.busload.SyncToRpdo`).

What is left above the wire floor is what the bus, the sockets and the scheduler of
this machine cost: no rig model, no decoding, no law. ``bench/demo_targets.py``
prints the demo's excess over the wire floor as its ratio to this one.
"""

from __future__ import annotations

import argparse
import contextlib
import select
import socket
import statistics
import sys
import time
import tomllib

from devices.busload import BusBudget, cycle_budget
from devices.config import parse_rig_config
from devices.socketcand import format_send
from hil.core.params import default_config
from hil.core.rt import SIM_PRIORITY, apply_rt_priority, missed_deadlines, sched_fifo, sleep_until
from simulated_bus.buswatch import BusWatch
from simulated_bus.demo_config import demo_rig_text
from simulated_bus.proc import python_cmd, run_process
from simulated_bus.vbus_client import raw_session, run_server_process

CHANNEL = "vcan0"


def _connect(port: int) -> socket.socket:
    s = raw_session("127.0.0.1", port, CHANNEL, timeout_s=10.0)
    s.settimeout(None)
    return s


def _budget(port: int) -> BusBudget:
    """The cycle of the demo's rig file (hil demo's), its bus at ``port``."""
    return cycle_budget(parse_rig_config(tomllib.loads(demo_rig_text(port, True, "socketcand", CHANNEL, None))))


def _blob(budget: BusBudget, kind: str) -> bytes:
    return b"".join(format_send(f.cob_id, bytes(f.dlc)) for f in budget.frames if f.kind == kind)


def echo_rig(port: int) -> None:
    """The rig with nothing in it: each SYNC received is answered with the TPDOs, prebuilt."""
    budget = _budget(port)
    answer = _blob(budget, "tpdo")
    sync = b"frame %03X " % budget.frames[0].cob_id
    s = _connect(port)
    print("echo rig: ready", flush=True)
    buf = b""
    while True:
        data = s.recv(65536)
        if not data:
            return
        buf += data
        n = buf.count(sync)
        if n:
            s.sendall(answer * n)
        buf = buf[buf.rfind(b">") + 1:]


def master(port: int, cycles: int, rate_hz: float) -> None:
    """The gateway with nothing in it: SYNC at absolute deadlines (the loop's timing rule),
    the RPDOs the moment the cycle's last TPDO is received (at most 0.9 period)."""
    budget = _budget(port)
    sync = format_send(budget.frames[0].cob_id, b"")
    rpdo = _blob(budget, "rpdo")
    # the wire delivers the TPDOs in arbitration order: the highest COB-id is the cycle's last
    last = b"frame %03X " % max(f.cob_id for f in budget.frames if f.kind == "tpdo")
    s = _connect(port)
    s.setblocking(False)
    period, spin = 1.0 / rate_hz, default_config().loop.spin_s
    print("master: ready", flush=True)
    time.sleep(0.5)
    deadline = time.monotonic() + period
    for _ in range(cycles):
        sleep_until(deadline, spin)
        with contextlib.suppress(BlockingIOError):    # an earlier cycle's late frames are not this one's
            while s.recv(65536):
                pass
        s.sendall(sync)
        end = deadline + 0.9 * period
        buf = b""
        while True:
            wait = end - time.monotonic()
            if wait <= 0.0:
                break
            ready, _, _ = select.select((s,), (), (), wait)
            if not ready:
                break
            buf += s.recv(65536)
            if last in buf:
                s.sendall(rpdo)
                break
        deadline += period
        deadline += missed_deadlines(deadline, period, time.monotonic()) * period
    print("master: done", flush=True)


def measure(cycles: int, rate_hz: float) -> dict:
    """One run: bus, echo rig and master as processes (priorities as in hil demo); returns
    the SYNC -> first RPDO p50/p99 (us), its excess over the wire floor and the counts."""
    prio = ["--rt-priority", str(SIM_PRIORITY)]
    loop_prio = default_config().loop.rt_priority
    me = __file__
    with contextlib.ExitStack() as stack:
        srv = stack.enter_context(run_server_process(channels=(CHANNEL,), extra_args=prio))
        budget = _budget(srv.port)
        latency = budget.latency_probe()
        stack.enter_context(BusWatch("127.0.0.1", srv.port, CHANNEL, keep_max=0, probe=latency.feed))
        stack.enter_context(run_process(python_cmd(me, "--echo-rig", str(srv.port), "--rt-priority",
                                                   str(SIM_PRIORITY)), r"echo rig: ready"))
        m = stack.enter_context(run_process(python_cmd(me, "--master", str(srv.port), "--cycles", str(cycles),
                                                       "--rate", repr(rate_hz), "--rt-priority", str(loop_prio)),
                                            r"master: ready"))
        m.proc.wait(timeout=30.0 + 2.0 * cycles / rate_hz)
        time.sleep(0.1)
    return over_floor({**latency.percentiles_us(), "wire_floor_us": round(budget.wire_floor_s * 1e6, 1)})


def over_floor(summary: dict) -> dict:
    """``summary`` (``sync_to_rpdo_p50_us``, ``sync_to_rpdo_p99_us``, ``wire_floor_us``, as
    ``hil demo --json`` and :func:`measure` give them) with ``sync_to_rpdo_{p50,p99}_over_floor_us``,
    the excess over the wire floor (us; None where either is missing)."""
    out = dict(summary)
    floor_us = out.get("wire_floor_us")
    for q in ("p50", "p99"):
        v = out.get(f"sync_to_rpdo_{q}_us")
        out[f"sync_to_rpdo_{q}_over_floor_us"] = None if v is None or floor_us is None else round(v - floor_us, 1)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--echo-rig", type=int, metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--master", type=int, metavar="PORT", help=argparse.SUPPRESS)
    ap.add_argument("--rt-priority", type=int, default=0, help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.echo_rig or a.master:
        note = apply_rt_priority(a.rt_priority, "sync_path_floor") if a.rt_priority else None
        if note:
            print(note, file=sys.stderr)
        echo_rig(a.echo_rig) if a.echo_rig else master(a.master, a.cycles, a.rate)
        sched_fifo(0)
        return
    runs = []
    for i in range(a.repeats):
        r = measure(a.cycles, a.rate)
        runs.append(r)
        print(f"run {i + 1}: SYNC -> first RPDO p50 {r['sync_to_rpdo_p50_us']} us, p99 {r['sync_to_rpdo_p99_us']} us "
              f"(wire floor {r['wire_floor_us']} us; excess p50 {r['sync_to_rpdo_p50_over_floor_us']}, "
              f"p99 {r['sync_to_rpdo_p99_over_floor_us']}); {r['sync_to_rpdo_cycles']} cycles, "
              f"{r['sync_unanswered']} unanswered", flush=True)
    for q in ("p50", "p99"):
        v = [r[f"sync_to_rpdo_{q}_over_floor_us"] for r in runs if r[f"sync_to_rpdo_{q}_over_floor_us"] is not None]
        if v:
            print(f"excess over the wire floor, {q}: median {statistics.median(v):.0f} us "
                  f"(min {min(v):.0f}, max {max(v):.0f}): the path's floor on this machine, no application work")


if __name__ == "__main__":
    main()
