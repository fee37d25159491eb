"""MRU samples in: validation, prediction to the cycle's time, staleness.

A sample carries heave h (m), heave rate (m/s), pitch phi (rad), pitch rate
(rad/s), the sender's time ``t_s`` (s, UNIX time) and a sequence number. The
gateway accepts a sample only if every field is present and finite, within the
configured ranges, newer than the last one (sequence and time moving forward),
and plausible against the last accepted one (the jump from the last sample,
predicted forward with its rate, stays below a bound). Everything else is
rejected and counted by reason; nothing raises.

Between samples (MRU at 50-200 Hz, loop at 500 Hz) the loop uses the last
accepted sample predicted forward with its rates to the cycle's time:
h(t) = h + h_dot (t - t_s), phi(t) = phi + phi_dot (t - t_s). The age used is
``now - t_s`` on the shared clock (same machine, or PTP-synchronised); if that is
negative or above a second the clocks disagree and the local receive time is
used instead. A feed older than ``stale_s`` is stale: the loop stops
compensating, on purpose.

Sources and re-synchronisation: a sample may name its ``source`` (a string of at
most 64 characters; none is the source ""). The filter locks on to the source of
the first sample it accepts, and rejects samples from any other source (reason
``source``): a second publisher on the key, a replay or a stray simulator can
neither interleave with the MRU nor take the feed over. When nothing has been
accepted for ``resync_s`` (local receive clock; longer than ``stale_s``, so
compensation has already stopped) the filter starts afresh with the next sample:
a restarted MRU counting from seq 1 again, or a feed locked out by one corrupt
timestamp, comes back after ``resync_s`` instead of never. ``on_event(dict)``
hears of each re-synchronisation, each new intruding source and, at most once a
second, of samples being rejected (with the reason and count), so a bad feed is
visible before it turns stale.

Conditioning (``limits.conditioning.enabled``; hil.gateway.mru_conditioning): each accepted
sample also feeds a Kalman filter on oscillators across the wave band, and the loop's
prediction comes from it instead: the feed's noise filtered, and the motion predicted across
its configured latency as well as the sample's age. A re-synchronisation starts it afresh;
its settings and state are in :meth:`MruFilter.counters` (``conditioning``).
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass

from hil.core.clock import WALL, Clock
from hil.core.params import MruLimits
from hil.core.values import is_int, is_number
from hil.gateway.mru_conditioning import MruConditioner

_DEFAULT_LIMITS = MruLimits()

__all__ = ["FIELDS", "MruFilter", "MruLimits", "MruSample"]

FIELDS = ("t_s", "seq", "heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s")



@dataclass(frozen=True, slots=True)
class MruSample:
    t_s: float
    seq: int
    heave_m: float
    heave_rate_m_s: float
    pitch_rad: float
    pitch_rate_rad_s: float
    rx_s: float                       # local receive time (same clock as ``now`` of the callers)


class MruFilter:
    """Validate incoming samples and hand the loop a prediction of the current motion.

    ``offer`` runs in the subscriber's thread, ``predict`` in the loop's; the
    accepted sample is swapped in as one immutable object, so no lock is needed.
    """

    def __init__(self, limits: MruLimits = _DEFAULT_LIMITS,
                 on_event: Callable[[dict], None] | None = None, clock: Clock = WALL) -> None:
        self.limits = limits
        self.clock = clock                # stamps the health events (t_s)
        self.last: MruSample | None = None
        self.source: str | None = None    # the locked-on source (None before the first accepted sample)
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        self.last_reason = ""
        self.resyncs = 0
        self.intruders: Counter[str] = Counter()   # samples from sources other than the locked one
        self.nonfinite_fields: Counter[str] = Counter()   # samples rejected as non-finite, by field
        self._on_event = on_event
        self._last_rejecting_event = -math.inf
        cond = getattr(limits, "conditioning", None)
        self.conditioner = MruConditioner(cond) if cond is not None and cond.enabled else None

    def _event(self, event: str, **kw) -> None:
        if self._on_event is not None:
            try:
                self._on_event({"t_s": self.clock.time(), "event": event, **kw})
            except Exception:  # noqa: BLE001 - reporting never breaks the filter
                pass

    def _reject(self, reason: str, detail: str, rx_s: float = math.nan) -> tuple[bool, str]:
        self.rejected[reason] += 1
        self.last_reason = detail
        if rx_s - self._last_rejecting_event >= 1.0:
            self._last_rejecting_event = rx_s
            self._event("mru_rejecting", reason=reason, detail=detail, rejected=dict(self.rejected))
        return False, detail

    def counters(self) -> dict:
        """Accepted, rejected by reason, re-synchronisations, intruding sources, non-finite
        samples by field (for telemetry)."""
        return {"accepted": self.accepted, "rejected": dict(self.rejected), "last_reason": self.last_reason,
                "resyncs": self.resyncs, "source": self.source, "intruders": dict(self.intruders),
                "nonfinite_fields": dict(self.nonfinite_fields),
                "conditioning": self.conditioner.state() if self.conditioner is not None else {"enabled": False}}

    def offer(self, d: object, rx_s: float) -> tuple[bool, str]:
        """Validate a decoded payload; returns (accepted, reason)."""
        if not isinstance(d, dict):
            return self._reject("malformed", "mru: payload is not an object", rx_s)
        vals = {}
        for f in FIELDS:
            v = d.get(f)
            if f == "seq":
                if not is_int(v):
                    return self._reject("malformed", f"mru.seq: {v!r} is not an integer", rx_s)
            elif not is_number(v):
                return self._reject("malformed", f"mru.{f}: {v!r} is not a number", rx_s)
            elif not math.isfinite(v):
                self.nonfinite_fields[f] += 1
                return self._reject("nonfinite", f"mru.{f}: {v!r} is not finite", rx_s)
            vals[f] = v
        source = d.get("source", "")
        if not isinstance(source, str) or len(source) > 64:
            return self._reject("malformed", f"mru.source: {str(source)[:70]!r} is not a string of <= 64 "
                                             "characters", rx_s)
        return self.accept(MruSample(float(vals["t_s"]), vals["seq"], float(vals["heave_m"]),
                                     float(vals["heave_rate_m_s"]), float(vals["pitch_rad"]),
                                     float(vals["pitch_rate_rad_s"]), rx_s), source)

    def accept(self, s: MruSample, source: str = "") -> tuple[bool, str]:
        """Validate a sample already typed (every field a finite float, ``seq`` an int, ``source``
        a string of at most 64 characters: what :meth:`offer` decodes, or an in-process feed):
        ranges, source, sequence, time and jumps; returns (accepted, reason)."""
        lim, rx_s = self.limits, s.rx_s
        for f, v, bound in (("heave_m", s.heave_m, lim.heave_max_m),
                            ("heave_rate_m_s", s.heave_rate_m_s, lim.heave_rate_max_m_s),
                            ("pitch_rad", s.pitch_rad, lim.pitch_max_rad),
                            ("pitch_rate_rad_s", s.pitch_rate_rad_s, lim.pitch_rate_max_rad_s)):
            if abs(v) > bound:
                return self._reject("range", f"mru.{f}: {v:.4g} is beyond +-{bound:g}", rx_s)
        last = self.last
        if last is not None and rx_s - last.rx_s > lim.resync_s:
            self.resyncs += 1
            self._event("mru_resync", detail=f"nothing accepted for {rx_s - last.rx_s:.2f} s: feed taken afresh "
                                             f"(seq {last.seq} -> {s.seq}, source {self.source!r} -> {source!r})")
            last = None
            if self.conditioner is not None:
                self.conditioner.reset()
        if last is not None:
            if source != self.source:
                self.intruders[source] += 1
                if self.intruders[source] == 1:
                    self._event("mru_second_source", locked=self.source, other=source)
                return self._reject("source", f"mru.source: {source!r} is not the locked-on {self.source!r}", rx_s)
            if s.seq <= last.seq:
                return self._reject("sequence", f"mru.seq: {s.seq} does not follow {last.seq}", rx_s)
            dt = s.t_s - last.t_s
            if not dt > 0.0:
                return self._reject("time", f"mru.t_s: {s.t_s:.6f} is not after {last.t_s:.6f}", rx_s)
            if dt < 1.0:   # after a long gap anything may have happened: accept afresh
                if abs(s.heave_m - (last.heave_m + last.heave_rate_m_s * dt)) > lim.jump_heave_m:
                    return self._reject("jump", f"mru.heave_m: jumped to {s.heave_m:.4f} from {last.heave_m:.4f}",
                                        rx_s)
                if abs(s.pitch_rad - (last.pitch_rad + last.pitch_rate_rad_s * dt)) > lim.jump_pitch_rad:
                    return self._reject("jump", f"mru.pitch_rad: jumped to {s.pitch_rad:.4f} from "
                                                f"{last.pitch_rad:.4f}", rx_s)
        self.source = source
        self.last = s
        self.accepted += 1
        if self.conditioner is not None:
            self.conditioner.update(s.t_s, s.rx_s, s.heave_m, s.heave_rate_m_s, s.pitch_rad, s.pitch_rate_rad_s)
        return True, ""

    def age(self, now_s: float, now_rx_s: float) -> float:
        """Age of the last accepted sample (s): on the shared clock ``now_s`` vs t_s, or on
        the local clock ``now_rx_s`` vs its receive time if the clocks disagree; inf if none."""
        s = self.last
        if s is None:
            return math.inf
        return _age(now_s, now_rx_s, s.t_s, s.rx_s)

    def stale(self, now_s: float, now_rx_s: float) -> bool:
        return self.age(now_s, now_rx_s) > self.limits.stale_s

    def predict(self, now_s: float, now_rx_s: float) -> tuple[float, float, float, float]:
        """(h m, h_dot m/s, phi rad, phi_dot rad/s) predicted to now; zeros if no sample. With
        conditioning, the filter's state predicted across the sample's age and the latency."""
        s = self.last
        if s is None:
            return 0.0, 0.0, 0.0, 0.0
        cond = self.conditioner
        if cond is not None:
            snap = cond.snapshot
            if snap is not None:
                return snap.at(min(_age(now_s, now_rx_s, snap.t_s, snap.rx_s), self.limits.max_predict_s)
                               + snap.latency_s)
        dt = min(self.age(now_s, now_rx_s), self.limits.max_predict_s)
        return (s.heave_m + s.heave_rate_m_s * dt, s.heave_rate_m_s,
                s.pitch_rad + s.pitch_rate_rad_s * dt, s.pitch_rate_rad_s)


def _age(now_s: float, now_rx_s: float, t_s: float, rx_s: float) -> float:
    """A sample's age (s): on the shared clock, or on the local receive clock if they disagree."""
    a = now_s - t_s
    if a < 0.0 or a > 1.0:
        a = now_rx_s - rx_s
    return a
