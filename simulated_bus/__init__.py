"""The simulated rig: hydraulic and rigid-body model, sensors, waves and platform.

Knows nothing of CAN and nothing of the control law.
"""
