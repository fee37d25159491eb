"""Heave-compensation HIL gateway: the tool-point law and the processes around it.

The control law (kinematics, redundancy resolution, actuator maps, compensation
reference) is pure functions of SI floats: see :mod:`hil.law`.
"""

__version__ = "0.1.0"
