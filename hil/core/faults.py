"""A fault as a record: which device or input, what kind, the detail, the time.

The device set (devices.deviceset) reports its faults as :class:`Fault` records, the loop
(hil.gateway.loop) adds its own (inputs silent, late or not finite, a joint near its limit,
the MRU feed stale) and latches the first one of a cycle into the safe state; telemetry
(``hil/<rig>/state``) and health events (``hil/<rig>/health``) carry them. Code and tests
match the :class:`FaultKind`, never the text.

The published JSON keeps the readable text where it always was (the state sample's
``faults`` list of strings, a health event's ``fault`` string: :attr:`Fault.text`, e.g.
``devices.pot3: heartbeat silent for more than 300 ms``) and adds the record next to it:
``fault_records`` (a list of :meth:`Fault.as_dict`) in the state sample, ``fault_kind`` and
``fault_source`` (:meth:`Fault.event_fields`) in a health event.

A record is made when a fault is seen, never in a healthy cycle.
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import StrEnum

from hil.core.signals import JOINTS

__all__ = ["DEVICE_KINDS", "Fault", "FaultKind"]


class FaultKind(StrEnum):
    """What went wrong (the value is the JSON's ``fault_kind``)."""

    BUS_LOST = "bus_lost"                  # the bus connection is gone (send or receive failed), or re-initialised
    FOREIGN_MASTER = "foreign_master"      # a frame on one of the gateway's own COB-ids from someone else
    HEARTBEAT_LOST = "heartbeat_lost"      # a device's heartbeat silent past its limit
    NMT_STATE = "nmt_state"                # a device reset or left OPERATIONAL mid-run
    EMCY = "emcy"                          # an emergency message (CiA 301) from a device
    VALVE_FAULT = "valve_fault"            # a valve's status word reports its fault state (CiA 408)
    INPUT_SILENT = "input_silent"          # an input frame missing for loop.missing_cycles_fault cycles in a row
    INPUT_LATE = "input_late"              # an input frame late or missing in too many recent cycles
    INPUT_NONFINITE = "input_nonfinite"    # an input not finite for loop.missing_cycles_fault cycles in a row
    JOINT_LIMIT = "joint_limit"            # a joint within loop.limit_margin of its limits
    MRU_STALE = "mru_stale"                # the MRU feed stale while compensating


#: the kinds a device reports (source: the device's name in the rig file)
DEVICE_KINDS = frozenset({FaultKind.HEARTBEAT_LOST, FaultKind.NMT_STATE, FaultKind.EMCY, FaultKind.VALVE_FAULT})


@dataclass(frozen=True, slots=True)
class Fault:
    """One fault.

    ``source``: what it is about: a device's name (``valve1``; ``kind`` in DEVICE_KINDS),
    the bus channel (BUS_LOST), the COB-id heard (FOREIGN_MASTER, ``0x080``), an input frame
    (``encoder1 TPDO1``; INPUT_SILENT, INPUT_LATE), an input signal (``q2_rad``;
    INPUT_NONFINITE, JOINT_LIMIT) or ``mru``. ``detail``: the readable rest. ``t_s``: when it
    was seen (s, the clock of whoever saw it: UNIX time for the device set, the loop's clock
    for the loop)."""

    source: str
    kind: FaultKind
    detail: str
    t_s: float

    @property
    def text(self) -> str:
        """The readable line, as published (``devices.valve1: EMCY 0x5000 (device hardware)``)."""
        kind = self.kind
        if kind in DEVICE_KINDS:
            return f"devices.{self.source}: {self.detail}"
        if kind is FaultKind.BUS_LOST:
            return f"bus {self.source}: {self.detail}"
        if kind is FaultKind.FOREIGN_MASTER:
            return f"another master on the bus: {self.detail}"
        if kind is FaultKind.JOINT_LIMIT and self.source in JOINTS:
            return f"joint {JOINTS.index(self.source) + 1}: {self.detail}"
        return f"{self.source}: {self.detail}"

    def as_dict(self) -> dict:
        """The record for JSON: kind, source, detail, t_s and the readable text."""
        return {"kind": self.kind.value, "source": self.source, "detail": self.detail, "t_s": self.t_s,
                "text": self.text}

    def event_fields(self) -> dict:
        """The fields a health event carries for it: ``fault`` (the text), ``fault_kind``,
        ``fault_source``."""
        return {"fault": self.text, "fault_kind": self.kind.value, "fault_source": self.source}

    def __str__(self) -> str:
        return self.text
