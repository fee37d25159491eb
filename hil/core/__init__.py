"""What every layer stands on, knowing nothing of the project above it: the clock
(:mod:`.clock`), the crane's physical parameters and configuration (:mod:`.params`, over the
raw TOML tables of :mod:`.toml_tables`; :mod:`.conditioning` and :mod:`.mru_bridge_config` for
the MRU's), its cylinder geometry (:mod:`.geometry`) and kinematics (:mod:`.kinematics`), the
signal names the loop reads and writes (:mod:`.signals`), the hardware contract the loop calls
and every hardware implements (:mod:`.hardware`), the fault record every layer reports and
publishes (:mod:`.faults`), the processes' real-time timing and priorities (:mod:`.rt`), the one
configuration error (:mod:`.errors`) and the one check of a number (:mod:`.values`).
"""
