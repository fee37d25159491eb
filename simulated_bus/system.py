"""Orchestration of the whole system on loopback for tests and benches: each part its own
process, started in order, operated and stopped by its pid.

    with System(tmp_dir, rig_name="sys") as s:          # router, bus, rig, platform, gateway
        s.operator.command("mode", mode="hold")
        s.compensate()                                  # compensate, wait until it is on
        t_kill = s.kill("gateway")                      # SIGKILL by pid; time.time() at the signal
        s.restart("gateway")
        s.bus_fault({"op": "drop", "cob_id": 0x18B})    # virtual bus fault rule (simulated_bus.faults)
        s.rig_fault({"op": "silent", "device": "encoder1"})   # simulated rig (simulated_bus.rig_faults)

The processes are the commands a user types (:mod:`simulated_bus.processes`, the same as
``hil demo``'s). Ports are free ones picked per run (``zenoh_port``, ``bus_port``). The rig
file is devices/data/rig.toml moved onto the bus's port; with ``tolerant=True`` (the default)
the rig file and the parameters are ``hil demo``'s (:mod:`simulated_bus.demo_config`: the
valves' watchdogs and the gateway's staleness bounds widened), so that a stall of a shared
machine does not trip a test that is not about stalls; ``tolerant=False`` runs the product
defaults. ``control`` adds TOML tables of overrides on top; ``rig_edit(text) -> text`` edits
the rig file's TOML text.

Everything is stopped by its pid in :meth:`System.close` (SIGTERM, then SIGKILL after
a bound), also when a start fails or a test raises. ``operator`` is an operator's Zenoh
client (:mod:`simulated_bus.operator_client`); ``watch`` a passive bus listener
(:mod:`simulated_bus.buswatch`). The fault campaign's scenarios are
:mod:`simulated_bus.fault_campaign`.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from hil.link import zenoh_link as zl
from hil.link.zenoh_session import free_tcp_port
from simulated_bus.buswatch import BusWatch
from simulated_bus.demo_config import demo_overrides, demo_rig_text, to_toml
from simulated_bus.operator_client import Operator
from simulated_bus.proc import ChildProcess, local_ports
from simulated_bus.processes import PROCESS_ORDER, Launch, Loopback

__all__ = ["PROCESS_ORDER", "SETTLE_HOLD_S", "SETTLE_MM", "SETTLE_TIMEOUT_S", "TOLERANT_CONTROL", "VALVE_TPDO_IDS",
           "System", "wait_for"]

SETTLE_MM, SETTLE_HOLD_S, SETTLE_TIMEOUT_S = 0.5, 1.0, 20.0   # a settled arm (System.settle): mm, s, s
VALVE_TPDO_IDS = (0x195, 0x196, 0x197)

#: hil/data/demo.toml's tolerance of a shared machine's stalls (see its comment), as override tables.
TOLERANT_CONTROL: dict[str, dict[str, Any]] = demo_overrides()


def wait_for(cond: Callable[[], Any], timeout_s: float = 10.0, poll_s: float = 0.02) -> bool:
    """Poll ``cond`` until true or ``timeout_s`` (an upper bound, never a timing assertion)."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(poll_s)
    return bool(cond())


class System:
    """Router, virtual bus, simulated rig, platform and gateway as processes (module docstring)."""

    query_timeout_s = 5.0
    """How long an operator command waits for the gateway's answer (s): a bound, never judged."""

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
        self.zenoh_port = free_tcp_port()
        self.bus_port = free_tcp_port()
        self.epoch = time.time() + epoch_delay_s
        self.procs: dict[str, ChildProcess] = {}
        self.exits: dict[str, list[int | None]] = {}     # exit codes of stopped processes, by name
        self.lines: dict[str, list[list[str]]] = {}      # output of every run, by name
        self._stacks: dict[str, contextlib.ExitStack] = {}
        self._stop_timeouts: dict[str, float] = {}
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
        self.loopback = Loopback(self.zenoh_port, rig_name, self.config_path)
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

    def launch(self, name: str) -> Launch:
        """The command of one process (:mod:`simulated_bus.processes`) with this system's ports and files."""
        if name == "router":
            return self.loopback.router()
        if name == "bus":
            return self.loopback.bus(self.bus_port)
        if name == "rig":
            return self.loopback.rig(self.rig_path, self.epoch)
        if name == "platform":
            return self.loopback.platform(self.epoch)
        if name == "gateway":
            rec = []
            if self.record_frames:
                path = self.tmp / f"gateway-{len(self.recordings) + 1}.blf"
                self.recordings.append(path)
                rec = ["--record", str(path)]
            return self.loopback.gateway(self.rig_path, self.start_mode, *rec)
        raise ValueError(f"system: unknown process {name!r} (one of {', '.join(PROCESS_ORDER)})")

    def start_process(self, name: str, start_timeout_s: float = 30.0) -> ChildProcess:
        """Start one process (it must not be running); returns once it reported ready."""
        if name in self.procs and self.procs[name].alive():
            raise RuntimeError(f"system: {name} is already running (pid {self.procs[name].pid})")
        launch = self.launch(name)
        stack = contextlib.ExitStack()
        try:
            child = stack.enter_context(launch.run(start_timeout_s))
        except BaseException:
            stack.close()
            raise
        self._stacks[name] = stack
        self._stop_timeouts[name] = launch.stop_timeout_s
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
        code = child.stop(timeout_s if timeout_s is not None else self._stop_timeouts[name], sig)
        if stack is not None:
            stack.close()
            self.exits.setdefault(name, []).append(code)
        return code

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
        """Reset, then request compensate until accepted (the MRU must be fresh) and wait for it;
        each command waits up to :attr:`query_timeout_s` for its answer."""
        op = self.operator
        q_s = self.query_timeout_s
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            with contextlib.suppress(TimeoutError):
                op.command("reset", timeout_s=q_s)   # again each try: a fault still present re-latches
                if op.command("mode", timeout_s=q_s, mode="compensate").get("accepted"):
                    t_ok = time.time()

                    def on(t_ok: float = t_ok) -> bool:    # a state published after the acceptance
                        st = op.last_state()
                        return st.get("_rx_s", 0.0) > t_ok + 0.05 and st.get("mode") == "compensate"

                    if wait_for(on, min(q_s, max(0.1, end - time.monotonic()))):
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
        from simulated_bus.rig_faults import rig_fault_key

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
