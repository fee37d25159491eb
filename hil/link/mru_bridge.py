"""The MRU bridge's core: the bytes of one real MRU stream in, the gateway's MRU samples out
(the ``hil/<rig>/mru`` payload of :mod:`hil.link.zenoh_link`, decoded by
:class:`hil.gateway.mru.MruFilter`), every bad input counted by its reason and none published.

Per frame: the format's decoder (:mod:`hil.link.mru_formats`) gives the vessel motion at the
MRU's monitoring point; :func:`~hil.link.mru_formats.paper_frame.to_base` carries it over the
lever arm to the platform's base frame and picks phi_b; rates come from the stream where the
format carries them (KM Binary) and are differentiated and filtered otherwise
(:mod:`~hil.link.mru_formats.rates`); the sample's time is the sender's where the format carries
it (KM Binary), else the receive time; the values are checked against the gateway's own
``[mru]`` limits (reason ``range``), so that what is published is what the gateway accepts.

Receive time: what the caller passes with the bytes (a UDP datagram's kernel arrival time; on a
serial line the arrival of a read's last byte, from which a frame is dated back to its first
byte by the bytes that followed and its own, at the line's byte time: TSS1, for one, is "valid
for the instant the transmission begins"). Two samples may not share a time: a receive time that does not move
forward is moved 1 us past the last; a sender time that does not is rejected (``time``).

Nothing raises out of :meth:`MruBridge.feed`. ``on_event(dict)`` hears, at most once a second
(by the receive time), that inputs are being rejected, with the reason, the detail and the
counts: the health event of the bridge.
"""

from __future__ import annotations

import math
from collections import Counter
from collections.abc import Callable
from typing import Any

from hil.core.mru_bridge_config import MruBridgeSettings
from hil.core.params import MruLimits
from hil.link.mru_formats import BadInput, Ignored, MruFormat, VesselMotion
from hil.link.mru_formats.paper_frame import to_base
from hil.link.mru_formats.rates import RateEstimator

__all__ = ["EVENT_INTERVAL_S", "MruBridge"]

#: at most one health event about rejected inputs in this time (s)
EVENT_INTERVAL_S = 1.0


class MruBridge:
    """Decode, convert, check and publish one MRU stream (module docstring).

    ``publish(sample)`` gets each sample as a dict with the keys of the MRU schema (``t_s``,
    ``seq``, ``heave_m``, ``heave_rate_m_s``, ``pitch_rad``, ``pitch_rate_rad_s``, ``source``).
    Counters: ``published``, ``rejected`` (by reason), ``ignored`` (sentences of the unit's
    family that carry nothing used), ``degraded`` (published, the unit reporting reduced accuracy),
    ``publish_errors``."""

    def __init__(self, fmt: MruFormat, settings: MruBridgeSettings, limits: MruLimits,
                 publish: Callable[[dict[str, Any]], None], *, source: str,
                 on_event: Callable[[dict[str, Any]], None] | None = None) -> None:
        self.format = fmt
        self.settings = settings
        self.limits = limits
        self.source = source
        self._publish = publish
        self._on_event = on_event
        self.framer = fmt.make_framer()
        self.decoder = fmt.make_decoder()
        fc = settings.rate_filter_coarse_hz if fmt.coarse else settings.rate_filter_hz
        self.heave_rate = RateEstimator(fc, settings.rate_max_gap_s)
        self.pitch_rate = RateEstimator(fc, settings.rate_max_gap_s)
        self.seq = 0
        self.published = 0
        self.rejected: Counter[str] = Counter()
        self.ignored = 0
        self.degraded = 0
        self.publish_errors = 0
        self.last_reason = ""
        self.last_t_s = -math.inf
        self._last_event_rx = -math.inf

    # ------------------------------------------------------------------ input
    def feed(self, data: bytes, t_read_s: float, byte_s: float = 0.0, *, datagram: bool = False) -> None:
        """Bytes read at ``t_read_s`` (UNIX s). ``byte_s``: the line's time per byte (serial: 10 bits
        at the baud rate; 0 for a datagram, whose frames all arrived at once); ``datagram``: the bytes
        are one whole UDP datagram (what is left of a frame at its end is cut short)."""
        try:
            items = self.framer.feed(data)
            if datagram:
                items += self.framer.flush()
        except Exception as exc:  # noqa: BLE001 - nothing raises out of the bridge
            self._reject("decoder_error", f"framing: {type(exc).__name__}: {exc}", t_read_s)
            return
        for item, after in items:
            size = len(item) if isinstance(item, bytes) else 0
            self._frame(item, t_read_s - (after + size) * byte_s)

    def _frame(self, item: bytes | BadInput, rx_s: float) -> None:
        try:
            if isinstance(item, BadInput):
                raise item
            m = self.decoder.decode(item)
            if m is not None:
                self._sample(m, rx_s)
        except BadInput as exc:
            self._reject(exc.reason, exc.detail, rx_s)
        except Ignored:
            self.ignored += 1
        except Exception as exc:  # noqa: BLE001 - a decoder bug is counted, never raised
            self._reject("decoder_error", f"{type(exc).__name__}: {exc}", rx_s)

    # ------------------------------------------------------------------ one sample
    def _sample(self, m: VesselMotion, rx_s: float) -> None:
        lim = self.limits
        if m.sender_time_s is not None:
            t = m.sender_time_s
            if not t > self.last_t_s:
                raise BadInput("time", f"sender time {t:.6f} is not after {self.last_t_s:.6f}")
        else:
            t = rx_s if rx_s > self.last_t_s else self.last_t_s + 1e-6
        b = to_base(m, self.settings)
        if not (math.isfinite(b.heave_m) and abs(b.heave_m) <= lim.heave_max_m):
            raise BadInput("range", f"heave {b.heave_m:.4g} m at the base frame is beyond +-{lim.heave_max_m:g} "
                                    "(mru.heave_max_m)")
        if not (math.isfinite(b.pitch_rad) and abs(b.pitch_rad) <= lim.pitch_max_rad):
            raise BadInput("range", f"phi_b {b.pitch_rad:.4g} rad is beyond +-{lim.pitch_max_rad:g} (mru.pitch_max_rad)")
        if b.heave_rate_m_s is None or b.pitch_rate_rad_s is None:
            heave_rate = self.heave_rate.update(t, b.heave_m)
            pitch_rate = self.pitch_rate.update(t, b.pitch_rad)
        else:
            heave_rate, pitch_rate = b.heave_rate_m_s, b.pitch_rate_rad_s
        if not (math.isfinite(heave_rate) and abs(heave_rate) <= lim.heave_rate_max_m_s):
            raise BadInput("range", f"heave rate {heave_rate:.4g} m/s is beyond +-{lim.heave_rate_max_m_s:g} "
                                    "(mru.heave_rate_max_m_s)")
        if not (math.isfinite(pitch_rate) and abs(pitch_rate) <= lim.pitch_rate_max_rad_s):
            raise BadInput("range", f"phi_b rate {pitch_rate:.4g} rad/s is beyond +-{lim.pitch_rate_max_rad_s:g} "
                                    "(mru.pitch_rate_max_rad_s)")
        self.seq += 1
        self.last_t_s = t
        sample = {"t_s": t, "seq": self.seq, "heave_m": b.heave_m, "heave_rate_m_s": heave_rate,
                  "pitch_rad": b.pitch_rad, "pitch_rate_rad_s": pitch_rate, "source": self.source}
        try:
            self._publish(sample)
        except Exception:  # noqa: BLE001 - a publisher failure is counted, the stream goes on
            self.publish_errors += 1
            return
        self.published += 1
        if m.degraded:
            self.degraded += 1

    # ------------------------------------------------------------------ bad input
    def _reject(self, reason: str, detail: str, rx_s: float) -> None:
        self.rejected[reason] += 1
        self.last_reason = detail
        if self._on_event is not None and not 0.0 <= rx_s - self._last_event_rx < EVENT_INTERVAL_S:
            self._last_event_rx = rx_s
            try:
                self._on_event({"t_s": rx_s, "event": "mru_bridge_rejecting", "source": self.source,
                                "format": self.format.name, "reason": reason, "detail": detail,
                                "rejected": dict(self.rejected), "published": self.published})
            except Exception:  # noqa: BLE001 - reporting never breaks the bridge
                pass

    def counters(self) -> dict[str, Any]:
        """What the bridge did, for its exit summary."""
        return {"format": self.format.name, "source": self.source, "published": self.published,
                "rejected": dict(self.rejected), "ignored": self.ignored, "degraded": self.degraded,
                "publish_errors": self.publish_errors, "last_reason": self.last_reason,
                "rate_restarts": self.heave_rate.restarts}
