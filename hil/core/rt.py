"""Real-time scheduling of this project's processes and threads (Linux SCHED_FIFO).

A thread at SCHED_FIFO priority p runs the moment it is runnable, ahead of every
normal (SCHED_OTHER) thread and every FIFO thread below p; threads it creates
inherit the policy. The kernel's RT throttling (``/proc/sys/kernel/
sched_rt_runtime_us``, 95 % by default) still leaves the rest of the machine a
share, so a runaway FIFO thread cannot lock it up.

Priorities used (highest first):
    50  the gateway's control cycle (``loop.rt_priority``)
    45  the gateway's other threads: Zenoh, telemetry, commands (``loop.rt_priority`` - 5)
    41  the virtual bus's loop, the wire (:data:`FRAME_PATH_ABOVE` over its ``--rt-priority``);
        the rig's frame handling stays at its process's priority, level with its heartbeat
        producers: above them, a flood into the rig would starve its heartbeats (as a real
        device's timers never are) on a slow machine
    40  the simulated hardware of ``hil demo`` and the fault tests: rig, bus, platform,
        router (``--rt-priority``), because on a lab they are separate devices that do
        not queue behind whatever else this PC runs.
"""

from __future__ import annotations

import argparse
import os

from hil.core.clock import WALL, Clock

__all__ = ["FRAME_PATH_ABOVE", "IO_BELOW_LOOP", "SIM_PRIORITY", "add_rt_argument", "apply_rt_priority",
           "missed_deadlines", "raise_if_fifo", "sched_fifo", "sleep_until"]

IO_BELOW_LOOP = 5        # the gateway's non-cycle threads run this far below loop.rt_priority
SIM_PRIORITY = 40        # the simulated devices of hil demo
FRAME_PATH_ABOVE = 1
"""The simulated hardware's frame path (the bus's loop, the rig's frame handling and SYNC answer)
runs this far above the rest of the simulated hardware at the same ``--rt-priority`` (the
platform's MRU samples, the laser tracker, Zenoh): threads at one SCHED_FIFO priority do not
pre-empt each other, so a bus that must deliver or a rig that must arm its next answer would
otherwise wait for a tracker sample or a router turn to end, as a device's CAN controller does
not wait for its firmware."""


def sched_fifo(priority: int) -> str | None:
    """Put the calling thread (and every thread it creates from now on) at SCHED_FIFO
    ``priority``; 0 puts it back to normal scheduling. Returns None, or a one-line
    note saying why it could not (no permission, not Linux)."""
    try:
        if priority > 0:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        else:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except (OSError, AttributeError) as exc:
        return f"SCHED_FIFO {priority}: not permitted here ({exc})"
    return None


def raise_if_fifo(by: int) -> int | None:
    """If the calling thread runs SCHED_FIFO, put it ``by`` higher (at most 99); returns its new
    priority, or None (not SCHED_FIFO, or not permitted)."""
    try:
        if os.sched_getscheduler(0) != os.SCHED_FIFO:
            return None
        p = min(99, os.sched_getparam(0).sched_priority + by)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(p))
    except (OSError, AttributeError):
        return None
    return p


class _WakeEstimate:
    """How late this machine's sleeps wake (s), about their 75th percentile, learnt from the
    sleeps themselves: up by a tenth of an overshoot above it, down by three hundredths of
    one below it (the spin covers most wake-ups; the rest are late by what is left over)."""

    __slots__ = ("late_s",)

    def __init__(self) -> None:
        self.late_s = 0.0

    def learn(self, over_s: float) -> None:
        e = self.late_s
        self.late_s = e + (0.1 if over_s > e else 0.03) * (over_s - e)


_WAKE = _WakeEstimate()


def sleep_until(deadline_s: float, spin_s: float, clock: Clock = WALL) -> None:
    """The loop's timing rule, first half: sleep until shortly before ``deadline_s``
    (``clock.monotonic()``, s), then spin to it (a wake-up from sleep is late by the timer's
    slack and the scheduler; the spin is not). The sleep ends as far ahead of the deadline
    as this machine's sleeps are late (:class:`_WakeEstimate`, learnt as it goes), at most
    ``spin_s``: the spin covers the wake-up's own lateness and no more, instead of burning
    ``spin_s`` of CPU every cycle on a machine that wakes sooner. A simulated clock sleeps to
    the deadline at once: virtual time has no slack to spin out."""
    if clock.simulated:
        clock.sleep(deadline_s - clock.monotonic())
        return
    wake = _WAKE
    lead = wake.late_s if wake.late_s < spin_s else spin_s
    rem = deadline_s - clock.monotonic()
    if rem > lead:
        target = deadline_s - lead
        clock.sleep(rem - lead)
        wake.learn(clock.monotonic() - target)
    while clock.monotonic() < deadline_s:
        pass


def missed_deadlines(deadline_s: float, period_s: float, now_s: float) -> int:
    """The loop's timing rule, second half: how many deadlines from ``deadline_s`` on, one
    every ``period_s``, have passed by ``now_s`` (0 if ``deadline_s`` is still ahead). A
    cycle that ends after its next deadline skips them, never catching up in a burst."""
    behind = now_s - deadline_s
    return int(behind // period_s) + 1 if behind > 0.0 else 0


def _priority(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if not 0 <= v <= 99:
        raise argparse.ArgumentTypeError(f"{v} is outside 0..99")
    return v


def add_rt_argument(ap: argparse.ArgumentParser) -> None:
    """``--rt-priority N`` for the processes that emulate hardware (rig, bus, platform, router)."""
    ap.add_argument("--rt-priority", type=_priority, default=0, metavar="N",
                    help="run this process at SCHED_FIFO priority N (1-99; 0, the default: normal). "
                         f"hil demo uses {SIM_PRIORITY}, below the gateway's, as for separate devices")


def apply_rt_priority(priority: int, who: str) -> str | None:
    """Apply ``--rt-priority`` at process start (before any thread, so all inherit it).

    Returns None, or, if not permitted, the one line for the command to print (the
    process goes on at normal priority)."""
    note = sched_fifo(priority)
    return f"{who}: --rt-priority {priority}: {note}; running at normal priority" if note else None
