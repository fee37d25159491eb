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
    kind: str = "sync"       # "sync", "tpdo" (devices -> gateway) or "rpdo" (gateway -> devices)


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
    def wire_floor_s(self) -> float:
        """The shortest time from the start of SYNC to the end of the first valve RPDO (s): the
        SYNC, every TPDO and the first RPDO back to back on the wire, worst-case stuffed. No
        gateway can answer sooner, whatever it runs on."""
        tpdo_bits = sum(f.bits for f in self.frames if f.kind == "tpdo")
        rpdo_bits = next((f.bits for f in self.frames if f.kind == "rpdo"), 0)
        return (self.frames[0].bits + tpdo_bits + rpdo_bits) / self.bitrate

    def latency_probe(self) -> SyncToRpdo:
        """A :class:`SyncToRpdo` for this cycle's SYNC and valve RPDOs, measured as
        :attr:`wire_floor_s` is defined."""
        return SyncToRpdo(self.frames[0].cob_id, [f.cob_id for f in self.frames if f.kind == "rpdo"],
                          sync_duration_s=self.frames[0].bits / self.bitrate,
                          durations_s={f.cob_id: f.bits / self.bitrate for f in self.frames[1:]})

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
            "wire_floor_us": round(self.wire_floor_s * 1e6, 1),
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
        lines.append(f"wire floor, SYNC -> first valve RPDO: {self.wire_floor_s * 1e6:.0f} us "
                     "(SYNC, every TPDO and one RPDO back to back)")
        return "\n".join(lines)


def cycle_budget(rig: RigConfig, rate_hz: float | None = None) -> BusBudget:
    """The frames of one cycle and the load at ``rate_hz`` (default: the configured rate)."""
    frames = [CycleFrame("SYNC", rig.gateway.sync_cob_id, 0, frame_bits(0))]
    for d in rig.devices:
        for p in d.tpdos:
            frames.append(CycleFrame(f"{d.name} TPDO{p.number}", p.cob_id, p.dlc, frame_bits(p.dlc), "tpdo"))
    for d in rig.devices:
        for p in d.rpdos:
            frames.append(CycleFrame(f"{d.name} RPDO{p.number}", p.cob_id, p.dlc, frame_bits(p.dlc), "rpdo"))
    return BusBudget(tuple(frames), rate_hz if rate_hz is not None else rig.gateway.rate_hz,
                     rig.bus.bitrate, rig.bus.max_load_frac)


STAMP_SLACK_S = 10e-6
"""How far two bus stamps of frames back to back on the wire may differ from the second's
time on the wire (s): stamps are printed to 1 us, and the bus re-reads its wall-clock offset
now and then. An answer to a SYNC cannot come within this of the SYNC's end."""


class SyncToRpdo:
    """SYNC -> first RPDO of the same cycle, from bus timestamps (s).

    Bus stamps mark the end of a frame on the wire. The SYNC's start is taken as its stamp
    less ``sync_duration_s`` (its bits at the bitrate), so that the latency is measured as
    :attr:`BusBudget.wire_floor_s` is defined: from the start of SYNC to the end of the RPDO.

    :meth:`feed` every frame (COB-id, bus time) in bus order. Each SYNC starts a cycle; the
    first frame after it with one of ``rpdo_ids`` ends it; a cycle with no RPDO before the
    next SYNC counts as ``unanswered``. The last ``keep`` latencies are kept.

    A cycle's frames can reach the wire after the next SYNC: its RPDOs, and in a slow cycle
    its last TPDOs too, wait for a busy wire while the next SYNC comes, and SYNC wins the
    arbitration. Frames back to back behind a SYNC (each starting where the frame before it
    ended, give or take :data:`STAMP_SLACK_S`; ``durations_s`` gives each cycle frame's time
    on the wire by COB-id) were waiting before that SYNC ended, and no answer to it can be
    that early (the rig needs the SYNC first, the gateway the cycle's TPDOs or its collect
    deadline): they are the cycle before's. If that cycle is unanswered, the first RPDO
    among them is its late answer, with its latency from that cycle's SYNC (more than a
    period), counted in ``late_answers`` and no longer as unanswered; if it was answered,
    they are the rest of its answer, and not this cycle's. (Taken as this cycle's, they read
    as SYNC + RPDO back to back, well under the wire floor.)
    """

    __slots__ = ("_chain_end", "_t_prev", "_t_sync", "durations_s", "late_answers", "latencies_s", "rpdo_ids",
                 "sync_duration_s", "sync_id", "syncs", "unanswered")

    def __init__(self, sync_id: int, rpdo_ids: tuple[int, ...] | frozenset[int], sync_duration_s: float = 0.0,
                 keep: int = 200_000, durations_s: dict[int, float] | None = None) -> None:
        from collections import deque

        self.sync_id = sync_id
        self.sync_duration_s = sync_duration_s
        self.durations_s = dict(durations_s or {})
        self.rpdo_ids = frozenset(rpdo_ids)
        self.latencies_s: deque[float] = deque(maxlen=keep)
        self.syncs = 0
        self.unanswered = 0
        self.late_answers = 0
        self._t_sync: float | None = None      # start of this cycle's SYNC, until its RPDO
        self._t_prev: float | None = None      # start of the SYNC before, if that cycle is unanswered
        self._chain_end: float | None = None   # end of the SYNC and of the frames back to back behind it

    def feed(self, cob_id: int, t_s: float) -> None:
        if cob_id == self.sync_id:
            self._t_prev = self._t_sync
            if self._t_sync is not None:
                self.unanswered += 1
            self.syncs += 1
            self._t_sync = t_s - self.sync_duration_s
            self._chain_end = t_s
            return
        dur = self.durations_s.get(cob_id)
        if self._chain_end is not None and dur is not None and t_s - dur - self._chain_end <= STAMP_SLACK_S:
            self._chain_end = t_s                  # waiting before this SYNC ended: the cycle before's
            if cob_id in self.rpdo_ids and self._t_prev is not None:
                self.latencies_s.append(t_s - self._t_prev)
                self.unanswered -= 1
                self.late_answers += 1
                self._t_prev = None
            return
        self._chain_end = None
        if cob_id in self.rpdo_ids and self._t_sync is not None:
            self.latencies_s.append(t_s - self._t_sync)
            self._t_sync = None

    def percentiles_us(self) -> dict[str, float | int | None]:
        """``sync_to_rpdo_p50_us``, ``sync_to_rpdo_p99_us`` (None without data), and the counts
        (cycles with a latency, unanswered SYNCs, answers that came after the next SYNC)."""
        xs = sorted(self.latencies_s)

        def q(f: float) -> float | None:
            return round(xs[min(len(xs) - 1, int(f * len(xs)))] * 1e6, 1) if xs else None

        return {"sync_to_rpdo_p50_us": q(0.5), "sync_to_rpdo_p99_us": q(0.99), "sync_to_rpdo_cycles": len(xs),
                "sync_unanswered": self.unanswered, "sync_late_answers": self.late_answers}
