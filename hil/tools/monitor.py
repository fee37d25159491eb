"""``hil monitor``: a live terminal view of a running gateway over Zenoh.

Subscribes to hil/<rig>/state and hil/<rig>/health and watches the gateway's
liveliness token; redraws every ``interval_s``: alive or gone, mode, safe state
and stop latch, faults, the earth-frame error (the gateway's estimate), MRU age,
loop counters, and a trend of |error| over the last ``trend_s`` seconds.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque

from hil.link import zenoh_link as zl

__all__ = ["MonitorView", "render", "sparkline"]

ONCE_WAIT_S = 3.0   # --once: the longest wait for 5 state samples and the gateway token's state (s)
_BARS = " ▁▂▃▄▅▆▇█"


def sparkline(values: list[float], width: int = 50) -> str:
    """A one-line trend of ``values`` (the last ``width``), scaled to their max; gaps blank."""
    vals = values[-width:]
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    if not finite:
        return ""
    top = max(finite) or 1.0
    return "".join(" " if v is None or not math.isfinite(v) else _BARS[min(8, int(8 * v / top + 0.5))] for v in vals)


class MonitorView:
    """What the monitor knows, fed by Zenoh callbacks (thread-safe)."""

    def __init__(self, trend_s: float = 10.0) -> None:
        self.lock = threading.Lock()
        self.state: dict = {}
        self.health: deque[dict] = deque(maxlen=5)
        self.alive: bool | None = None
        self.errors: deque[tuple[float, float]] = deque()
        self.trend_s = trend_s
        self.samples = 0

    def on_state(self, d: dict, info=None) -> None:
        with self.lock:
            self.state = d
            self.samples += 1
            e = d.get("error_earth_m") or [None, None]
            err = math.hypot(e[0], e[1]) if None not in e else math.nan
            t = d.get("t_s") or time.time()
            self.errors.append((t, err))
            while self.errors and self.errors[0][0] < t - self.trend_s:
                self.errors.popleft()

    def on_health(self, d: dict, info=None) -> None:
        with self.lock:
            self.health.append(d)

    def on_alive(self, alive: bool) -> None:
        with self.lock:
            self.alive = alive


def render(view: MonitorView, rig: str) -> str:
    """The screen as text."""
    with view.lock:
        s, health, alive = dict(view.state), list(view.health), view.alive
        errs = [e for _, e in view.errors]
        n = view.samples
    status = {None: "unknown", True: "ALIVE", False: "GONE"}[alive]
    lines = [f"hil monitor  rig {rig}  gateway {status}  state samples {n}"]
    if not s:
        lines.append("(no state sample yet)")
    else:
        lines.append(f"mode {s.get('mode')}   safe {s.get('safe')}   stopped {s.get('stopped')}")
        lines.append(f"faults {', '.join(s.get('faults') or []) or 'none'}")
        e = s.get("error_earth_m") or [None, None]
        if None not in e:
            lines.append(f"error earth  X {1e3 * e[0]:+8.3f} mm   Y {1e3 * e[1]:+8.3f} mm   "
                         f"|e| {1e3 * math.hypot(*e):7.3f} mm")
        mru = s.get("mru") or {}
        age = s.get("mru_age_s")
        lines.append(f"MRU  heave {1e3 * (mru.get('heave_m') or 0.0):+7.1f} mm  pitch "
                     f"{math.degrees(mru.get('pitch_rad') or 0.0):+6.2f} deg  age "
                     f"{'-' if age is None else f'{1e3 * age:.1f} ms'}")
        q = s.get("q") or []
        if q:
            lines.append(f"q   {q[0]:.4f} rad  {q[1]:.4f} rad  {q[2]:.4f} m     u {s.get('u_cmd')}")
        lp = s.get("loop") or {}
        lines.append(f"loop cycles {lp.get('cycles')}  overruns {lp.get('overruns')} (skipped {lp.get('skipped')})  "
                     f"incomplete {lp.get('incomplete')}")
        finite = [x for x in errs if math.isfinite(x)]
        if finite:
            lines.append(f"|e| last {view.trend_s:g} s (max {1e3 * max(finite):.2f} mm) {sparkline(errs)}")
    for h in health:
        lines.append(f"health {h.get('event')}: {h.get('fault') or h.get('devices') or ''}")
    return "\n".join(lines)


def run_monitor(session, rig: str, interval_s: float = 0.5, once: bool = False, duration_s: float | None = None,
                out=None) -> int:
    import sys

    out = out or sys.stdout
    keys = zl.Keys(rig)
    view = MonitorView()
    subs = [zl.Subscriber(session, keys.state, view.on_state), zl.Subscriber(session, keys.health, view.on_health)]
    watch = zl.watch_alive(session, keys, view.on_alive)
    t0 = time.monotonic()
    try:
        if once:                       # 5 state samples and the token's state, or what came in ONCE_WAIT_S
            end = t0 + max(interval_s, ONCE_WAIT_S)
            while time.monotonic() < end and (view.samples < 5 or view.alive is None):
                time.sleep(0.05)
            print(render(view, rig), file=out)
            return 0
        while duration_s is None or time.monotonic() - t0 < duration_s:
            out.write("\x1b[H\x1b[2J" + render(view, rig) + "\n")
            out.flush()
            time.sleep(interval_s)
    except KeyboardInterrupt:
        pass
    finally:
        watch.close()
        for s in subs:
            s.close()
    return 0
