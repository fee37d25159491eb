"""The bottom layer: the crane's physical parameters and configuration (:mod:`.params`), its
cylinder geometry (:mod:`.geometry`) and kinematics (:mod:`.kinematics`), the signal names the
loop reads and writes (:mod:`.signals`), and the one configuration error (:mod:`.errors`).
Imports nothing else of the project.
"""
