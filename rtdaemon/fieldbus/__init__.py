"""The fieldbus as the cycle sees it: one small interface, and its profiles.

:mod:`.native` is the first profile: today's DBC frame set on python-can (SYNC, sensor frames,
STOP, heartbeats). Every exception the bus raises stays inside this room and comes out as
evidence for the fault judge, never as an exception into the loop. :mod:`.bus_errors` decodes
SocketCAN error frames; :mod:`.budget` computes the worst-case bus time of one cycle.
"""
