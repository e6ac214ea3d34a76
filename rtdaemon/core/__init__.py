"""The numeric core: arrays in, arrays out; no bus, no clock, no I/O.

Rigid-body dynamics built once from the URDF (:mod:`.dynamics`; the URDF's joints and limits
as it states them, :mod:`.urdf`, read at construction like the model), the observers
(:mod:`.observers`), motor-side θ to link q (:mod:`.joint_state`), thresholds and isolation
(:mod:`.detect`), and the physical bounds a joint's values must respect (:mod:`.plausibility`).
The same code runs in the daemon, in the offline reproduction of the paper and in a replay of
a recorded log.
"""
