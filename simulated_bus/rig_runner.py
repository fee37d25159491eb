"""Run the rig model in real time with its simulated CANopen nodes on a CAN bus.

    runner = RigRunner(rig_config, params, bus=None)   # bus from rig_config.bus
    runner.start(); ...; runner.stop()
or from the command line: ``hil rig [--rig FILE] [--config FILE] [--duration S]``.

On the machine's clock the model moves with the cycle, and the SYNC answer is ready before
the SYNC comes (a CANopen device's controller sends a synchronous TPDO it prepared, in a
fraction of a millisecond, whatever its firmware does meanwhile):

- each valve's RPDO first brings the model up to the RPDO's end on the wire (its stamp) with
  the commands held until then, then takes effect;
- once every valve that takes RPDOs has this cycle's, the next SYNC's answer is prepared and
  armed in the bus's transmit mailbox; a SYNC without its answer armed is answered at once,
  sampled at its stamp (:mod:`simulated_bus.rig_answer_ahead`);
- a background thread keeps the model on real time while no cycle steps it (ticks of
  ``tick_s``, :data:`WATCH_S` while the cycle runs) and runs the valves' watchdogs. If the
  model falls more than ``max_lag_s`` behind (a stalled machine), the lag is dropped and
  counted, never caught up in a burst; a catch-up steps in turns (:data:`MODEL_SLICE_S`)
  and takes no step while a SYNC answer is being sent.

When the rig cannot keep up (the median delay between a frame's end on the wire and its
handling here above a period, or model lag dropped :data:`LAG_DROPS` times within
:data:`LAG_DROPS_WINDOW_S`) it says so, once and again whenever it
doubles: "simulated rig 120 ms behind real time: the machine is too slow for 500 Hz; use
--rate" (``report``, else a warning on this module's logger); and once when its answers
miss their SYNCs while the model keeps up (:mod:`simulated_bus.rig_answer_ahead`): "simulated
rig behind real time: its answers missed 62 % of the last 1000 SYNCs: ...". A node whose answer changes
(silenced, reset, an internal fault) and any NMT command empty the mailbox: the next SYNC is
answered live. The platform motion, if given, drives the base: at the simulation time, or,
with ``epoch_s``, at the wall-clock time since that epoch (the step's own time), the clock
the Stewart platform simulator publishes its MRU samples on.

On a simulated clock (:class:`hil.core.clock.SimClock`) none of this: the model advances
in ticks and to each SYNC and RPDO instant, and each node answers ``answer_delay_s`` after
the SYNC (:class:`simulated_bus.sync_responder.SyncResponder`).

The bus link is watched (every ``link_check_s``): when the bus goes away (the
virtual bus server killed or restarted) the runner tears its side down and
reconnects by itself, retrying every ``reconnect_s``, while the model keeps
running; the nodes keep their NMT and valve states, as real devices on a cut
cable do (a valve's heartbeat consumer trips meanwhile: FAULT_HOLD, neutral).
After the reconnect the heartbeats start again. ``link_losses`` and
``reconnects`` count this. On kernel SocketCAN (``socketcan``: vcan, or can0 on
a bench) ``ip link set vcan0 down`` is such a loss: the socket's next receive
fails with "Network is down" and the runner reconnects once the link is up again.

Any python-can interface will do: the rig opens its bus as the gateway does
(:func:`devices.deviceset.open_bus`); on ``socketcan`` with the acceptance
filters of CANopen devices (:func:`device_filters`), so that a flood of other
ids stays in the kernel. A node reset over the bus (NMT "reset node" or "reset
communication", e.g. ``cansend vcan0 000#810D``) resets that simulated node as a
real one does (:meth:`SimulatedNode.reset_node`: boot-up message, defaults,
PRE-OPERATIONAL).
"""

from __future__ import annotations

import contextlib
import logging
import socket
import statistics
import threading
from collections import deque
from collections.abc import Callable

import can
import canopen
import numpy as np

from devices.bus import EVERY_HEARTBEAT, can_filters, server_closed
from devices.cia301 import COB_NMT, cob_sdo_rx
from devices.config import RigConfig
from devices.deviceset import disconnect, open_bus
from hil.core.clock import WALL, Clock
from hil.core.params import Config
from simulated_bus.nodes import build_nodes
from simulated_bus.platform import PlatformMotion
from simulated_bus.rig import REST, RigModel
from simulated_bus.rig_answer_ahead import AnswerAhead, Back, Front
from simulated_bus.sensors import SENSOR_SEED_OFFSET, SensorModel

__all__ = ["RigRunner", "device_filters"]

_log = logging.getLogger(__name__)

_NMT_RESETS = (0x81, 0x82)     # NMT reset node, reset communication

WATCH_S = 0.005
"""The model thread's tick while the cycle steps the model (s): it only runs the valves'
watchdogs then (their timeouts are 100 ms and more)."""

BEHIND_WINDOW = 250
"""Frames over which the rig's handling delay is judged (their median), and judged again every
fifth of that."""

LAG_DROPS, LAG_DROPS_WINDOW_S = 3, 2.0
"""Lag drops (``max_lag_s`` each) this close together say the machine is too slow for the rig;
one alone is a stall of the machine, said only if it is as long as :data:`LONG_STALL_S`."""

LONG_STALL_S = 0.25
"""A stall of the rig this long is said at once: its devices are silent for as long (the gateway
calls a device silent after 100 ms, ``hil demo`` after 300 ms)."""

MODEL_SLICE_S, MODEL_YIELD_S = 0.0005, 0.0002
"""The model thread's turns (s): it steps for at most MODEL_SLICE_S, and while a SYNC
answer is being packed and sent not at all, then sleeps MODEL_YIELD_S. Python runs one
thread at a time, and the simulated devices answer SYNC from the bus thread: a model
catching up (after a stall of the machine, or always on one too slow to keep real time,
such as the emulated vcan guest) would otherwise hold the interpreter for its whole
catch-up and take it back in the middle of an answer. Real devices answer SYNC from their
own CAN controller, whatever their physics does. A slice holds many ordinary ticks, so only
a catch-up is interleaved (a tick's cost: docs/benchmarks.md, "Figures behind constants")."""

BASE_TABLE_S = 0.05
"""Span of one table of base motion (s). The table is computed while the model thread
holds the interpreter, and a SYNC that arrives meanwhile waits for it: the span is kept
short enough that computing a table stays well inside a 500 Hz cycle's answer window, and a
longer table saves nothing per sample (docs/benchmarks.md, "Figures behind constants")."""


def device_filters(rig: RigConfig) -> list[dict]:
    """The acceptance filters of the simulated devices together (python-can's
    ``can_filters``; applied in the kernel on ``socketcan``): NMT (0x000), SYNC, the
    valves' RPDOs, each node's SDO requests and the heartbeats (0x700-0x77F, the valves
    consume the master's), standard frames only."""
    exact = {COB_NMT, rig.gateway.sync_cob_id}
    exact |= {p.cob_id for d in rig.devices for p in d.rpdos}
    exact |= {cob_sdo_rx(d.node_id) for d in rig.devices}
    return can_filters(sorted(exact), (EVERY_HEARTBEAT,))


class RigRunner:
    """The simulated rig: model + sensors + CANopen nodes + real-time thread."""

    def __init__(self, rig: RigConfig, params: Config, bus: can.BusABC | None = None,
                 platform: PlatformMotion | None = None, epoch_s: float | None = None,
                 tick_s: float = 0.001, max_lag_s: float = 0.05, link_check_s: float = 0.05,
                 reconnect_s: float = 0.1, clock: Clock = WALL,
                 answer_delay_s: Callable[[object], float] | None = None,
                 report: Callable[[str], None] | None = None) -> None:
        self.rig = rig
        self.clock = clock
        self.params = params
        self.model = RigModel(params.manipulator, params.sim.rig_step_s)
        self.x = self.model.equilibrium_state(params.sim.q0)
        self.sensors = SensorModel(params.manipulator, seed=params.sim.seed + SENSOR_SEED_OFFSET)
        self.platform = platform
        self.epoch_s = epoch_s
        self._base_table = None
        self.tick_s = tick_s
        self.max_lag_s = max_lag_s
        self._bus = bus
        self._own_bus = bus is None
        self.network = canopen.Network()
        self._raw = self._read_raw()       # the readings the next answer packs
        raw = self._raw_now if clock.simulated else (lambda: self._raw)
        self.sensor_nodes, self.valve_nodes, self.responder = build_nodes(
            rig, self.network, raw, lambda i: self.x[12 + i], clock, answer_delay_s)
        self._raw_at = -1                  # model step of the snapshot in _raw (simulated clock)
        self.period_s = 1.0 / rig.gateway.rate_hz
        self.sync_id = rig.gateway.sync_cob_id
        self.report = report
        self.lock = threading.Lock()      # the model (state, steps, t0): the bus thread and the model thread step it
        self._wall_off = clock.time() - clock.monotonic()   # monotonic -> the stamps' clock
        self.ahead = AnswerAhead(self)     # the SYNC answer armed ahead (machine's clock)
        self._delays: deque[float] = deque(maxlen=BEHIND_WINDOW)
        self._drops: deque[tuple[float, float]] = deque(maxlen=LAG_DROPS)   # (clock time, lag) of the last drops
        self._delay_n = 0
        self.behind_s = 0.0                # the worst delay behind real time reported
        self.reports: list[str] = []
        self._said_missed = False          # answers_missed has spoken
        if clock.simulated:
            for v in self.valve_nodes:
                v.before_command = lambda _stamp: self.advance_model(self.clock.monotonic())
        else:
            for v in self.valve_nodes:
                v.before_command = self.ahead.before_command
                v.on_command = self.ahead.on_command
            for n in (*self.sensor_nodes, *self.valve_nodes):
                n.on_change = self.ahead.disarm
        self.sim_time_s = 0.0
        self.lag_drops = 0
        self.steps = 0
        self._stop = threading.Event()
        self._thread = None                # the model's thread (machine's clock) or timer (simulated)
        self._link_thread = None
        self._t0 = 0.0                     # clock time of model step 0 (s)
        self.link_check_s = link_check_s
        self.reconnect_s = reconnect_s
        self.link_up = False
        self.link_losses = 0
        self.reconnects = 0
        self.error: BaseException | None = None

    def _base_at(self, t_s: float):
        """Base motion at platform time t, from a table of 1 ms samples computed
        ``BASE_TABLE_S`` at a time (one numpy call)."""
        tab = self._base_table
        if tab is None or not tab[0] <= t_s < tab[0] + BASE_TABLE_S - 1e-3:
            ts = t_s + np.arange(round(BASE_TABLE_S * 1e3) + 1) * 1e-3
            p = self.platform.sample(ts)
            tab = (t_s, list(zip(p.pitch_rad.tolist(), p.pitch_rate_rad_s.tolist(), p.pitch_acc_rad_s2.tolist(),
                                 p.base_acc_x_m_s2.tolist(), p.base_acc_y_m_s2.tolist())))
            self._base_table = tab
        return tab[1][int((t_s - tab[0]) * 1e3)]

    def _raw_now(self) -> tuple[int, ...]:
        """The raw readings of the model as it stands (a simulated clock: read when a SYNC asks,
        once per model step, instead of at every tick): the model is brought up to the SYNC's
        instant first, as a real sensor samples at the SYNC."""
        self.advance_model(self.clock.monotonic())
        if self._raw_at != self.steps:
            self._raw = self._read_raw()
            self._raw_at = self.steps
        return self._raw

    def _read_raw(self) -> tuple[int, ...]:
        e1, e2, pot, pres = self.sensors.raw(self.x)
        return (e1, e2, pot, *pres)

    @property
    def nodes(self):
        return (*self.sensor_nodes, *self.valve_nodes)

    def start(self) -> None:
        """Connect, power the nodes up (boot-up message, PRE-OPERATIONAL) and start the clock."""
        if self._bus is None:
            self._bus = open_bus(self.rig, can_filters=device_filters(self.rig))
        self.network.bus = self._bus
        self.network.subscribe(0x000, self._on_nmt)
        if not self.clock.simulated:       # sees each SYNC before canopen routes it, and after
            self.network.listeners.insert(0, Front(self.ahead, self.sync_id))
            self.network.listeners.append(Back(self.ahead, self.sync_id))
            self.ahead.arming = callable(getattr(self._bus, "arm", None))
        self.network.notifier = self.clock.listen(self._bus, self.network.listeners)   # canopen's connect()
        for n in self.nodes:
            n.node.nmt.send_command(0x81)   # reset: boot-up message
            n.node.nmt.send_command(0x80)   # -> PRE-OPERATIONAL, heartbeat from 0x1017
        self.link_up = True
        self._t0 = self.clock.monotonic()
        if self.clock.simulated:            # one tick an event: the model and the watchdogs in virtual time
            self._thread = self.clock.call_every(self.tick_s, self._sim_tick, "rig-runner")
            return
        self._thread = self.clock.start_thread(self._run, "rig-runner")
        if self._own_bus:
            self._link_thread = self.clock.start_thread(self._watch_link, "rig-link")

    def _on_nmt(self, cob_id: int, data: bytearray, timestamp: float) -> None:
        """An NMT reset from the bus (canopen's NMT slave only changes the state): the
        addressed node (or every node, id 0) resets as a real device does. Any NMT command
        empties the mailbox (a node's state may change what it answers)."""
        if not self.clock.simulated:
            self.ahead.disarm()
        if len(data) < 2 or data[0] not in _NMT_RESETS:
            return
        for n in self.nodes:
            if data[1] in (0, n.dev.node_id):
                n.reset_node()

    # ------------------------------------------------------------------ the bus link
    def _link_lost(self) -> bool:
        """True if the bus is gone: the notifier died, or (socketcand) the server closed our socket."""
        net = self.network
        if net.notifier is not None and net.notifier.exception is not None:
            return True
        # devices.socketcand's client raises on EOF (the notifier stops with it); python-can's
        # own socketcand client reads EOF as "no frame": devices.bus peeks at its socket
        return server_closed(self._bus)

    def _server_listening(self) -> bool:
        opts = self.rig.bus.options
        if self.rig.bus.interface != "socketcand":
            return True
        try:
            with socket.create_connection((opts.get("host", "127.0.0.1"), int(opts["port"])), timeout=0.5):
                return True
        except OSError:
            return False

    def _watch_link(self) -> None:
        while not self._stop.wait(self.link_check_s):
            if not self._link_lost():
                continue
            self.link_up = False
            self.link_losses += 1
            for n in self.nodes:
                n.node.nmt.stop_heartbeat()
            with contextlib.suppress(Exception):
                disconnect(self.network, self._bus)
            self._bus = None
            while not self._stop.is_set():
                # probe first: python-can's connect spins for 10 s without sleeping on a refused port
                if self._server_listening():
                    try:
                        bus = open_bus(self.rig, can_filters=device_filters(self.rig))
                    except Exception:  # noqa: BLE001 - not there yet: retry
                        bus = None
                    if bus is not None:
                        self._bus = bus
                        self.ahead.armed_for = None
                        self.network.bus = bus
                        self.network.notifier = self.clock.listen(bus, self.network.listeners)
                        for n in self.nodes:
                            n.restart_heartbeat()
                        self.link_up = True
                        self.reconnects += 1
                        break
                self._stop.wait(self.reconnect_s)

    def fault_status(self) -> dict:
        """Every node's NMT state (valves: state, status word, EMCYs sent), the link counters and
        the SYNC answers' ledger (simulated_bus.sync_responder.SyncLedger)."""
        nodes = {}
        for n in self.nodes:
            d = {"nmt": n.node.nmt.state, "silent": n.silent, "silent_heartbeat": n.silent_heartbeat,
                 "resets": n.resets, "send_errors": n.send_errors}
            if n in self.valve_nodes:
                d.update(state=n.state, status=n.status, hb_lost=n.hb_lost, emcy_sent=list(n.emcy_sent[-8:]))
            nodes[n.dev.name] = d
        return {"nodes": nodes, "link_up": self.link_up, "link_losses": self.link_losses,
                "reconnects": self.reconnects, "sim_time_s": self.sim_time_s, "lag_drops": self.lag_drops,
                "sync": self.responder.ledger._asdict(),
                "mailbox": self.ahead.status(),
                "behind_ms": round(self.behind_s * 1e3, 1)}

    def _base(self, t_s: float):
        """The base motion for a model step at clock time ``t_s`` (REST without a platform)."""
        if self.platform is None:
            return REST
        if not self.clock.simulated and self.epoch_s is not None:     # the step's own time, ahead or not
            return self._base_at(t_s + self._wall_off - self.epoch_s)
        return self._base_at(t_s - self._t0 if self.epoch_s is None else self.clock.time() - self.epoch_s)

    def _sim_tick(self) -> None:
        """One tick in virtual time: the model up to now with the valves' commands held, the
        valves' watchdogs."""
        now = self.clock.monotonic()
        self.advance_model(now)
        for v in self.valve_nodes:
            v.tick(now)

    def advance_model(self, now: float) -> None:
        """Whole model steps up to clock time ``now``, the valves' commands held (on the
        machine's clock: under ``_lock``; a lag beyond ``max_lag_s`` is dropped and counted)."""
        self._step_to(self._step_at(now), now)

    def _step_at(self, now: float) -> int:
        """The whole model steps from ``_t0`` up to clock time ``now``. Counted with a margin of
        1e-6 step: the clock's seconds since boot (1e4-1e7 s) carry a rounding error of
        1e-12-1e-9 s, so a time exactly on a step must not round to the step before."""
        return int((now - self._t0) / self.model.dt_s + 1e-6)

    def _step_to(self, target: int, now: float) -> None:
        """The model stepped to step ``target`` (clock time ``now`` for a dropped lag)."""
        dt = self.model.dt_s
        done = self.steps
        if target > done and not self.clock.simulated and (target - done) * dt > self.max_lag_s:
            lag = (target - done) * dt
            self.lag_drops += 1
            self._t0 += lag                    # the model goes on from here: the lag is not caught up
            drops = self._drops
            drops.append((now, lag))
            if lag >= LONG_STALL_S or (len(drops) == drops.maxlen and now - drops[0][0] < LAG_DROPS_WINDOW_S):
                self._behind(max(d[1] for d in drops))     # a long stall, or not one stall: the machine is too slow
            return
        if target > done:
            u = tuple(v.command for v in self.valve_nodes)
            base = self._base(self._t0 + done * dt)
            x, step = self.x, self.model.step
            for _ in range(target - done):
                step(x, u, base)
            self.steps = target
            self.sim_time_s = target * dt

    # ------------------------------------------------------------------ the machine's clock
    def mono(self, stamp_s: float) -> float:
        """A frame's stamp (s since the epoch) on the monotonic clock, never later than now."""
        t = stamp_s - self._wall_off
        now = self.clock.monotonic()
        return t if t < now else now

    def mono_of(self, stamp_s: float) -> float:
        """A stamp (s since the epoch) on the monotonic clock, ahead of now or not."""
        return stamp_s - self._wall_off

    def sample_sensors(self) -> None:
        """The sensors sampled on the model as it stands: the readings the next answer packs."""
        self._raw = self._read_raw()

    @property
    def bus(self) -> can.BusABC | None:
        """The bus the rig's nodes are on (None while the link is down)."""
        return self._bus

    def note_delay(self, delay_s: float) -> None:
        """How late a frame is handled here after its end on the wire; their median over the
        last :data:`BEHIND_WINDOW` above a period (and 2 ms) says the rig is behind real time."""
        d = self._delays
        d.append(delay_s)
        self._delay_n += 1
        if len(d) == d.maxlen and self._delay_n % (BEHIND_WINDOW // 5) == 0:
            med = statistics.median(d)
            if med > max(self.period_s, 0.002):
                self._behind(med)

    def answers_missed(self, share: float, syncs: int) -> None:
        """The answers to ``share`` of the last ``syncs`` SYNCs answered went out too late: said
        once (the model may keep up while the answers do not: what the gateway sees as late TPDOs)."""
        if self._said_missed:
            return
        self._said_missed = True
        self._say(f"simulated rig behind real time: its answers missed {100 * share:.0f} % of the last {syncs} "
                  f"SYNCs: the machine is too slow for {self.rig.gateway.rate_hz:g} Hz; use --rate")

    def _behind(self, lag_s: float) -> None:
        if lag_s < 2.0 * self.behind_s:
            return
        self.behind_s = lag_s
        self._say(f"simulated rig {lag_s * 1e3:.0f} ms behind real time: the machine is too slow for "
                  f"{self.rig.gateway.rate_hz:g} Hz; use --rate")

    def _say(self, text: str) -> None:
        """A line of trouble: to ``report``, else a warning on this module's logger."""
        self.reports.append(text)
        if self.report is not None:
            self.report(text)
        else:
            _log.warning("%s", text)

    def _run(self) -> None:
        """The model thread (machine's clock): real time while no cycle steps the model, the
        valves' watchdogs, the monotonic-to-stamp offset."""
        clock = self.clock
        dt = self.model.dt_s
        slice_steps = max(1, round(MODEL_SLICE_S / dt))
        try:
            next_tick = clock.monotonic()
            while not self._stop.is_set():
                now = clock.monotonic()
                self._wall_off = clock.time() - now
                if now - (self._t0 + self.steps * dt) > self.max_lag_s:
                    with self.lock:               # too far behind: the lag is dropped, not caught up
                        self.advance_model(now)
                while self.steps < self._step_at(now - self.tick_s) and not self._stop.is_set():
                    with self.lock:               # a catch-up, in turns of at least one step
                        self._step_to(min(self._step_at(now), self.steps + slice_steps), now)
                    clock.sleep(MODEL_YIELD_S)    # the other threads' turn: heartbeats, SDO, frames
                    while self.responder.answering:
                        clock.sleep(MODEL_YIELD_S)
                for v in self.valve_nodes:
                    v.tick(now)
                next_tick += WATCH_S if now - self.ahead.last_cmd < 0.1 else self.tick_s
                delay = next_tick - clock.monotonic()
                if delay > 0:
                    self._stop.wait(delay)
                else:
                    next_tick = clock.monotonic()
        except BaseException as exc:  # pragma: no cover - surfaced by stop()
            self.error = exc

    def stop(self) -> None:
        """Stop the clock, the nodes' heartbeats and the bus (bounded in time)."""
        self._stop.set()
        if self.clock.simulated and self._thread is not None:
            self._thread.cancel()
        elif self._thread is not None:
            self._thread.join(timeout=2.0)
        if self._link_thread is not None:
            self._link_thread.join(timeout=3.0)
        for n in self.nodes:
            n.node.nmt.stop_heartbeat()
        if self._bus is not None or self.network.notifier is not None:
            disconnect(self.network, self._bus if self._own_bus else None)
        self._bus = None
        if self.error is not None:
            raise RuntimeError("rig runner thread failed") from self.error

    def __enter__(self) -> RigRunner:
        self.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop()
