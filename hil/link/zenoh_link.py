"""The gateway's Zenoh layer: keys, session configuration, JSON payloads, a
non-blocking publisher, a validating subscriber, liveliness. Commands with replies (the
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

Embedded default topology: everything on one machine. One session in ``router``
mode listens on ``tcp/127.0.0.1:7447``; every other session is a ``client`` that
connects to it. Multicast scouting is always off. A JSON5 Zenoh config file can be
given instead for a lab network (:func:`make_config`).
"""

from __future__ import annotations

import collections
import ipaddress
import json
import socket
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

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

DEFAULT_PORT = 7447
"""TCP port of the embedded router on 127.0.0.1."""
MAX_PAYLOAD_BYTES = 64 * 1024
"""Largest accepted payload, bytes. Anything bigger is refused before parsing."""
JSON_ENCODING = "application/json"
_ENCODING = zenoh.Encoding.APPLICATION_JSON
_FORBIDDEN_IN_RIG = set("/*$#?")
_LOCAL_PROTOCOLS = {"unixsock-stream", "unixpipe", "vsock", "serial"}


# --------------------------------------------------------------------------- keys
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

    @property
    def mru(self) -> str:
        return f"{self.prefix}/mru"

    @property
    def state(self) -> str:
        return f"{self.prefix}/state"

    @property
    def health(self) -> str:
        return f"{self.prefix}/health"

    @property
    def cmd_prefix(self) -> str:
        return f"{self.prefix}/cmd"

    @property
    def cmd_all(self) -> str:
        """``hil/<rig>/cmd/**``: what the gateway's queryable serves."""
        return f"{self.cmd_prefix}/**"

    def cmd(self, name: str) -> str:
        """``hil/<rig>/cmd/<name>``; ``name`` obeys the same rule as the rig name."""
        check_key_chunk(name, "command name")
        return f"{self.cmd_prefix}/{name}"

    @property
    def alive(self) -> str:
        return f"{self.prefix}/alive/gateway"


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


# --------------------------------------------------------------------------- config
def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free on ``host`` a moment ago (for tests; racy by nature)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


def make_config(mode: str | None = None, listen: Iterable[str] | None = None,
                connect: Iterable[str] | None = None, config_file: str | Path | None = None, *,
                port: int = DEFAULT_PORT, allow_non_loopback: bool = False) -> zenoh.Config:
    """A checked :class:`zenoh.Config`.

    Without ``config_file`` (the embedded default, one machine): ``mode`` is
    ``"client"`` unless given, multicast scouting is off, and endpoints default by mode:

    - ``router``: listens on ``tcp/127.0.0.1:<port>``, connects nowhere;
    - ``client``: listens nowhere (a client cannot), connects to ``tcp/127.0.0.1:<port>``;
    - ``peer``: listens on ``tcp/127.0.0.1:0`` (an ephemeral port), connects to
      ``tcp/127.0.0.1:<port>``, gossip on so peers meeting at one node find each other.

    ``listen`` / ``connect`` replace those defaults (lists of Zenoh endpoints such as
    ``tcp/127.0.0.1:7447``; ``[]`` for none).

    With ``config_file`` (JSON5/YAML Zenoh config, e.g. lab routers and TLS) the file
    is used as it is; ``mode``, ``listen`` and ``connect`` must then be left out.

    Either way the result is refused with a ValueError naming the field if it turns
    multicast scouting on (unset counts as on: that is Zenoh's default) or listens
    anywhere but loopback (``0.0.0.0``, ``[::]``, a LAN address, a host name), unless
    ``allow_non_loopback=True``. Connect endpoints are not restricted.
    """
    if config_file is not None:
        if mode is not None or listen is not None or connect is not None:
            raise ValueError("make_config: give either config_file or mode/listen/connect, not both")
        try:
            cfg = zenoh.Config.from_file(str(config_file))
        except zenoh.ZError as exc:
            raise ValueError(f"{config_file}: not a valid Zenoh config: {exc}") from None
        check_config(cfg, allow_non_loopback=allow_non_loopback)
        return cfg

    mode = "client" if mode is None else mode
    if mode not in ("peer", "client", "router"):
        raise ValueError(f"mode: {mode!r} must be 'peer', 'client' or 'router'")
    if not isinstance(port, int) or not 0 < port < 65536:
        raise ValueError(f"port: {port!r} must be an int in 1..65535")
    local = f"tcp/127.0.0.1:{port}"
    default_listen = {"router": [local], "client": [], "peer": ["tcp/127.0.0.1:0"]}[mode]
    default_connect = [] if mode == "router" else [local]
    listen_eps = _endpoint_list(listen, default_listen, "listen/endpoints")
    connect_eps = _endpoint_list(connect, default_connect, "connect/endpoints")
    if mode == "client" and listen_eps:
        raise ValueError("listen/endpoints: a client does not listen; use mode 'peer' or 'router'")

    cfg = zenoh.Config()
    for key, value in (("mode", mode), ("listen/endpoints", listen_eps), ("connect/endpoints", connect_eps),
                       ("scouting/multicast/enabled", False), ("scouting/gossip/enabled", mode != "client")):
        try:
            cfg.insert_json5(key, json.dumps(value))
        except zenoh.ZError as exc:
            raise ValueError(f"{key}: {value!r} refused by zenoh: {exc}") from None
    check_config(cfg, allow_non_loopback=allow_non_loopback)
    return cfg


def _endpoint_list(value: Iterable[str] | None, default: list[str], field: str) -> list[str]:
    if value is None:
        return list(default)
    if isinstance(value, str):
        raise ValueError(f"{field}: expected a list of endpoints, got the string {value!r}")
    out = list(value)
    for ep in out:
        if not isinstance(ep, str) or "/" not in ep:
            raise ValueError(f"{field}: {ep!r} is not an endpoint like 'tcp/127.0.0.1:7447'")
    return out


def check_config(cfg: zenoh.Config, *, allow_non_loopback: bool = False) -> None:
    """Raise ValueError naming the field if ``cfg`` enables multicast scouting or
    listens on a non-loopback address (in the mode it will run in), unless allowed."""
    if allow_non_loopback:
        return
    multicast = json.loads(cfg.get_json("scouting/multicast/enabled"))
    if multicast is not False:
        state = "unset (Zenoh's default is on)" if multicast is None else repr(multicast)
        raise ValueError(f"scouting/multicast/enabled: {state}; set it to false, "
                         "or pass allow_non_loopback=True")
    mode = json.loads(cfg.get_json("mode")) or "peer"
    endpoints = json.loads(cfg.get_json("listen/endpoints"))
    if isinstance(endpoints, dict):  # a mode-dependent value: {"router": [...], "peer": [...]}
        endpoints = endpoints.get(mode) or []
    if isinstance(endpoints, str):
        endpoints = [endpoints]
    for ep in endpoints:
        if not _is_loopback_endpoint(ep):
            raise ValueError(f"listen/endpoints: {ep!r} is not a loopback address (mode {mode}); "
                             "listen on tcp/127.0.0.1:PORT, or pass allow_non_loopback=True")


def _is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``proto/127.x.x.x:port``, ``proto/[::1]:port``, ``proto/localhost:port``
    and local-only transports (unix sockets, pipes, vsock, serial)."""
    proto, _, address = endpoint.partition("/")
    if proto in _LOCAL_PROTOCOLS:
        return True
    address = address.split("#", 1)[0].split("?", 1)[0]
    if address.startswith("["):
        host = address[1:].split("]", 1)[0]
    else:
        host = address.rsplit(":", 1)[0]
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # another host name: may resolve to anything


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


class Subscriber:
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

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass

    def __enter__(self) -> Subscriber:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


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


class AliveWatch:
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

    def close(self) -> None:
        try:
            self._sub.undeclare()
        except zenoh.ZError:
            pass

    def __enter__(self) -> AliveWatch:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def watch_alive(session: zenoh.Session, keys: Keys, on_change: Callable[[bool], Any]) -> AliveWatch:
    """Start an :class:`AliveWatch` on the rig's gateway token; ``close()`` it when done."""
    return AliveWatch(session, keys, on_change)
