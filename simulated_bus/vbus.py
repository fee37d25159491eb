"""The cross-process virtual CAN bus's front door: the names its users import, and
``python -m simulated_bus.vbus`` (the ``hil bus`` command).

Where the kernel has no SocketCAN (no ``vcan0``), processes share a CAN bus
through a socketcand-compatible TCP server. It speaks the socketcand ASCII protocol, so
python-can's stock ``socketcand`` interface and every python-can tool attach unchanged::

    can.Bus(interface="socketcand", host="127.0.0.1", port=29536, channel="vcan0")
    python -m can.logger -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0
    python -m can.viewer -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0
    python -m can.player -i socketcand --bus-kwargs host=127.0.0.1 port=29536 -c vcan0 run.asc

(``--bus-kwargs`` swallows every word after it: put it before ``-c`` and the file.)
Pass ``tcp_tune=True`` to ``can.Bus`` for lower latency (TCP_NODELAY on the
client; the server already sets TCP_NODELAY and answers with quick ACKs).

Knows nothing of what frames mean: it moves them between processes. The bus is cut into
modules with one job each:

* :mod:`simulated_bus.vbus_protocol`: the socketcand lines (tokens, ``send``, the one
  builder and the one parser of ``< frame ID SECS.USECS HEXDATA >``);
* :mod:`simulated_bus.vbus_server`: :class:`VirtualBusServer`, its connections and loop;
* :mod:`simulated_bus.vbus_fanout`: channels, clients, bounded send queues, sending;
* :mod:`simulated_bus.vbus_wire`: driving each channel's :class:`simulated_bus.wire.Wire`;
* :mod:`simulated_bus.vbus_faults`: releasing what :class:`simulated_bus.faults.BusFaults`
  delays and injects;
* :mod:`simulated_bus.vbus_stats`: the statistics (``stats()``, ``--stats-interval``,
  ``--query``): frames, bits and load in % of the bitrate with worst-case bit stuffing
  (:func:`frame_bits`);
* :mod:`simulated_bus.vbus_cli`: the ``hil bus`` options and run;
* :mod:`simulated_bus.vbus_client`: the clients of a running bus (``< stats >``,
  ``< fault >``, a raw session, the server as a child process) and
  :func:`quiet_socketcand_logger` for python-can's chatty client logger.

When the server stops, python-can's client does not notice in ``recv`` (which keeps
returning None on the closed socket until its timeout); its next ``send`` after the close
fails.
"""

from __future__ import annotations

import sys

from devices.busload import (
    frame_bits,  # worst-case bits of a frame: one definition for gateway and bus
)
from simulated_bus.vbus_cli import DESCRIPTION as DESCRIPTION
from simulated_bus.vbus_cli import add_arguments, build_parser, main, run
from simulated_bus.vbus_client import (
    DEFAULT_BITRATE,
    DEFAULT_HOST,
    DEFAULT_PORT,
    SOCKETCAND_LOGGER,
    quiet_socketcand_logger,
)
from simulated_bus.vbus_client import GREETING as GREETING
from simulated_bus.vbus_client import query_stats as query_stats
from simulated_bus.vbus_fanout import SEND_COALESCE as SEND_COALESCE
from simulated_bus.vbus_protocol import MAX_LINE as MAX_LINE
from simulated_bus.vbus_server import DEFAULT_HOLD_S as DEFAULT_HOLD_S
from simulated_bus.vbus_server import DEFAULT_QUEUE_FRAMES, VirtualBusServer
from simulated_bus.vbus_server import RECV_BYTES as RECV_BYTES
from simulated_bus.vbus_stats import CLOSED_KEEP as CLOSED_KEEP
from simulated_bus.vbus_stats import SNAPSHOT_KEEP as SNAPSHOT_KEEP
from simulated_bus.vbus_stats import SNAPSHOT_S as SNAPSHOT_S

# ``X as X`` above: importable from here as before (``hil bus`` takes DESCRIPTION), though not
# in __all__; _parser is the name the tests know the parser by.
_parser = build_parser

__all__ = [
    "DEFAULT_BITRATE",
    "DEFAULT_HOST",
    "DEFAULT_PORT",
    "DEFAULT_QUEUE_FRAMES",
    "SOCKETCAND_LOGGER",
    "VirtualBusServer",
    "add_arguments",
    "frame_bits",
    "main",
    "quiet_socketcand_logger",
    "run",
]

if __name__ == "__main__":
    sys.exit(main(prog="python -m simulated_bus.vbus"))
