"""Time, sleeping, timers and background work behind one interface, so that the whole system
(loop, device set, simulated devices, rig, bus, MRU feed) can run on one simulated clock.

Every module of the gateway and the simulated rig takes a :class:`Clock` and asks it for
the time (``monotonic``, ``time``, ``perf_counter``), for a pause (``sleep``), for timers
(``call_at``, ``call_every``) and for background work (``start_thread``, ``listen``); none
calls :mod:`time` or starts a thread itself (``tests/test_clock_seam.py`` reads their code).

- :data:`WALL` (:class:`WallClock`, the default everywhere) is the machine's clock, real
  threads and python-can's ``Notifier``: ``hil run``, ``hil rig``, ``hil bus`` and ``hil demo``
  behave as they always did.
- :class:`SimClock` is virtual time in one thread, as FoundationDB and TigerBeetle run a
  cluster: a heap of (time, sequence, callback). ``sleep(s)`` runs every event due before
  ``now + s`` in time order and then stands at ``now + s``; nothing happens between events,
  so a run is as fast as its work and, with seeded randomness, the same every time.
  ``start_thread`` runs a background job in lockstep with the events (one runs at a time, in a
  fixed order), and ``listen`` asks the bus to hand frames to the listeners as events.
"""

from __future__ import annotations

import heapq
import math
import threading
import time as _time
from collections.abc import Callable, Sequence
from typing import Any, Protocol

__all__ = ["WALL", "Clock", "SimClock", "Timer", "WallClock"]


class Timer(Protocol):
    """A scheduled callback that can be called off."""

    def cancel(self) -> None:
        """Call it off (idempotent)."""


class Listening(Protocol):
    """Frames handed to listeners in the background (python-can's ``Notifier`` has this shape)."""

    def stop(self, timeout: float = 5.0) -> None:
        """Stop handing frames over (bounded by ``timeout`` s where a thread must end)."""


class Clock(Protocol):
    """What a component needs of time. Times are seconds; ``monotonic`` and ``perf_counter``
    share an arbitrary origin, ``time`` is seconds since the UNIX epoch."""

    simulated: bool

    def monotonic(self) -> float: ...

    def time(self) -> float: ...

    def perf_counter(self) -> float: ...

    def sleep(self, s: float) -> None: ...

    def call_at(self, t_s: float, fn: Callable[[], Any]) -> Timer: ...

    def call_every(self, period_s: float, fn: Callable[[], Any], name: str = "timer") -> Timer: ...

    def start_thread(self, fn: Callable[[], Any], name: str) -> Any: ...

    def listen(self, bus: Any, listeners: Sequence[Any]) -> Listening: ...

    def wait(self, event: threading.Event, timeout_s: float) -> bool: ...

    def wait_until(self, pred: Callable[[], bool], timeout_s: float) -> bool: ...


# --------------------------------------------------------------------------- the machine's clock
class _WallTimer:
    """A daemon thread that calls ``fn`` once at ``t_s`` or every ``period_s`` until cancelled."""

    def __init__(self, fn: Callable[[], Any], t_s: float | None, period_s: float | None, name: str) -> None:
        self._stop = threading.Event()

        def run() -> None:
            if t_s is not None:
                if self._stop.wait(max(0.0, t_s - _time.monotonic())):
                    return
                fn()
                return
            while not self._stop.is_set():
                if fn() is False:          # the job says it is done (e.g. the bus refused a frame)
                    return
                self._stop.wait(period_s)

        self._thread = threading.Thread(target=run, name=name, daemon=True)
        self._thread.start()

    def cancel(self) -> None:
        self._stop.set()
        if self._thread is not threading.current_thread():
            self._thread.join(2.0)


class WallClock:
    """The machine's clock: :mod:`time`, real daemon threads, python-can's ``Notifier``."""

    simulated = False

    def monotonic(self) -> float:
        return _time.monotonic()

    def time(self) -> float:
        return _time.time()

    def perf_counter(self) -> float:
        return _time.perf_counter()

    def sleep(self, s: float) -> None:
        if s > 0.0:
            _time.sleep(s)

    def call_at(self, t_s: float, fn: Callable[[], Any]) -> Timer:
        """Call ``fn`` once at monotonic time ``t_s``, from a thread of its own."""
        return _WallTimer(fn, t_s, None, "call-at")

    def call_every(self, period_s: float, fn: Callable[[], Any], name: str = "timer") -> Timer:
        """Call ``fn`` now and then every ``period_s`` from a thread of its own, until cancelled
        or until ``fn`` returns False."""
        return _WallTimer(fn, None, period_s, name)

    def start_thread(self, fn: Callable[[], Any], name: str) -> threading.Thread:
        """Run ``fn`` in a daemon thread (returned, started)."""
        t = threading.Thread(target=fn, name=name, daemon=True)
        t.start()
        return t

    def listen(self, bus: Any, listeners: Sequence[Any]) -> Listening:
        """python-can's ``Notifier``: a thread that receives from ``bus`` and calls every listener."""
        import can

        return can.Notifier(bus, list(listeners), 1.0)

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        """Block until ``event`` is set (set by another thread) or ``timeout_s`` passed."""
        return event.wait(timeout_s)

    def wait_until(self, pred: Callable[[], bool], timeout_s: float, poll_s: float = 0.001) -> bool:
        """Poll ``pred`` every ``poll_s`` until it is true or ``timeout_s`` passed."""
        end = _time.monotonic() + timeout_s
        while not pred():
            if _time.monotonic() >= end:
                return False
            _time.sleep(poll_s)
        return True


WALL = WallClock()
"""The default clock of every component."""


# --------------------------------------------------------------------------- virtual time
class _SimTimer:
    __slots__ = ("cancelled", "fn", "period_s")

    def __init__(self, fn: Callable[[], Any], period_s: float | None) -> None:
        self.fn = fn
        self.period_s = period_s
        self.cancelled = False

    def cancel(self) -> None:
        self.cancelled = True


class _SimTask:
    """A background job in virtual time (what :meth:`SimClock.start_thread` returns): it runs in
    a thread of its own, but only while the event loop waits for it, in lockstep, so that the
    run stays one sequence of instants. When the job waits (``sleep``, ``wait_until``, a bus
    receive) it hands control back and is resumed at the event that ends its wait: the instant
    its condition becomes true, or its deadline."""

    def __init__(self, clock: SimClock, fn: Callable[[], Any], name: str) -> None:
        self.name = name
        clock._task_seq += 1
        self.seq = clock._task_seq            # the order in which ready jobs are resumed
        self._clock = clock
        self._fn = fn
        self._go = threading.Semaphore(0)      # main -> task: run
        self._back = threading.Semaphore(0)    # task -> main: blocked again, or done
        self._alive = True
        self.until: Callable[[], bool] | None = None
        self.deadline_s = math.inf
        self.error: BaseException | None = None
        self._thread = threading.Thread(target=self._main, name=f"sim-{name}", daemon=True)

    def _main(self) -> None:
        self._go.acquire()
        try:
            self._fn()
        except BaseException as exc:  # noqa: BLE001 - kept for whoever joins, as a thread would
            self.error = exc
        finally:
            self._alive = False
            self._clock._tasks.discard(self)
            self._back.release()

    def resume(self) -> None:
        """Run the job (from the event loop) until it waits again or ends."""
        self.until, self.deadline_s = None, math.inf
        self._clock._current = self
        self._go.release()
        self._back.acquire()
        self._clock._current = None

    def block(self, t_s: float, until: Callable[[], bool] | None) -> bool:
        """From the job's thread: wait until ``until()`` or virtual time ``t_s``."""
        if until is not None and until():
            return True
        self.until, self.deadline_s = until, t_s
        self._clock._push(t_s, _SimTimer(self._wake_at_deadline, None))
        self._back.release()
        self._go.acquire()
        return until is not None and until()

    def _wake_at_deadline(self) -> None:
        if self._alive and self.deadline_s <= self._clock.now_s and self._clock._current is None:
            self.resume()

    def is_alive(self) -> bool:
        return self._alive

    def join(self, timeout: float | None = None) -> None:
        return None


class SimClock:
    """Virtual time in one thread: events run in (time, order of scheduling) order.

    ``epoch_s`` is what :meth:`time` says at virtual time 0. Calling :meth:`sleep` (or
    :meth:`run_until`) from inside an event is refused: an event is an instant, and a wait
    inside one would reorder everything scheduled after it.
    """

    simulated = True

    def __init__(self, start_s: float = 0.0, epoch_s: float = 1_700_000_000.0) -> None:
        self.now_s = float(start_s)
        self.epoch_s = float(epoch_s)
        self._heap: list[tuple[float, int, _SimTimer]] = []
        self._seq = 0
        self._in_event = False
        self.events_run = 0
        self._tasks: set[_SimTask] = set()      # background jobs not yet ended
        self._current: _SimTask | None = None   # the job running now (its thread), if any
        self._task_seq = 0

    # --- readings
    def monotonic(self) -> float:
        return self.now_s

    def time(self) -> float:
        return self.epoch_s + self.now_s

    def perf_counter(self) -> float:
        return self.now_s

    # --- scheduling
    def _push(self, t_s: float, timer: _SimTimer) -> None:
        self._seq += 1
        heapq.heappush(self._heap, (t_s if t_s > self.now_s else self.now_s, self._seq, timer))

    def call_at(self, t_s: float, fn: Callable[[], Any]) -> Timer:
        """Run ``fn`` at virtual time ``t_s`` (now, if that has passed)."""
        timer = _SimTimer(fn, None)
        self._push(t_s, timer)
        return timer

    def call_later(self, delay_s: float, fn: Callable[[], Any]) -> Timer:
        """Run ``fn`` ``delay_s`` from now."""
        return self.call_at(self.now_s + delay_s, fn)

    def call_every(self, period_s: float, fn: Callable[[], Any], name: str = "timer") -> Timer:
        """Run ``fn`` now and every ``period_s`` after, until cancelled or ``fn`` returns False."""
        if not period_s > 0.0:
            raise ValueError(f"{name}: period_s {period_s!r} must be > 0")
        timer = _SimTimer(fn, period_s)
        self._push(self.now_s, timer)
        return timer

    def start_thread(self, fn: Callable[[], Any], name: str) -> _SimTask:
        """A background job in lockstep with the event loop (see :class:`_SimTask`): it starts
        at the next event and runs whenever what it waits for has come."""
        task = _SimTask(self, fn, name)
        self._tasks.add(task)
        task._thread.start()
        self._push(self.now_s, _SimTimer(task.resume, None))
        return task

    def listen(self, bus: Any, listeners: Sequence[Any]) -> Listening:
        """Ask the bus (a :class:`simulated_bus.simbus.SimBus`) to hand each frame to the
        listeners as it is delivered; a bus of another kind cannot run in virtual time."""
        attach = getattr(bus, "attach", None)
        if attach is None:
            raise TypeError(f"{type(bus).__name__}: a simulated clock needs a bus that delivers frames as events")
        return attach(list(listeners))

    # --- running
    def next_event_s(self) -> float | None:
        """Virtual time of the next event still to run, or None."""
        heap = self._heap
        while heap and heap[0][2].cancelled:
            heapq.heappop(heap)
        return heap[0][0] if heap else None

    def run_until(self, t_s: float, until: Callable[[], bool] | None = None) -> bool:
        """Run every event due by ``t_s`` in order, then stand at ``t_s``; with ``until``,
        stop right after the first event that makes it true (standing at that event's time).
        Returns True if ``until`` became true (False without one)."""
        task = self._current
        if task is not None and threading.current_thread() is task._thread:
            return task.block(t_s, until)          # a background job waits: the event loop goes on
        if self._in_event:
            raise RuntimeError("SimClock: a wait inside an event (an event is an instant; schedule instead)")
        heap = self._heap
        pop, push = heapq.heappop, heapq.heappush
        if until is not None and until():
            return True
        while heap and heap[0][0] <= t_s:
            t, _, timer = pop(heap)
            if timer.cancelled:
                continue
            self.now_s = t
            self._in_event = True
            try:
                again = timer.fn()
            finally:
                self._in_event = False
            self.events_run += 1
            if timer.period_s is not None and again is not False and not timer.cancelled:
                self._seq += 1
                push(heap, (t + timer.period_s, self._seq, timer))
            if self._tasks:
                self._resume_ready()
            if until is not None and until():
                return True
        if t_s > self.now_s:
            self.now_s = t_s
        return False

    def _resume_ready(self) -> None:
        """Resume each background job whose wait condition an event has just made true."""
        for task in sorted(self._tasks, key=lambda t: t.seq):
            if task.until is not None and task.until():
                task.resume()

    def sleep(self, s: float) -> None:
        self.run_until(self.now_s + max(0.0, s))

    def wait_until(self, pred: Callable[[], bool], timeout_s: float) -> bool:
        """Run events until ``pred()`` is true or ``timeout_s`` of virtual time has passed."""
        return self.run_until(self.now_s + timeout_s, pred)

    def wait(self, event: threading.Event, timeout_s: float) -> bool:
        """Run events until ``event`` is set (by one of them) or ``timeout_s`` has passed."""
        return self.run_until(self.now_s + timeout_s, event.is_set)
