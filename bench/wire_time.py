"""The virtual bus's wire time: how late a frame is delivered after the end of its time on the wire.

    python bench/wire_time.py [--frames 2000] [--rate 500] [--repeats 3] [--bitrate 1000000]

A sender sends one 8-byte frame at a time at ``--rate`` to an in-process bus with wire time on,
through a raw socketcand connection. A receiver in the same process takes the difference
between its wall clock on receipt and the frame's stamp. The bus stamps each frame with the
end of its time on the wire, so that difference is the delivery's lateness: the bus's select
loop and the loopback TCP hop. It is the resolution within which the wire's timing holds
on this machine. Each repeat prints its median, p99 and max.

The same measurement with ``--no-wire-time`` is the baseline, taken in the same run: the
socket hop alone, with frames stamped when the bus receives them. The bench also prints
the ratio of the two medians.
"""

from __future__ import annotations

import argparse
import socket
import statistics
import threading
import time

from simulated_bus.vbus import VirtualBusServer
from simulated_bus.vbus_client import raw_session


def _client(port: int) -> socket.socket:
    return raw_session("127.0.0.1", port, "vcan0", timeout_s=10.0)


def measure(wire_time: bool, frames: int, rate_hz: float, bitrate: int) -> list[float]:
    """Lateness of each frame, receipt wall time - bus stamp (s)."""
    late: list[float] = []
    with VirtualBusServer(port=0, bitrate=bitrate, hold_s=0.0, wire_time=wire_time) as srv:
        rx, tx = _client(srv.port), _client(srv.port)
        try:
            time.sleep(0.05)
            done = threading.Event()

            def receive() -> None:
                buf = b""
                rx.settimeout(0.5)
                while len(late) < frames and not done.is_set():
                    try:
                        chunk = rx.recv(65536)
                    except TimeoutError:
                        continue
                    now = time.time()
                    if not chunk:
                        return
                    buf += chunk
                    *lines, buf = buf.split(b">")
                    for ln in lines:
                        tok = ln.split()
                        if tok[:2] == [b"<", b"frame"]:
                            late.append(now - float(tok[3]))

            th = threading.Thread(target=receive, daemon=True)
            th.start()
            period = 1.0 / rate_hz
            t0 = time.monotonic()
            for k in range(frames):
                while time.monotonic() < t0 + k * period:
                    time.sleep(max(0.0, t0 + k * period - time.monotonic()))
                tx.sendall(b"< send 181 8 00 11 22 33 44 55 66 77 >")
            th.join(timeout=10 + frames * period)
            done.set()
        finally:
            rx.close()
            tx.close()
    return late


def pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * len(s)))]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=2000)
    ap.add_argument("--rate", type=float, default=500.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--bitrate", type=int, default=1_000_000)
    a = ap.parse_args()
    meds = {True: [], False: []}
    for r in range(a.repeats):
        for wire in (True, False):
            xs = measure(wire, a.frames, a.rate, a.bitrate)
            if not xs:
                print(f"  repeat {r}: wire {'on ' if wire else 'off'}: no frames received")
                continue
            meds[wire].append(statistics.median(xs))
            print(f"  repeat {r}: wire {'on ' if wire else 'off'}: {len(xs)} frames, lateness after the stamp "
                  f"median {statistics.median(xs) * 1e6:.0f} us, p99 {pct(xs, 0.99) * 1e6:.0f} us, "
                  f"max {max(xs) * 1e6:.0f} us", flush=True)
    if meds[True] and meds[False]:
        on, off = statistics.median(meds[True]), statistics.median(meds[False])
        print(f"wire time resolution: median lateness {on * 1e6:.0f} us with wire time "
              f"(spread {min(meds[True]) * 1e6:.0f}-{max(meds[True]) * 1e6:.0f}), {off * 1e6:.0f} us without "
              f"(the socket hop alone); ratio {on / off:.2f}")


if __name__ == "__main__":
    main()
