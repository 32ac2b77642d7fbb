"""drivers: everything about the wire, from both ends.

The codec (:mod:`drivers.codec`) is the one place where bytes exist; the object
dictionary (:mod:`drivers.od`), the state machines (:mod:`drivers.nmt`,
:mod:`drivers.ds402`), the SDO transfer logic (:mod:`drivers.sdo`), bus opening
(:mod:`drivers.bus`) and the bus budget (:mod:`drivers.budget`) build on it.
"""
