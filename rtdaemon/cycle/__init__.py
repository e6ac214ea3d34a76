"""The cycle: read → compute → decide → write → record, at a fixed rate.

:mod:`.loop` runs one cycle; :mod:`.supervisor` alone owns the safety state (STARTING / ARMED /
STOPPED, the latch, re-arm); :mod:`.faults` judges one cycle's evidence (with the fieldbus's book
of the cycle's inputs, :mod:`rtdaemon.fieldbus.interface`); :mod:`.clock` says when cycles
start; :mod:`.latch` persists the two facts that must survive the process; :mod:`.service` is
``rtdaemon run``.
"""
