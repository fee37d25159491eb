"""Where the CPU of ``hil demo`` goes (issue 24, item 1): CPU microseconds per control cycle,
user and system, per process and per thread, each beside its floor measured in the same run.

    python3 -m bench.cpu_per_cycle [--duration 30] [--warmup 8] [--floor-cycles 2000] [--floor-repeats 3]

How:

- **the demo.** :func:`hil.tools.demo.run_demo` runs in a thread of this process (so this
  process is the demo parent). Its five children are found by their parent pid and command
  line (``hil router``, ``hil bus``, ``hil rig``, ``hil platform``, ``hil run``). ``--warmup``
  s after the gateway's process appears (start-up, the ramp into compensate) every thread of
  every process is read from ``/proc/PID/task/TID/stat`` (``utime``, ``stime``, in clock
  ticks), again ``--window`` s later (default: up to 2 s before the demo's end). CPU per
  cycle is the difference over the window divided by the SYNC cycles of the window (the rig
  file's ``gateway.rate_hz`` times the window): what each process costs for one cycle of the
  system. The demo parent's row leaves out this bench's own sampling thread. Thread names
  come from ``py-spy dump`` when py-spy is installed (else the thread id, ``main`` for the
  process's first thread). The clock tick is 10 ms: over a 20 s window at 500 Hz that is
  1 us per cycle, the resolution of every figure. ``wakes`` is each thread's voluntary context
  switches per cycle (``/proc/PID/task/TID/status``): how often it slept or blocked.
- **the gateway's floor**: the sum of its stage floors (sync, wait, read, checks, law, write),
  each the median per call of :mod:`bench.stage_cost`'s loop stages (the real loop on the real
  device set, frames already queued, no other process), measured before the demo.
- **the bus's floor**: the system calls that move one cycle's frames through bare loopback TCP
  sockets in one thread, as a bus with wire time must at least: one ``recv`` per write of a
  sender (the master's SYNC, the rig's TPDOs, the master's RPDOs: 3 a cycle), and per frame
  (SYNC, 8 TPDOs, 3 RPDOs) one timed wake-up (a ``select`` with a 20 us timeout, as at the end of
  its time on the wire) and one ``send`` of its line to each of the other two clients, each
  blocked in ``recv`` in a thread of their own (whose CPU is not counted). Thread CPU time
  (``time.thread_time``), per cycle.
- **the rig's floor**: its model step (``RigModel.step`` as many times as a cycle has steps,
  base motion from the platform) and its SYNC answer alone (sensor readings, the TPDOs packed
  with the devices' codecs, the ``< send >`` lines formatted), in this process, no socket.

Ratios are each process's CPU per cycle over its floor. The total is the six processes'
CPU as a share of one core. Units: ``us`` microseconds per cycle, ``%`` of one core.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import re
import select
import shutil
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

TICK_S = 1.0 / os.sysconf("SC_CLK_TCK")
CHILDREN = ("router", "bus", "rig", "platform", "run")
ORDER = ("hil run", "hil bus", "hil rig", "hil demo", "hil platform", "hil router")
LABEL = {"hil run": "hil run (gateway)", "hil bus": "hil bus (virtual bus)", "hil rig": "hil rig (simulated rig)",
         "hil demo": "hil demo (parent)", "hil platform": "hil platform", "hil router": "hil router (Zenoh)"}
STAGE_NAMES = ("sync", "wait", "read", "checks", "law", "write")


# ---------------------------------------------------------------------- /proc

def thread_times(pid: int) -> dict[int, tuple[int, int, int]]:
    """tid -> (utime, stime in clock ticks, voluntary context switches: its wake-ups) for every
    thread of ``pid`` (empty if it is gone)."""
    out: dict[int, tuple[int, int, int]] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for t in tids:
        try:
            with open(f"/proc/{pid}/task/{t}/stat", "rb") as f:
                raw = f.read()
        except OSError:
            continue
        fields = raw[raw.rindex(b")") + 2:].split()
        wakes = 0
        try:
            with open(f"/proc/{pid}/task/{t}/status", "rb") as f:
                for line in f:
                    if line.startswith(b"voluntary_ctxt_switches:"):
                        wakes = int(line.split()[1])
        except OSError:
            pass
        out[int(t)] = (int(fields[11]), int(fields[12]), wakes)   # fields 14 and 15 of stat(5)
    return out


def children(ppid: int) -> dict[str, int]:
    """``hil NAME`` -> pid of the children of ``ppid`` that run ``-m hil NAME``."""
    out: dict[str, int] = {}
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/stat", "rb") as f:
                raw = f.read()
            if int(raw[raw.rindex(b")") + 2:].split()[1]) != ppid:
                continue
            with open(f"/proc/{d}/cmdline", "rb") as f:
                argv = f.read().split(b"\0")
        except (OSError, ValueError):
            continue
        for i, a in enumerate(argv[:-2]):
            if a == b"-m" and argv[i + 1] == b"hil" and argv[i + 2].decode() in CHILDREN:
                out[f"hil {argv[i + 2].decode()}"] = int(d)
    return out


def thread_names(pid: int) -> dict[int, str]:
    """tid -> Python thread name, from ``py-spy dump`` (empty without py-spy or permission)."""
    exe = shutil.which("py-spy") or str(Path(sys.executable).with_name("py-spy"))
    if not Path(exe).exists():
        return {}
    try:
        r = subprocess.run([exe, "dump", "--pid", str(pid)], capture_output=True, text=True, timeout=20)
    except (OSError, subprocess.TimeoutExpired):
        return {}
    return {int(m.group(1)): m.group(2) for m in re.finditer(r'^Thread (\d+) \([^)]*\): "([^"]*)"', r.stdout, re.M)}


@dataclass
class Row:
    process: str
    thread: str
    user_us: float
    sys_us: float
    wakes: float = 0.0          # voluntary context switches per cycle (sleeps and blocking waits)

    @property
    def total_us(self) -> float:
        return self.user_us + self.sys_us


@dataclass
class DemoCpu:
    rows: list[Row] = field(default_factory=list)        # one per thread
    window_s: float = 0.0
    cycles: float = 0.0
    summary: dict = field(default_factory=dict)

    def process_us(self, process: str) -> tuple[float, float]:
        u = sum(r.user_us for r in self.rows if r.process == process)
        s = sum(r.sys_us for r in self.rows if r.process == process)
        return u, s


def measure_demo(duration_s: float, warmup_s: float, window_s: float | None, rate_hz: float,
                 out_dir: str | None) -> DemoCpu:
    """Run the demo in a thread and read every thread's CPU over the window (module docstring)."""
    from hil.tools.demo import run_demo

    result: dict = {}

    def demo() -> None:
        try:
            result["summary"] = run_demo(duration_s, out_dir, progress=False)
        except BaseException as exc:  # noqa: BLE001 - reported below
            result["error"] = exc

    me = os.getpid()
    sampler = threading.get_native_id()
    th = threading.Thread(target=demo, name="demo", daemon=True)
    th.start()
    t_gw = None
    while th.is_alive() and t_gw is None:
        if "hil run" in children(me):
            t_gw = time.monotonic()
        else:
            time.sleep(0.05)
    if window_s is None:
        window_s = max(1.0, duration_s - warmup_s - 2.0)
    procs: dict[str, int] = {}
    before: dict[str, dict[int, tuple[int, int]]] = {}
    after: dict[str, dict[int, tuple[int, int]]] = {}
    names: dict[str, dict[int, str]] = {}
    if t_gw is not None:
        time.sleep(max(0.0, t_gw + warmup_s - time.monotonic()))
        procs = {**children(me), "hil demo": me}
        t0 = time.monotonic()
        before = {p: thread_times(pid) for p, pid in procs.items()}
        time.sleep(max(0.0, t0 + window_s - time.monotonic()))
        after = {p: thread_times(pid) for p, pid in procs.items()}
        window_s = time.monotonic() - t0
        names = {p: thread_names(pid) for p, pid in procs.items()}   # after the window: its cost is not counted
    th.join()
    if "error" in result:
        raise result["error"]
    cycles = window_s * rate_hz
    out = DemoCpu(window_s=window_s, cycles=cycles, summary=result.get("summary", {}))
    for p in ORDER:
        if p not in procs:
            continue
        for tid, (u1, s1, w1) in sorted(after[p].items()):
            if p == "hil demo" and tid == sampler:
                continue
            u0, s0, w0 = before[p].get(tid, (0, 0, 0))
            name = names.get(p, {}).get(tid) or ("main" if tid == procs[p] else f"tid {tid}")
            out.rows.append(Row(p, name, (u1 - u0) * TICK_S * 1e6 / cycles, (s1 - s0) * TICK_S * 1e6 / cycles,
                                (w1 - w0) / cycles))
    return out


# ---------------------------------------------------------------------- floors

def gateway_floor(cycles: int, repeats: int) -> dict[str, float]:
    """The median per call (us) of each of the loop's stages (bench.stage_cost), and their sum."""
    from bench.stage_cost import Figures, Rig, loop_stages

    figs = Figures()
    r = Rig()
    try:
        r.start_compensating()
        for _ in range(repeats):
            loop_stages(r, cycles, figs)
    finally:
        r.close()
    out = {s: figs.summary(f"loop {s}")[0] for s in STAGE_NAMES}
    out["sum"] = sum(out[s] for s in STAGE_NAMES)
    return out


def _cycle_frames():
    """(rig config, SYNC line, 8 TPDO lines, 3 RPDO lines) of the demo's rig file, as the bus sends them."""
    import tomllib

    from devices.busload import cycle_budget
    from devices.config import parse_rig_config
    from simulated_bus.demo_config import demo_rig_text
    from simulated_bus.vbus_protocol import frame_line, stamp

    rig = parse_rig_config(tomllib.loads(demo_rig_text(29536, True, "socketcand", "vcan0", None)))
    budget = cycle_budget(rig)
    ts = stamp(time.time())
    lines = {k: [frame_line(b"%03X" % f.cob_id, ts, bytes(f.dlc).hex().encode()) for f in budget.frames
                 if f.kind == k] for k in ("sync", "tpdo", "rpdo")}
    return rig, lines


def bus_floor(cycles: int, repeats: int) -> float:
    """Thread CPU (us) per cycle of moving one cycle's frames through bare loopback sockets
    (module docstring): 3 recv, 12 timed wake-ups, 24 sends."""
    _, lines = _cycle_frames()
    sync, tpdos, rpdos = lines["sync"], lines["tpdo"], lines["rpdo"]
    ls = socket.create_server(("127.0.0.1", 0))
    port = ls.getsockname()[1]
    clients, served = [], []
    for _ in range(3):
        c = socket.create_connection(("127.0.0.1", port))
        c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        s, _ = ls.accept()
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        clients.append(c)
        served.append(s)
    ls.close()
    master, rig, watch = served                 # the bus's ends
    c_master, c_rig, c_watch = clients          # the clients' ends
    stop = threading.Event()

    def reader(sock: socket.socket) -> None:   # a client blocked in recv, as the real ones wait
        with contextlib.suppress(OSError):
            while sock.recv(262144):
                pass

    readers = [threading.Thread(target=reader, args=(c,), daemon=True) for c in (c_rig, c_watch)]
    m_reader = threading.Thread(target=reader, args=(c_master,), daemon=True)
    for t in (*readers, m_reader):
        t.start()
    sync_w = b"< send 080 0 >"
    tpdo_w = b"".join(b"< send 18B 8 0 0 0 0 0 0 0 0 >" for _ in tpdos)
    rpdo_w = b"".join(b"< send 215 4 0 0 0 0 >" for _ in rpdos)
    per = []
    try:
        for _ in range(repeats):
            cpu = 0.0
            for _ in range(cycles):
                for sender, w, out, dests in ((master, sync_w, sync, (rig, watch)),
                                              (rig, tpdo_w, tpdos, (master, watch)),
                                              (master, rpdo_w, rpdos, (rig, watch))):
                    peer = c_master if sender is master else c_rig
                    peer.sendall(w)                             # the client's write (not counted)
                    select.select((sender,), (), (), 1.0)       # readable: untimed
                    t0 = time.thread_time()
                    sender.recv(262144)
                    for line in out:
                        select.select((), (), (), 20e-6)        # the wake-up at the frame's end on the wire
                        for d in dests:
                            d.send(line)
                    cpu += time.thread_time() - t0
            per.append(cpu / cycles * 1e6)
    finally:
        stop.set()
        for s in (*served, *clients):
            with contextlib.suppress(OSError):
                s.close()
    return statistics.median(per)


def rig_floor(cycles: int, repeats: int) -> dict[str, float]:
    """Thread CPU (us) per cycle of the rig's model steps (with platform base motion) and of its
    SYNC answer alone (readings, 8 TPDOs packed, their send lines formatted)."""
    from devices.deviceset import make_driver
    from devices.socketcand import format_send
    from hil.core.params import default_config
    from simulated_bus.nodes import SENSOR_WIRING
    from simulated_bus.platform import PlatformMotion
    from simulated_bus.rig import RigModel
    from simulated_bus.sensors import SensorModel

    rig, _ = _cycle_frames()
    cfg = default_config()
    model = RigModel(cfg.manipulator, cfg.sim.rig_step_s)
    x = model.equilibrium_state(cfg.sim.q0)
    sensors = SensorModel(cfg.manipulator, seed=1)
    platform = PlatformMotion(cfg.sea, cfg.manipulator.base_offset_m, cfg.sim.seed)
    steps = round(1.0 / rig.gateway.rate_hz / cfg.sim.rig_step_s)
    codecs = [(drv, codec) for drv in (make_driver(d) for d in rig.devices) for codec in drv.tpdo_codecs]
    import numpy as np

    p = platform.sample(np.arange(cycles * steps) * cfg.sim.rig_step_s)
    bases = list(zip(p.pitch_rad.tolist(), p.pitch_rate_rad_s.tolist(), p.pitch_acc_rad_s2.tolist(),
                     p.base_acc_x_m_s2.tolist(), p.base_acc_y_m_s2.tolist()))
    u = (0.0, 0.0, 0.0)
    model_us, answer_us = [], []
    for _ in range(repeats):
        xx = list(x)
        t0 = time.thread_time()
        for k in range(cycles * steps):
            model.step(xx, u, bases[k])
        model_us.append((time.thread_time() - t0) / cycles * 1e6)
        t0 = time.thread_time()
        for _ in range(cycles):
            e1, e2, pot, pres = sensors.raw(xx)
            raw = (e1, e2, pot, *pres)
            frames = []
            for drv, codec in codecs:
                if drv.profile == "cia408":
                    vals = [0 for _ in codec.names]
                else:
                    vals = [raw[SENSOR_WIRING[n]] for n in codec.names]
                frames.append((codec.pdo.cob_id, codec.encode_raw(vals)))
            b"".join(format_send(c, d) for c, d in frames)
        answer_us.append((time.thread_time() - t0) / cycles * 1e6)
    m, a = statistics.median(model_us), statistics.median(answer_us)
    return {"model": m, "answer": a, "sum": m + a, "steps": steps}


# ---------------------------------------------------------------------- the table

def report(cpu: DemoCpu, floors: dict[str, float], floor_notes: dict[str, str]) -> str:
    lines = [f"cpu_per_cycle: hil demo, window {cpu.window_s:.1f} s = {cpu.cycles:.0f} cycles at "
             f"{cpu.cycles / max(cpu.window_s, 1e-9):.0f} Hz; CPU us per cycle (user, sys) from /proc/PID/task/*/stat",
             f"{'process / thread':42s} {'user':>8s} {'sys':>8s} {'total':>8s} {'% core':>7s} {'floor':>8s} {'ratio':>6s}"
             f" {'wakes':>6s}"]
    rate = cpu.cycles / max(cpu.window_s, 1e-9)
    total = 0.0
    for p in ORDER:
        rows = [r for r in cpu.rows if r.process == p]
        if not rows:
            continue
        u, s = cpu.process_us(p)
        total += u + s
        fl = floors.get(p)
        fl_txt = f"{fl:8.1f} {(u + s) / fl:6.2f}" if fl else f"{'-':>8s} {'-':>6s}"
        wk = sum(r.wakes for r in rows)
        lines.append(f"{LABEL[p]:42s} {u:8.1f} {s:8.1f} {u + s:8.1f} {100 * (u + s) * rate * 1e-6:7.1f} {fl_txt}"
                     f" {wk:6.2f}")
        for r in sorted(rows, key=lambda r: -r.total_us):
            if r.total_us < 0.05:
                continue
            lines.append(f"  {r.thread[:40]:40s} {r.user_us:8.1f} {r.sys_us:8.1f} {r.total_us:8.1f} "
                         f"{100 * r.total_us * rate * 1e-6:7.1f} {'':8s} {'':6s} {r.wakes:6.2f}")
    lines.append(f"{'all six processes':42s} {'':8s} {'':8s} {total:8.1f} {100 * total * rate * 1e-6:7.1f}")
    for p, note in floor_notes.items():
        lines.append(f"floor {LABEL[p]}: {note}")
    s = cpu.summary
    if s:
        keys = ("cycles", "overrun_frac", "incomplete", "compute_p99_us", "sync_to_rpdo_p50_us", "sync_to_rpdo_p99_us",
                "wire_floor_us", "error_ratio", "cpu_frac", "bus_mailbox")
        lines.append("demo: " + ", ".join(f"{k} {s[k]:.4g}" if isinstance(s.get(k), float) else f"{k} {s.get(k)}"
                                          for k in keys if k in s) + f"; faults {s.get('faults')}")
        if s.get("error"):
            lines.append(f"demo: NOT MEASURED: {s['error']}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=30.0, help="the demo's duration (s)")
    ap.add_argument("--warmup", type=float, default=8.0, help="s after the gateway's process appears before the window")
    ap.add_argument("--window", type=float, default=None, help="the window (s; default: to 2 s before the end)")
    ap.add_argument("--floor-cycles", type=int, default=2000)
    ap.add_argument("--floor-repeats", type=int, default=3)
    ap.add_argument("--out", default=None, help="the demo's output directory (default: a temporary one)")
    a = ap.parse_args(argv)
    if a.floor_cycles < 1 or a.floor_repeats < 1 or a.duration <= 0 or a.warmup < 0:
        ap.error("--floor-cycles and --floor-repeats must be at least 1, --duration > 0, --warmup >= 0")
    rig, _ = _cycle_frames()
    gw = gateway_floor(a.floor_cycles, a.floor_repeats)
    bus = bus_floor(max(1, a.floor_cycles // 4), a.floor_repeats)
    rg = rig_floor(max(1, a.floor_cycles // 4), a.floor_repeats)
    floors = {"hil run": gw["sum"], "hil bus": bus, "hil rig": rg["sum"]}
    notes = {"hil run": "sum of stage floors (bench.stage_cost medians): "
                        + ", ".join(f"{s} {gw[s]:.1f}" for s in STAGE_NAMES) + f" = {gw['sum']:.1f} us",
             "hil bus": f"3 recv + 12 timed wake-ups + 24 sends of one cycle on bare loopback sockets: {bus:.1f} us",
             "hil rig": f"model {rg['steps']} steps {rg['model']:.1f} us + SYNC answer {rg['answer']:.1f} us = "
                        f"{rg['sum']:.1f} us"}
    out = a.out or tempfile.mkdtemp(prefix="cpu-per-cycle-")
    cpu = measure_demo(a.duration, a.warmup, a.window, rig.gateway.rate_hz, out)
    print(report(cpu, floors, notes), flush=True)
    return 0 if cpu.rows else 1


if __name__ == "__main__":
    sys.exit(main())
