"""An operator's Zenoh client on a rig's keys, for tests and benches: commands, and every
state, health and tracker sample kept with its receive time, with the tool-point error
measured from the rig's laser tracker.

    op = Operator(zenoh_port, "sys")
    op.command("mode", mode="hold")          # the gateway's reply
    op.tool_error_m(t0, t1)                  # the largest tracker distance from the target (m)

Every sample gets ``_rx_s`` (its receive time, ``time.time()``) added; lists grow in
arrival order under ``lock``.
"""

from __future__ import annotations

import contextlib
import math
import threading
import time
from typing import Any

import zenoh

from hil.link import zenoh_link as zl
from hil.link.commands import send_command
from hil.link.zenoh_session import make_config

__all__ = ["Operator"]


class Operator:
    """A Zenoh client on the rig's keys: commands, and every state, health and tracker
    sample and liveliness change, kept in arrival order with ``_rx_s`` (time.time())."""

    def __init__(self, port: int, rig_name: str) -> None:
        self.port = port
        self.keys = zl.Keys(rig_name)
        self.session = zenoh.open(make_config("client", port=port))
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
