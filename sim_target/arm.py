"""The simulated arm on the bus: joint nodes + F/T node around one plant (on the CAN FD
profile also the arm hub, which sends the joints' feedback in one frame).

:class:`SimArm` is sans I/O like the nodes: ``handle(cob_id, data, now)`` returns the
frames to send. At a SYNC every node first applies its latched RPDO and samples (so all
TPDOs of cycle k describe the same instant); in lock-step mode the plant then integrates
exactly one period (DESIGN 3.4). In real-time mode the runner advances the plant on the
sim's own clock with :meth:`advance`.
"""
from __future__ import annotations

import math
from collections import deque
from typing import Sequence

import numpy as np

from drivers.protocol import node_kernels as nk
from drivers.protocol.frame import Frame
from drivers.protocol.constants import COB_SYNC, UNCONFIGURED_NODE_ID, emcy_cob, heartbeat_cob, sdo_tx_cob, tpdo_cob
from drivers.protocol.eds_import import DeviceFile
from drivers.protocol.od import IDENTITY_INDEX, TPDO_COMM_INDEX, JointParams
from drivers.slave.node import SyncGroup, default_compiled
from scenario import Scenario
from sim_target.devices import BoundJointIO, BoundWrenchIO, FtNode, HubNode, JointIO, JointNode, WrenchIO
from sim_target.drivetrain import DriveParams, DriveTrain
from sim_target.extra_nodes import check_joints, check_node_ids, extra_node
from sim_target.plant import ArmPlant
from sim_target.world import World

DEFAULT_TORQUE_SCALE = {"lwa3": (0.05, 0.05, 0.01, 0.01, 0.01, 0.01, 0.01), "planar3": (0.01,) * 3}
LOOP_KV_T_PER_M = 0.3
"""the drives' factory tuning of their velocity loop (csp, csv): K_v T / J = 0.3 at the home
pose (T the SYNC period, J the joint's apparent inertia, its rotor's N^2 J_m included), a
bandwidth K_v / J = 0.3 / T; the integral's corner and the position loop's gain are a tenth
of it"""
JITTER_STREAM = 3
"""The second word of plant.delay_jitter_cycles's seed ([run.seed, JITTER_STREAM]; the world's
phases are stream 1, bus.loss's 2)."""
LOOP_FRACTION = 0.1
"""K_i / K_v and the position loop gain, as fractions of the velocity loop's bandwidth"""


def joint_params(scenario: Scenario, plant: ArmPlant) -> list[JointParams]:
    """The per-joint values each node exposes over SDO, from the scenario and the URDF."""
    out = []
    model = scenario.robot.model
    T = scenario.run.period_ns * 1e-9
    inertia = plant.apparent_inertia()  # the plant at its start (the home pose)
    for i in range(plant.nq):
        kv = LOOP_KV_T_PER_M * float(inertia[i]) / T
        drive = scenario.plant.drives[i] if scenario.plant.drives else None
        rated = drive.rated_torque if drive else float(plant.model.effortLimit[i])
        scale = drive.torque_scale if drive else DEFAULT_TORQUE_SCALE[model][i]
        gear = drive.gear_ratio if drive else 1.0
        # gear ratio as motor revs : shaft revs in integers (0x6091), 3 decimals kept
        motor, shaft = (round(gear), 1) if float(gear).is_integer() else (round(gear * 1000), 1000)
        out.append(JointParams(
            gear_motor_revs=motor, gear_shaft_revs=shaft,
            rated_torque_mnm=round(rated * 1000), torque_scale_unm=round(scale * 1e6),
            position_min_urad=round(plant.lower[i] * 1e6), position_max_urad=round(plant.upper[i] * 1e6),
            velocity_max_mrad_s=round(float(plant.model.velocityLimit[i]) * 1000),
            device_name=f"{model} joint {i + 1}",
            velocity_gain_mnm_s=round(kv * 1000), velocity_integral_mnm=round(kv * LOOP_FRACTION * LOOP_KV_T_PER_M / T * 1000),
            position_gain_mhz=round(LOOP_FRACTION * LOOP_KV_T_PER_M / T * 1000),
        ))
    return out


class SimArm:
    """All nodes of one arm and its plant.

    ``compiled`` (default: unless ``HIL_REFERENCE_PATH=1``): the nodes keep their PDO objects
    in one process image and a SYNC is answered by one compiled call for all of them
    (:class:`drivers.slave.node.SyncGroup`), the plant's values in one IO array; a SYNC
    on which a node needs a CiA 301/402 service goes the Python path, node by node, which
    is the reference (``compiled=False``: the same frames)."""

    def __init__(self, scenario: Scenario, *, lockstep: bool = True, compiled: bool | None = None,
                 extra_devices: Sequence[DeviceFile] = ()):
        self.compiled = default_compiled() if compiled is None else compiled
        self.scenario = scenario
        self.lockstep = lockstep
        self.period_ns = scenario.run.period_ns
        r = scenario.robot
        drive = None
        if not scenario.plant.ideal:
            drive = DriveTrain(DriveParams.from_config(scenario.plant.drives, scenario.plant.friction,
                                                       scenario.plant.friction_scale))
        self.plant = ArmPlant(r.urdf_path, r.home, gravity=scenario.robot.gravity,
                                    mass_scale=scenario.plant.mass_scale,
                                    substep_s=scenario.plant.substep_s, drive=drive, compiled=self.compiled)
        nq = self.plant.nq
        self._io = np.zeros((nq + 1, nk.IO_WIDTH)) if self.compiled else None
        """compiled: the plant IO array, a row per joint then the F/T sensor's (``nk.IO_*``)"""
        self.joint_io = [BoundJointIO(self._io, i) for i in range(nq)] if self.compiled else [JointIO() for _ in range(nq)]
        self.params = joint_params(scenario, self.plant)
        self.fd = scenario.bus.fd
        """CAN FD bus profile (``bus.fd``): the nodes take FD frames and PDOs of up to 64 bytes"""
        replaced = check_joints(extra_devices, nq, hub=scenario.bus.hub_node_id is not None)
        self.joints = [JointNode(nid, p, io, period_ns=self.period_ns, realtime=not lockstep, fd=self.fd,
                                 compiled=self.compiled)
                       for k, (nid, p, io) in enumerate(zip(r.joint_ids, self.params, self.joint_io), 1)
                       if k not in replaced]
        """the arm's joint nodes: one per plant joint but those a device file's drive replaces
        (``--extra-node FILE:joint=K``)"""
        self.wrench_io = BoundWrenchIO(self._io, nq) if self.compiled else WrenchIO()
        self.world = World(scenario.world, self.plant.ee_position(), scenario.run.tare_s, seed=scenario.run.seed)
        self.rng = np.random.default_rng(scenario.run.seed)
        self.f_ext = np.zeros(3)
        """external force applied over the last interval, world frame [N] (/sim/truth's f_ext):
        the held profiles' plus a wall's mean over the interval's substeps (it acts at every
        substep: sim_target.world)"""
        self.f_sample = self.f_ext
        """the external force the F/T sensor reads at this sample, world frame [N]: the held
        profiles' (as applied over the last interval) plus a wall's at the plant's state now;
        without a wall ``f_ext`` itself"""
        self.ft = FtNode(r.ft_node_id, self.wrench_io, realtime=not lockstep, fd=self.fd, compiled=self.compiled)
        hub_id = scenario.bus.hub_node_id
        self.hub = (HubNode(hub_id, self.joints, device_name=f"{r.model} CAN FD arm hub", realtime=not lockstep,
                            compiled=self.compiled)
                    if hub_id is not None else None)
        """the CAN FD arm hub (``bus.fd_arm_tpdo``): after the joints, so that at a SYNC it
        sends what they sampled at that SYNC"""
        self.nodes = [*self.joints, self.ft] + ([self.hub] if self.hub is not None else [])
        self.group = SyncGroup(self.nodes, self._io) if self.compiled else None
        """compiled: the nodes answered by one kernel call per SYNC"""
        check_node_ids(extra_devices, {n.node_id: f"that of the arm's {type(n).__name__}" for n in self.nodes})
        self.extra = [extra_node(dev, realtime=not lockstep, fd=self.fd, joint_io=self.joint_io)
                      for dev in extra_devices]
        """devices from an EDS/DCF (``--extra-node``): plain dictionary nodes, or CiA 402 drives
        on a plant joint's IO, on the same bus after the arm's nodes (they answer a SYNC on
        the Python path, after the group)"""
        self.nodes += self.extra
        self._all_nodes = tuple(self.nodes)
        """every node on the arm's bus, in order (one in bus-off is out of ``nodes``)"""
        self._routes: dict[int, tuple[tuple, tuple]] = {}
        """COB-ID -> (the nodes that want it, the others), from each node's ``wants``: asked
        once per COB-ID instead of per frame, dropped when a node's answer may change or
        ``nodes`` changes (a device taken off the bus)"""
        self._routed_nodes: list = []
        """the ``nodes`` the routes were made for (set up, with each node's
        ``on_routing_change``, by the first frame)"""
        self.cycles = 0
        self.sim_time_ns = 0
        self.advance_pending = False
        self.truth = None
        """optional :class:`logformat.truth.TruthWriter`"""
        self._sync_state = None
        d, jitter = scenario.plant.delay_cycles, scenario.plant.delay_jitter_cycles
        self._held = deque(np.zeros(self.plant.nq) for _ in range(d - 1)) if d > 1 and not jitter else None
        """plant.delay_cycles > 1 (no jitter): the commands latched at the last d - 1 SYNCs, oldest first"""
        self._jitter = jitter
        """plant.delay_jitter_cycles: J > 0, each command's delay d - 1 + U{0..J} SYNCs"""
        self._in_flight: deque[tuple[int, np.ndarray]] = deque()
        """plant.delay_jitter_cycles > 0: (the SYNC it acts from, the command), oldest first"""
        self._arrival = 0
        """the SYNC index the newest command in flight acts from (the wire keeps order)"""
        self._jitter_rng = np.random.default_rng((scenario.run.seed, JITTER_STREAM))
        self._tau_acting = np.zeros(self.plant.nq)
        """plant.delay_cycles > 1 or a jitter: the command acting now [N m]"""
        counts = scenario.plant.encoder_counts
        self.encoder_quantum = 2 * math.pi / counts if counts else 0.0
        """plant.encoder_counts: the joint encoders' position quantum [rad] (0: none)"""
        self._encoder_last: tuple[np.ndarray, int, np.ndarray] | None = None
        """the last quantised sample (q [rad], sim time [ns], the velocity reported [rad/s]):
        the next velocity is the difference from it"""
        self._drifts = any(scenario.world.sensor.drift_n_s)
        """world.sensor.drift_n_s is not zero (fixed at construction)"""
        self._drift_from_ns: int | None = None
        """world.sensor.drift_n_s: the sim time [ns] the F/T bias starts drifting, the end of
        the controller's tare window (run.tare_s after the first SYNC, the controller's first
        cycle: sim time 0 in lock-step, after the bring-up in real time); None before it"""
        self._publish()

    def transmitted_cob_ids(self) -> set[int]:
        """COB-IDs this arm's nodes send (their echo on udp_multicast is not input); a node
        without a node id (waiting for LSS) sends none of them yet."""
        ids = set()
        for n in self.nodes:
            nid = n.node_id
            if nid == UNCONFIGURED_NODE_ID:
                continue
            ids |= {emcy_cob(nid), sdo_tx_cob(nid), heartbeat_cob(nid), *(tpdo_cob(n, nid) for n in (1, 2, 3, 4))}
        for n in self.extra:  # a device file's TPDOs may have COB-IDs of their own
            ids |= {n.store.get(i, 1) & 0x7FF for i in range(TPDO_COMM_INDEX, TPDO_COMM_INDEX + 4)
                    if n.store.od.has_entry(i, 1)}
        return ids

    def node(self, node_id: int):
        """The arm's node ``node_id`` (KeyError naming the arm's node ids if none)."""
        for n in self._all_nodes:
            if n.node_id == node_id:
                return n
        raise KeyError(f"no node {node_id} in this arm: expected one of "
                       f"{', '.join(str(n.node_id) for n in self._all_nodes)}")

    def bus_off(self, node_id: int, now_ns: int) -> None:
        """Node ``node_id``'s CAN controller goes bus-off: the node is off the bus (out of
        ``nodes``: it receives nothing, sends nothing, its tick is not run) until
        :meth:`back_on_bus`."""
        n = self.node(node_id)
        if n in self.nodes:
            n.can_bus_off(now_ns)
            self.nodes = [m for m in self.nodes if m is not n]

    def back_on_bus(self, node_id: int, now_ns: int) -> None:
        """Node ``node_id`` recovered from bus-off: back on the bus in its place, its EMCY
        0x8140 sent with its next tick (``Cia301Node.can_bus_off_recovered``)."""
        n = self.node(node_id)
        if n not in self.nodes:
            on = {id(m) for m in self.nodes} | {id(n)}
            self.nodes = [m for m in self._all_nodes if id(m) in on]
            n.can_bus_off_recovered(now_ns)

    def add_unconfigured_ft(self, serial_number: int) -> FtNode:
        """Put a spare F/T sensor on the bus: not mounted (it reads zero), without a node id
        (0xFF), so that at power-on it waits for LSS (CiA 305) until a master gives it one
        (``python -m sim_target --unconfigured-ft SERIAL``). ``serial_number`` (1..0xFFFFFFFF)
        tells its LSS address (0x1018) from the arm's own F/T sensor's (serial 0). It is
        answered in Python, after the compiled group's kernel call."""
        own = self.ft.store.get(IDENTITY_INDEX, 4)
        if not 0 <= serial_number <= 0xFFFF_FFFF or serial_number == own:
            raise ValueError(f"serial number {serial_number} of the spare F/T sensor: 0..0xFFFFFFFF other than the "
                             f"arm's own F/T sensor's ({own}), which shares its vendor, product and revision")
        node = FtNode(UNCONFIGURED_NODE_ID, WrenchIO(), realtime=not self.lockstep, fd=self.fd, compiled=False,
                      serial_number=serial_number)
        self.nodes.append(node)
        self._all_nodes += (node,)
        return node

    def power_on(self, now_ns: int) -> list[Frame]:
        out: list[Frame] = []
        for n in self.nodes:
            out += n.power_on(now_ns)
        return out

    def handle(self, cob_id: int, data: bytes, now_ns: int, *, rtr: bool = False) -> list[Frame]:
        if self.nodes != self._routed_nodes:  # identities first: ~0.1 us for 8 nodes
            self._routes.clear()
            self._routed_nodes = list(self.nodes)
            for n in self.nodes:
                n.on_routing_change = self._routes.clear
        route = self._routes.get(cob_id)
        if route is None:
            wants = [n.wants(cob_id) for n in self.nodes]
            route = self._routes[cob_id] = (tuple(n for n, w in zip(self.nodes, wants) if w),
                                            tuple(n for n, w in zip(self.nodes, wants) if not w))
        wanting, others = route  # a node's handle changes only its own answer to wants
        out = None
        group = self.group
        if cob_id == COB_SYNC and not rtr and len(data) == 1 and group is not None \
                and wanting[:len(group.nodes)] == group.nodes:
            out = group.answer(data[0], now_ns)  # None: a node needs the Python path
            if out is not None:  # the nodes outside the group (extra devices, a spare) after its
                for n in wanting[len(group.nodes):]:
                    out += n.handle(cob_id, data, now_ns, rtr=rtr)
        if out is None:
            out = []
            for n in wanting:
                out += n.handle(cob_id, data, now_ns, rtr=rtr)
        for n in others:
            n.counters["other_traffic"] += 1
        if cob_id == COB_SYNC and not rtr:
            self.cycles += 1
            if self._drift_from_ns is None:  # the controller's tare window starts at its first SYNC
                self._drift_from_ns = self.sim_time_ns + round(self.scenario.run.tare_s * 1e9)
            if self._held is not None:
                self._hold_commands()
            elif self._jitter:
                self._jitter_commands()
            self._sync_state = (self.plant.q.copy(), self.plant.dq.copy(), self.sim_time_ns)
            if self.lockstep:
                self.advance_pending = True  # the runner integrates after sending the TPDOs
        return out

    def _hold_commands(self) -> None:
        """plant.delay_cycles: latch this SYNC's commands, act with the one d - 1 SYNCs old.
        A joint whose brake is closed at this SYNC (its drive left operation enabled: quick
        stop, disable, fault) drops what it held: a re-enabled drive never acts with a
        command from before its stop. A stop that keeps the brake open (none of the shipped
        drives' does) would act with the held commands for d - 1 more periods, as a drive
        with that much internal delay would."""
        self._held.append(np.array([io.tau_command for io in self.joint_io]))
        self._tau_acting = self._held.popleft()
        self._drop_for_stopped((*self._held, self._tau_acting))

    def _drop_for_stopped(self, commands) -> None:
        """Zero, in each of ``commands``, the joints whose brake is closed at this SYNC."""
        stopped = [i for i, io in enumerate(self.joint_io) if not io.brake_released]
        for held in commands:
            held[stopped] = 0.0

    def _jitter_commands(self) -> None:
        """plant.delay_jitter_cycles = J: the command latched at SYNC n acts from SYNC n + d -
        1 + x, x uniform in {0, ..., J} (seeded [run.seed, JITTER_STREAM]), never before the
        one latched before it (a bus delivers one sender's frames in order: a late command
        holds back the next); at each SYNC the newest command that has arrived acts, the
        older ones it overtook never do. J = 0 is plant.delay_cycles alone. A joint whose
        brake is closed drops what is in flight for it, as :meth:`_hold_commands`."""
        n = self.cycles
        due = n + self.scenario.plant.delay_cycles - 1 + int(self._jitter_rng.integers(0, self._jitter + 1))
        self._arrival = max(self._arrival, due)
        self._in_flight.append((self._arrival, np.array([io.tau_command for io in self.joint_io])))
        while self._in_flight and self._in_flight[0][0] <= n:
            self._tau_acting = self._in_flight.popleft()[1]
        self._drop_for_stopped((*(held for _, held in self._in_flight), self._tau_acting))

    def finish_cycle(self) -> None:
        """Lock-step: integrate exactly one period after this SYNC's TPDOs went out; then
        record the cycle's truth (if a truth writer is attached)."""
        if self.advance_pending:
            self.advance_pending = False
            self.advance(self.period_ns)
        if self.truth is not None and self._sync_state is not None:
            q, dq, t_ns = self._sync_state
            self._sync_state = None
            self.truth.write(self.cycles - 1, t_ns, self.f_ext, self.plant.friction_torque(), q, dq)

    def tick(self, now_ns: int) -> list[Frame]:
        out: list[Frame] = []
        for n in self.nodes:
            out += n.tick(now_ns)
        return out

    def commands(self) -> tuple[np.ndarray, np.ndarray]:
        """(the joint torques acting now [N m], the joints whose brake is closed): what
        :meth:`advance` integrates with; taken before a SYNC to integrate, after the answer,
        a gap that the commands of the last cycle acted in."""
        tau = (np.array([io.tau_command for io in self.joint_io]) if self._held is None and not self._jitter
               else self._tau_acting.copy())  # plant.delay_cycles > 1 or a jitter: the command in the drives
        return tau, np.array([not io.brake_released for io in self.joint_io])

    def advance(self, duration_ns: int, commands: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """Integrate the plant for ``duration_ns`` with the drives' current commands (or
        ``commands``, from :meth:`commands`); the external force is evaluated at the start
        of the interval and held over it, but a wall's, which the plant evaluates at every
        substep from that substep's state (``World.wall_force``: a stiff spring held over a
        period would feed energy into the contact)."""
        tau, brake = self.commands() if commands is None else commands
        p, _, J = self.plant.ee_kinematics()  # at the state the last period ended in
        t = self.sim_time_ns * 1e-9
        if self.world.has_walls:  # the walls at every substep, from its own state (sim_target.world)
            held = self.world.held_force(t, p, J @ self.plant.dq)
            wall_mean = self.plant.step(tau, brake, duration_ns * 1e-9, held,
                                        contact=lambda pp, vv: self.world.wall_force(t, pp, vv))
            self.f_ext = held + wall_mean  # the truth: what acted over the interval
            p, _, J = self.plant.ee_kinematics()
            # what the sensor reads at this sample: the walls at the state the interval ended in
            self.f_sample = held + self.world.wall_force(t, p, J @ self.plant.dq)
        else:
            self.f_ext = self.f_sample = self.world.force(t, p, J @ self.plant.dq)
            self.plant.step(tau, brake, duration_ns * 1e-9, self.f_ext if self.f_ext.any() else None)
        self.sim_time_ns += duration_ns
        self._publish()

    def _publish_wrench(self) -> None:
        """F/T sensor: the force the environment exerts on the robot, in the sensor (= end
        effector) frame, plus the scenario's offset, its drift since the end of the
        controller's tare window (world.sensor.drift_n_s [N/s], :attr:`_drift_from_ns`) and
        Gaussian noise."""
        sc = self.scenario.world.sensor
        R = self.plant.ee_kinematics()[1]
        bias = np.asarray(sc.offset_n)
        if self._drifts and self._drift_from_ns is not None and self.sim_time_ns > self._drift_from_ns:
            bias = bias + np.asarray(sc.drift_n_s) * ((self.sim_time_ns - self._drift_from_ns) * 1e-9)
        f = R.T @ self.f_sample + bias + (self.rng.normal(0.0, sc.noise_n, 3) if sc.noise_n else 0.0)
        t = self.rng.normal(0.0, sc.noise_nm, 3) if sc.noise_nm else np.zeros(3)
        self.wrench_io.force = tuple(float(x) for x in f)
        self.wrench_io.torque = tuple(float(x) for x in t)

    def sampled_joints(self) -> tuple[np.ndarray, np.ndarray]:
        """(q [rad], dq [rad/s]) as the drives sample them: the plant's, or with
        plant.encoder_counts q rounded to the encoder's quantum and dq the difference of two
        quantised samples over the sim time between them (0 at the first sample, the arm at
        rest). Called once per publish (it keeps the last sample)."""
        p = self.plant
        if not self.encoder_quantum:
            return p.q, p.dq
        qq = np.round(p.q / self.encoder_quantum) * self.encoder_quantum
        last = self._encoder_last
        dt_ns = self.sim_time_ns - last[1] if last is not None else 0
        dq = (qq - last[0]) / (dt_ns * 1e-9) if dt_ns > 0 else (np.zeros_like(qq) if last is None else last[2])
        self._encoder_last = (qq, self.sim_time_ns, dq)
        return qq, dq

    def _publish(self) -> None:
        """Plant state -> joint IO (measured torque: current-derived, or the ideal source's);
        q and dq as the drives sample them (:meth:`sampled_joints`), the same for both paths."""
        self._publish_wrench()
        q, dq = self.sampled_joints()
        if self._io is not None:  # compiled: the same values, written into the IO array at once
            io, p, nq = self._io, self.plant, self.plant.nq
            io[:nq, nk.IO_Q] = q
            io[:nq, nk.IO_DQ] = dq
            io[:nq, nk.IO_TAU_MEASURED] = np.where(io[:nq, nk.IO_BRAKE] != 0.0, p.tau_measured, 0.0)
            io[:nq, nk.IO_LIMITED] = p.torque_limited
            io[:nq, nk.IO_Q][~np.isfinite(io[:nq, nk.IO_Q])] = 0.0
            return
        for i, io in enumerate(self.joint_io):
            io.q = float(q[i])
            io.dq = float(dq[i])
            io.tau_measured = float(self.plant.tau_measured[i]) if io.brake_released else 0.0
            io.torque_limited = bool(self.plant.torque_limited[i])
            if not math.isfinite(io.q):
                io.q = 0.0
