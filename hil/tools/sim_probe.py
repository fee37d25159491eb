"""Instruments on the simulated system's wire and rig: what the valves were told, when, and
how far the true tool point went, for tests and ``hil explore`` to judge in virtual time.

:class:`ValveProbe` taps the channel and decodes every valve RPDO with the rig file's own
codec (control word, spool setpoint as a fraction): a command that is not finite or outside
[-1, 1] is a violation; a valve's RPDO is *neutral* when its setpoint is 0 and its control
word does not ask for ACTIVE. :class:`Excursion` follows the rig's true earth-frame tool
point against the target the loop holds.
"""

from __future__ import annotations

import math
from collections import deque

import can

from devices.config import RigConfig
from devices.pdo import PdoCodec
from devices.valve import CW_ACTIVE

__all__ = ["Excursion", "ValveProbe"]


class ValveProbe:
    """Every valve RPDO on the wire, decoded (see the module docstring)."""

    def __init__(self, channel, rig: RigConfig, keep: int = 4096) -> None:
        self.codecs: dict[int, tuple[int, PdoCodec]] = {}
        valves = [d for d in rig.devices if d.profile == "cia408"]
        for i, d in enumerate(valves):
            for p in d.rpdos:
                self.codecs[p.cob_id] = (i, PdoCodec(p))
        self.names = [d.name for d in valves]
        n = len(valves)
        self.frames = 0
        self.last: list[tuple[float, int, float] | None] = [None] * n     # (wire time s, control word, spool)
        self.neutral_since: list[float | None] = [None] * n   # start of each valve's current neutral run
        self.bad: deque[str] = deque(maxlen=keep)             # commands out of range or not finite
        self.bad_count = 0
        channel.taps.append(self._on)

    def _on(self, t_s: float, msg: can.Message) -> None:
        got = self.codecs.get(msg.arbitration_id)
        if got is None:
            return
        i, codec = got
        self.frames += 1
        try:
            cw, spool = codec.decode(bytes(msg.data))[:2]
        except Exception as exc:  # noqa: BLE001 - a frame the codec refuses is a violation, not a crash
            self.bad_count += 1
            self.bad.append(f"t={t_s:.6f} {self.names[i]}: undecodable RPDO ({exc})")
            return
        if not math.isfinite(spool) or not -1.0 <= spool <= 1.0:
            self.bad_count += 1
            self.bad.append(f"t={t_s:.6f} {self.names[i]}: spool command {spool!r} outside [-1, 1]")
        neutral = spool == 0.0 and not int(cw) & CW_ACTIVE
        if neutral:
            if self.neutral_since[i] is None:
                self.neutral_since[i] = t_s
        else:
            self.neutral_since[i] = None
        self.last[i] = (t_s, int(cw), spool)

    def all_neutral_since(self) -> float | None:
        """Wire time since which every valve's RPDOs have been neutral (None: one is not)."""
        if any(t is None for t in self.neutral_since):
            return None
        return max(self.neutral_since)


class Excursion:
    """The largest distance (m) of the true tool point from a target over a window."""

    def __init__(self) -> None:
        self.target: tuple[float, float] | None = None
        self.peak_m = 0.0
        self.t_start_s = math.nan

    def start(self, t_s: float, target: tuple[float, float]) -> None:
        self.target, self.peak_m, self.t_start_s = target, 0.0, t_s

    def stop(self) -> None:
        self.target = None

    def feed(self, point: tuple[float, float]) -> None:
        if self.target is not None:
            d = math.hypot(point[0] - self.target[0], point[1] - self.target[1])
            if d > self.peak_m:
                self.peak_m = d
