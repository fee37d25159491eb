"""Fault injection in the simulated rig's CANopen nodes, and its Zenoh server.

A Zenoh queryable on ``hil/<rig>/sim/fault`` in the ``hil rig`` process (its loopback
session), JSON in and out, one answer a query:

    {"op": "silent", "device": "encoder1", "what": "all"|"pdo"}    stop TPDOs (and heartbeat: "all")
    {"op": "resume", "device": "encoder1"}                         back to normal
    {"op": "reset",  "device": "valve2"}      NMT reset as a real node: boot-up message, object
                                              dictionary back to its defaults (PDO maps, watchdogs
                                              lost), valve DISABLED and neutral, PRE-OPERATIONAL
    {"op": "emcy",   "device": "valve2", "code": 0x5000, "fault": true}
                                              send EMCY; a valve with fault=true (default) goes to
                                              FAULT_HOLD (neutral) first, as CiA 408 valves do
    {"op": "status"}                          every node's NMT state, valve states, link counters,
                                              the SYNC answers' ledger ("sync": sync_responder.SyncLedger)

A refused command is answered ``{"ok": false, "error": "<field>: ..."}`` (the fields are
checked as :mod:`simulated_bus.faults` checks the bus's). The bus's own faults (drop,
delay, DLC, garbage, flood) are :mod:`simulated_bus.faults`.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Mapping
from typing import Any

from simulated_bus.faults import FaultError, check_int, only_fields

__all__ = ["RigFaultServer", "apply_rig_fault", "rig_fault_key"]


def rig_fault_key(keys) -> str:
    """``hil/<rig>/sim/fault`` for a :class:`hil.link.zenoh_link.Keys`."""
    return f"{keys.prefix}/sim/fault"


def apply_rig_fault(runner, obj: Any) -> dict[str, Any]:
    """Apply one rig fault command to a running :class:`simulated_bus.rig_runner.RigRunner`;
    returns the answer (``ok``, ``t_s``; or ``error`` naming the field). Never raises."""
    try:
        ans = _apply_rig_fault(runner, obj)
    except FaultError as exc:
        return {"ok": False, "error": str(exc)}
    except Exception as exc:  # noqa: BLE001 - a bad command must never kill the rig
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    ans.update(ok=True, t_s=runner.clock.time())
    return ans


def _node(runner, obj: Mapping[str, Any]):
    name = obj.get("device")
    for n in runner.nodes:
        if n.dev.name == name:
            return n
    raise FaultError(f"device: {name!r} is not one of {', '.join(n.dev.name for n in runner.nodes)}")


def _apply_rig_fault(runner, obj: Any) -> dict[str, Any]:
    from simulated_bus.nodes import SimulatedSensor, SimulatedValve

    if not isinstance(obj, dict):
        raise FaultError(f"command: a JSON object expected, got {type(obj).__name__}")
    op = obj.get("op")
    if op == "status":
        only_fields(obj, set())
        return runner.fault_status()
    if op == "silent":
        only_fields(obj, {"device", "what"})
        n = _node(runner, obj)
        what = obj.get("what", "all")
        if what not in ("all", "pdo"):
            raise FaultError(f"what: {what!r} is not 'all' or 'pdo'")
        n.set_silent(pdo=True, heartbeat=what == "all")
        return {"device": n.dev.name, "silent": what}
    if op == "resume":
        only_fields(obj, {"device"})
        n = _node(runner, obj)
        n.set_silent(pdo=False, heartbeat=False)
        return {"device": n.dev.name}
    if op == "reset":
        only_fields(obj, {"device"})
        n = _node(runner, obj)
        n.reset_node()
        return {"device": n.dev.name, "nmt": n.node.nmt.state}
    if op == "emcy":
        only_fields(obj, {"device", "code", "fault", "register"})
        n = _node(runner, obj)
        code = check_int(obj, "code", 0, 0xFFFF, 0x5000)
        register = check_int(obj, "register", 0, 0xFF, 0x01)
        fault = obj.get("fault", True)
        if not isinstance(fault, bool):
            raise FaultError(f"fault: {fault!r} must be true or false")
        if isinstance(n, SimulatedValve) and fault:
            n.internal_fault(code)
        else:
            n.emcy(code, register)
        return {"device": n.dev.name, "code": code,
                "state": n.state if isinstance(n, SimulatedValve) else None,
                "kind": "sensor" if isinstance(n, SimulatedSensor) else "valve"}
    raise FaultError(f"op: {op!r} is not one of silent, resume, reset, emcy, status")


class RigFaultServer:
    """The rig's fault queryable ``hil/<rig>/sim/fault`` on a Zenoh session (see the module
    docstring). Every query gets one JSON reply; bad ones a refusal naming the field."""

    def __init__(self, session, keys, runner) -> None:
        from hil.link import zenoh_link as zl
        self._zl = zl
        self.runner = runner
        self.key = rig_fault_key(keys)
        self.lock = threading.Lock()
        self.received = 0
        self.refused = 0
        self.log: deque[dict[str, Any]] = deque(maxlen=256)
        self._q = session.declare_queryable(self.key, self._on_query)

    def _on_query(self, query) -> None:
        zl = self._zl
        try:
            try:
                zb = query.payload
                enc = query.encoding
                obj = zl.decode_json(zb.to_bytes() if zb is not None else b"{}",
                                     str(enc) if enc is not None else zl.JSON_ENCODING)
            except ValueError as exc:
                ans: dict[str, Any] = {"ok": False, "error": f"payload: {exc}"}
            else:
                with self.lock:
                    ans = apply_rig_fault(self.runner, obj)
            with self.lock:
                self.received += 1
                self.refused += not ans.get("ok")
                self.log.append({"command": obj if ans.get("ok") else None, **ans})
            query.reply(query.key_expr, zl.encode_json(ans), encoding=zl.JSON_ENCODING)
        except Exception:  # noqa: BLE001 - never into Zenoh's thread
            pass
        finally:
            try:
                query.drop()
            except Exception:  # noqa: BLE001
                pass

    def close(self) -> None:
        try:
            self._q.undeclare()
        except Exception:  # noqa: BLE001
            pass

