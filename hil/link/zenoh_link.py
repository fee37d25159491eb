"""What the gateway's Zenoh contract carries: its keys, JSON payloads, a non-blocking
publisher, a validating subscriber and liveliness. Commands with replies (the
queryable on ``hil/<rig>/cmd/**`` and its client) are :mod:`hil.link.commands`.

Written against eclipse-zenoh 1.x (checked with 1.10.2). Nothing here knows the
control law or CAN; the control loop owns what the payloads mean.

Keys under a rig name (see :class:`Keys`)::

    hil/<rig>/mru            MRU samples in        (t_s, seq, heave_m, heave_rate_m_s,
                                                    pitch_rad, pitch_rate_rad_s)
    hil/<rig>/state          telemetry out
    hil/<rig>/cmd/<name>     operator commands in  (queries with a JSON payload,
                                                    one JSON reply each)
    hil/<rig>/health         health and faults out
    hil/<rig>/alive/gateway  liveliness token of the running gateway

Payloads are JSON objects, at most :data:`MAX_PAYLOAD_BYTES`, with the sample's
encoding set to ``application/json``.

The sessions these run on (the embedded one-machine topology, or a JSON5 file for a lab
network; multicast scouting always off) are :mod:`hil.link.zenoh_session`.
"""

from __future__ import annotations

import collections
import json
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Self

import zenoh

# the session configurations are hil.link.zenoh_session's; tests and benches still reach them here
from hil.link.zenoh_session import DEFAULT_PORT, check_config, free_tcp_port, make_config

__all__ = [
    "DEFAULT_PORT",
    "JSON_ENCODING",
    "MAX_PAYLOAD_BYTES",
    "AliveWatch",
    "Keys",
    "Publisher",
    "SampleInfo",
    "Subscriber",
    "check_config",
    "check_key_chunk",
    "declare_alive",
    "decode_json",
    "encode_json",
    "free_tcp_port",
    "make_config",
    "watch_alive",
]

MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest accepted payload, bytes. Anything bigger is refused before parsing."""
JSON_ENCODING = "application/json"
_ENCODING = zenoh.Encoding.APPLICATION_JSON
_FORBIDDEN_IN_RIG = set("/*$#?")


# --------------------------------------------------------------------------- keys
def _under_rig(suffix: str, doc: str) -> property:
    """A :class:`Keys` property: ``hil/<rig>/<suffix>``."""
    return property(lambda self: f"{self.prefix}/{suffix}", doc=doc)


@dataclass(frozen=True)
class Keys:
    """The key expressions of one rig, e.g. ``Keys("lab1").mru == "hil/lab1/mru"``.

    ``rig`` must be one non-empty key-expression chunk: no ``/ * $ # ?``, no
    whitespace, and not starting with ``@`` (a verbatim chunk in Zenoh, which
    ``*`` and ``**`` never match, so monitors on ``hil/*/state`` would miss it).
    """

    rig: str

    def __post_init__(self) -> None:
        check_key_chunk(self.rig, "rig name")

    @property
    def prefix(self) -> str:
        return f"hil/{self.rig}"

    mru = _under_rig("mru", "``hil/<rig>/mru``: MRU samples in.")
    state = _under_rig("state", "``hil/<rig>/state``: telemetry out.")
    health = _under_rig("health", "``hil/<rig>/health``: health events and faults out.")
    cmd_prefix = _under_rig("cmd", "``hil/<rig>/cmd``: below it, the operator's commands.")
    cmd_all = _under_rig("cmd/**", "``hil/<rig>/cmd/**``: what the gateway's queryable serves.")
    alive = _under_rig("alive/gateway", "``hil/<rig>/alive/gateway``: the running gateway's liveliness token.")

    def cmd(self, name: str) -> str:
        """``hil/<rig>/cmd/<name>``; ``name`` obeys the same rule as the rig name."""
        check_key_chunk(name, "command name")
        return f"{self.cmd_prefix}/{name}"


def check_key_chunk(value: object, what: str) -> None:
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what}: must be a non-empty string, got {value!r}")
    bad = sorted(_FORBIDDEN_IN_RIG.intersection(value))
    if bad:
        raise ValueError(f"{what}: {value!r} contains {' '.join(bad)}: not allowed in a key chunk")
    if any(c.isspace() or not c.isprintable() for c in value):
        raise ValueError(f"{what}: {value!r} contains whitespace or control characters")
    if value.startswith("@"):
        raise ValueError(f"{what}: {value!r} starts with '@' (a Zenoh verbatim chunk)")
    try:
        zenoh.KeyExpr(f"hil/{value}")
    except zenoh.ZError as exc:
        raise ValueError(f"{what}: {value!r} is not a valid key expression chunk: {exc}") from None


# --------------------------------------------------------------------------- payloads
def encode_json(obj: Any) -> bytes:
    """Compact UTF-8 JSON. Raises ValueError for NaN/inf (not JSON) or an object
    that JSON cannot carry, or one bigger than :data:`MAX_PAYLOAD_BYTES`."""
    try:
        data = json.dumps(obj, separators=(",", ":"), allow_nan=False, ensure_ascii=False).encode()
    except (TypeError, ValueError, RecursionError) as exc:
        raise ValueError(f"not encodable as JSON: {exc}") from None
    if len(data) > MAX_PAYLOAD_BYTES:
        raise ValueError(f"payload of {len(data)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return data


def _reject_constant(name: str) -> Any:
    raise ValueError(f"{name} is not JSON")


#: encodings a command may arrive with besides JSON: unset (what a plain ``session.get(key,
#: payload=...)`` sends) and ``text/plain``; the payload must still parse as a JSON object
LENIENT_ENCODINGS = ("", "zenoh/bytes", "text/plain")


def _encoding_ok(enc: str, lenient: bool) -> bool:
    base = enc.split(";", 1)[0]
    return base == JSON_ENCODING or (lenient and base in LENIENT_ENCODINGS)


def decode_json(payload: bytes, encoding: str, *, lenient: bool = False) -> dict[str, Any]:
    """The JSON object in ``payload`` (bytes) sent with encoding ``encoding`` (its
    string form, e.g. ``str(sample.encoding)``).

    Raises ValueError, and nothing else, if the encoding is not ``application/json``
    (a ``;schema`` suffix is allowed), the payload exceeds :data:`MAX_PAYLOAD_BYTES`,
    is not UTF-8 JSON (NaN/Infinity included), nests too deep, or is not an object.
    With ``lenient`` (commands: be liberal in what you accept) an unset encoding
    (``zenoh/bytes``) or ``text/plain`` is accepted too, when the payload parses as a
    JSON object; any other encoding is refused with the reason.
    """
    try:
        enc = str(encoding)
        if not _encoding_ok(enc, lenient):
            allowed = JSON_ENCODING + (" (or unset, or text/plain)" if lenient else "")
            raise ValueError(f"encoding {enc!r} is not {allowed}")
        size = len(payload)
        if size > MAX_PAYLOAD_BYTES:
            raise ValueError(f"payload of {size} bytes exceeds {MAX_PAYLOAD_BYTES}")
        obj = json.loads(bytes(payload).decode("utf-8"), parse_constant=_reject_constant)
    except ValueError as exc:  # includes JSONDecodeError and UnicodeDecodeError
        raise ValueError(str(exc)) from None
    except (RecursionError, TypeError, MemoryError) as exc:
        raise ValueError(f"invalid JSON payload: {type(exc).__name__}: {exc}") from None
    if not isinstance(obj, dict):
        raise ValueError(f"JSON payload is a {type(obj).__name__}, not an object")
    return obj


# --------------------------------------------------------------------------- publisher
class Publisher:
    """A Zenoh publisher on ``key`` whose :meth:`put` never blocks the caller.

    ``put(obj)`` appends a shallow copy of ``obj`` (a JSON-able mapping) to a bounded
    queue of ``queue_size`` items; when full the oldest item is dropped and counted in
    ``dropped``. A background thread encodes (:func:`encode_json`) and publishes each
    item with encoding ``application/json``; items that cannot be encoded or sent are
    counted in ``errors`` (``last_error`` keeps the reason). Nested containers are not
    copied: do not mutate them after ``put``.

    Used for ``state`` (telemetry) and ``health``. ``express=True`` sends without
    batching (lower latency, more packets). ``start=False`` leaves the thread
    unstarted until :meth:`start` (items queue up and drop meanwhile).

    Congestion control is BLOCK by default: only the background thread ever waits
    for a full Zenoh transmit queue, and every loss is then one counted here. (With
    Zenoh's default, DROP, the transport silently drops samples when its queue is
    full, e.g. a small sample right behind a large one.)
    """

    def __init__(self, session: zenoh.Session, key: str, *, queue_size: int = 64,
                 express: bool = False, start: bool = True,
                 congestion_control: zenoh.CongestionControl = zenoh.CongestionControl.BLOCK) -> None:
        if queue_size < 1:
            raise ValueError(f"queue_size: {queue_size} must be >= 1")
        self.key = key
        self._pub = session.declare_publisher(key, encoding=_ENCODING, express=express,
                                              congestion_control=congestion_control)
        self._queue: collections.deque[Any] = collections.deque(maxlen=queue_size)
        self._cond = threading.Condition()
        self._closing = False
        self.sent = 0
        self.dropped = 0
        self.errors = 0
        self.last_error: str | None = None
        self._thread = threading.Thread(target=self._run, name=f"zenoh-pub {key}", daemon=True)
        if start:
            self._thread.start()

    def start(self) -> None:
        """Start the publishing thread (only needed with ``start=False``)."""
        with self._cond:
            if self._thread.ident is None and not self._closing:
                self._thread.start()

    @property
    def matching(self) -> bool:
        """True when Zenoh knows of at least one subscriber matching the key."""
        try:
            return bool(self._pub.matching_status.matching)
        except zenoh.ZError:
            return False

    @property
    def pending(self) -> int:
        """Items queued and not yet taken by the publishing thread."""
        return len(self._queue)

    def put(self, obj: Mapping[str, Any] | bytes) -> None:
        """Queue ``obj`` for publication; never blocks, never raises for a full queue.
        ``bytes`` are taken as already encoded JSON (:func:`encode_json`): the caller then
        pays for the encoding, in its own thread, instead of this one (the control
        loop does so in the idle part of its period, so that no other thread of the
        process holds the interpreter for the length of a JSON encoding when a
        deadline comes)."""
        item = dict(obj) if isinstance(obj, Mapping) else obj
        with self._cond:
            if self._closing:
                self.dropped += 1
                return
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1  # deque(maxlen) drops the oldest on append
            self._queue.append(item)
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if not self._queue:
                    return
                item = self._queue.popleft()
            try:
                self._send(item if isinstance(item, bytes) else encode_json(item))
                self.sent += 1
            except (ValueError, zenoh.ZError) as exc:
                self.errors += 1
                self.last_error = str(exc)
            except Exception as exc:  # noqa: BLE001 - the thread must survive anything
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"

    def _send(self, payload: bytes) -> None:
        """Publish one encoded payload (the publisher carries the JSON encoding)."""
        self._pub.put(payload)

    def close(self, timeout_s: float = 1.0) -> None:
        """Publish what is queued for at most ``timeout_s`` seconds, then undeclare.
        Returns within about ``timeout_s``; a thread still stuck is left (daemon)."""
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        if self._thread.is_alive():
            self._thread.join(timeout_s)
        with self._cond:
            self.dropped += len(self._queue)
            self._queue.clear()
        try:
            self._pub.undeclare()
        except zenoh.ZError:
            pass  # session already closed

    def __enter__(self) -> Publisher:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# --------------------------------------------------------------------------- subscriber
@dataclass(frozen=True)
class SampleInfo:
    """What a subscriber callback learns about a sample besides its payload.

    ``zenoh_time_s``: the Zenoh timestamp (UNIX time, s) if the sample carries one
    (routers stamp samples), else None. ``rx_monotonic_s``: ``time.monotonic()`` on
    arrival, s. ``size_bytes``: payload length."""

    key: str
    encoding: str
    size_bytes: int
    zenoh_time_s: float | None
    rx_monotonic_s: float


class _Declared:
    """What a subscriber-like object shares: ``close()`` undeclares its Zenoh subscriber
    (``_sub``; an error from a closed session is ignored), and it is a context manager."""

    _sub: Any

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class Subscriber(_Declared):
    """A Zenoh subscriber on ``key`` calling ``callback(payload: dict, info: SampleInfo)``
    for every valid JSON-object sample (see :func:`decode_json`).

    Nothing is ever raised into Zenoh's thread: invalid samples (wrong encoding,
    invalid JSON, not an object, too big, delete samples) are counted in ``rejected``
    with ``last_reject_reason``; exceptions from ``callback`` are counted in
    ``callback_errors`` with ``last_callback_error``. ``received`` counts valid samples.
    The callback runs in one Zenoh-owned Python thread, in arrival order: keep it short.
    """

    def __init__(self, session: zenoh.Session, key: str,
                 callback: Callable[[dict[str, Any], SampleInfo], Any]) -> None:
        self.key = key
        self._callback = callback
        self._lock = threading.Lock()
        self.received = 0
        self.rejected = 0
        self.last_reject_reason: str | None = None
        self.callback_errors = 0
        self.last_callback_error: str | None = None
        self._sub = session.declare_subscriber(key, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        try:
            rx = time.monotonic()
            if sample.kind != zenoh.SampleKind.PUT:
                raise ValueError(f"{sample.kind} sample, not a put")
            zbytes = sample.payload
            size = len(zbytes)
            if size > MAX_PAYLOAD_BYTES:  # refuse before copying it out of Zenoh
                raise ValueError(f"payload of {size} bytes exceeds {MAX_PAYLOAD_BYTES}")
            encoding = str(sample.encoding)
            payload = decode_json(zbytes.to_bytes(), encoding)
            ts = sample.timestamp
            info = SampleInfo(key=str(sample.key_expr), encoding=encoding, size_bytes=size,
                              zenoh_time_s=ts.get_time_as_ntp64().as_secs_f64() if ts is not None else None,
                              rx_monotonic_s=rx)
        except Exception as exc:  # noqa: BLE001 - never into Zenoh's thread
            with self._lock:
                self.rejected += 1
                self.last_reject_reason = str(exc)
            return
        with self._lock:
            self.received += 1
        try:
            self._callback(payload, info)
        except Exception as exc:  # noqa: BLE001
            with self._lock:
                self.callback_errors += 1
                self.last_callback_error = f"{type(exc).__name__}: {exc}"


# --------------------------------------------------------------------------- liveliness
def declare_alive(session: zenoh.Session, keys: Keys) -> zenoh.LivelinessToken:
    """Declare the gateway's liveliness token ``hil/<rig>/alive/gateway``.

    Keep the returned token referenced for as long as the gateway runs: Zenoh
    undeclares a token when it is garbage collected. Undeclare it
    (``token.undeclare()``) on an orderly stop; closing the session or the process
    dying removes it too. Measured on loopback: a watcher through the router
    sees a SIGKILLed gateway gone within milliseconds (the kernel closes its socket);
    a hung process (SIGSTOP, a frozen host) only after the transport lease, 10 s by
    default. A Python-level hang with Zenoh's threads still running is not seen at all:
    that is the health heartbeat's job.
    """
    return session.liveliness().declare_token(keys.alive)


class AliveWatch(_Declared):
    """Calls ``on_change(alive: bool)`` when the gateway's token appears or disappears.

    ``alive`` starts False and is not reported until the token is first seen; a token
    already present when the watch starts is reported (history). Only changes are
    reported. Exceptions from ``on_change`` are counted in ``callback_errors``."""

    def __init__(self, session: zenoh.Session, keys: Keys, on_change: Callable[[bool], Any]) -> None:
        self._on_change = on_change
        self._lock = threading.Lock()
        self.alive = False
        self.callback_errors = 0
        self._sub = session.liveliness().declare_subscriber(keys.alive, self._on_sample, history=True)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        alive = sample.kind == zenoh.SampleKind.PUT
        with self._lock:
            if alive == self.alive:
                return
            self.alive = alive
        try:
            self._on_change(alive)
        except Exception:  # noqa: BLE001
            with self._lock:
                self.callback_errors += 1



def watch_alive(session: zenoh.Session, keys: Keys, on_change: Callable[[bool], Any]) -> AliveWatch:
    """Start an :class:`AliveWatch` on the rig's gateway token; ``close()`` it when done."""
    return AliveWatch(session, keys, on_change)
