"""The gateway's links beyond the CAN bus, on hil.core: Zenoh keys and payloads
(:mod:`.zenoh_link`), session configs (:mod:`.zenoh_session`) and the commands' Zenoh options
(:mod:`.zenoh_args`), operator commands (:mod:`.commands`), the telemetry channels' JSON schemas
(:mod:`.telemetry_schemas`), and a real MRU's stream in: its formats (:mod:`.mru_formats`), its
input (:mod:`.mru_input`) and the bridge to the gateway's samples (:mod:`.mru_bridge`).
"""
