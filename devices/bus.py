"""The device set's python-can bus: opening it (any interface, errors as one line that says
what to check), its kernel filters, the cycle's frames sent back to back, and closing it.

The device set and the simulated rig open their bus here, so both sides of the bus read the
same ``[bus]`` section of the rig file the same way, and build their acceptance filters
with the same :func:`can_filters`. :func:`python_can_socketcand_socket` is the one place
that reads a private attribute of python-can (see there why).
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Iterable

import can
import canopen

from devices.cia301 import COB_NMT, cob_sdo_rx, cob_sdo_tx
from devices.config import RigConfig
from devices.socketcand import SocketcandBus

__all__ = ["EVERY_HEARTBEAT", "SYNC_AND_EMCY", "BusOpenError", "can_filters", "disconnect", "gateway_filters",
           "open_bus", "python_can_socketcand_socket", "send_frames", "server_closed"]

#: (COB-id, mask) blocks of :func:`can_filters`: SYNC and EMCY 0x080-0x0FF, heartbeats 0x700-0x77F
SYNC_AND_EMCY = (0x080, 0x780)
EVERY_HEARTBEAT = (0x700, 0x780)

_log = logging.getLogger(__name__)


class BusOpenError(can.CanInitializationError):
    """The bus could not be opened; ``str()`` is one line: interface, channel, the error
    and what to check. A ``can.CanInitializationError``, so code that retries on
    ``can.CanError`` (the rig's reconnect, the gateway's bus reopen) keeps working."""


def _bus_hint(rig: RigConfig) -> str:
    """What to check when the rig file's bus does not open, by interface."""
    b = rig.bus
    if b.interface == "socketcand":
        host, port = b.options.get("host", "127.0.0.1"), b.options.get("port", 29536)
        return (f"is `hil bus` (or a socketcand daemon) running on {host}:{port} with channel {b.channel}? "
                "(bus.options.host / port in the rig file)")
    if b.interface == "socketcan":
        return (f"does `ip link show {b.channel}` list it UP, bitrate set "
                f"(`ip link set {b.channel} up type can bitrate {b.bitrate}`; vcan: `ip link add dev {b.channel} "
                f"type vcan`)? does this kernel have SocketCAN?")
    return (f"is the {b.interface} adapter connected, its driver and vendor library installed, channel "
            f"{b.channel!r} right and bitrate {b.bitrate} that of the bus?")


class _HeldWarnings(logging.Handler):
    """Keeps the texts of warnings logged while a bus opens, to be part of its error line
    (or logged as they came when the bus opened after all)."""

    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.texts: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.texts.append(record.getMessage())


def open_bus(rig: RigConfig, can_filters: list[dict] | None = None) -> can.BusABC:
    """A python-can bus from the configuration (any interface python-can knows; for
    ``socketcand`` this project's client, :mod:`devices.socketcand`). On ``socketcan`` the
    socket never receives its own frames (``receive_own_messages`` off) and ``can_filters``
    (python-can's form, e.g. :func:`gateway_filters`) are set in the kernel; elsewhere they
    are not applied: what arrives is counted (unknown ids), not dropped unseen.

    Raises :class:`BusOpenError` (one line: interface, channel, error, what to check)
    whatever the interface raised (python-can's errors, ``OSError``, a missing vendor
    library's ``ImportError``, a bad argument's ``ValueError``/``TypeError``)."""
    kwargs = dict(rig.bus.options)
    # python-can's interfaces log why they cannot work (e.g. "Kvaser canlib is unavailable.")
    # when imported: held back here and made part of the one line if the open fails
    held = _HeldWarnings()
    can_log = logging.getLogger("can")
    propagate = can_log.propagate
    can_log.addHandler(held)
    can_log.propagate = False
    try:
        if rig.bus.interface == "socketcand":
            return SocketcandBus(channel=rig.bus.channel, **kwargs)
        if rig.bus.interface == "socketcan":
            kwargs.setdefault("receive_own_messages", False)
            if can_filters is not None:
                kwargs.setdefault("can_filters", can_filters)
        elif rig.bus.interface != "virtual":
            kwargs.setdefault("bitrate", rig.bus.bitrate)
        return can.Bus(interface=rig.bus.interface, channel=rig.bus.channel, **kwargs)
    except Exception as exc:  # noqa: BLE001 - every interface fails in its own way: one line for all
        err = "; ".join(" ".join(t.split()) for t in (str(exc) or type(exc).__name__, *held.texts))
        held.texts.clear()
        raise BusOpenError(f"bus {rig.bus.interface} {rig.bus.channel}: cannot open ({err}); "
                           f"check: {_bus_hint(rig)}") from exc
    finally:
        can_log.removeHandler(held)
        can_log.propagate = propagate
        for text in held.texts:              # the bus opened: say them as python-can would have
            _log.warning("%s", text)


def gateway_filters(rig: RigConfig) -> list[dict]:
    """Kernel filters for the gateway's socket (python-can's ``can_filters``), standard
    frames only: the exact COB-ids it uses (the devices' TPDOs and SDO answers, and, to
    hear another master, its valves' RPDOs and its SDO requests), NMT (0x000), SYNC and
    EMCY (0x080-0x0FF) and every heartbeat (0x700-0x77F). The rest of a busy bus stays
    in the kernel and costs the gateway's Python nothing."""
    exact = {p.cob_id for d in rig.devices for p in (*d.tpdos, *d.rpdos)}
    exact |= {c for d in rig.devices for c in (cob_sdo_tx(d.node_id), cob_sdo_rx(d.node_id))}
    return can_filters(sorted(exact) + [COB_NMT], (SYNC_AND_EMCY, EVERY_HEARTBEAT))


def can_filters(exact: Iterable[int], blocks: Iterable[tuple[int, int]] = ()) -> list[dict]:
    """python-can's ``can_filters`` for standard frames: each COB-id of ``exact`` alone (in
    that order), then each ``(COB-id, mask)`` block, e.g. :data:`EVERY_HEARTBEAT`."""
    out = [{"can_id": c, "can_mask": 0x7FF, "extended": False} for c in exact]
    return out + [{"can_id": c, "can_mask": m, "extended": False} for c, m in blocks]


def python_can_socketcand_socket(bus: can.BusABC) -> socket.socket | None:
    """The TCP socket of python-can's own socketcand client (``can.interfaces.socketcand``),
    None for any other bus.

    python-can keeps it private (``__socket``, name-mangled) and reads the server's EOF as "no
    frame", so a closed connection shows only on the socket itself. This is the one place of
    the project that reads a private attribute of another package; if python-can renames it,
    this returns None and a lost server is noticed by the next failed send instead."""
    return getattr(bus, "_SocketCanDaemonBus__socket", None)


def server_closed(bus: can.BusABC) -> bool:
    """True if ``bus`` is python-can's socketcand client and its server has closed the connection
    (EOF waiting on the socket) or the socket has failed; False otherwise, without consuming
    anything."""
    sock = python_can_socketcand_socket(bus)
    if sock is None:
        return False
    try:
        return sock.recv(1, socket.MSG_PEEK | socket.MSG_DONTWAIT) == b""
    except (BlockingIOError, InterruptedError):
        return False
    except OSError:
        return True


def send_frames(bus: can.BusABC, lock: threading.Lock, frames: list[tuple[int, bytes]],
                timeout_s: float | None = None) -> None:
    """Send standard-id frames back to back. On socketcand they go out in one TCP write
    (the protocol allows several ``< send ... >`` in a row): one system call, and the
    virtual bus and its other clients see them in one read; a bus that says ``sends_many``
    (the simulated one) takes them as raw pairs too. Elsewhere one send each,
    each waiting at most ``timeout_s`` for room in the transmit queue (None: not at all,
    python-can's default: a full queue raises at once)."""
    with lock:
        if isinstance(bus, SocketcandBus) or getattr(bus, "sends_many", False):
            bus.send_many(frames)
        else:
            for c, d in frames:
                bus.send(can.Message(arbitration_id=c, data=d, is_extended_id=False), timeout=timeout_s)


def disconnect(network: canopen.Network, own_bus: can.BusABC | None) -> None:
    """Stop a network's notifier (bounded) and shut ``own_bus`` down if we opened it."""
    if network.notifier is not None:
        network.notifier.stop(2.0)
        network.notifier = None
    if own_bus is not None:
        own_bus.shutdown()
    network.bus = None
