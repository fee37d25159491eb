"""The floor of each stage of the control cycle (issue 13, item 4): what sync, wait,
read, checks, law and write cost with the real code when nothing else runs and the
cycle's frames are already there, in one process, no rig processes.

    python3 -m bench.stage_cost [--cycles 2000] [--repeats 7]

How:

- **the loop's own stages.** ``hil.gateway.loop.ControlLoop.cycle`` runs, in compensate
  mode, on ``hil.gateway.process.DeviceSetHardware`` over a ``devices.deviceset.DeviceSet``
  whose bus is this project's socketcand client (``devices.socketcand.SocketcandBus``)
  connected to a loopback TCP server in this process. Before each cycle the server
  writes the cycle's eight TPDOs (and, once per device heartbeat period of the wall clock,
  the devices' heartbeats) into the connection as the virtual bus delivers them
  (``< frame ID SECS.USECS HEX >``), packed with the values the simulated devices send
  (``simulated_bus.nodes`` wiring, ``simulated_bus.sensors.SensorModel`` readings of the
  rig at rest at ``sim.q0``, valves in HOLD); after each cycle it drains what the gateway
  sent. Both happen outside the timed stages. The stages are the loop's own stamps
  (``ControlLoop._ts``, the ones ``hil demo --json`` reports), so ``wait`` here is only
  the receive work (select, recv, parse, route, decode) with no waiting for devices.
  Only cycles in which the law ran count: a stall of the shared machine that latches the
  safe state (MRU stale, a heartbeat late) is reset, untimed, and reported (recoveries).
- **parts, to see where a stage's time goes**, each timed call by call: the socketcand
  client parsing one cycle's frames, routing and decoding them, the codecs' decode alone
  (the baseline for read), ``DeviceSet.read`` alone, one empty poll of the socket;
  ``DeviceSet.write``'s encode alone, ``send_frames`` on the socketcand client, the bare
  ``sendall`` of the same bytes (the system call's floor), both again towards a peer
  process blocked in ``recv`` (a send that wakes a reader, as one to ``hil bus`` does),
  and ``send_frames`` on python-can's ``virtual`` bus (the baseline: no system call); the law alone on
  ``bench.law_cost``'s samples (the baseline for the loop's law stage).

Each figure is per call in microseconds: the median over the repeats of each repeat's
median (and of each repeat's p99), with the spread (min..max) of the repeats' medians.
``timer`` is two ``perf_counter`` calls back to back: the resolution every other figure
carries. Units: ``_us`` microseconds, ``_s`` seconds.
"""

from __future__ import annotations

import argparse
import math
import select
import socket
import statistics
import subprocess
import sys
import threading
import time

import can

from bench.law_cost import inputs as law_inputs
from bench.wire_time import pct
from devices.cia301 import HB_OPERATIONAL, cob_heartbeat
from devices.config import default_rig_config
from devices.deviceset import DeviceSet, make_driver, send_frames
from devices.socketcand import SocketcandBus, format_send
from devices.valve import STATE_ACTIVE, STATE_HOLD, status_word
from hil.control.law import ToolPointLaw
from hil.core.params import default_config
from hil.gateway.loop import COMPENSATE, COMPUTE_FROM, COMPUTE_TO, STAGES, ControlLoop
from hil.gateway.mru import MruFilter
from hil.gateway.process import DeviceSetHardware, live_config
from simulated_bus.nodes import SENSOR_WIRING
from simulated_bus.rig import RigModel
from simulated_bus.sensors import SensorModel

SIGNALS_U = (0.1, -0.2, 0.3)        # spool commands (fraction) for the write parts
ROUTE, DECODE = "wait: route + decode, 8 frames", "baseline: PdoCodec.decode alone, 8 frames"
SEND_SC, SENDALL = "write: send_frames, socketcand", "baseline: sock.sendall, same bytes"
SEND_VIRTUAL, LAW = "baseline: send_frames, python-can virtual", "baseline: ToolPointLaw.step alone"
SEND_WOKEN = "write: send_frames, socketcand, reader process"
SENDALL_WOKEN = "baseline: sock.sendall, reader process"
STAMP_AHEAD_S = 0.5                 # frames are stamped this far after the feed: never "before this cycle's SYNC"


# ---------------------------------------------------------------------- one cycle's frames

def cycle_frames(rig, cfg) -> list[tuple[int, bytes]]:
    """(COB-id, payload) of every TPDO of one cycle, as the simulated devices pack them:
    sensors from ``SensorModel.raw`` of the rig at rest at ``sim.q0`` (``SENSOR_WIRING``),
    valves with the status word of HOLD and the spool at 0."""
    model = RigModel(cfg.manipulator, cfg.sim.rig_step_s)
    x = model.equilibrium_state(cfg.sim.q0)
    e1, e2, pot, pres = SensorModel(cfg.manipulator, seed=cfg.sim.seed).raw(x)
    raw = (e1, e2, pot, *pres)
    out = []
    for drv in (make_driver(d) for d in rig.devices):
        for codec in drv.tpdo_codecs:
            if drv.profile == "cia408":
                vals = [status_word(STATE_HOLD) if n == drv.status_signal else 0 for n in codec.names]   # spool at 0
            else:
                vals = [raw[SENSOR_WIRING[n]] for n in codec.names]
            out.append((codec.pdo.cob_id, codec.encode_raw(vals)))
    return out


def frame_lines(frames: list[tuple[int, bytes]], stamp_s: float) -> bytes:
    """The virtual bus's ``< frame ID SECS.USECS HEX >`` lines for ``frames``."""
    from simulated_bus.vbus_protocol import frame_line, stamp

    ts = stamp(stamp_s)
    return b"".join(frame_line(b"%03X" % c, ts, d.hex().upper().encode()) for c, d in frames)


# ---------------------------------------------------------------------- the loopback server

class LoopbackServer:
    """A socketcand rawmode peer on 127.0.0.1 for one client: a thread answers the
    handshake (bounded, 5 s), then the caller feeds frame lines and drains what the
    client sent, in its own thread (nothing runs beside the timed code)."""

    def __init__(self) -> None:
        self._lsock = socket.create_server(("127.0.0.1", 0))
        self._lsock.settimeout(5.0)
        self.port = self._lsock.getsockname()[1]
        self.conn: socket.socket | None = None
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._handshake, name="stage-cost-server", daemon=True)
        self._thread.start()

    def _handshake(self) -> None:
        try:
            conn, _ = self._lsock.accept()
            conn.settimeout(5.0)
            conn.sendall(b"< hi >")
            for _ in range(2):                       # < open CH >, < rawmode >
                got = b""
                while b">" not in got:
                    chunk = conn.recv(256)
                    if not chunk:
                        raise ConnectionError("client closed during the handshake")
                    got += chunk
                conn.sendall(b"< ok >")
            conn.setblocking(False)
            self.conn = conn
        except BaseException as exc:  # noqa: BLE001 - reported to the caller by ready()
            self.error = exc

    def ready(self) -> socket.socket:
        self._thread.join(5.0)
        if self.conn is None:
            raise RuntimeError(f"loopback server: no client ({self.error})")
        return self.conn

    def feed(self, payload: bytes) -> None:
        self.conn.setblocking(True)
        self.conn.sendall(payload)
        self.conn.setblocking(False)

    def drain(self) -> int:
        """Read and drop what the client sent; returns the bytes read."""
        n = 0
        while True:
            try:
                chunk = self.conn.recv(65536)
            except BlockingIOError:
                return n
            if not chunk:
                return n
            n += len(chunk)

    def close(self) -> None:
        if self.conn is not None:
            self.conn.close()
        self._lsock.close()
        self._thread.join(1.0)


# a socketcand rawmode peer in its own process that reads everything and drops it: a send to
# it wakes a reader blocked in recv, as a send to `hil bus` does (bounded: gone after 300 s)
DRAIN_SRC = r"""
import socket, sys
ls = socket.create_server(("127.0.0.1", 0))
ls.settimeout(30.0)
print(ls.getsockname()[1], flush=True)
c, _ = ls.accept()
c.settimeout(300.0)
c.sendall(b"< hi >")
for _ in range(2):
    got = b""
    while b">" not in got:
        chunk = c.recv(256)
        if not chunk:
            sys.exit(0)
        got += chunk
    c.sendall(b"< ok >")
try:
    while c.recv(65536):
        pass
except OSError:
    pass
"""


class DrainProcess:
    """The reading peer of :data:`DRAIN_SRC` and this process's socketcand client to it."""

    def __init__(self, channel: str) -> None:
        self.proc = subprocess.Popen([sys.executable, "-c", DRAIN_SRC], stdout=subprocess.PIPE, text=True)
        try:
            ready, _, _ = select.select((self.proc.stdout,), (), (), 30.0)
            line = self.proc.stdout.readline() if ready else ""
            if not line.strip().isdigit():
                raise RuntimeError(f"drain process did not start (said {line!r})")
            self.bus = SocketcandBus(channel=channel, host="127.0.0.1", port=int(line))
        except BaseException:
            self.proc.kill()
            self.proc.wait(5.0)
            raise

    def close(self) -> None:
        self.bus.shutdown()                      # end of file: the process exits
        try:
            self.proc.wait(5.0)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(5.0)


def wait_readable(sock: socket.socket, timeout_s: float = 1.0) -> None:
    """Untimed: until the fed bytes are in the client's receive queue."""
    select.select((sock,), (), (), timeout_s)


# ---------------------------------------------------------------------- statistics

class Figures:
    """Per-call times (us) of every named stage or part, repeat by repeat."""

    def __init__(self) -> None:
        self.runs: dict[str, list[tuple[float, float]]] = {}   # name -> [(median_us, p99_us) per repeat]
        self.order: list[str] = []

    def add(self, name: str, calls_us: list[float]) -> None:
        if name not in self.runs:
            self.runs[name] = []
            self.order.append(name)
        self.runs[name].append((pct(calls_us, 0.50), pct(calls_us, 0.99)))

    def summary(self, name: str) -> tuple[float, float, float, float]:
        """(median_us, p99_us, min median_us, max median_us) over the repeats."""
        med = [m for m, _ in self.runs[name]]
        p99 = [p for _, p in self.runs[name]]
        return statistics.median(med), statistics.median(p99), min(med), max(med)


# ---------------------------------------------------------------------- the parts

def time_calls(fn, n: int, before=None) -> list[float]:
    """``n`` calls of ``fn()``, each timed alone (us); ``before()`` untimed ahead of each."""
    pc = time.perf_counter
    out = [0.0] * n
    for k in range(n):
        if before is not None:
            before()
        t0 = pc()
        fn()
        out[k] = (pc() - t0) * 1e6
    return out


class Rig:
    """The device set, its hardware adapter and the loop on the loopback socketcand bus."""

    def __init__(self) -> None:
        self.rig = default_rig_config()
        self.cfg = live_config(default_config(), self.rig)
        self.frames = cycle_frames(self.rig, self.cfg)
        self.hb_frames = [(cob_heartbeat(d.node_id), bytes((HB_OPERATIONAL,))) for d in self.rig.devices]
        self.hb_period_s = min(d.heartbeat_ms for d in self.rig.devices) * 1e-3
        self.hb_last_s = -math.inf
        self.server = LoopbackServer()
        self.bus = SocketcandBus(channel=self.rig.bus.channel, host="127.0.0.1", port=self.server.port)
        self.conn = self.server.ready()
        self.ds = DeviceSet(self.rig, bus=self.bus)
        self.ds.open(listen_s=0.0)
        self.ds._running = True                  # as DeviceSet.start_up leaves it (no SDO start-up here)
        self.ds.receive_inline()                 # as the gateway runs: the cycle's thread owns the bus
        self.drain = DrainProcess(self.rig.bus.channel)
        self.hw = DeviceSetHardware(self.ds)
        self.mru = MruFilter(self.cfg.mru)
        self.loop = ControlLoop(self.cfg, self.hw, self.mru)
        self.seq = 0
        self.recoveries = 0                      # safe states left by reset (machine stalls), see start_compensating

    def feed(self) -> None:
        """Untimed: this cycle's TPDOs (and heartbeats when due) into the client's socket."""
        now = time.time()
        payload = frame_lines(self.frames, now + STAMP_AHEAD_S)
        if now - self.hb_last_s >= self.hb_period_s:        # the devices' heartbeats, on the wall clock
            self.hb_last_s = now
            payload = frame_lines(self.hb_frames, now) + payload
        self.server.drain()
        self.server.feed(payload)
        wait_readable(self.bus._sock)

    def offer_mru(self) -> None:
        self.seq += 1
        t = time.time()
        self.mru.offer({"t_s": t, "seq": self.seq, "heave_m": 0.02 * math.sin(t), "heave_rate_m_s": 0.02 * math.cos(t),
                        "pitch_rad": 0.0, "pitch_rate_rad_s": 0.0}, time.monotonic())

    def loop_cycle(self) -> None:
        self.offer_mru()                         # untimed, every cycle: fresh after the parts between repeats
        self.feed()
        self.loop.cycle()

    def compensating(self) -> bool:
        return self.loop.mode == COMPENSATE and not self.loop.safe

    def start_compensating(self) -> None:
        """Untimed: (reset if safe, then) compensate mode. A stall of the shared machine (MRU
        stale after 50 ms, a heartbeat silent for 300 ms) latches the safe state: the
        timed loop calls this again, counted in ``recoveries``."""
        loop = self.loop
        if loop.safe or loop.stopped:
            loop.command("reset", {})
        for _ in range(400):
            self.loop_cycle()
            if not loop.safe and not loop.stopped and loop.command("mode", {"mode": COMPENSATE})["accepted"]:
                break
        for _ in range(20):
            self.loop_cycle()
        if not self.compensating():
            why = "; ".join(f.text for f in loop.faults[-3:]) or loop.mode
            raise RuntimeError(f"the loop is not compensating on the bench's frames: {why}")

    def close(self) -> None:
        self.ds.close()
        self.bus.shutdown()                      # given to the device set: not closed by it
        self.server.close()
        self.drain.close()


def loop_stages(r: Rig, n: int, figs: Figures) -> None:
    """The loop's own stage stamps over ``n`` cycles (ControlLoop._ts)."""
    names = [x for x in STAGES if x != "telemetry"]    # telemetry: none published here
    per = {s: [0.0] * n for s in names}
    compute = [0.0] * n
    ts = r.loop._ts
    for k in range(n):
        while True:
            if not r.compensating():
                r.recoveries += 1
                r.start_compensating()
            r.loop_cycle()
            if r.compensating():                 # the law ran: a cycle of compensation (else again)
                break
        for s in names:
            i = STAGES.index(s)
            per[s][k] = (ts[i + 1] - ts[i]) * 1e6
        compute[k] = (ts[COMPUTE_TO] - ts[COMPUTE_FROM]) * 1e6
    for s in names:
        figs.add(f"loop {s}", per[s])
    figs.add("loop compute (read..write)", compute)


def receive_parts(r: Rig, n: int, figs: Figures) -> None:
    ds, bus = r.ds, r.bus
    listeners = ds.network.listeners
    msgs: list[can.Message] = []

    def before_parse() -> None:
        ds.sync()
        r.feed()

    def parse() -> None:                         # socketcand client: select, recv, parse into can.Message
        msgs.clear()
        while len(msgs) < len(r.frames):
            m = bus.recv(0.1)
            if m is None:
                break
            if m.arbitration_id < 0x700:
                msgs.append(m)

    figs.add("wait: socketcand recv + parse, 8 frames", time_calls(parse, n, before_parse))
    held = list(msgs)
    for m in held:
        m.timestamp = time.time() + 1e6          # never "before this cycle's SYNC"

    def before_route() -> None:
        ds.sync()
        r.server.drain()

    def route() -> None:                         # canopen routing, plausibility, slots
        for m in held:
            for listener in listeners:
                listener.on_message_received(m)

    figs.add(ROUTE, time_calls(route, n, before_route))
    codecs = [(ds._slots[c].codec, d) for c, d in r.frames]

    def decode() -> None:
        for c, d in codecs:
            c.decode(d)

    figs.add(DECODE, time_calls(decode, n))

    def before_read() -> None:
        ds.sync()
        r.feed()
        ds.wait(0.1)

    figs.add("read: DeviceSet.read", time_calls(ds.read, n, before_read))
    figs.add("read: DeviceSetHardware.read", time_calls(r.hw.read, n, before_read))
    figs.add("read: one empty poll (bus.recv(0))", time_calls(lambda: bus.recv(0.0), n, r.server.drain))


def send_parts(r: Rig, n: int, figs: Figures) -> None:
    ds, bus = r.ds, r.bus
    valves = ds.valves
    lock = ds.network.send_lock
    frames = [(v.dev.rpdos[0].cob_id, v.encode_command(STATE_ACTIVE, u)) for v, u in zip(valves, SIGNALS_U)]
    drain = r.server.drain

    def encode() -> None:
        [(v.dev.rpdos[0].cob_id, v.encode_command(STATE_ACTIVE, u)) for v, u in zip(valves, SIGNALS_U)]

    figs.add("write: encode 3 RPDOs", time_calls(encode, n))
    figs.add("write: DeviceSet.write", time_calls(lambda: ds.write(SIGNALS_U, STATE_ACTIVE), n, drain))
    figs.add(SEND_SC, time_calls(lambda: send_frames(bus, lock, frames), n, drain))
    figs.add("write: format 3 sends", time_calls(lambda: b"".join(format_send(c, d) for c, d in frames), n))
    payload = b"".join(format_send(c, d) for c, d in frames)
    sock = bus._sock
    figs.add(SENDALL, time_calls(lambda: sock.sendall(payload), n, drain))
    far = r.drain.bus
    figs.add(SEND_WOKEN, time_calls(lambda: send_frames(far, lock, frames), n))
    figs.add(SENDALL_WOKEN, time_calls(lambda: far._sock.sendall(payload), n))
    ch = f"stage-cost-{id(r)}"
    vbus = can.Bus(interface="virtual", channel=ch)
    peer = can.Bus(interface="virtual", channel=ch)
    try:
        def drain_peer() -> None:
            while peer.recv(0.0) is not None:
                pass

        figs.add(SEND_VIRTUAL, time_calls(lambda: send_frames(vbus, lock, frames), n,
                                                                         drain_peer))
    finally:
        vbus.shutdown()
        peer.shutdown()


def law_part(samples, law: ToolPointLaw, figs: Figures) -> None:
    """The law alone, one call per sample of ``bench.law_cost.inputs`` (the loop's law stage's baseline)."""
    pc = time.perf_counter
    out = [0.0] * len(samples)
    for k, (q, qd, pa, pb, mru) in enumerate(samples):
        t0 = pc()
        law.step(q, qd, pa, pb, mru)
        out[k] = (pc() - t0) * 1e6
    figs.add(LAW, out)


def report(figs: Figures, r: Rig, args) -> None:
    st = r.ds.stats
    print(f"stage_cost: {args.repeats} repeats x {args.cycles} cycles; socketcand client on a loopback server in this "
          f"process, {len(r.frames)} TPDOs per cycle queued before SYNC; per call, us")
    print(f"{'stage / part':48s} {'median':>8s} {'(min..max of medians)':>22s} {'p99':>8s}")
    for name in figs.order:
        med, p99, lo, hi = figs.summary(name)
        print(f"{name:48s} {med:8.2f} {f'({lo:.2f}..{hi:.2f})':>22s} {p99:8.2f}")
    def ratio(a: str, b: str) -> float:
        return figs.summary(a)[0] / max(figs.summary(b)[0], 1e-9)

    print("ratios of medians (same run): "
          f"route+decode / codec decode {ratio(ROUTE, DECODE):.1f}x; "
          f"send_frames socketcand / bare sendall {ratio(SEND_SC, SENDALL):.2f}x; "
          f"socketcand / python-can virtual {ratio(SEND_SC, SEND_VIRTUAL):.2f}x; "
          f"sendall waking a reader / not {ratio(SENDALL_WOKEN, SENDALL):.1f}x; "
          f"loop law / law alone {ratio('loop law', LAW):.2f}x")
    med = figs.summary("loop compute (read..write)")
    print(f"compute floor {med[0]:.1f} us median, p99 {med[1]:.1f} us (demo target p99 <= 200 us)")
    print(f"cycles: {st.frames} frames received, missing TPDOs {st.missing_tpdos}, late {st.late_tpdos}, "
          f"implausible {st.implausible}, bad {st.bad_frames}; safe-state recoveries {r.recoveries}; "
          f"loop safe {r.loop.safe}, mode {r.loop.mode}"
          + (f" ({'; '.join(f.text for f in r.loop.faults)})" if r.loop.faults else ""))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=2000, help="cycles (calls) per repeat and part")
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args(argv)
    if args.cycles < 1 or args.repeats < 1:
        ap.error("--cycles and --repeats must be at least 1")
    figs = Figures()
    r = Rig()
    try:
        r.start_compensating()
        cfg, samples = law_inputs(args.cycles)
        law = ToolPointLaw(cfg.manipulator, cfg.controller)
        law.capture_target(samples[0][0], samples[0][4])
        for _ in range(args.repeats):           # interleaved: every part once per repeat
            figs.add("timer (perf_counter pair)", time_calls(lambda: None, args.cycles))
            loop_stages(r, args.cycles, figs)
            receive_parts(r, args.cycles, figs)
            send_parts(r, args.cycles, figs)
            law_part(samples, law, figs)
        report(figs, r, args)
        st = r.ds.stats                         # every fed frame decoded as this cycle's: the bench measured what it says
        ok = st.missing_tpdos == st.late_tpdos == st.implausible == st.bad_frames == 0
    finally:
        r.close()
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
