"""MRU fault injection for the Stewart platform simulator: what a faulty MRU feed does to its samples.

The platform simulator (simulated_bus.stewart) passes every sample it would publish
through a :class:`MruFaultInjector`, which turns it into zero or more messages to put
on ``hil/<rig>/mru``: the sample as it is, nothing (a stopped feed), a corrupted copy,
or extra ones (repeats, an old sample, a second source). The gateway is never touched:
what it sees is exactly what a faulty MRU or network would send.

Fault modes (one active at a time; ``count`` = samples affected, 0 = until cleared):

======================  =======================================================  =========
mode                    what goes on the key                                     count
======================  =======================================================  =========
``none``                the sample (normal operation; clears any fault)          -
``stop``                nothing: the feed stops until cleared                    -
``stall``               nothing for ``duration_s`` (on the samples' clock, from   -
                        the first suppressed one), then normal again
``nan``                 ``field`` = NaN, written as the JSON token ``NaN``        0 (all)
                        (what Python's json does by default; not valid JSON)
``inf``                 ``field`` = ``1e999``: valid JSON that decodes to inf     0
``jump``                ``field`` + ``offset`` (a spike for count=1, a step       1
                        for count=0)
``repeat``              each sample twice (same seq, same time)                  1
``backwards``           each sample, then a copy ``steps`` samples older          1
                        (seq - steps, t_s - steps / rate)
``seq_reset``           the sequence restarts from 1, as after an MRU reboot;    -
                        one-shot: the mode is ``none`` again at once
``future``              t_s + ``offset`` s (default one hour ahead)              1
``not_json``            garbage bytes with encoding application/json             1
``wrong_encoding``      the valid JSON sample with encoding ``text/plain``       1
``second``              the sample, and a second publisher's sample of the       0
                        same motion with its own seq (from ``seq_start``), its
                        own ``source``, heave + ``offset`` and t_s + ``delay_s``
======================  =======================================================  =========

Faults are set at run time through the simulator's queryable ``hil/<rig>/sim/mru_fault``
(:func:`send_fault`): a JSON object ``{"mode": ..., ...}`` sets a fault, an empty
query or ``{}`` asks for the status. Every reply is one JSON object, ``{"accepted": true,
"fault": {...}, "stats": {...}}`` or ``{"accepted": false, "reason": ...}``. A
request is validated (:func:`parse_fault`): unknown keys, wrong types or values out
of range are refused naming the field; nothing is evaluated. The simulator's session
is loopback-only like every other (hil.link.zenoh_session.make_config); under the shipped
access-control router configuration no login may use the key, so fault injection is
a simulator-only facility.
"""

from __future__ import annotations

import json
import math
import threading
from dataclasses import asdict, dataclass
from typing import Any, NamedTuple

from hil.core.values import is_int, is_number

__all__ = ["FAULT_MODES", "NONE", "Emit", "FaultSpec", "MruFaultInjector", "fault_key", "parse_fault", "send_fault"]

FAULT_MODES = ("none", "stop", "stall", "nan", "inf", "jump", "repeat", "backwards", "seq_reset", "future",
               "not_json", "wrong_encoding", "second")
VALUE_FIELDS = ("heave_m", "heave_rate_m_s", "pitch_rad", "pitch_rate_rad_s")
JSON_ENCODING = "application/json"
GARBAGE = b"\x00\xffnot json {"
_DEFAULT_COUNT = {"nan": 0, "inf": 0, "jump": 1, "repeat": 1, "backwards": 1, "future": 1, "not_json": 1,
                  "wrong_encoding": 1, "second": 0}
_KEYS = {"mode", "count", "duration_s", "field", "offset", "steps", "seq_start", "source", "delay_s"}
_INF_MARK = "__mru_fault_inf__"


class Emit(NamedTuple):
    """One message to put on the MRU key: ``payload`` (bytes) with ``encoding``, from
    publisher ``publisher`` (0 the simulator's own, 1 the second source)."""

    payload: bytes
    encoding: str
    publisher: int = 0


@dataclass(frozen=True)
class FaultSpec:
    """A validated fault (see the module table). Units: duration_s s, offset in the
    field's unit (m, m/s, rad, rad/s; s for ``future``), delay_s s, steps and count in samples."""

    mode: str = "none"
    count: int = 0
    duration_s: float = 0.0
    field: str = "heave_m"
    offset: float = 0.0
    steps: int = 10
    seq_start: int = 1
    source: str = "intruder"
    delay_s: float = 0.005

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


NONE = FaultSpec()


def fault_key(rig_prefix: str) -> str:
    """The simulator's fault-control key, ``hil/<rig>/sim/mru_fault``, from ``hil/<rig>``."""
    return f"{rig_prefix}/sim/mru_fault"


def _int(d: dict, name: str, lo: int, hi: int, default: int) -> int:
    v = d.get(name, default)
    if not is_int(v):
        raise ValueError(f"mru_fault.{name}: {v!r} is not an integer")
    if not lo <= v <= hi:
        raise ValueError(f"mru_fault.{name}: {v} is outside [{lo}, {hi}]")
    return v


def _float(d: dict, name: str, lo: float, hi: float, default: float) -> float:
    v = d.get(name, default)
    if not is_number(v, finite=True):
        raise ValueError(f"mru_fault.{name}: {v!r} is not a finite number")
    if not lo <= v <= hi:
        raise ValueError(f"mru_fault.{name}: {v:g} is outside [{lo:g}, {hi:g}]")
    return float(v)


def parse_fault(d: object) -> FaultSpec:
    """A :class:`FaultSpec` from a request object; ValueError naming the field otherwise."""
    if not isinstance(d, dict):
        raise ValueError(f"mru_fault: request is a {type(d).__name__}, not an object")
    unknown = sorted(str(k) for k in d if k not in _KEYS)
    if unknown:
        raise ValueError(f"mru_fault: unknown field {unknown[0]!r} (known: {', '.join(sorted(_KEYS))})")
    mode = d.get("mode")
    if mode not in FAULT_MODES:
        raise ValueError(f"mru_fault.mode: {mode!r} is not one of {', '.join(FAULT_MODES)}")
    field = d.get("field", "heave_m")
    if field not in VALUE_FIELDS:
        raise ValueError(f"mru_fault.field: {field!r} is not one of {', '.join(VALUE_FIELDS)}")
    source = d.get("source", "intruder")
    if not isinstance(source, str) or not 0 < len(source) <= 64 or not source.isprintable():
        raise ValueError(f"mru_fault.source: {source!r} is not a printable string of 1..64 characters")
    offset_default = 3600.0 if mode == "future" else (0.05 if mode == "jump" else 0.0)
    return FaultSpec(
        mode=mode,
        count=_int(d, "count", 0, 1_000_000, _DEFAULT_COUNT.get(mode, 0)),
        duration_s=_float(d, "duration_s", 0.0, 600.0, 0.5 if mode == "stall" else 0.0),
        field=field,
        offset=_float(d, "offset", -1e7, 1e7, offset_default),
        steps=_int(d, "steps", 1, 1_000_000, 10),
        seq_start=_int(d, "seq_start", 0, 2**62, 1),
        source=source,
        delay_s=_float(d, "delay_s", -10.0, 10.0, 0.005),
    )


def _encode(sample: dict, *, nan_ok: bool = False) -> bytes:
    return json.dumps(sample, separators=(",", ":"), allow_nan=nan_ok).encode()


class MruFaultInjector:
    """Turns each sample into the messages a faulty MRU would send (see the module table).

    ``apply`` runs in the simulator's thread, ``set`` in Zenoh's (the fault queryable):
    a lock guards the state. Counters (``stats()``): samples ``offered``, messages
    ``emitted``, samples ``suppressed`` (stop/stall), ``affected`` per mode, and
    ``t_first_s``: the sample time of the first sample the current fault changed.
    """

    def __init__(self, rate_hz: float = 100.0) -> None:
        self.period_s = 1.0 / rate_hz
        self._lock = threading.Lock()
        self.spec = NONE
        self._left = 0              # samples left for a counted fault
        self._until_s = math.inf    # end of a stall (sample time, s)
        self._seq_shift = 0         # subtracted from every seq after a seq_reset
        self._second_seq = 0
        self.offered = self.emitted = self.suppressed = 0
        self.affected: dict[str, int] = {}
        self.t_set_s: float | None = None
        self.t_first_s: float | None = None

    def set(self, spec: FaultSpec, now_s: float) -> None:
        """Make ``spec`` the active fault from the next sample on (``now_s``: UNIX time, s)."""
        with self._lock:
            self.t_set_s = now_s
            self.t_first_s = None
            self._left = spec.count
            self._until_s = math.inf       # a stall ends duration_s after its first sample (sample clock)
            self._second_seq = spec.seq_start - 1
            if spec.mode == "seq_reset":
                self._seq_shift = -1        # resolved at the next sample: its seq becomes 1
                self.spec = NONE
                return
            self.spec = spec

    def stats(self) -> dict[str, Any]:
        with self._lock:
            return {"offered": self.offered, "emitted": self.emitted, "suppressed": self.suppressed,
                    "affected": dict(self.affected), "t_set_s": self.t_set_s, "t_first_s": self.t_first_s,
                    "seq_shift": max(self._seq_shift, 0)}

    def _hit(self, mode: str, t_s: float) -> None:
        self.affected[mode] = self.affected.get(mode, 0) + 1
        if self.t_first_s is None:
            self.t_first_s = t_s

    def _done_one(self) -> None:
        if self.spec.count > 0:
            self._left -= 1
            if self._left <= 0:
                self.spec = NONE

    def apply(self, sample: dict) -> list[Emit]:
        """The messages for one sample (a dict with t_s, seq and the four values)."""
        with self._lock:
            self.offered += 1
            s = dict(sample)
            if self._seq_shift < 0:
                self._seq_shift = int(s["seq"]) - 1
                self._hit("seq_reset", s["t_s"])
            s["seq"] = int(s["seq"]) - self._seq_shift
            out = self._apply(s)
            self.emitted += len(out)
            return out

    def _apply(self, s: dict) -> list[Emit]:
        spec, t = self.spec, s["t_s"]
        mode = spec.mode
        if mode == "stall":
            if self._until_s == math.inf:
                self._until_s = t + spec.duration_s
            elif t >= self._until_s:
                self.spec = spec = NONE
                mode = "none"
        if mode == "none":
            return [Emit(_encode(s), JSON_ENCODING)]
        self._hit(mode, t)
        if mode in ("stop", "stall"):
            self.suppressed += 1
            return []
        out: list[Emit]
        if mode == "nan":
            s[spec.field] = math.nan
            out = [Emit(_encode(s, nan_ok=True), JSON_ENCODING)]
        elif mode == "inf":
            s[spec.field] = _INF_MARK
            out = [Emit(_encode(s).replace(f'"{_INF_MARK}"'.encode(), b"1e999"), JSON_ENCODING)]
        elif mode == "jump":
            s[spec.field] = s[spec.field] + spec.offset
            out = [Emit(_encode(s), JSON_ENCODING)]
        elif mode == "repeat":
            out = [Emit(_encode(s), JSON_ENCODING)] * 2
        elif mode == "backwards":
            old = dict(s, seq=s["seq"] - spec.steps, t_s=s["t_s"] - spec.steps * self.period_s)
            out = [Emit(_encode(s), JSON_ENCODING), Emit(_encode(old), JSON_ENCODING)]
        elif mode == "future":
            s["t_s"] = s["t_s"] + spec.offset
            out = [Emit(_encode(s), JSON_ENCODING)]
        elif mode == "not_json":
            out = [Emit(GARBAGE, JSON_ENCODING)]
        elif mode == "wrong_encoding":
            out = [Emit(_encode(s), "text/plain")]
        else:  # second
            self._second_seq += 1
            other = dict(s, seq=self._second_seq, source=spec.source, heave_m=s["heave_m"] + spec.offset,
                         t_s=s["t_s"] + spec.delay_s)
            out = [Emit(_encode(s), JSON_ENCODING), Emit(_encode(other), JSON_ENCODING, 1)]
        self._done_one()
        return out


def send_fault(session, rig_prefix: str, request: dict | None = None, timeout_s: float = 2.0) -> dict:
    """Set a fault on the platform simulator of rig ``hil/<rig>`` (``rig_prefix``), or with
    ``request=None`` ask for its status; returns the reply object. Raises TimeoutError
    if no simulator answers within ``timeout_s`` s."""
    from hil.link import zenoh_link as zl
    payload = zl.encode_json(request) if request is not None else None
    key = fault_key(rig_prefix)
    kwargs = {"payload": payload, "encoding": zl.JSON_ENCODING} if payload is not None else {}
    for reply in session.get(key, timeout=timeout_s, **kwargs):
        ok = reply.ok
        if ok is not None:
            return zl.decode_json(ok.payload.to_bytes(), str(ok.encoding))
    raise TimeoutError(f"no reply on {key!r} within {timeout_s} s")
