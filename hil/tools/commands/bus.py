"""``hil bus``: the virtual CAN bus (socketcand protocol) on 127.0.0.1.

The command line is the simulator's own (``python -m simulated_bus.vbus`` is the same
command, for the simulator's processes started without hil.tools)."""

from __future__ import annotations

from simulated_bus.vbus import DESCRIPTION, add_arguments, run

__all__ = ["DESCRIPTION", "add_arguments", "run"]
