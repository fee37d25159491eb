"""CANopen master side: the rig file (:mod:`.config`), the device drivers (CiA 406 encoders,
CiA 404 measuring amplifiers, CiA 408 servo valves), PDO codecs (raw <-> SI, in one place), the
device set that runs NMT, SYNC, heartbeats and EMCY on a python-can bus, and bus-load budgets.

They turn frames into engineering values and back, and know nothing of the control law, the
gateway or the simulator: they import only the bottom layer, hil.core.
"""
