"""The operator's view in a browser (``hil dashboard``), and the Foxglove bridge beside it.

    hub.py      what the page shows: decimated series, status, refusals (no HTTP)
    server.py   the HTTP server (standard library) with Server-Sent Events and command posts
    static/     the page, its canvas strip charts and its style (package data; no CDN)
"""

from __future__ import annotations

from hil.tools.dashboard.hub import GONE_BUDGET_S, DashboardHub, Limits, predict_refusals
from hil.tools.dashboard.server import DashboardServer, check_host

__all__ = ["GONE_BUDGET_S", "DashboardHub", "DashboardServer", "Limits", "check_host", "limits_from_config",
           "predict_refusals", "run_dashboard"]


def limits_from_config(cfg, rig=None) -> Limits:
    """:class:`Limits` from a loaded :class:`hil.core.params.Config` and optionally a
    :class:`devices.config.RigConfig` (for the bus-load estimate)."""
    bits = rate = 0
    if rig is not None:
        from devices.busload import cycle_budget

        b = cycle_budget(rig)
        bits, rate = b.bits_per_cycle, b.bitrate
    m = cfg.manipulator
    return Limits(q_min=tuple(m.q_min), q_max=tuple(m.q_max), limit_margin=tuple(cfg.loop.limit_margin),
                  mru_stale_s=float(cfg.mru.stale_s), bus_bits_per_cycle=int(bits), bus_bitrate=int(rate))


def run_dashboard(session, rig_name: str, *, host: str = "127.0.0.1", port: int = 8080, limits: Limits | None = None,
                  foxglove_port: int | None = None, duration_s: float | None = None,
                  allow_non_loopback: bool = False, out=None) -> int:
    """``hil dashboard``: serve until SIGINT/SIGTERM (or ``duration_s``); prints the URL(s)."""
    import signal
    import sys
    import threading

    from hil.link import zenoh_link as zl
    out = out or sys.stderr
    keys = zl.Keys(rig_name)
    stop = threading.Event()
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, lambda *_: stop.set())
    dash = DashboardServer(session, keys, host=host, port=port, limits=limits,
                           allow_non_loopback=allow_non_loopback).start()
    bridge = None
    try:
        print(f"hil dashboard: {dash.url} (hil/{rig_name}/...); Ctrl-C stops", file=out, flush=True)
        if foxglove_port is not None:
            from hil.tools.foxglove_bridge import FoxgloveBridge

            bridge = FoxgloveBridge(session, keys, port=foxglove_port)
            print(f"hil dashboard: foxglove {bridge.url} (Foxglove / PlotJuggler: Foxglove WebSocket)",
                  file=out, flush=True)
        stop.wait(duration_s)
    finally:
        if bridge is not None:
            bridge.close()
        dash.close()
    return 0
