"""The commands and offline tools: the ``hil`` command line, sim, tune, calibrate, demo,
operability, report, record, monitor and the dashboard. The only layer that joins the gateway
(hil.gateway) and the simulated rig (simulated_bus).
"""
