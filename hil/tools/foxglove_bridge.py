"""The telemetry live on the Foxglove WebSocket protocol (``hil dashboard --foxglove``).

Foxglove (app or Studio) and PlotJuggler (its "Foxglove WebSocket" streamer) connect
to ``ws://127.0.0.1:8765`` and plot any field. The server is the ``foxglove-sdk``
package's (PyPI ``foxglove-sdk``, subprotocol ``foxglove.sdk.v1``), in a context of
its own so nothing else this process logs reaches it.

Channels: one per Zenoh key, topic = the key (``hil/<rig>/state``, ``mru``,
``health``, ``tracker``), message encoding ``json`` with the JSON schemas of
:mod:`hil.link.telemetry_schemas` (the same channels and schemas as the MCAP
recordings). Each message is the sample's JSON object as it came over Zenoh; its
log time is the sample's ``t_s`` (ns since the UNIX epoch), else the receive time.

The server listens on 127.0.0.1 only.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from typing import Any

from hil.core.values import is_number
from hil.link import zenoh_link as zl
from hil.link.telemetry_schemas import CHANNEL_KINDS, SCHEMAS, topic

__all__ = ["DEFAULT_FOXGLOVE_PORT", "FoxgloveBridge", "foxglove_available"]

log = logging.getLogger(__name__)

DEFAULT_FOXGLOVE_PORT = 8765
"""Foxglove's and PlotJuggler's default WebSocket port."""
HOST = "127.0.0.1"


def foxglove_available() -> str | None:
    """None if ``foxglove-sdk`` can be imported, else the one-line reason."""
    try:
        import foxglove  # noqa: F401
    except ImportError as exc:
        return (f"the Foxglove bridge needs the foxglove-sdk package ({exc}); "
                "pip install -e '.[dashboard]'")
    return None


class FoxgloveBridge:
    """Zenoh subscribers on the rig's telemetry keys -> Foxglove channels on a WebSocket
    server at ``ws://127.0.0.1:<port>`` (``port=0``: any free port; see :attr:`port`).

    Counters: ``forwarded`` (messages logged, per kind), ``errors`` (with ``last_error``).
    """

    def __init__(self, session, keys: zl.Keys, port: int = DEFAULT_FOXGLOVE_PORT, name: str | None = None) -> None:
        reason = foxglove_available()
        if reason is not None:
            raise RuntimeError(reason)
        import foxglove

        self.keys = keys
        self._lock = threading.Lock()
        self.forwarded: dict[str, int] = {k: 0 for k in CHANNEL_KINDS}
        self.errors = 0
        self.last_error: str | None = None
        self._ctx = foxglove.Context()
        self.channels = {kind: foxglove.Channel(topic(keys.prefix, kind), schema=SCHEMAS[kind], context=self._ctx,
                                                metadata={"units": "SI, in the field names"})
                         for kind in CHANNEL_KINDS}
        self.server = foxglove.start_server(name=name or f"heave-hil {keys.rig}", host=HOST, port=port,
                                            context=self._ctx)
        p = self.server.port
        self.port = int(p() if callable(p) else p)
        self._subs = [zl.Subscriber(session, topic(keys.prefix, kind), self._forwarder(kind)) for kind in CHANNEL_KINDS]
        log.info("foxglove bridge on ws://%s:%d", HOST, self.port)

    @property
    def url(self) -> str:
        return f"ws://{HOST}:{self.port}"

    def _forwarder(self, kind: str):
        ch = self.channels[kind]

        def forward(d: dict[str, Any], info: zl.SampleInfo) -> None:
            t = d.get("t_s")
            t_ns = int(t * 1e9) if is_number(t) and t > 0 \
                else time.time_ns()
            try:
                ch.log(json.dumps(d).encode("utf-8"), log_time=t_ns)
            except Exception as exc:  # noqa: BLE001 - counted, never into Zenoh's thread
                with self._lock:
                    self.errors += 1
                    self.last_error = f"{type(exc).__name__}: {exc}"
                return
            with self._lock:
                self.forwarded[kind] += 1

        return forward

    def close(self) -> None:
        for s in self._subs:
            s.close()
        try:
            self.server.stop()
        except Exception as exc:  # noqa: BLE001 - closing anyway
            log.warning("foxglove bridge: stop: %s", exc)

    def __enter__(self) -> FoxgloveBridge:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
