"""Heave-compensation HIL gateway: the tool-point law and the processes around it.

Layers, bottom up (docs/architecture.md): :mod:`hil.core` (what everything stands on: the
clock, the crane's parameters and kinematics, the hardware contract, the fault record),
:mod:`hil.link` (the Zenoh contract and the MRU's input), :mod:`hil.control` (the law),
:mod:`hil.gateway` (the loop and ``hil run``), and :mod:`hil.tools` (the commands and offline
tools, the only layer that joins the gateway and the simulator). The drivers are in
:mod:`devices`, the simulated rig in :mod:`simulated_bus`.
"""

__version__ = "0.1.0"
