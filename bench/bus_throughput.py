"""Throughput and latency of the cross-process virtual CAN bus (issue 3 target: >= 50,000 frames/s).

Starts ``python -m simulated_bus.vbus`` on a free loopback port and, for each
repeat, three python-can ``socketcand`` clients in separate processes: one
sender and two receivers on vcan0. The sender sends ``--frames`` 8-byte frames
carrying a sequence number; each receiver counts what it gets, and the losses
(missing sequence numbers), so every frame is checked at both receivers.

* burst: the sender sends as fast as python-can lets it. Throughput = frames /
  (last frame at the slower receiver - first send), i.e. frames/s delivered to
  *each* of the two receivers (the server forwards twice that).
* paced: the sender paces itself at ``--rate`` (default 50,000 frames/s).

Then the one-way latency between two processes (sender and one receiver,
``--latency-frames`` frames 1 ms apart; CLOCK_MONOTONIC stamps in the payload,
shared by all processes), and the same over python-can's ``virtual`` interface
inside one process (receiver thread) as the baseline, and over a bare Unix
socketpair between two processes: the machine's own scheduling floor, which on a
shared 2-core machine sets the p99.

PASS when no run (burst, paced or latency) lost a frame and the median burst
throughput is >= 50,000 frames/s to each receiver. The paced runs' delivered
rate is printed for information: it falls short of --rate only when the sender
gets too little CPU to pace itself (a loaded machine), and any loss in them fails.

    python bench/bus_throughput.py [--repeats 5] [--frames 100000] [--rate 50000]
                                   [--latency-frames 2000] [--latency-repeats 3] [--tcp-tune]

Bounded in time (every wait has a timeout); every process it starts is stopped
by its pid (SIGTERM, then SIGKILL) on the way out.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

TARGET = 50_000
SEQ_ID = 0x100


# ------------------------------------------------------------------ workers (child processes)
def _bus(port: int):
    import can

    from simulated_bus.vbus import quiet_socketcand_logger

    quiet_socketcand_logger()
    return can.Bus(interface="socketcand", host="127.0.0.1", port=port, channel="vcan0",
                   tcp_tune=os.environ.get("VBUS_BENCH_TCP_TUNE") == "1")


def _worker_recv(port: int, frames: int, idle_s: float, stamped: bool) -> None:
    bus = _bus(port)
    print("READY", flush=True)
    got = 0
    lost = 0
    expect = 0
    out_of_order = 0
    t_first = t_last = None
    lat: list[int] = []
    last_seq = frames - 1
    mono = time.monotonic_ns
    try:
        while True:
            m = bus.recv(idle_s)
            if m is None:
                break
            now = mono()
            d = m.data
            seq = int.from_bytes(d[:4], "big")
            if t_first is None:
                t_first = now
            t_last = now
            got += 1
            if seq != expect:
                if seq > expect:
                    lost += seq - expect
                else:
                    out_of_order += 1
            expect = seq + 1
            if stamped:                    # latency runs: bytes 4..8 = low 32 bits of the send time, ns
                sent = int.from_bytes(d[4:8], "big")
                lat.append(((now & 0xFFFFFFFF) - sent) & 0xFFFFFFFF)
            if seq >= last_seq:
                break
    finally:
        bus.shutdown()
    lost += max(0, frames - expect)
    print(json.dumps({"got": got, "lost": lost, "out_of_order": out_of_order,
                      "t_first_ns": t_first, "t_last_ns": t_last, "lat_ns": lat}), flush=True)


def _worker_send(port: int, frames: int, rate: float, stamped: bool) -> None:
    import can

    bus = _bus(port)
    print("READY", flush=True)
    if sys.stdin.readline().strip() != "GO":
        bus.shutdown()
        return
    mono = time.monotonic_ns
    send = bus.send
    Message = can.Message
    pad = b"\0\0\0\0"
    t0 = mono()
    try:
        if rate <= 0:
            for i in range(frames):
                send(Message(arbitration_id=SEQ_ID, is_extended_id=False, data=i.to_bytes(4, "big") + pad))
        elif stamped:                      # latency: one frame per 1/rate, sleeping in between
            period = 1.0 / rate
            for i in range(frames):
                stamp = (mono() & 0xFFFFFFFF).to_bytes(4, "big")
                send(Message(arbitration_id=SEQ_ID, is_extended_id=False, data=i.to_bytes(4, "big") + stamp))
                time.sleep(period)
        else:                              # paced: catch up to t0 + i / rate in bursts
            step_ns = 1e9 / rate
            i = 0
            while i < frames:
                due = min(frames, int((mono() - t0) / step_ns) + 1)
                while i < due:
                    send(Message(arbitration_id=SEQ_ID, is_extended_id=False, data=i.to_bytes(4, "big") + pad))
                    i += 1
                if i < frames and int((mono() - t0) / step_ns) + 1 <= i:
                    time.sleep(0.0002)
    finally:
        t1 = mono()
        print(json.dumps({"t_start_ns": t0, "t_end_ns": t1}), flush=True)
        time.sleep(0.2)                    # let the last bytes leave before the socket closes
        bus.shutdown()


# ------------------------------------------------------------------ orchestration
class Procs:
    """Child processes of this bench; all stopped by pid on the way out."""

    def __init__(self) -> None:
        self.procs: list[subprocess.Popen] = []

    def spawn(self, *args: str) -> subprocess.Popen:
        env = dict(os.environ)
        env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        p = subprocess.Popen([sys.executable, "-u", str(Path(__file__).resolve()), "--worker", *args],
                             stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                             text=True, env=env)
        self.procs.append(p)
        return p

    def stop_all(self, timeout: float = 3.0) -> None:
        for p in self.procs:
            if p.poll() is None:
                try:
                    p.send_signal(signal.SIGTERM)
                except ProcessLookupError:
                    pass
        deadline = time.monotonic() + timeout
        for p in self.procs:
            try:
                p.wait(max(0.05, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2.0)
        for p in self.procs:
            for f in (p.stdin, p.stdout, p.stderr):
                try:
                    if f:
                        f.close()
                except OSError:
                    pass
        self.procs.clear()


def _readline(p: subprocess.Popen, timeout: float) -> str:
    box: list[str] = []
    t = threading.Thread(target=lambda: box.append(p.stdout.readline()), daemon=True)
    t.start()
    t.join(timeout)
    if not box or not box[0]:
        err = ""
        if p.poll() is not None:
            err = p.stderr.read()[-2000:]
        raise RuntimeError(f"worker {p.args[3:]} gave no line within {timeout} s (exit {p.poll()}) {err}")
    return box[0].strip()


def run_flow(port: int, frames: int, rate: float, receivers: int = 2, stamped: bool = False,
             timeout: float = 60.0) -> dict:
    procs = Procs()
    flag = "1" if stamped else "0"
    try:
        rx = [procs.spawn("recv", str(port), str(frames), "3.0", flag) for _ in range(receivers)]
        tx = procs.spawn("send", str(port), str(frames), str(rate), flag)
        for p in (*rx, tx):
            line = _readline(p, 20.0)
            if line != "READY":
                raise RuntimeError(f"worker said {line!r}")
        time.sleep(0.2)          # past the server's hold of the new receivers (50 ms)
        tx.stdin.write("GO\n")
        tx.stdin.flush()
        s = json.loads(_readline(tx, timeout))
        r = [json.loads(_readline(p, timeout)) for p in rx]
    finally:
        procs.stop_all()
    t_last = max(x["t_last_ns"] or 0 for x in r)
    dur = (t_last - s["t_start_ns"]) / 1e9
    return {"rate": frames / dur if dur > 0 else 0.0, "lost": sum(x["lost"] for x in r),
            "got": [x["got"] for x in r], "ooo": sum(x["out_of_order"] for x in r),
            "send_rate": frames / max((s["t_end_ns"] - s["t_start_ns"]) / 1e9, 1e-9),
            "lat_ns": [v for x in r for v in x["lat_ns"]]}


def virtual_latency(frames: int, rate: float) -> list[int]:
    """One-way latency over python-can's ``virtual`` interface, one process, receiver thread."""
    import can

    a = can.Bus(interface="virtual", channel="bench_baseline")
    b = can.Bus(interface="virtual", channel="bench_baseline")
    lat: list[int] = []

    def rx() -> None:
        for _ in range(frames):
            m = b.recv(3.0)
            if m is None:
                return
            lat.append(time.monotonic_ns() - int.from_bytes(m.data, "big"))

    t = threading.Thread(target=rx, daemon=True)
    t.start()
    try:
        for _ in range(frames):
            a.send(can.Message(arbitration_id=SEQ_ID, is_extended_id=False,
                               data=time.monotonic_ns().to_bytes(8, "big")))
            time.sleep(1.0 / rate)
        t.join(5.0)
    finally:
        a.shutdown()
        b.shutdown()
    return lat


def socketpair_latency(frames: int, rate: float) -> list[int]:
    """The machine's floor: one-way latency of a bare Unix socketpair between two processes."""
    import socket

    a, b = socket.socketpair()
    pid = os.fork()
    if pid == 0:                       # child: send stamps, then exit without cleanup
        try:
            b.close()
            for _ in range(frames):
                a.sendall(time.monotonic_ns().to_bytes(8, "big"))
                time.sleep(1.0 / rate)
        finally:
            os._exit(0)
    a.close()
    lat: list[int] = []
    b.settimeout(5.0)
    buf = b""
    try:
        while len(lat) < frames:
            chunk = b.recv(4096)
            if not chunk:
                break
            now = time.monotonic_ns()
            buf += chunk
            while len(buf) >= 8:
                lat.append(now - int.from_bytes(buf[:8], "big"))
                buf = buf[8:]
    except OSError:
        pass
    finally:
        b.close()
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        os.waitpid(pid, 0)
    return lat


def _pct(v: list[float], q: float) -> float:
    s = sorted(v)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def _spread(v: list[float], fmt: str = "{:,.0f}") -> str:
    return (f"median {fmt.format(statistics.median(v))} "
            f"(min {fmt.format(min(v))}, max {fmt.format(max(v))}, n={len(v)})")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--frames", type=int, default=100_000, help="frames per throughput run")
    ap.add_argument("--rate", type=float, default=TARGET, help="paced run's rate, frames/s")
    ap.add_argument("--latency-frames", type=int, default=2000)
    ap.add_argument("--latency-repeats", type=int, default=3)
    ap.add_argument("--tcp-tune", action="store_true",
                    help="clients with python-can's tcp_tune=True (TCP_NODELAY); default: stock settings")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.tcp_tune:
        os.environ["VBUS_BENCH_TCP_TUNE"] = "1"      # inherited by the worker processes
    if a.worker:
        kind, *w = a.worker
        if kind == "recv":
            _worker_recv(int(w[0]), int(w[1]), float(w[2]), w[3] == "1")
        elif kind == "send":
            _worker_send(int(w[0]), int(w[1]), float(w[2]), w[3] == "1")
        return 0

    from simulated_bus.vbus_client import run_server_process

    print(f"virtual bus bench: 1 sender + 2 receivers (python-can socketcand, separate processes"
          f"{', tcp_tune' if a.tcp_tune else ''}), 8-byte frames, {a.frames:,} frames x {a.repeats}; "
          f"{os.cpu_count()} cores, load average {os.getloadavg()[0]:.2f}")
    burst, paced, lat_med, lat_p99, losses = [], [], [], [], 0
    # the transport's throughput: without wire time (a 1 Mbit/s wire carries at most ~7,400 8-byte frames/s)
    with run_server_process(port=0, extra_args=["--no-wire-time"]) as srv:
        for _ in range(a.repeats):
            r = run_flow(srv.port, a.frames, 0)
            burst.append(r["rate"])
            losses += r["lost"]
            print(f"  burst: {r['rate']:,.0f} frames/s to each receiver (sender {r['send_rate']:,.0f}/s), "
                  f"lost {r['lost']}, received {r['got']}", flush=True)
        for _ in range(a.repeats):
            r = run_flow(srv.port, a.frames, a.rate)
            paced.append(r["rate"])
            losses += r["lost"]
            print(f"  paced at {a.rate:,.0f}/s: delivered {r['rate']:,.0f} frames/s, lost {r['lost']}, "
                  f"received {r['got']}", flush=True)
        for _ in range(a.latency_repeats):
            r = run_flow(srv.port, a.latency_frames, 1000.0, receivers=1, stamped=True)
            lat = [v / 1e3 for v in r["lat_ns"]]
            lat_med.append(statistics.median(lat))
            lat_p99.append(_pct(lat, 0.99))
            losses += r["lost"]
        st = srv.stats()
    print(f"burst throughput, frames/s to each of 2 receivers: {_spread(burst)}")
    print(f"paced at {a.rate:,.0f}/s, delivered frames/s: {_spread(paced)}")
    print(f"frames lost in all runs: {losses}; server drops {st['drops']}, malformed {st['malformed']}")
    print(f"one-way latency, 2 processes over the bus, {a.latency_frames} frames at 1 kHz x {a.latency_repeats}:\n"
          f"  per-run median: {_spread(lat_med, '{:.0f}')} us\n  per-run p99:    {_spread(lat_p99, '{:.0f}')} us")
    vm, vp = [], []
    for _ in range(a.latency_repeats):
        lat = [v / 1e3 for v in virtual_latency(a.latency_frames, 1000.0)]
        vm.append(statistics.median(lat))
        vp.append(_pct(lat, 0.99))
    print(f"baseline, python-can 'virtual' in one process (receiver thread), same pattern:\n"
          f"  per-run median: {_spread(vm, '{:.0f}')} us\n  per-run p99:    {_spread(vp, '{:.0f}')} us")
    fm, fp = [], []
    for _ in range(a.latency_repeats):
        lat = [v / 1e3 for v in socketpair_latency(a.latency_frames, 1000.0)]
        fm.append(statistics.median(lat))
        fp.append(_pct(lat, 0.99))
    print(f"machine floor, bare Unix socketpair between 2 processes, same pattern:\n"
          f"  per-run median: {_spread(fm, '{:.0f}')} us\n  per-run p99:    {_spread(fp, '{:.0f}')} us")
    ok = losses == 0 and statistics.median(burst) >= TARGET
    print(f"target >= {TARGET:,} frames/s with three clients without loss: {'PASS' if ok else 'FAIL'}")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
