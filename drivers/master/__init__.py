"""The master side: :class:`drivers.master.driver.ArmDriver`, composed of the bring-up
(:mod:`.bringup`) and the cyclic exchange (:mod:`.cyclic`); what it reports
(:mod:`.state`: ``ArmState``, ``JointInfo``, ``DriverStats``). Imports
:mod:`drivers.protocol` and :mod:`drivers.bus`, never :mod:`drivers.slave`.
"""
