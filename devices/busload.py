"""CAN bus load of one control cycle, from the rig configuration.

Worst-case frame length with bit stuffing (classical CAN 2.0, Bosch spec): of a
data frame with n data bytes, the 34 + 8n bits from SOF to the CRC (standard
id; 54 + 8n extended) are subject to stuffing, one stuff bit after every four
in the worst case after the first, so
    standard: 47 + 8n + floor((34 + 8n - 1) / 4) bits
    extended: 67 + 8n + floor((54 + 8n - 1) / 4) bits
(47/67 = the frame's fixed bits including the 3-bit interframe space).
One cycle is the SYNC, every TPDO answering it, and every RPDO the gateway writes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:  # the virtual bus imports frame_bits without the configuration layer
    from devices.config import RigConfig

__all__ = ["BusBudget", "CycleFrame", "cycle_budget", "frame_bits"]


def frame_bits(dlc: int, extended: bool = False) -> int:
    """Worst-case bits on the wire of a data frame with ``dlc`` bytes (0..8)."""
    if extended:
        return 67 + 8 * dlc + (54 + 8 * dlc - 1) // 4
    return 47 + 8 * dlc + (34 + 8 * dlc - 1) // 4


@dataclass(frozen=True, slots=True)
class CycleFrame:
    name: str
    cob_id: int
    dlc: int
    bits: int


@dataclass(frozen=True, slots=True)
class BusBudget:
    frames: tuple[CycleFrame, ...]
    rate_hz: float
    bitrate: int
    max_load_frac: float

    @property
    def frames_per_cycle(self) -> int:
        return len(self.frames)

    @property
    def bits_per_cycle(self) -> int:
        return sum(f.bits for f in self.frames)

    @property
    def load_frac(self) -> float:
        return self.bits_per_cycle * self.rate_hz / self.bitrate

    @property
    def cycle_time_s(self) -> float:
        """Time the cycle's frames occupy the bus (s)."""
        return self.bits_per_cycle / self.bitrate

    @property
    def ok(self) -> bool:
        return self.load_frac <= self.max_load_frac

    def as_dict(self) -> dict:
        return {
            "frames": [{"name": f.name, "cob_id": f.cob_id, "dlc": f.dlc, "bits": f.bits} for f in self.frames],
            "frames_per_cycle": self.frames_per_cycle,
            "bits_per_cycle": self.bits_per_cycle,
            "rate_hz": self.rate_hz,
            "bitrate": self.bitrate,
            "load_frac": self.load_frac,
            "max_load_frac": self.max_load_frac,
            "ok": self.ok,
        }

    def format(self) -> str:
        lines = [f"{'frame':<22} {'COB-id':>6} {'DLC':>3} {'bits':>5}"]
        for f in self.frames:
            lines.append(f"{f.name:<22} 0x{f.cob_id:03X} {f.dlc:>5} {f.bits:>5}")
        lines.append(f"{'total':<22} {'':>6} {'':>3} {self.bits_per_cycle:>5}  "
                     f"({self.frames_per_cycle} frames per cycle)")
        lines.append(f"load at {self.rate_hz:g} Hz and {self.bitrate / 1e6:g} Mbit/s: {100 * self.load_frac:.1f} % "
                     f"(limit {100 * self.max_load_frac:.0f} %): {'ok' if self.ok else 'OVER BUDGET'}")
        return "\n".join(lines)


def cycle_budget(rig: RigConfig, rate_hz: float | None = None) -> BusBudget:
    """The frames of one cycle and the load at ``rate_hz`` (default: the configured rate)."""
    frames = [CycleFrame("SYNC", rig.gateway.sync_cob_id, 0, frame_bits(0))]
    for d in rig.devices:
        for p in d.tpdos:
            frames.append(CycleFrame(f"{d.name} TPDO{p.number}", p.cob_id, p.dlc, frame_bits(p.dlc)))
    for d in rig.devices:
        for p in d.rpdos:
            frames.append(CycleFrame(f"{d.name} RPDO{p.number}", p.cob_id, p.dlc, frame_bits(p.dlc)))
    return BusBudget(tuple(frames), rate_hz if rate_hz is not None else rig.gateway.rate_hz,
                     rig.bus.bitrate, rig.bus.max_load_frac)
