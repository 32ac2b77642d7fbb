"""drivers: everything about the wire, from both ends, split by side (docs/ARCHITECTURE.md).

- :mod:`drivers.protocol`: what both sides share, sans I/O: constants, the codec (the one
  place where bytes exist; SI values past it), object dictionaries, SDO transfers, NMT
  and CiA 402 state machines, EDS and doc generation;
- :mod:`drivers.master`: ``ArmDriver`` (bring-up and the cyclic exchange);
- :mod:`drivers.slave`: the generic CiA 301 node and CiA 402 drive any device builds on;
- :mod:`drivers.bus` (spec parsing and opening), :mod:`drivers.budget` (bus load) and
  :mod:`drivers.errors` (the error tree of the whole package).

``master`` and ``slave`` never import each other; both import ``protocol``.
"""
