"""Heave-compensation HIL gateway: the tool-point law and the processes around it.

Layers, bottom up (docs/architecture.md): :mod:`hil.model` and :mod:`hil.link` (the crane's
parameters and the Zenoh contract), :mod:`hil.control` (the law), :mod:`hil.gateway` (the loop
and ``hil run``), and :mod:`hil.tools` (the commands). The drivers are in :mod:`devices`, the
simulated rig in :mod:`simulated_bus`.
"""

__version__ = "0.1.0"
