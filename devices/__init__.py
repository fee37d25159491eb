"""CANopen device drivers (CiA 406 encoders, CiA 404 measuring amplifiers, CiA 408
servo valves). They turn frames into engineering values and back and know nothing
of the control law. The drivers themselves are the subject of issue 3.
"""
