"""The gateway on the rig PC: the fixed-rate control loop (:mod:`.loop`), the MRU feed's
validation and prediction (:mod:`.mru`), and ``hil run``'s process joining the device set, the
loop and Zenoh (:mod:`.process`). Stands on hil.control, devices and the bottom layer; never
imports simulated_bus or hil.tools.
"""
