"""What the dashboard knows, fed by Zenoh callbacks, handed to browsers in frames.

:class:`DashboardHub` keeps, for a scrolling window of ``window_s`` seconds, the plot
series of the gateway's telemetry decimated on this side: the samples (100 Hz) of
each push period (``1 / push_hz`` s) become at most two points per series, the
period's minimum and maximum in time order (peaks survive, the browser draws at
most ``2 * push_hz`` points per second per trace). Every push period a *frame*
goes out: the new points, the latest state with rates derived from its counters,
new health events, the gateway's liveliness, and which commands the gateway would
refuse and why (:func:`predict_refusals`). A liveliness change is pushed at once.

Memory is bounded whatever the run length: series ring buffers of
``window_s * push_hz * 2`` points, the last ``HEALTH_KEPT`` health events, the
last ``FRAMES_KEPT`` frames for browsers catching up (one further behind gets the
whole snapshot again), the last ``COMMANDS_KEPT`` command replies.
"""

from __future__ import annotations

import collections
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from hil.core.values import is_number

__all__ = ["GONE_BUDGET_S", "SERIES", "DashboardHub", "Limits", "predict_refusals", "series_values"]

HEALTH_KEPT = 200
FRAMES_KEPT = 100
COMMANDS_KEPT = 50
GONE_BUDGET_S = 1.0
"""A gateway that dies is shown gone within this (liveliness is pushed at once)."""

#: plot series: name -> (chart, label, unit)
SERIES: dict[str, tuple[str, str, str]] = {
    "err_x_mm": ("error", "error X", "mm"), "err_y_mm": ("error", "error Y", "mm"),
    "heave_mm": ("base", "heave", "mm"), "pitch_deg": ("pitch", "pitch", "deg"),
    **{f"u{i}": ("spool", f"u{i} cmd", "") for i in (1, 2, 3)},
    **{f"s{i}": ("spool", f"spool{i} actual", "") for i in (1, 2, 3)},
    **{f"pa{i}_bar": ("pressure", f"pA{i}", "bar") for i in (1, 2, 3)},
    **{f"pb{i}_bar": ("pressure", f"pB{i}", "bar") for i in (1, 2, 3)},
    "ps_bar": ("pressure", "supply", "bar"),
    "mru_age_ms": ("health", "MRU age", "ms"),
}


def _f(v: Any) -> float | None:
    return float(v) if is_number(v, finite=True) else None


def _at(seq: Any, i: int) -> Any:
    return seq[i] if isinstance(seq, (list, tuple)) and len(seq) > i else None


def _scaled(v: Any, k: float) -> float | None:
    x = _f(v)
    return None if x is None else x * k


def series_values(d: dict) -> dict[str, float | None]:
    """The plot values of one state sample (units of :data:`SERIES`; None where absent)."""
    e = d.get("error_earth_m")
    mru = d.get("mru") if isinstance(d.get("mru"), dict) else {}
    u, s = d.get("u_cmd"), d.get("spool_actual")
    pa, pb = d.get("pa_pa"), d.get("pb_pa")
    out = {"err_x_mm": _scaled(_at(e, 0), 1e3), "err_y_mm": _scaled(_at(e, 1), 1e3),
           "heave_mm": _scaled(mru.get("heave_m"), 1e3), "pitch_deg": _scaled(mru.get("pitch_rad"), 180.0 / math.pi),
           "ps_bar": _scaled(d.get("ps_pa"), 1e-5), "mru_age_ms": _scaled(d.get("mru_age_s"), 1e3)}
    for i in range(3):
        out[f"u{i + 1}"] = _f(_at(u, i))
        out[f"s{i + 1}"] = _f(_at(s, i))
        out[f"pa{i + 1}_bar"] = _scaled(_at(pa, i), 1e-5)
        out[f"pb{i + 1}_bar"] = _scaled(_at(pb, i), 1e-5)
    return out


@dataclass(frozen=True)
class Limits:
    """What the page draws joints and predictions against (from the configuration):
    joint limits q_min/q_max (rad, rad, m), the loop's limit margin (same units), the
    MRU staleness limit (s), and the bus budget for the load estimate (bits per cycle,
    bit rate in bit/s; 0 when unknown)."""

    q_min: tuple[float, float, float] = (1.1, 0.98, 0.0)
    q_max: tuple[float, float, float] = (2.7, 2.2, 0.2)
    limit_margin: tuple[float, float, float] = (0.0, 0.0, 0.0)
    mru_stale_s: float = 0.05
    bus_bits_per_cycle: int = 0
    bus_bitrate: int = 0

    def as_dict(self) -> dict:
        return {"q_min": list(self.q_min), "q_max": list(self.q_max), "limit_margin": list(self.limit_margin),
                "mru_stale_s": self.mru_stale_s, "bus_bits_per_cycle": self.bus_bits_per_cycle,
                "bus_bitrate": self.bus_bitrate}


def predict_refusals(state: dict | None, alive: bool | None, mru_stale_s: float) -> dict[str, str | None]:
    """For each button (idle, hold, compensate, stop, reset): None if the gateway would
    accept the command now, else the reason it would give (mirrors
    hil.gateway.loop.ControlLoop.command; advisory: the page still sends, and shows the reply)."""
    out: dict[str, str | None] = {k: None for k in ("idle", "hold", "compensate", "stop", "reset")}
    if alive is False:
        return {k: "the gateway is not running (liveliness token gone)" for k in out}
    if not state:
        return {k: "no telemetry from the gateway yet" for k in out}
    if state.get("stopped"):
        for k in ("idle", "hold", "compensate"):
            out[k] = "stop is latched: send reset first"
        return out
    if state.get("safe"):
        faults = "; ".join(str(f) for f in (state.get("faults") or [])[-3:]) or "no fault text"
        for k in ("hold", "compensate"):
            out[k] = f"in the safe state: send reset first ({faults})"
        return out
    age = _f(state.get("mru_age_s"))
    if age is None or age > mru_stale_s:
        out["compensate"] = "no fresh MRU sample: compensation needs the feed"
    return out


class _Bucket:
    """Min and max (with their times) of one series over one push period."""

    __slots__ = ("tmax", "tmin", "vmax", "vmin")

    def __init__(self) -> None:
        self.tmin = self.tmax = 0.0
        self.vmin = math.inf
        self.vmax = -math.inf

    def add(self, t: float, v: float) -> None:
        if v < self.vmin:
            self.vmin, self.tmin = v, t
        if v > self.vmax:
            self.vmax, self.tmax = v, t

    def points(self) -> list[list[float]]:
        if self.vmin == math.inf:
            return []
        if self.tmin == self.tmax:
            return [[self.tmin, self.vmin]]
        a, b = [self.tmin, self.vmin], [self.tmax, self.vmax]
        return [a, b] if a[0] < b[0] else [b, a]


class _Rates:
    """Per-second rates of monotonic counters over the last ``span_s`` seconds."""

    def __init__(self, span_s: float = 1.0) -> None:
        self.span_s = span_s
        self._hist: collections.deque[tuple[float, dict[str, float]]] = collections.deque(maxlen=512)

    def update(self, t: float, counters: dict[str, float | None]) -> dict[str, float | None]:
        vals = {k: v for k, v in counters.items() if v is not None}
        self._hist.append((t, vals))
        while len(self._hist) > 2 and self._hist[1][0] <= t - self.span_s:
            self._hist.popleft()
        t0, old = self._hist[0]
        dt = t - t0
        return {k: ((v - old[k]) / dt if dt > 0 and k in old and v >= old[k] else None) for k, v in vals.items()}


class DashboardHub:
    """Thread-safe store of the dashboard's state; see the module docstring."""

    def __init__(self, limits: Limits | None = None, window_s: float = 30.0, push_hz: float = 20.0,
                 clock: Callable[[], float] = time.time) -> None:
        if not window_s > 0 or not push_hz > 0:
            raise ValueError(f"window_s {window_s}, push_hz {push_hz}: must be > 0")
        self.limits = limits or Limits()
        self.window_s = float(window_s)
        self.push_hz = float(push_hz)
        self.clock = clock
        self._cond = threading.Condition()
        n = int(window_s * push_hz * 2) + 8
        self._series: dict[str, collections.deque[list[float]]] = {k: collections.deque(maxlen=n) for k in SERIES}
        self._buckets: dict[str, _Bucket] = {k: _Bucket() for k in SERIES}
        self._new_points = False
        self.state: dict | None = None
        self.state_rx_s: float | None = None
        self.states = 0
        self._rates = _Rates()
        self.rates: dict[str, float | None] = {}
        self.health: collections.deque[dict] = collections.deque(maxlen=HEALTH_KEPT)
        self._health_new: list[dict] = []
        self.alive: bool | None = None
        self.alive_changed_s: float | None = None
        self.commands: collections.deque[dict] = collections.deque(maxlen=COMMANDS_KEPT)
        self._commands_new: list[dict] = []
        self.frames: collections.deque[dict] = collections.deque(maxlen=FRAMES_KEPT)
        self.seq = 0
        self._urgent = False
        self.closed = False

    # ------------------------------------------------------------------ inputs (Zenoh threads)
    def on_state(self, d: dict, info: Any = None) -> None:
        rx = self.clock()
        t = _f(d.get("t_s")) or rx
        vals = series_values(d)
        lp = d.get("loop") if isinstance(d.get("loop"), dict) else {}
        bus = d.get("bus") if isinstance(d.get("bus"), dict) else {}
        counters = {"cycles": _f(lp.get("cycles")), "overruns": _f(lp.get("overruns")),
                    "incomplete": _f(lp.get("incomplete")), "bus_frames": _f(bus.get("frames")),
                    "late_tpdos": _f(bus.get("late_tpdos")), "missing_tpdos": _f(bus.get("missing_tpdos"))}
        with self._cond:
            for k, v in vals.items():
                if v is not None:
                    self._buckets[k].add(t, v)
                    self._new_points = True
            self.state = d
            self.state_rx_s = rx
            self.states += 1
            self.rates = self._rates.update(t, counters)

    def on_health(self, d: dict, info: Any = None) -> None:
        ev = {**d, "_rx_s": self.clock()}
        with self._cond:
            self.health.append(ev)
            self._health_new.append(ev)

    def on_alive(self, alive: bool) -> None:
        with self._cond:
            self.alive = alive
            self.alive_changed_s = self.clock()
            self._urgent = True
            self._cond.notify_all()

    def on_command(self, name: str, args: dict, reply: dict) -> dict:
        rec = {"t_s": self.clock(), "command": name, "args": args, "reply": reply}
        with self._cond:
            self.commands.append(rec)
            self._commands_new.append(rec)
            self._urgent = True
            self._cond.notify_all()
        return rec

    # ------------------------------------------------------------------ derived
    def _status(self) -> dict:
        """Everything but the series, from the latest state (lock held)."""
        s = self.state or {}
        lp = s.get("loop") if isinstance(s.get("loop"), dict) else {}
        lim = self.limits
        q = s.get("q") if isinstance(s.get("q"), list) else None
        margins = None
        if q and len(q) == 3 and all(_f(v) is not None for v in q):
            margins = [min(q[i] - lim.q_min[i], lim.q_max[i] - q[i]) for i in range(3)]
        lateness = {k: lp[k] for k in lp if "lateness" in k}       # if the gateway publishes it
        cyc = self.rates.get("cycles")
        load = (lim.bus_bits_per_cycle * cyc / lim.bus_bitrate) if cyc and lim.bus_bitrate else None
        now = self.clock()
        return {
            "state": self.state, "state_rx_s": self.state_rx_s, "states": self.states,
            "sample_age_s": (now - self.state_rx_s) if self.state_rx_s is not None else None,
            "latency_s": (self.state_rx_s - s["t_s"]) if self.state_rx_s is not None and _f(s.get("t_s")) else None,
            "margins": margins, "lateness": lateness or None,
            "rates": dict(self.rates), "bus_load_est": load,
            "alive": self.alive, "alive_changed_s": self.alive_changed_s,
            "refusals": predict_refusals(self.state, self.alive, lim.mru_stale_s),
        }

    def tick(self) -> dict:
        """Close this push period: its points, status, new events; store and return the frame."""
        with self._cond:
            points: dict[str, list[list[float]]] = {}
            if self._new_points:
                for k, b in self._buckets.items():
                    pts = b.points()
                    if pts:
                        points[k] = pts
                        self._series[k].extend(pts)
                        self._buckets[k] = _Bucket()
                self._new_points = False
            self._trim()
            self.seq += 1
            frame = {"seq": self.seq, "t_s": self.clock(), "points": points, **self._status(),
                     "health": self._health_new, "commands": self._commands_new}
            self._health_new, self._commands_new = [], []
            self._urgent = False
            self.frames.append(frame)
            self._cond.notify_all()
            return frame

    def _trim(self) -> None:
        t_last = max((d[-1][0] for d in self._series.values() if d), default=None)
        if t_last is None:
            return
        cut = t_last - self.window_s
        for d in self._series.values():
            while d and d[0][0] < cut:
                d.popleft()

    def snapshot(self) -> dict:
        """The whole picture for a browser that (re)connects."""
        with self._cond:
            return {"seq": self.seq, "t_s": self.clock(), "window_s": self.window_s, "push_hz": self.push_hz,
                    "limits": self.limits.as_dict(), "series_meta": {k: list(v) for k, v in SERIES.items()},
                    "series": {k: list(v) for k, v in self._series.items()}, **self._status(),
                    "health": list(self.health), "commands": list(self.commands)}

    def wake_waiters(self) -> None:
        """Wake every :meth:`frames_after` waiting for a frame (the server is closing)."""
        with self._cond:
            self._cond.notify_all()

    def frames_after(self, seq: int, timeout_s: float) -> list[dict] | None:
        """Frames newer than ``seq`` (waits up to ``timeout_s`` for one); None if ``seq``
        is older than the frames kept (send a snapshot instead); [] on timeout or close."""
        with self._cond:
            if not (self.seq > seq or self.closed):
                self._cond.wait(timeout_s)
            if self.seq <= seq:
                return []
            if not self.frames or self.frames[0]["seq"] > seq + 1:
                return None
            return [f for f in self.frames if f["seq"] > seq]

    def run_ticker(self, stop: threading.Event) -> None:
        """Tick every push period, and at once on a liveliness change or a command reply."""
        period = 1.0 / self.push_hz
        next_t = time.monotonic()
        while not stop.is_set():
            with self._cond:
                wait = next_t - time.monotonic()
                if wait > 0 and not self._urgent:
                    self._cond.wait(wait)
            if stop.is_set():
                break
            now = time.monotonic()
            if now >= next_t or self._urgent:
                self.tick()
                if now >= next_t:
                    next_t = max(next_t + period, now)
        with self._cond:
            self.closed = True
            self._cond.notify_all()
