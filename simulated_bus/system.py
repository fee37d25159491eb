"""The whole system on loopback, each part its own process, for tests and benches.

    with System(tmp_dir, rig_name="sys") as s:          # router, bus, rig, platform, gateway
        s.operator.command("mode", mode="hold")
        s.compensate()                                  # compensate, wait until it is on
        t_kill = s.kill("gateway")                      # SIGKILL by pid; time.time() at the signal
        s.restart("gateway")
        s.bus_fault({"op": "drop", "cob_id": 0x18B})    # virtual bus fault rule (simulated_bus.faults)
        s.rig_fault({"op": "silent", "device": "encoder1"})   # simulated rig (hil/<rig>/sim/fault)

Processes (the same commands a user types; ``python -m hil ...``):

    router    hil router   --zenoh-port ZP
    bus       hil bus      --port BP                        (the virtual CAN bus)
    rig       hil rig      --platform --tracker --epoch E   (simulated CANopen devices)
    platform  hil platform --epoch E                        (MRU samples on Zenoh)
    gateway   hil run      --json [--record gateway-N.blf]  (the product)

Ports are free ones picked per run (``zenoh_port``, ``bus_port``); the rig
configuration is devices/data/rig.toml with the bus port (and, ``tolerant=True``, the
valves' watchdogs of ``hil demo``: 400 ms setpoint timeout, 600 ms consumer
heartbeat) and the gateway/rig parameters are the product defaults, or with
``tolerant=True`` hil/data/demo.toml's (MRU stale after 0.3 s, a device silent
after 150 cycles): this shared 2-core VM stalls 20-90 ms now and then, and a stall
must not trip a test. ``control`` adds TOML tables of overrides on top;
``rig_edit(text) -> text`` edits the rig configuration's TOML text.

Everything is stopped by its pid in :meth:`System.close` (SIGTERM, then SIGKILL after
a bound), also when a start fails or a test raises. ``operator`` keeps every sample
it receives (``_rx_s`` added: its receive time, ``time.time()``); ``watch`` is a
passive bus listener (simulated_bus.buswatch).

:class:`Scenario` is the shape the fault campaign (bench/faults.py) runs.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import zenoh

from hil.link import zenoh_link as zl
from hil.link.commands import send_command
from hil.link.rt import SIM_PRIORITY
from simulated_bus.buswatch import BusWatch
from simulated_bus.demo_config import demo_overrides, demo_rig_text, to_toml
from simulated_bus.proc import ChildProcess, python_cmd, run_process

__all__ = ["PROCESS_ORDER", "SETTLE_HOLD_S", "SETTLE_MM", "SETTLE_TIMEOUT_S", "TOLERANT_CONTROL", "Operator",
           "Scenario", "System", "event_time", "local_ports", "observe_fault", "wait_for"]

PROCESS_ORDER = ("router", "bus", "rig", "platform", "gateway")
SETTLE_MM, SETTLE_HOLD_S, SETTLE_TIMEOUT_S = 0.5, 1.0, 20.0   # a settled arm (System.settle): mm, s, s
VALVE_TPDO_IDS = (0x195, 0x196, 0x197)

#: hil/data/demo.toml's tolerance of VM stalls (see its comment), as override tables.
TOLERANT_CONTROL: dict[str, dict[str, Any]] = demo_overrides()


def wait_for(cond: Callable[[], Any], timeout_s: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll ``cond`` until true or ``timeout_s`` (an upper bound, never a timing assertion)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())


@dataclass(frozen=True)
class Scenario:
    """One fault for the campaign (bench/faults.py) and its designed reaction.

    ``inject(system)`` starts the fault and returns its wall time (``time.time()``, s).
    ``expected``: the designed reaction in one line (for the report).
    ``recovery``: recovery is designed: after ``observe_s`` the campaign calls
    ``clear(system)`` (if given), sends ``reset`` and checks that compensation resumes.
    ``expect_safe``: the designed reaction includes the safe state.
    ``safe_time(system, t_fault)``: wall time the system reached its safe state, or None;
    default: the first ``safe_state_confirmed`` health event after ``t_fault``.
    ``detect_time(system, t_fault)``: when the fault was detected; default: the first
    ``safe_state`` health event after ``t_fault``.
    ``restore(system)``: run after the recovery check (pass or fail) to give the next
    scenario a clean system (e.g. restart the rig and the gateway).
    """

    name: str
    inject: Callable[[System], float]
    expected: str
    recovery: bool = False
    expect_safe: bool = True
    clear: Callable[[System], None] | None = None
    safe_time: Callable[[System, float], float | None] | None = None
    detect_time: Callable[[System, float], float | None] | None = None
    observe_s: float = 2.0
    tags: tuple[str, ...] = field(default=())
    restore: Callable[[System], None] | None = None   # after the recovery check: a clean system again


class Operator:
    """A Zenoh client on the rig's keys: commands, and every state, health and tracker
    sample and liveliness change, kept in arrival order with ``_rx_s`` (time.time())."""

    def __init__(self, port: int, rig_name: str) -> None:
        self.port = port
        self.keys = zl.Keys(rig_name)
        self.session = zenoh.open(zl.make_config("client", port=port))
        self.lock = threading.Lock()
        self.states: list[dict] = []
        self.health: list[dict] = []
        self.tracker: list[dict] = []
        self.alive: list[bool] = []
        self.alive_at: list[tuple[float, bool]] = []
        self.subs = [
            zl.Subscriber(self.session, self.keys.state, lambda d, i: self._add(self.states, d)),
            zl.Subscriber(self.session, self.keys.health, lambda d, i: self._add(self.health, d)),
            zl.Subscriber(self.session, f"{self.keys.prefix}/tracker", lambda d, i: self._add(self.tracker, d)),
        ]
        self.watch = zl.watch_alive(self.session, self.keys, self._on_alive)

    def _add(self, lst: list[dict], d: dict) -> None:
        d["_rx_s"] = time.time()
        with self.lock:
            lst.append(d)

    def _on_alive(self, alive: bool) -> None:
        with self.lock:
            self.alive.append(alive)
            self.alive_at.append((time.time(), alive))

    def command(self, name: str, timeout_s: float = 5.0, **args: Any) -> dict:
        return send_command(self.session, self.keys, name, args, timeout_s=timeout_s)

    def accepts(self, name: str, timeout_s: float = 5.0, **args: Any) -> bool:
        """The command sent and accepted; False also when no reply came (no queryable yet:
        right after a gateway or router restart), so that it can be polled with wait_for."""
        try:
            return self.command(name, timeout_s, **args).get("accepted") is True
        except TimeoutError:
            return False

    def query(self, key: str, payload: dict, timeout_s: float = 5.0) -> dict:
        """One JSON query on ``key`` (e.g. the rig's fault queryable); the first reply."""
        for reply in self.session.get(key, payload=zl.encode_json(payload), encoding=zl.JSON_ENCODING,
                                      timeout=timeout_s):
            if reply.ok is not None:
                return zl.decode_json(reply.ok.payload.to_bytes(), str(reply.ok.encoding))
            return {"ok": False, "error": "error reply: " + reply.err.payload.to_bytes().decode("utf-8", "replace")}
        raise TimeoutError(f"no reply on {key!r} within {timeout_s} s")

    def last_state(self) -> dict:
        with self.lock:
            return self.states[-1] if self.states else {}

    def health_since(self, t_s: float, event: str | None = None) -> list[dict]:
        """Health events with the gateway's ``t_s`` >= ``t_s`` (optionally of one kind)."""
        with self.lock:
            out = [h for h in self.health if h.get("t_s", 0.0) >= t_s]
        return out if event is None else [h for h in out if h.get("event") == event]

    def tracker_between(self, t0_s: float, t1_s: float) -> list[dict]:
        with self.lock:
            return [d for d in self.tracker if t0_s <= d["t_s"] <= t1_s]

    def target_before(self, t_s: float) -> list[float] | None:
        """The gateway's earth-frame target (m) in its last state received before ``t_s``."""
        with self.lock:
            d = next((d for d in reversed(self.states) if d["_rx_s"] <= t_s), None)
        return d.get("target_earth_m") if d else None

    def tool_errors_m(self, t0_s: float, t1_s: float, target: list[float] | None = None) -> list[float]:
        """Distances (m) of the true tool point (the rig's tracker samples in [t0_s, t1_s],
        earth frame) from ``target`` (default: :meth:`target_before` ``t0_s``); empty
        without a target or tracker samples."""
        if target is None:
            target = self.target_before(t0_s)
        tr = self.tracker_between(t0_s, t1_s)
        if not target or None in target:
            return []
        return [math.hypot(d["tool_earth_m"][0] - target[0], d["tool_earth_m"][1] - target[1]) for d in tr]

    def tool_error_m(self, t0_s: float, t1_s: float, target: list[float] | None = None) -> float | None:
        """The largest of :meth:`tool_errors_m` (m), None without samples."""
        e = self.tool_errors_m(t0_s, t1_s, target)
        return max(e) if e else None

    def tool_error_rms_m(self, t0_s: float, t1_s: float, target: list[float] | None = None) -> float | None:
        """The RMS of :meth:`tool_errors_m` (m), None without samples."""
        e = self.tool_errors_m(t0_s, t1_s, target)
        return math.sqrt(sum(x * x for x in e) / len(e)) if e else None

    def wait_settled(self, max_m: float = 1.0e-3, window_s: float = 0.5, hold_s: float = 1.0,
                     timeout_s: float = 20.0) -> float | None:
        """Wait until the tool error has stayed within ``max_m`` (m) for ``hold_s``: checked
        every ``window_s`` on the last ``window_s`` of tracker samples. Returns the largest
        error (m) over the held stretch, or None after ``timeout_s`` (s) without one: a fault
        campaign injects from a settled arm, so that its excursion is the fault's and not a
        transient's (after a reset the arm takes several seconds to converge)."""
        end = time.time() + timeout_s
        held: list[float] = []
        while time.time() < end:
            time.sleep(window_s)
            t = time.time()
            e = self.tool_error_m(t - window_s, t)
            if e is None or e > max_m:
                held = []
                continue
            held.append(e)
            if len(held) * window_s >= hold_s:
                return max(held)
        return None

    def close(self) -> None:
        with contextlib.suppress(Exception):
            self.watch.close()
        for s in self.subs:
            with contextlib.suppress(Exception):
                s.close()
        with contextlib.suppress(Exception):
            self.session.close()


def local_ports(pid: int, remote_port: int) -> list[int]:
    """Local TCP ports of process ``pid``'s connections to 127.0.0.1:``remote_port`` (Linux /proc)."""
    inodes = set()
    with contextlib.suppress(OSError):
        for fd in os.listdir(f"/proc/{pid}/fd"):
            with contextlib.suppress(OSError):
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
                if link.startswith("socket:["):
                    inodes.add(link[8:-1])
    out = []
    with contextlib.suppress(OSError), open("/proc/net/tcp", encoding="ascii") as f:
        next(f)
        for line in f:
            cols = line.split()
            local, remote, inode = cols[1], cols[2], cols[9]
            if inode in inodes and int(remote.split(":")[1], 16) == remote_port:
                out.append(int(local.split(":")[1], 16))
    return out


class System:
    """Router, virtual bus, simulated rig, platform and gateway as processes (module docstring)."""

    def __init__(self, tmp_dir: str | Path, rig_name: str = "sys", *, tolerant: bool = True,
                 control: dict[str, dict[str, Any]] | None = None, record_frames: bool = True,
                 watch_bus: bool = True, start_mode: str = "idle", epoch_delay_s: float = 2.0,
                 start: tuple[str, ...] = PROCESS_ORDER, rig_edit: Callable[[str], str] | None = None) -> None:
        self.tmp = Path(tmp_dir)
        self.tmp.mkdir(parents=True, exist_ok=True)
        self.rig_name = rig_name
        self.keys = zl.Keys(rig_name)
        self.tolerant = tolerant
        self.record_frames = record_frames
        self.watch_bus = watch_bus
        self.start_mode = start_mode
        self.to_start = start
        self.zenoh_port = zl.free_tcp_port()
        self.bus_port = zl.free_tcp_port()
        self.epoch = time.time() + epoch_delay_s
        self.procs: dict[str, ChildProcess] = {}
        self.exits: dict[str, list[int | None]] = {}     # exit codes of stopped processes, by name
        self.lines: dict[str, list[list[str]]] = {}      # output of every run, by name
        self._stacks: dict[str, contextlib.ExitStack] = {}
        self.recordings: list[Path] = []                 # gateway .blf files, one per gateway run
        self.gateway_bus_ports: list[int] = []           # the gateway's bus client port, per run
        self.operator: Operator | None = None
        self.watch: BusWatch | None = None
        ctl: dict[str, dict[str, Any]] = {}
        for table in (TOLERANT_CONTROL if tolerant else {}), (control or {}):
            for k, v in table.items():
                ctl.setdefault(k, {}).update(v)
        self.control = ctl
        self.config_path = self.tmp / "control.toml"
        self.config_path.write_text(to_toml(ctl), encoding="utf-8")
        text = demo_rig_text(self.bus_port, tolerant)
        if rig_edit is not None:
            text = rig_edit(text)
        self.rig_path = self.tmp / "rig.toml"
        self.rig_path.write_text(text, encoding="utf-8")

    # ------------------------------------------------------------------ lifecycle
    def __enter__(self) -> System:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> System:
        """Start the processes (router, bus, rig, platform, gateway) and the operator;
        returns once the gateway publishes its state. On any error, stops what started."""
        try:
            for name in PROCESS_ORDER:
                if name not in self.to_start:
                    continue
                if name == "rig" and self.operator is None:
                    self.operator = Operator(self.zenoh_port, self.rig_name)
                if name == "rig" and self.watch_bus and self.watch is None:
                    self.watch = BusWatch("127.0.0.1", self.bus_port, valve_tpdo_ids=VALVE_TPDO_IDS).start()
                self.start_process(name)
            if "gateway" in self.to_start and not wait_for(lambda: self.operator.last_state(), 15.0):
                raise RuntimeError("system: the gateway published no state within 15 s: "
                                   + " | ".join(self.procs["gateway"].lines[-5:]))
        except BaseException:
            self.close()
            raise
        return self

    def _cmd(self, name: str) -> tuple[list[str], str, float]:
        z = ["--zenoh-port", str(self.zenoh_port), "--rig-name", self.rig_name]
        cfg = ["--config", str(self.config_path)]
        rt = ["--rt-priority", str(SIM_PRIORITY)]     # the simulated devices, as hil demo runs them
        if name == "router":
            return python_cmd("-m", "hil", "router", *z, *rt), r"hil router:", 5.0
        if name == "bus":
            return python_cmd("-m", "hil", "bus", "--port", str(self.bus_port), *rt), r"listening on", 5.0
        if name == "rig":
            return (python_cmd("-m", "hil", "rig", "--rig", str(self.rig_path), "--platform", "--epoch",
                               repr(self.epoch), "--tracker", *cfg, *z, *rt), r"hil rig: \d+ simulated", 5.0)
        if name == "platform":
            return (python_cmd("-m", "hil", "platform", "--epoch", repr(self.epoch), *cfg, *z, *rt),
                    r"hil platform: publishing", 5.0)
        if name == "gateway":
            rec = []
            if self.record_frames:
                path = self.tmp / f"gateway-{len(self.recordings) + 1}.blf"
                self.recordings.append(path)
                rec = ["--record", str(path)]
            return (python_cmd("-m", "hil", "run", "--rig", str(self.rig_path), *cfg, "--json", "--start-mode",
                               self.start_mode, *rec, *z), r"hil run: \d+ devices up", 10.0)
        raise ValueError(f"system: unknown process {name!r} (one of {', '.join(PROCESS_ORDER)})")

    def start_process(self, name: str, start_timeout_s: float = 30.0) -> ChildProcess:
        """Start one process (it must not be running); returns once it reported ready."""
        if name in self.procs and self.procs[name].alive():
            raise RuntimeError(f"system: {name} is already running (pid {self.procs[name].pid})")
        cmd, ready, stop_timeout = self._cmd(name)
        stack = contextlib.ExitStack()
        try:
            child = stack.enter_context(run_process(cmd, ready, start_timeout_s, stop_timeout))
        except BaseException:
            stack.close()
            raise
        self._stacks[name] = stack
        self.procs[name] = child
        self.lines.setdefault(name, []).append(child.lines)
        if name == "gateway":
            ports = local_ports(child.pid, self.bus_port)
            self.gateway_bus_ports.append(ports[0] if ports else -1)
        return child

    def stop_process(self, name: str, sig: int = signal.SIGTERM, timeout_s: float | None = None) -> int | None:
        """Signal one process by its pid (SIGTERM by default), wait (bounded), SIGKILL if it
        does not go; returns its exit code. A process that is not running returns its last code."""
        child = self.procs.get(name)
        if child is None:
            raise ValueError(f"system: {name!r} was never started")
        if name == "gateway" and child.alive() and self.gateway_bus_ports:
            ports = local_ports(child.pid, self.bus_port)     # its client now (a bus reopen changes it)
            if ports:
                self.gateway_bus_ports[-1] = ports[0]
        stack = self._stacks.pop(name, None)
        code = child.stop(timeout_s if timeout_s is not None else self._cmd_timeout(name), sig)
        if stack is not None:
            stack.close()
            self.exits.setdefault(name, []).append(code)
        return code

    def _cmd_timeout(self, name: str) -> float:
        return 10.0 if name == "gateway" else 5.0

    def kill(self, name: str, sig: int = signal.SIGKILL) -> float:
        """Send ``sig`` (SIGKILL by default) to one process by its pid; returns time.time()
        just before the signal. Waits (bounded) until it is gone."""
        child = self.procs[name]
        t = time.time()
        with contextlib.suppress(ProcessLookupError):
            os.kill(child.pid, sig)
        self.stop_process(name, sig)
        return t

    def restart(self, name: str, sig: int = signal.SIGTERM) -> ChildProcess:
        """Stop ``name`` if it runs (``sig``), then start it again with the same command and ports."""
        if name in self.procs and self.procs[name].alive():
            self.stop_process(name, sig)
        elif name in self._stacks:
            self.stop_process(name)
        return self.start_process(name)

    def alive(self, name: str) -> bool:
        return name in self.procs and self.procs[name].alive()

    def close(self) -> None:
        """Stop every process by its pid in reverse order (each bounded), close the clients."""
        errors = []
        for name in reversed(PROCESS_ORDER):
            if name in self._stacks:
                try:
                    self.stop_process(name)
                except Exception as exc:  # noqa: BLE001 - stop the rest anyway
                    errors.append(f"{name}: {exc}")
        for c in (self.watch, self.operator):
            if c is not None:
                with contextlib.suppress(Exception):
                    c.close()
        if errors:
            raise RuntimeError("system: while stopping: " + "; ".join(errors))

    # ------------------------------------------------------------------ operating it
    def compensate(self, timeout_s: float = 15.0) -> bool:
        """Reset, then request compensate until accepted (the MRU must be fresh) and wait for it."""
        op = self.operator
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                op.command("reset")              # again each try: a fault still present re-latches
                if op.command("mode", mode="compensate").get("accepted"):
                    t_ok = time.time()

                    def on(t_ok: float = t_ok) -> bool:    # a state published after the acceptance
                        st = op.last_state()
                        return st.get("_rx_s", 0.0) > t_ok + 0.05 and st.get("mode") == "compensate"

                    if wait_for(on, min(2.0, max(0.1, end - time.monotonic()))):
                        time.sleep(0.1)
                        st = op.last_state()
                        if st.get("mode") == "compensate" and not st.get("safe"):
                            return True
            time.sleep(0.2)
        return False

    def compensating_since(self) -> float | None:
        """Receive time (time.time()) of the first state of the current unbroken run of
        "compensate, not safe" samples, or None if the last state is not compensating."""
        with self.operator.lock:
            states = list(self.operator.states)
        since = None
        for d in reversed(states):
            if d.get("mode") != "compensate" or d.get("safe"):
                break
            since = d["_rx_s"]
        return since

    def wait_state(self, cond: Callable[[dict], bool], after_s: float, timeout_s: float = 10.0) -> bool:
        """Wait until a state sample received after ``after_s`` (time.time()) satisfies ``cond``."""
        op = self.operator

        def ok() -> bool:
            st = op.last_state()
            return st.get("_rx_s", 0.0) > after_s and cond(st)

        return wait_for(ok, timeout_s)

    def bus_fault(self, command: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """A fault command to the virtual bus (``< fault JSON >``; see simulated_bus.faults)."""
        from simulated_bus.faults import send_bus_fault

        return send_bus_fault("127.0.0.1", self.bus_port, command, timeout_s)

    def rig_fault(self, command: dict[str, Any], timeout_s: float = 5.0) -> dict[str, Any]:
        """A fault command to the simulated rig (Zenoh query on hil/<rig>/sim/fault)."""
        from simulated_bus.faults import rig_fault_key

        return self.operator.query(rig_fault_key(self.keys), command, timeout_s)

    def settle(self, hold_s: float = SETTLE_HOLD_S) -> dict[str, Any]:
        """Wait (at most SETTLE_TIMEOUT_S) until the tool error has stayed within SETTLE_MM
        for ``hold_s`` (s): a fault campaign injects from a settled arm. Returns the row
        fields ``settled`` (bool) and ``settle_s`` (how long it took, s)."""
        t = time.time()
        e = self.operator.wait_settled(SETTLE_MM * 1e-3, hold_s=hold_s, timeout_s=SETTLE_TIMEOUT_S)
        return {"settled": e is not None, "settle_s": time.time() - t}

    def bus_stats(self, timeout_s: float = 5.0) -> dict[str, Any]:
        from simulated_bus.vbus_client import query_stats

        return query_stats("127.0.0.1", self.bus_port, timeout_s)

    def gateway_summary(self, run: int = -1) -> dict | None:
        """The ``hil run --json`` exit summary of a gateway run (None if it printed none)."""
        runs = self.lines.get("gateway", [])
        if not runs:
            return None
        for line in reversed(runs[run]):
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    return json.loads(line)
        return None


def bus_port_open(port: int, host: str = "127.0.0.1") -> bool:
    """True if something accepts TCP connections on host:port."""
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def event_time(*events: str) -> Callable[[System, float], float | None]:
    """A Scenario's detect_time / safe_time: the gateway's time of the first health event
    of these kinds after the fault."""
    def f(s: System, t_fault: float) -> float | None:
        ev = [h for e in events for h in s.operator.health_since(t_fault, e)]
        return min(h["t_s"] for h in ev) if ev else None
    return f


def observe_fault(s: System, sc: Scenario) -> tuple[float, float, dict[str, Any]]:
    """Inject ``sc``'s fault, watch for ``observe_s``, and time the reaction (the Scenario
    defaults: detected at the first ``safe_state``, safe at ``safe_state_confirmed``).
    Returns (t_fault, t_end, row) with the campaign's common figures."""
    t_fault = sc.inject(s)
    time.sleep(sc.observe_s)
    t_end = time.time()
    detect = (sc.detect_time or event_time("safe_state"))(s, t_fault)
    safe = (sc.safe_time or event_time("safe_state_confirmed"))(s, t_fault)
    safe_events = s.operator.health_since(t_fault, "safe_state")
    return t_fault, t_end, {
        "name": sc.name, "expect_safe": sc.expect_safe,
        "detected": detect is not None, "detect_s": None if detect is None else detect - t_fault,
        "safe": safe is not None or bool(safe_events), "safe_s": None if safe is None else safe - t_fault,
        "faults": [e.get("fault") for e in safe_events],
    }
