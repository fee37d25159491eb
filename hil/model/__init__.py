"""The bottom layer: the crane's physical parameters and configuration (:mod:`.params`, over the
raw TOML tables of :mod:`.toml_tables`), its cylinder geometry (:mod:`.geometry`) and kinematics
(:mod:`.kinematics`), the signal names the loop reads and writes (:mod:`.signals`), the one
configuration error (:mod:`.errors`) and the one check of a number (:mod:`.values`).
Imports nothing else of the project.
"""
