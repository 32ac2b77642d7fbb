"""The slave side: the generic CiA 301 node (:mod:`.node`: NMT, SDO server, SYNC,
heartbeat, PDO mapping) and the CiA 402 drive on it (:mod:`.drive`: power state machine,
fault reaction, watchdogs), sans I/O, for any device to build on (the simulated joints
and F/T sensor in ``sim_target.devices``). Imports :mod:`drivers.protocol`, never
:mod:`drivers.master`.
"""
