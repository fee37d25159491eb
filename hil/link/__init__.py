"""The bottom layer's wire contract: Zenoh keys and payloads (:mod:`.zenoh_link`), session
configs (:mod:`.zenoh_session`), commands (:mod:`.commands`), the telemetry channels' JSON schemas (:mod:`.telemetry_schemas`), the
fault record every layer reports and publishes (:mod:`.faults`) and the processes' real-time
priorities (:mod:`.rt`). Imports nothing of the project but hil.model.
"""
