"""Operator commands over Zenoh: the gateway's queryable on ``hil/<rig>/cmd/**``
(:class:`CommandServer`, one JSON reply per query, a bounded queue, its own worker thread)
and the client side (:func:`send_command`). Keys and payload rules are :mod:`hil.link.zenoh_link`'s.
"""

from __future__ import annotations

import collections
import threading
from collections.abc import Callable, Mapping
from typing import Any

import zenoh

from hil.link.zenoh_link import MAX_PAYLOAD_BYTES, Keys, check_key_chunk, decode_json, encode_json

__all__ = ["CommandHandler", "CommandServer", "send_command"]

_ENCODING = zenoh.Encoding.APPLICATION_JSON

CommandHandler = Callable[[str, dict[str, Any]], dict[str, Any]]


class CommandServer:
    """The gateway's queryable on ``hil/<rig>/cmd/**``.

    Each query on ``hil/<rig>/cmd/<name>`` with a JSON-object payload (or none: ``{}``)
    becomes ``handler(name, args) -> dict`` with at least ``{"accepted": bool}``, sent
    back as the one JSON reply. Every query gets exactly one reply:

    - malformed (bad name, wrong encoding, invalid JSON, not an object, too big):
      ``{"accepted": false, "reason": ...}`` at once, from Zenoh's thread;
    - more than ``max_pending`` commands queued or running: ``{"accepted": false,
      "reason": "busy"}`` at once, so a flood never grows memory;
    - otherwise queued, and the handler runs in this server's own worker thread, one
      command at a time in arrival order (a slow handler never stalls Zenoh). A handler
      that raises or returns no ``{"accepted": bool, ...}`` dict gives a refusal naming why;
    - still queued at :meth:`close`: ``{"accepted": false, "reason": "shutting down"}``.

    Counters: ``received``, ``handled`` (passed to the handler), ``malformed``, ``busy``,
    ``handler_errors`` (raised, or returned no valid reply),
    ``reply_errors`` (a reply Zenoh could not send, e.g. the querier timed out).
    """

    def __init__(self, session: zenoh.Session, keys: Keys, handler: CommandHandler, *,
                 max_pending: int = 32) -> None:
        if max_pending < 1:
            raise ValueError(f"max_pending: {max_pending} must be >= 1")
        self.keys = keys
        self.max_pending = max_pending
        self._handler = handler
        self._cond = threading.Condition()
        self._queue: collections.deque[tuple[str, dict[str, Any], zenoh.Query]] = collections.deque()
        self._pending = 0  # queued + running
        self._closing = False
        self.received = self.handled = self.malformed = self.busy = 0
        self.handler_errors = self.reply_errors = 0
        self._thread = threading.Thread(target=self._run, name=f"zenoh-cmd {keys.rig}", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(keys.cmd_all, self._on_query)

    @property
    def pending(self) -> int:
        """Commands queued or running."""
        return self._pending

    def _on_query(self, query: zenoh.Query) -> None:
        try:
            with self._cond:
                self.received += 1
            try:
                name, args = self._parse(query)
            except ValueError as exc:
                with self._cond:
                    self.malformed += 1
                self._reply(query, {"accepted": False, "reason": str(exc)})
                return
            with self._cond:
                if not self._closing and self._pending < self.max_pending:
                    self._pending += 1
                    self._queue.append((name, args, query))
                    self._cond.notify()
                    return
                self.busy += 1
                reason = "shutting down" if self._closing else "busy"
            self._reply(query, {"accepted": False, "reason": reason})
        except Exception:  # noqa: BLE001 - never into Zenoh's thread
            with self._cond:
                self.reply_errors += 1

    def _parse(self, query: zenoh.Query) -> tuple[str, dict[str, Any]]:
        key = str(query.key_expr)
        prefix = self.keys.cmd_prefix + "/"
        name = key[len(prefix):] if key.startswith(prefix) else ""
        try:
            check_key_chunk(name, "command name")
        except ValueError as exc:
            raise ValueError(f"{exc} (query on {key!r})") from None
        zbytes = query.payload
        if zbytes is None or len(zbytes) == 0:
            return name, {}
        if len(zbytes) > MAX_PAYLOAD_BYTES:
            raise ValueError(f"payload of {len(zbytes)} bytes exceeds {MAX_PAYLOAD_BYTES}")
        encoding = query.encoding
        return name, decode_json(zbytes.to_bytes(), str(encoding) if encoding is not None else "", lenient=True)

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._queue and not self._closing:
                    self._cond.wait()
                if self._closing:
                    return
                name, args, query = self._queue.popleft()
            try:
                self._reply(query, self._handle(name, args))
            except Exception:  # noqa: BLE001 - the worker must survive anything
                with self._cond:
                    self.reply_errors += 1
            finally:
                with self._cond:
                    self._pending -= 1

    def _handle(self, name: str, args: dict[str, Any]) -> dict[str, Any]:
        with self._cond:
            self.handled += 1
        try:
            reply = self._handler(name, args)
        except Exception as exc:  # noqa: BLE001
            with self._cond:
                self.handler_errors += 1
            return {"accepted": False, "reason": f"handler error: {type(exc).__name__}: {exc}"}
        if not isinstance(reply, dict) or not isinstance(reply.get("accepted"), bool):
            with self._cond:
                self.handler_errors += 1
            return {"accepted": False, "reason": f"handler returned {reply!r}, not {{'accepted': bool, ...}}"}
        return reply

    def _reply(self, query: zenoh.Query, reply: dict[str, Any]) -> None:
        """Send ``reply`` as the query's one JSON reply, then release the query."""
        try:
            try:
                payload = encode_json(reply)
            except ValueError as exc:
                payload = encode_json({"accepted": False, "reason": f"reply not encodable: {exc}"})
            query.reply(query.key_expr, payload, encoding=_ENCODING)
        except zenoh.ZError:
            with self._cond:
                self.reply_errors += 1
        finally:
            try:
                query.drop()  # finalises the query: the querier's get() ends now
            except zenoh.ZError:
                pass

    def close(self, timeout_s: float = 2.0) -> None:
        """Stop taking queries, let the running command finish (at most ``timeout_s``),
        and refuse those still queued with "shutting down"."""
        try:
            self._queryable.undeclare()
        except zenoh.ZError:
            pass
        with self._cond:
            self._closing = True
            self._cond.notify_all()
        self._thread.join(timeout_s)
        with self._cond:
            left = list(self._queue)
            self._queue.clear()
        for _name, _args, query in left:
            self._reply(query, {"accepted": False, "reason": "shutting down"})
            with self._cond:
                self._pending -= 1

    def __enter__(self) -> CommandServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def send_command(session: zenoh.Session, keys: Keys, name: str, args: Mapping[str, Any] | None = None,
                 timeout_s: float = 2.0) -> dict[str, Any]:
    """Send command ``name`` with ``args`` (JSON object) to the rig's gateway and return
    its reply dict, e.g. ``{"accepted": True}`` or ``{"accepted": False, "reason": ...}``.

    Raises TimeoutError if no reply arrives within ``timeout_s`` seconds (also at once
    when Zenoh knows no queryable on the key), ValueError for a bad ``name``, ``args``
    that are not JSON, or a reply that is not a JSON object. If several gateways
    answer, the first reply wins. Blocks the caller for up to ``timeout_s``.
    """
    replies = session.get(keys.cmd(name), payload=encode_json(dict(args or {})), encoding=_ENCODING,
                          timeout=timeout_s)
    for reply in replies:  # ends when the query is finalised or times out
        ok = reply.ok
        if ok is not None:
            return decode_json(ok.payload.to_bytes(), str(ok.encoding))
        err = reply.err  # not sent by CommandServer; another queryable may
        data = err.payload.to_bytes() if err is not None else b""
        try:
            return decode_json(data, str(err.encoding) if err is not None else "")
        except ValueError:
            return {"accepted": False, "reason": "error reply: " + data.decode("utf-8", "replace")[:200]}
    raise TimeoutError(f"no reply to {keys.cmd(name)!r} within {timeout_s} s")
