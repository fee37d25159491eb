"""The signal vocabulary: the names of the values the control loop reads and writes.

A rig configuration (``devices/data/rig.toml``) maps CANopen objects to named engineering
values; these are the names the rest of the project relies on (units in the names). They
are spelled here once: the rig configuration's check (devices.config), the gateway
(hil.gateway.loop, hil.gateway.process), the simulated sensors (simulated_bus.nodes) and the
offline loop (hil.tools.sim) import them.

Read by the loop (TPDOs):
    JOINTS     q1_rad, q2_rad (joint angles, rad), q3_m (telescope extension, m)
    CHAMBERS   pa1_pa, pb1_pa, pa2_pa, pb2_pa, pa3_pa, pb3_pa (cylinder A/B chamber
               pressures, Pa gauge), cylinder by cylinder as the pressure amplifier maps them
    SUPPLY     ps_pa (supply pressure, Pa gauge; optional in a rig file)
Written by the loop (RPDOs):
    SPOOL_COMMANDS  u1, u2, u3 (valve spool setpoints, fraction of stroke [-1, 1])

The valves' own status word, actual spool and control word are per valve (``status1``,
``spool1``, ``control1`` in the shipped file): the code finds them by their CiA 408 object
(devices.config.VALVE_STATUS_WORD etc.), never by their place in a PDO.
"""

from __future__ import annotations

__all__ = ["CHAMBERS", "INPUTS", "JOINTS", "PRESSURES_A", "PRESSURES_B", "REQUIRED_INPUTS", "SENSOR_READINGS",
           "SPOOL_COMMANDS", "SUPPLY"]

JOINTS: tuple[str, str, str] = ("q1_rad", "q2_rad", "q3_m")
CHAMBERS: tuple[str, ...] = ("pa1_pa", "pb1_pa", "pa2_pa", "pb2_pa", "pa3_pa", "pb3_pa")
PRESSURES_A: tuple[str, str, str] = ("pa1_pa", "pa2_pa", "pa3_pa")
PRESSURES_B: tuple[str, str, str] = ("pb1_pa", "pb2_pa", "pb3_pa")
SUPPLY = "ps_pa"

INPUTS: tuple[str, ...] = (*JOINTS, *PRESSURES_A, *PRESSURES_B, SUPPLY)
"""The loop's inputs in the order of its measurement: q, pa, pb, ps (hil.gateway.loop)."""
REQUIRED_INPUTS: tuple[str, ...] = (*JOINTS, *CHAMBERS)
"""The inputs a rig configuration must map in a TPDO (the supply pressure is optional)."""
SENSOR_READINGS: tuple[str, ...] = (*JOINTS, *CHAMBERS, SUPPLY)
"""The order of the simulated sensors' flat raw reading tuple (simulated_bus.sensors)."""
SPOOL_COMMANDS: tuple[str, str, str] = ("u1", "u2", "u3")
"""The signals the loop writes, valve by valve (a rig configuration must map them in an RPDO)."""
