"""A virtual-bus client's lines before raw mode: opening a channel, and the one-shot requests
(``stats``, ``probe``, ``fault``) whose JSON answer closes the connection once it is out.

Called by :mod:`simulated_bus.vbus_server` for each complete line of a client that has not
opened a channel yet; the requests' answers come from the server (``requests``).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import Any

from simulated_bus.vbus_fanout import ST_OPEN, Channel, Client, Fanout
from simulated_bus.vbus_protocol import ECHO, OK, error_line, json_answer, json_request, split_segment

__all__ = ["on_handshake_line", "probe_request"]


def on_handshake_line(c: Client, p: bytes, channels: Mapping[bytes, Channel], out: Fanout,
                      requests: Mapping[bytes, Callable[[bytes], dict[str, Any]]]) -> None:
    """One handshake line ``p`` of client ``c``: ``< open ch >`` (``< ok >``, or an error naming
    the channel), ``< echo >``, or a request of ``requests`` (``stats`` takes no argument, the
    others a JSON object); anything else is counted malformed and answered with an error."""
    toks, bad = split_segment(p)
    c.malformed += bad
    if toks is None:
        return
    cmd = toks[0]
    if cmd == b"open" and len(toks) == 2:
        ch = channels.get(toks[1])
        if ch is None:
            c.malformed += 1
            out.reply(c, error_line(b"unknown channel " + toks[1][:64]))
            return
        c.channel = ch
        c.state = ST_OPEN
        out.reply(c, OK)
    elif cmd == b"echo" and len(toks) == 1:
        out.reply(c, ECHO)
    elif cmd in requests and (len(toks) == 1) == (cmd == b"stats"):
        out.reply(c, json_answer(requests[cmd](p)))
        c.close_after_flush = True       # closed once the answer is out
        c.lines.clear()
        out.flush(c)
    else:
        c.malformed += 1
        out.reply(c, error_line(b"unknown command"))


def probe_request(p: bytes, channels: Mapping[bytes, Channel]) -> dict[str, Any]:
    """``< probe {"channel", "sync_id", "rpdo_ids", "sync_duration_s", "durations_s"} >``: the
    SYNC -> first RPDO latency of that channel from the bus's own stamps, for every frame
    delivered from now on (:class:`devices.busload.SyncToRpdo`); the server's ``stats()``
    reports it under ``probes``. A listener that would read every frame for it is not needed."""
    from devices.busload import SyncToRpdo

    try:
        obj = json_request(p, b"probe")
        ch = channels.get(str(obj["channel"]).encode())
        if ch is None:
            return {"ok": False, "error": f"probe: unknown channel {obj['channel']!r}"}
        ch.probe = SyncToRpdo(int(obj["sync_id"]), [int(x) for x in obj["rpdo_ids"]],
                              float(obj.get("sync_duration_s", 0.0)),
                              durations_s={int(k): float(v) for k, v in obj.get("durations_s", {}).items()})
    except (ValueError, UnicodeDecodeError, TypeError, KeyError, AttributeError) as exc:
        return {"ok": False, "error": f"probe: {exc}"}
    return {"ok": True, "channel": ch.name}
