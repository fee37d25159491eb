"""What every CANopen device driver does at start-up, over SDO (CiA 301).

- check the identity object 0x1018 against the configuration;
- set the producer heartbeat time 0x1017;
- configure each TPDO: disable (COB-id bit 31), transmission type 1 (synchronous,
  every SYNC), mapping 0x1A0n, then enable with the configured COB-id.
Profiles (encoder, analog, valve) add their own objects on top.

The SDO transport is anything with ``upload(index, sub) -> bytes`` and
``download(index, sub, data)``: canopen's ``SdoClient`` in the gateway, a fake in
tests.
"""

from __future__ import annotations

import struct
from typing import Protocol

from devices.config import Device, Pdo
from devices.pdo import PdoCodec

__all__ = ["PDO_DISABLED", "TRANSMISSION_ASYNC", "TRANSMISSION_SYNC", "DeviceDriver", "DeviceError", "SdoLike"]

PDO_DISABLED = 0x80000000
TRANSMISSION_SYNC = 1        # synchronous, every SYNC
TRANSMISSION_ASYNC = 255     # RPDO applied on reception (device-profile event driven)


class SdoLike(Protocol):
    def upload(self, index: int, subindex: int) -> bytes: ...
    def download(self, index: int, subindex: int, data: bytes) -> None: ...


class DeviceError(RuntimeError):
    """A device refused or failed its start-up; the message names the device."""


class DeviceDriver:
    """Start-up and per-cycle codecs of one configured device."""

    profile = ""

    def __init__(self, dev: Device) -> None:
        if dev.profile != self.profile:
            raise ValueError(f"devices.{dev.name}: profile {dev.profile} is not {self.profile}")
        self.dev = dev
        self.tpdo_codecs = tuple(PdoCodec(p) for p in dev.tpdos)
        self.rpdo_codecs = tuple(PdoCodec(p) for p in dev.rpdos)

    @property
    def where(self) -> str:
        return f"devices.{self.dev.name}"

    # ------------------------------------------------------------------ SDO helpers

    def _read(self, sdo: SdoLike, index: int, sub: int, fmt: str) -> int:
        try:
            data = sdo.upload(index, sub)
        except Exception as exc:  # canopen raises SdoAbortedError / SdoCommunicationError
            raise DeviceError(f"{self.where} (node {self.dev.node_id}): SDO read 0x{index:04X}:{sub} "
                              f"failed: {exc}") from None
        size = struct.calcsize(fmt)
        if len(data) < size:
            raise DeviceError(f"{self.where}: SDO read 0x{index:04X}:{sub} gave {len(data)} bytes, "
                              f"expected {size}")
        return struct.unpack_from(fmt, data)[0]

    def _write(self, sdo: SdoLike, index: int, sub: int, fmt: str, value: int) -> None:
        try:
            sdo.download(index, sub, struct.pack(fmt, value))
        except Exception as exc:
            raise DeviceError(f"{self.where} (node {self.dev.node_id}): SDO write 0x{index:04X}:{sub} = "
                              f"{value:#x} failed: {exc}") from None

    # ------------------------------------------------------------------ start-up

    def check_identity(self, sdo: SdoLike) -> None:
        ident = self.dev.identity
        checks = [(1, "vendor_id", ident.vendor_id), (2, "product_code", ident.product_code),
                  (3, "revision", ident.revision)]
        if ident.serial is not None:
            checks.append((4, "serial", ident.serial))
        for sub, name, want in checks:
            got = self._read(sdo, 0x1018, sub, "<I")
            if got != want:
                raise DeviceError(f"{self.where}.identity.{name}: node {self.dev.node_id} reports 0x{got:08X}, "
                                  f"configured 0x{want:08X}: wrong device on this node id?")

    def configure_pdo(self, sdo: SdoLike, comm_index: int, map_index: int, pdo: Pdo, transmission: int) -> None:
        self._write(sdo, comm_index, 1, "<I", PDO_DISABLED | pdo.cob_id)
        self._write(sdo, comm_index, 2, "<B", transmission)
        self._write(sdo, map_index, 0, "<B", 0)
        for i, s in enumerate(pdo.signals, 1):
            self._write(sdo, map_index, i, "<I", s.mapping_entry)
        self._write(sdo, map_index, 0, "<B", len(pdo.signals))
        self._write(sdo, comm_index, 1, "<I", pdo.cob_id)

    def configure(self, sdo: SdoLike, master_node_id: int) -> None:
        """The whole SDO start-up sequence (the device must be PRE-OPERATIONAL)."""
        self.check_identity(sdo)
        self.check_profile(sdo)
        self._write(sdo, 0x1017, 0, "<H", self.dev.heartbeat_ms)
        for p in self.dev.tpdos:
            self.configure_pdo(sdo, 0x1800 + p.number - 1, 0x1A00 + p.number - 1, p, TRANSMISSION_SYNC)
        self.configure_profile(sdo, master_node_id)

    def check_profile(self, sdo: SdoLike) -> None:
        """Profile-specific checks before anything is written; nothing for a plain sensor."""

    def configure_profile(self, sdo: SdoLike, master_node_id: int) -> None:
        """Profile-specific objects; nothing for a plain sensor."""
