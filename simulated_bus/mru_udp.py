"""The simulated platform's motion as a real MRU sends it: each sample in one of the formats of
:mod:`hil.link.mru_formats`, one UDP datagram a sample (``hil platform --format F --udp HOST:PORT``),
for ``hil mru-bridge`` to read as it reads a real unit.

The MRU sits at the ``[mru_bridge]`` monitoring point: the base frame's motion is carried back
over the lever arm (:func:`~hil.link.mru_formats.paper_frame.at_monitoring_point`), so that the
bridge, carrying it forward again, gives the gateway the motion the rig feels. The sender's time
(where the format carries one: KM Binary; PASHR's time of day) is the sample's motion time.
"""

from __future__ import annotations

import socket

from hil.core.mru_bridge_config import MruBridgeSettings
from hil.link.mru_formats import MruFormat
from hil.link.mru_formats.paper_frame import BaseMotion, at_monitoring_point

__all__ = ["MruUdpSender"]


class MruUdpSender:
    """Sends ``sender(sample)`` (the platform's MRU payload: t_s, heave_m, heave_rate_m_s,
    pitch_rad, pitch_rate_rad_s) as one datagram of ``fmt`` to ``host:port``. Counters: ``sent``,
    ``errors`` (a send the kernel refused, e.g. nobody listening yet on loopback)."""

    def __init__(self, fmt: MruFormat, host: str, port: int, settings: MruBridgeSettings) -> None:
        self.format = fmt
        self.address = (host, port)
        self.settings = settings
        self.sock = socket.socket(socket.AF_INET6 if ":" in host else socket.AF_INET, socket.SOCK_DGRAM)
        self.sent = 0
        self.errors = 0

    def encode(self, sample: dict) -> bytes:
        b = BaseMotion(sample["heave_m"], sample["pitch_rad"], sample["heave_rate_m_s"], sample["pitch_rate_rad_s"])
        return self.format.encode(at_monitoring_point(b, self.settings, sender_time_s=sample["t_s"]))

    def __call__(self, sample: dict) -> None:
        try:
            self.sock.sendto(self.encode(sample), self.address)
            self.sent += 1
        except OSError:
            self.errors += 1

    def close(self) -> None:
        self.sock.close()
