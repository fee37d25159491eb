"""The demo's loop rate on this machine: the rig file's rate where the machine carries six
processes at it, a lower one where it is too slow, chosen from the cost of the law's step.

``hil demo`` runs the router, the bus, the rig, the platform and the gateway on the machine it
is given, at the rig file's 500 Hz. On a machine several times slower than the one the rig file
was sized for (a loaded laptop, a shared CI runner in a slow week), the simulated rig cannot
answer its SYNCs in time, the gateway rightly calls its TPDOs late and goes to the safe state,
and the quick start ends without compensation. Where the user gives no ``--rate``, the demo
measures one fixed piece of the product's own work, the law step
(:meth:`hil.control.law.ToolPointLaw.step` on fixed inputs), before it starts anything, and
runs at the highest of the rig file's rate divided by :data:`RATE_DIVISORS` whose law time per
second stays within :data:`LAW_US_PER_S_MAX`. The choice is said on the demo's first line and in its summary.

The rig PC's ``hil run`` never does this: there the rate is the rig file's, and a late device
is a fault.
"""

from __future__ import annotations

import math
import statistics
import time

from simulated_bus.rig_answer_ahead import MISSED_SHARE_TOO_SLOW  # the rig's own bound, on the bus's counts

__all__ = ["LAW_US_PER_S_MAX", "MISSED_SHARE_TOO_SLOW", "RATE_DIVISORS", "demo_rate_hz", "law_step_us", "missed_line",
           "rate_line"]

RATE_DIVISORS = (1, 2, 4, 10)
"""The demo's loop rates are the rig file's divided by these (500 Hz: 500, 250, 125, 50 Hz)."""

LAW_US_PER_S_MAX = 6000.0
"""Law-step time per second of loop, us/s, up to which the demo's six processes keep their rate
on two cores: a 12 us step at 500 Hz. The demo held 500 Hz with steps of 4-10 us and lost it
at 17-23 us, where 250 Hz held (docs/benchmarks.md, 'The demo's rate on a slow machine')."""


def law_step_us(steps: int = 400, repeats: int = 5, clock=time.perf_counter) -> float:
    """Median over ``repeats`` of the mean cost of one law step, us, on fixed inputs (the
    default crane's mid-range pose, a moving MRU sample)."""
    from hil.control.law import ToolPointLaw
    from hil.core.params import default_config

    if steps < 1 or repeats < 1:
        raise ValueError(f"law_step_us: steps {steps} and repeats {repeats} must be >= 1")
    cfg = default_config()
    m = cfg.manipulator
    q = tuple(0.5 * (lo + hi) for lo, hi in zip(m.q_min, m.q_max))
    qd = (0.01, -0.02, 0.015)
    pa, pb = (5e6, 4e6, 6e6), (3e6, 5e6, 2.5e6)
    samples = [(0.02 * math.sin(0.1 * k), 0.01 * math.cos(0.1 * k), 0.03 * math.sin(0.07 * k), 0.0)
               for k in range(steps)]
    law = ToolPointLaw(m, cfg.controller)
    law.capture_target(q, samples[0])
    costs = []
    for _ in range(repeats):
        t0 = clock()
        for mru in samples:
            law.step(q, qd, pa, pb, mru)
        costs.append((clock() - t0) / steps * 1e6)
    return statistics.median(costs)


def demo_rate_hz(step_us: float, rig_rate_hz: float) -> float:
    """The highest of ``rig_rate_hz / d`` (d in :data:`RATE_DIVISORS`), Hz, at which
    ``step_us * rate`` stays within :data:`LAW_US_PER_S_MAX`; the lowest when none does."""
    if not (math.isfinite(step_us) and step_us > 0.0):
        raise ValueError(f"demo_rate_hz: law step {step_us!r} us must be finite and > 0")
    if not (math.isfinite(rig_rate_hz) and rig_rate_hz > 0.0):
        raise ValueError(f"demo_rate_hz: rig rate {rig_rate_hz!r} Hz must be finite and > 0")
    for d in RATE_DIVISORS:
        if step_us * rig_rate_hz / d <= LAW_US_PER_S_MAX:
            return rig_rate_hz / d
    return rig_rate_hz / RATE_DIVISORS[-1]


def rate_line(step_us: float, rate_hz: float, rig_rate_hz: float) -> str:
    """The demo's line about its rate: said only when it is below the rig file's."""
    if rate_hz >= rig_rate_hz:
        return ""
    return (f"this machine takes {step_us:.1f} us per law step, too slow for {rig_rate_hz:g} Hz "
            f"(at most {LAW_US_PER_S_MAX / rig_rate_hz:.0f} us); running at {rate_hz:g} Hz "
            f"(give --rate {rig_rate_hz:g} to insist)")


def missed_line(mailbox: dict | None, rate_hz: float) -> str:
    """Why a demo never compensated, when the bus's mailbox counts say the simulated rig's
    answers missed their SYNCs (``sent``, ``late``, ``expired`` frames: ``hil bus``'s figures);
    "" when they do not say so."""
    if not mailbox:
        return ""
    sent, late, expired = (int(mailbox.get(k) or 0) for k in ("sent", "late", "expired"))
    total = sent + late + expired
    if total == 0 or (late + expired) / total <= MISSED_SHARE_TOO_SLOW:
        return ""
    return (f"the simulated rig's answers missed their SYNC for {100 * (late + expired) / total:.0f} % of their "
            f"frames ({late} sent late, {expired} expired): the machine is too slow for {rate_hz:g} Hz; "
            f"try --rate {rate_hz / 2:g}")
