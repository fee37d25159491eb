"""The demo's MRU feed (``hil demo --mru-format F``): the platform's motion on Zenoh as usual, or as a
real MRU's stream in format F, ``hil platform --format F --udp`` -> UDP on 127.0.0.1 -> ``hil
mru-bridge`` -> ``hil/<rig>/mru`` -> the gateway; and what the summary says of it.
"""

from __future__ import annotations

import contextlib
import json

from hil.link.mru_input import free_udp_port
from simulated_bus.proc import ChildProcess
from simulated_bus.processes import Loopback

__all__ = ["mru_feed_line", "mru_feed_summary", "start_mru_feed"]


def start_mru_feed(stack: contextlib.ExitStack, procs: Loopback, epoch_s: float,
                   mru_format: str | None) -> ChildProcess | None:
    """Start the platform (and, with ``mru_format``, the bridge before it, so that it listens when the
    first datagram comes); both stopped by ``stack``. Returns the bridge's process, or None."""
    if mru_format is None:
        stack.enter_context(procs.platform(epoch_s).run())
        return None
    udp = f"127.0.0.1:{free_udp_port()}"
    bridge = stack.enter_context(procs.mru_bridge(mru_format, udp).run())
    stack.enter_context(procs.platform(epoch_s, "--format", mru_format, "--udp", udp).run())
    return bridge


def mru_feed_summary(mru_format: str | None, bridge: ChildProcess | None, gateway_stats: dict | None) -> dict:
    """The summary's MRU feed: its format (None: the platform on Zenoh), the bridge's exit counters
    (``hil mru-bridge --json``: published, rejected by reason...) and the source the gateway locked on."""
    out: dict = {"mru_format": mru_format,
                 "mru_source": ((gateway_stats or {}).get("mru") or {}).get("source")}
    if bridge is not None:
        out["mru_bridge"] = None
        for line in reversed(bridge.lines):
            if line.startswith("{"):
                with contextlib.suppress(ValueError):
                    out["mru_bridge"] = json.loads(line)
                    break
    return out


def mru_feed_line(s: dict) -> str | None:
    """The summary's line about the feed when it came through the bridge, else None."""
    if not s.get("mru_format"):
        return None
    b = s.get("mru_bridge") or {}
    return (f"MRU feed               {s['mru_format']} over UDP through hil mru-bridge: {b.get('published', '?')} "
            f"published, rejected {b.get('rejected') or 'none'}; the gateway locked on {s.get('mru_source')}")
