"""The master side: :class:`drivers.master.driver.ArmDriver`, composed of service objects
over one :class:`drivers.master.link.Link`: the bring-up (:mod:`.bringup`), the cyclic
exchange (:mod:`.cyclic`), the SDO client (:mod:`.sdo_client`), NMT and heartbeats
(:mod:`.monitor`); what it reports (:mod:`.state`: ``ArmState``, ``JointInfo``,
``DriverStats``). Imports :mod:`drivers.protocol` and :mod:`drivers.bus`, never
:mod:`drivers.slave`.
"""
