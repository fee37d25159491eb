"""Statistics of the virtual bus: connection totals, per-channel snapshots, the rates and
load over a recent window, the report :meth:`VirtualBusServer.stats` returns, and its
one-line text form.

Per channel: frames and bits in total and per second over the last second (by default),
and the load in % of the nominal bitrate with worst-case bit stuffing
(:func:`devices.busload.frame_bits`). Rates come from snapshots of the running totals
taken every :data:`SNAPSHOT_S` by the server's loop; :data:`SNAPSHOT_KEEP` of them bound the
window to 10 s.

The owner holds its lock around :meth:`BusStats.snapshot`, :meth:`BusStats.client_closed`,
:meth:`BusStats.channels` and :meth:`BusStats.load_last_second`, which read what its loop
thread writes.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable
from typing import Any

from simulated_bus.vbus_fanout import Channel, Client

__all__ = ["CLOSED_KEEP", "SNAPSHOT_KEEP", "SNAPSHOT_S", "BusStats", "channel_figures", "format_stats"]

SNAPSHOT_S = 0.25        # statistics snapshot period
SNAPSHOT_KEEP = 41       # 10 s of snapshots
CLOSED_KEEP = 64         # closed clients whose final counters stats() still reports


class BusStats:
    """The bus's counters beyond each channel's and client's own, and the rate snapshots.

    ``t0_s`` is the monotonic start time (uptime and the means since start count from it).
    """

    def __init__(self, t0_s: float) -> None:
        self.t0_s = t0_s
        self.accepted = 0
        self.disconnects = 0
        self.rejected = 0
        self.malformed_closed = 0          # malformed / drops of clients already gone
        self.drops_closed = 0
        self.closed_info: deque[dict[str, Any]] = deque(maxlen=CLOSED_KEEP)
        self._snaps: dict[str, deque[tuple[float, int, int]]] = {}   # channel -> (t, frames, bits)

    def restart(self, t0_s: float, channels: Iterable[str]) -> None:
        """Count uptime from ``t0_s`` and start every channel's snapshots at zero there."""
        self.t0_s = t0_s
        self._snaps = {name: deque([(t0_s, 0, 0)], maxlen=SNAPSHOT_KEEP) for name in channels}

    def snapshot(self, now: float, channels: Iterable[Channel]) -> None:
        """Record every channel's running totals at monotonic ``now``."""
        for ch in channels:
            self._snaps[ch.name].append((now, ch.frames, ch.bits))

    def client_closed(self, c: Client) -> None:
        """Keep the counters of a client that is gone (its final line, if it had opened a channel)."""
        self.malformed_closed += c.malformed
        self.drops_closed += c.drops
        if c.channel is not None:
            info = c.info()
            info["state"] = "closed"
            info["queued"] = 0
            self.closed_info.append(info)

    def load_last_second(self, now: float, channels: Iterable[Channel], bitrate: int) -> dict[str, float]:
        """Each channel's load over about the last second, as a fraction of ``bitrate``."""
        load = {}
        for ch in channels:
            snaps = self._snaps[ch.name]
            t_ref, _, b_ref = snaps[0]
            for t, _f, b in snaps:
                if t <= now - 1.0:
                    t_ref, b_ref = t, b
            load[ch.name] = (ch.bits - b_ref) / max(now - t_ref, 1e-9) / bitrate
        return load

    def channels(self, now: float, window_s: float, channels: Iterable[Channel], bitrate: int) -> dict[str, Any]:
        """Per channel: totals, rates and load over the last ``window_s`` and since start."""
        chans: dict[str, Any] = {}
        for ch in channels:
            frames, bits = ch.frames, ch.bits
            snaps = self._snaps[ch.name]
            t_ref, f_ref, b_ref = snaps[0]
            for t, f, b in snaps:
                if t <= now - window_s:
                    t_ref, f_ref, b_ref = t, f, b
                else:
                    break
            dt = max(now - t_ref, 1e-9)
            bits_s = (bits - b_ref) / dt
            up = max(now - self.t0_s, 1e-9)
            chans[ch.name] = {
                "frames": frames, "bits": bits, "frames_ext": ch.frames_ext,
                "frames_s": round((frames - f_ref) / dt, 1), "bits_s": round(bits_s, 1),
                "load_pct": round(100.0 * bits_s / bitrate, 3),
                "mean_frames_s": round(frames / up, 1),
                "mean_load_pct": round(100.0 * bits / up / bitrate, 3),
                "clients": len(ch.clients),
            }
            if ch.wire is not None:
                chans[ch.name]["wire"] = ch.wire.stats()
        return chans

    def report(self, now: float, window_s: float, *, host: str, port: int, bitrate: int, wire_time: bool,
               queue_frames: int, chans: dict[str, Any], clients: list[dict[str, Any]],
               closed: list[dict[str, Any]], wire_drops: int, faults: dict[str, Any]) -> dict[str, Any]:
        """The whole report (see :meth:`VirtualBusServer.stats`) from its parts: ``chans`` from
        :meth:`channels`, ``clients`` the open connections' :meth:`Client.info`, ``closed``
        the kept lines of closed ones, ``wire_drops`` the frames the wires dropped."""
        return {
            "host": host, "port": port, "bitrate": bitrate, "wire_time": wire_time,
            "uptime_s": round(now - self.t0_s, 3), "window_s": window_s,
            "queue_frames": queue_frames, "channels": chans, "clients": clients,
            "accepted": self.accepted, "disconnects": self.disconnects, "rejected": self.rejected,
            "malformed": self.malformed_closed + sum(c["malformed"] for c in clients),
            "drops": self.drops_closed + sum(c["drops"] for c in clients) + wire_drops,
            "closed_clients": closed,
            "faults": faults,
        }


def _percentiles(probe: Any) -> dict[str, Any]:
    """A probe's figures, read from another thread than the loop's (a deque changing under the
    copy is read again)."""
    for _ in range(5):
        try:
            return probe.percentiles_us()
        except RuntimeError:
            continue
    return {}


def channel_figures(channels: Iterable[Channel]) -> dict[str, Any]:
    """The report's ``probes`` (each channel's SYNC -> first RPDO figures, where a probe is
    set) and ``mailboxes`` (frames sent from transmit mailboxes, late, expired, waiting)."""
    channels = list(channels)
    return {"probes": {ch.name: _percentiles(ch.probe) for ch in channels if ch.probe is not None},
            "mailboxes": {ch.name: {"sent": ch.armed, "late": ch.late, "expired": ch.expired,
                                    "waiting": sum(len(b) for b in ch.mailboxes.values())} for ch in channels}}


def format_stats(st: dict[str, Any]) -> str:
    """One line of a :meth:`VirtualBusServer.stats` report, for ``--stats-interval`` and the exit."""
    rows = []
    for name, ch in st["channels"].items():
        rows.append(f"{name}: {ch['frames_s']:.0f} frames/s, {ch['bits_s'] / 1e3:.1f} kbit/s, "
                    f"load {ch['load_pct']:.1f} % of {st['bitrate'] / 1e3:g} kbit/s, "
                    f"{ch['clients']} clients, {ch['frames']} frames")
    rows.append(f"clients {len(st['clients'])}, drops {st['drops']}, malformed {st['malformed']}, "
                f"disconnects {st['disconnects']}")
    return "; ".join(rows)
