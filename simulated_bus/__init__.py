"""The simulated rig: hydraulic and rigid-body physics (scalar and batched), sensors, waves,
the Stewart platform and its MRU feed, the simulated CANopen devices on the virtual CAN bus
(a socketcand server), and fault injection on the bus, the devices and the MRU feed.

Stands on devices (the simulated nodes share the drivers' object dictionaries and PDO codecs)
the bottom layer (hil.core) and the Zenoh contract (hil.link); knows nothing of the control law or the gateway,
and never imports them.
"""
