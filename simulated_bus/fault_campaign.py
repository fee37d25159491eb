"""The fault campaign's unit (bench/faults.py, bench/faults_zenoh.py): a :class:`Scenario`
(one fault and its designed reaction) and :func:`observe_fault`, which injects it into a
running :class:`simulated_bus.system.System` and times the reaction from health events.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from simulated_bus.system import System

__all__ = ["Scenario", "event_time", "observe_fault"]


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
