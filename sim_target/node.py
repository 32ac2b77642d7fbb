"""The simulated devices on the bus: what a joint drive and the F/T sensor do with the
plant, and the CAN FD arm hub that sends the joints' feedback in one frame. The CANopen behaviour is the generic slave's (:mod:`drivers.slave`: the CiA 301
node and the CiA 402 drive); here are only the device glue and the SI values it
exchanges with the plant (:class:`JointIO`, :class:`WrenchIO`), encoded into the
dictionary through the codec's scales. Sans I/O: the runner (:mod:`sim_target.runner`)
does the bus.
"""
from __future__ import annotations

from dataclasses import dataclass

from drivers.protocol import codec as c
from drivers.protocol.codec import DataType, Frame
from drivers.protocol.ds402 import Ds402State
from drivers.protocol.od import (
    HUB_POSITION_INDEX, HUB_TORQUE_INDEX, HUB_VELOCITY_INDEX, JointParams, ObjectStore, ft_dictionary, hub_dictionary,
    joint_dictionary,
)
from drivers.slave.drive import Cia402Drive
from drivers.slave.node import Cia301Node

I16 = DataType.INTEGER16


# ====================================================================== joint

@dataclass
class JointIO:
    """What a joint node and the plant exchange for one joint (SI units)."""

    q: float = 0.0
    """joint position [rad]"""
    dq: float = 0.0
    """joint velocity [rad/s]"""
    tau_measured: float = 0.0
    """current-derived joint torque [N m]"""
    tau_command: float = 0.0
    """torque the drive is asked to produce [N m]"""
    brake_released: bool = False
    """holding brake open (only in operation enabled)"""
    torque_limited: bool = False
    """the drive could not produce tau_command (current or max-torque limit)"""


class JointNode(Cia402Drive):
    """A joint drive on the plant: the target torque goes to ``io.tau_command`` (limited by
    0x6072 of the rated torque), the plant's q, dq and current-derived torque come back."""

    def __init__(self, node_id: int, params: JointParams, io: JointIO, *, period_ns: int,
                 realtime: bool = False, fd: bool = False):
        self.io = io
        super().__init__(node_id, ObjectStore(joint_dictionary(params), node_id), realtime=realtime, fd=fd)
        self.params = params
        self.period_ns = period_ns
        self.torque_scale = params.torque_scale
        """PDO torque scale [N m/count] (0x2000)"""
        self._rated_torque = params.rated_torque
        """0x6076 [N m] (the params are frozen)"""
        self._permille_scale = params.rated_torque / 1000
        """N m per count of 0x6077 (per mille of the rated torque)"""

    def on_power_state(self) -> None:
        self.io.brake_released = self.state.brake_released
        if not self.state.brake_released:
            self.io.tau_command = 0.0

    def internal_limit(self) -> bool:
        return self.io.torque_limited

    def apply_target(self) -> None:
        if self.state is not Ds402State.OPERATION_ENABLED:
            self.io.tau_command = 0.0
            return
        get = self.store.get
        limit = self._rated_torque * min(get(0x6072), 1000) / 1000.0
        tau = c.torque_from_counts(get(0x2003), self.torque_scale)
        self.io.tau_command = -limit if tau < -limit else limit if tau > limit else tau

    def sample(self) -> None:
        """Copy the plant's joint state into the dictionary (saturated to the object ranges)."""
        io = self.io
        # 0x6077 in CiA units: per mille of the rated torque
        pos, vel, vel16, tau, permille = c.joint_sample_counts(io.q, io.dq, io.tau_measured, self.torque_scale,
                                                                self._permille_scale)
        self.store.set_many({(0x6064, 0): pos, (0x606C, 0): vel, (0x2001, 0): vel16, (0x2002, 0): tau,
                             (0x6077, 0): permille})
        self._publish_internal_limit()


# ====================================================================== F/T sensor

@dataclass
class WrenchIO:
    """What the plant gives the F/T node: the wrench the environment exerts on the robot,
    in the sensor (= end-effector) frame, SI units, noise and offset included."""

    force: tuple[float, float, float] = (0.0, 0.0, 0.0)
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)
    status: int = 0


class FtNode(Cia301Node):
    """The force/torque sensor node (node 16 by default)."""

    def __init__(self, node_id: int, io: WrenchIO, *, realtime: bool = False, fd: bool = False):
        super().__init__(node_id, ObjectStore(ft_dictionary(), node_id), realtime=realtime, fd=fd)
        self.io = io
        self.samples = 0

    def on_sync(self, now_ns: int) -> list[Frame]:
        self.samples = (self.samples + 1) & 0xFFFF
        sat, (fx, fy, fz), (tx, ty, tz) = c.saturated_counts, self.io.force, self.io.torque
        self.store.set_many({
            (0x2100, 1): sat(fx, c.FORCE_SCALE, I16), (0x2100, 2): sat(fy, c.FORCE_SCALE, I16),
            (0x2100, 3): sat(fz, c.FORCE_SCALE, I16),
            (0x2101, 1): sat(tx, c.FT_TORQUE_SCALE, I16), (0x2101, 2): sat(ty, c.FT_TORQUE_SCALE, I16),
            (0x2101, 3): sat(tz, c.FT_TORQUE_SCALE, I16),
            (0x2102, 0): self.io.status, (0x2103, 0): self.samples})
        return []


# ====================================================================== CAN FD arm hub

class HubNode(Cia301Node):
    """The CAN FD arm hub (``bus.fd_arm_tpdo``, node 32 by default): the arm's gateway, a
    CANopen device of its own (NMT, heartbeat, boot-up, SDO server, its dictionary
    :func:`drivers.protocol.od.hub_dictionary`) on the arm's internal backplane to its
    joints. At each SYNC it takes every joint's values as the joint sampled them at that
    SYNC (the joint TPDO1's objects 0x6064, 0x2001, 0x2002, in their counts) and sends
    them in its one CAN FD TPDO1. The backplane is the joints' dictionaries: the arm hands
    the SYNC to the joints before the hub (:class:`sim_target.arm.SimArm`)."""

    def __init__(self, node_id: int, joints: list[JointNode], *, device_name: str, realtime: bool = False):
        super().__init__(node_id, ObjectStore(hub_dictionary([j.node_id for j in joints], device_name), node_id),
                         realtime=realtime, fd=True)
        self.joints = joints

    def on_sync(self, now_ns: int) -> list[Frame]:
        store = self.store
        for k, j in enumerate(self.joints, 1):  # the backplane: the values the joint sampled at this SYNC
            js = j.store
            store.set(HUB_POSITION_INDEX, k, js.get(0x6064))
            store.set(HUB_VELOCITY_INDEX, k, js.get(0x2001))
            store.set(HUB_TORQUE_INDEX, k, js.get(0x2002))
        return []
