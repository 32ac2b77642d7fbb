"""The scenario file (DESIGN 3.6): schema, loader and validator.

One YAML file with the sections ``robot``, ``bus``, ``run``, ``controller``, ``plant``,
``world``. It is read by :mod:`scenario.yamlfile` and validated once, into frozen
dataclasses; every error names the file, the line, the key path and what was expected.
It imports nothing of the project beyond its own package (only the standard library and
PyYAML).

The controller process is given :class:`ControllerView` (``robot``, ``bus``, ``run``,
``controller``), never ``plant`` or ``world``.
"""
from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, Union

import yaml

from scenario.yamlfile import ConfigError, OriginMark, YamlDoc, is_null, kind, load_yaml, plain_node, walk

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
ROBOT_DOF = {"planar3": 3, "lwa3": 7}
"""Joint count of each robot model."""
TASK_DIM = {"planar3": 2, "lwa3": 3}
"""Task-space dimension (end-effector position axes) of each robot model."""
ROBOT_DIR = Path(__file__).resolve().parent / "robots"
HOME_Q0 = {"planar3": (0.4, 1.2, 0.9), "lwa3": (0.0, 0.5, 0.0, 1.3, 0.0, 0.8, 0.0)}
"""Default initial joint positions [rad]: away from singularities and joint limits."""


def period_ns_of(rate_hz: float) -> int:
    """Control period in integer ns of a rate [Hz] (333 Hz -> 3,003,003 ns, DESIGN 3.4)."""
    return round(1e9 / rate_hz)


def default_urdf(model: str) -> Path:
    """The shipped URDF of a robot model (one source for the sim and the controller)."""
    return ROBOT_DIR / f"{model}.urdf"


def _f(default=dataclasses.MISSING, *, lo=None, hi=None, lo_open=False, doc="", factory=None, requires=None):
    """A schema field: range [lo, hi] (``lo_open``: lo excluded) and a one-line doc with unit.
    ``requires``: the name of a boolean sibling (or a tuple of them) without which the key
    may not be given (checked in the cross-checks; left out of :func:`to_plain` and
    :func:`flatten` while a sibling is false)."""
    md = {"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc, "requires": requires}
    if factory is not None:
        return field(default_factory=factory, metadata=md)
    return field(default=default, metadata=md)


def _present(obj: Any, f: dataclasses.Field) -> bool:
    """False for a key whose ``requires`` siblings are not all true (e.g. bus.data_bitrate
    without bus.fd): such a key is not part of the configuration."""
    req = f.metadata.get("requires")
    if not req:
        return True
    return all(getattr(obj, r) for r in ((req,) if isinstance(req, str) else req))


# --------------------------------------------------------------------------- sections

@dataclass(frozen=True, kw_only=True)
class RobotConfig:
    model: Literal["planar3", "lwa3"] = _f(doc="robot model")
    urdf: str | None = _f(None, doc="URDF path (relative to the scenario file); default: shipped model")
    node_ids: tuple[int, ...] | None = _f(None, lo=1, hi=127, doc="joint node ids; default 1..n")
    ft_node_id: int = _f(16, lo=1, hi=127, doc="F/T sensor node id")
    q0: tuple[float, ...] | None = _f(None, doc="initial joint positions [rad]; default: model's home")
    gravity: bool = _f(True, doc="gravity acts on the arm as mounted (false: the planar arm lies in a horizontal plane); known to sim and controller")

    @property
    def dof(self) -> int:
        return ROBOT_DOF[self.model]

    @property
    def task_dim(self) -> int:
        return TASK_DIM[self.model]

    @property
    def urdf_path(self) -> Path:
        return Path(self.urdf) if self.urdf is not None else default_urdf(self.model)

    @property
    def home(self) -> tuple[float, ...]:
        return self.q0 if self.q0 is not None else HOME_Q0[self.model]

    @property
    def joint_ids(self) -> tuple[int, ...]:
        return self.node_ids if self.node_ids is not None else tuple(range(1, self.dof + 1))


@dataclass(frozen=True, kw_only=True)
class BusFault:
    """One CAN error state put on a station, or on the whole bus, during a run (bus.faults;
    docs/RELIABILITY.md, CAN error states)."""

    at_s: float = _f(lo=0.0, lo_open=True, hi=86_400.0,
                     doc="when [s] after the first SYNC, in control periods: the fault acts from cycle "
                         "round(at_s / period) on (the station misses that SYNC if it goes bus-off)")
    state: Literal["error_passive", "bus_off", "error_frame"] = _f(
        doc="error_passive: the station's controller goes error passive (a node sends EMCY 0x8120 once and keeps "
            "working); bus_off: it sends and receives nothing until its restart (a node then sends EMCY 0x8140 "
            "and follows 0x1029:01; the master's own is a safe stop); error_frame: it signals one bus error (a "
            "bit-stuffing error), an error frame every other station receives")
    node: int | None = _f(None, lo=1, hi=127, doc="the station: this node of the arm (a joint, the F/T sensor, "
                                                  "the CAN FD hub); with neither node nor master: every station")
    master: bool = _f(False, doc="the station is the master's own CAN controller (the project's in-process buses "
                                 "only: virtual, udp_multicast)")
    restart_ms: float | None = _f(None, lo=0.0, lo_open=True, hi=60_000.0,
                                  doc="bus_off only: how long the controller stays off the bus [ms], as SocketCAN's "
                                      "restart-ms; default the bus-off recovery, 128 x 11 recessive bits at "
                                      "bus.bitrate (1.408 ms at 1 Mbit/s)")


@dataclass(frozen=True, kw_only=True)
class BusLoss:
    """Cyclic frames lost on the wire (bus.loss; docs/RELIABILITY.md, "Frame loss"): each frame
    of a kind lost with its probability, drawn from run.seed on a stream of its own per kind,
    from cycle 1 on (cycle 0's answer is the start-up's, which the master waits for);
    lock-step on the in-process bus of ``hil run`` only (sim_target/inline.py)."""

    tpdo: float = _f(0.0, lo=0.0, hi=1.0,
                     doc="probability that a cyclic TPDO on its way to the master is lost (a joint's TPDO1, "
                         "the F/T sensor's TPDO1 and TPDO2, the CAN FD arm hub's TPDO): the master's stale rule "
                         "takes it as missing at the receive deadline")
    rpdo: float = _f(0.0, lo=0.0, hi=1.0,
                     doc="probability that a torque RPDO on its way to the drives is lost (a joint's RPDO1, a "
                         "packed RPDO, the CAN FD arm RPDO): the drives keep the torque they latched last")

    @property
    def any(self) -> bool:
        """Whether any frame may be lost."""
        return self.tpdo > 0 or self.rpdo > 0


@dataclass(frozen=True, kw_only=True)
class BusConfig:
    spec: str = _f("auto", doc="INTERFACE:CHANNEL or auto (DESIGN 3.1)")
    bitrate: int = _f(1_000_000, lo=10_000, hi=1_000_000, doc="nominal bit rate [bit/s] for load accounting")
    packed_rpdo: bool = _f(False, doc="send torques in packed RPDOs (up to 4 joints per frame); classic CAN only")
    fd: bool = _f(False, doc="CAN FD bus profile: every frame an FD frame with bit-rate switch, one FD arm RPDO "
                             "carrying every joint's controlword and torque and (bus.fd_arm_tpdo) one arm TPDO "
                             "carrying every joint's q, dq, tau (docs/PROTOCOL.md, CAN FD profile); "
                             "false: classic CAN")
    data_bitrate: int = _f(5_000_000, lo=1_000_000, hi=8_000_000, requires="fd",
                           doc="CAN FD data-phase bit rate [bit/s] for load accounting (bus.fd: true only; "
                               "at least 1 Mbit/s, the highest nominal bus.bitrate; at most 8 Mbit/s, SIC "
                               "transceivers)")
    fd_arm_tpdo: bool = _f(True, requires="fd",
                           doc="CAN FD only: the arm hub (bus.fd_hub_node_id) sends every joint's q, dq and tau in "
                               "one CAN FD TPDO per SYNC and the joints' own TPDO1 are switched off at bring-up "
                               "(docs/PROTOCOL.md, CAN FD profile); false: one TPDO1 per joint as on classic CAN")
    fd_hub_node_id: int = _f(32, lo=1, hi=127, requires=("fd", "fd_arm_tpdo"),
                             doc="node id of the CAN FD arm hub (bus.fd and bus.fd_arm_tpdo only); its arm TPDO "
                                 "is its TPDO1, 0x180 + this id")
    """default: drivers.protocol.constants.FD_HUB_NODE_ID (scenario/ imports nothing of the project)"""
    heartbeat_ms: int = _f(100, lo=10, hi=10_000, doc="producer heartbeat time of every node [ms]")
    heartbeat_consumer_ms: int = _f(250, lo=20, hi=65_535,
                                    doc="heartbeat consumer time, the nodes' for the master's heartbeat (0x1016) "
                                        "and the master's for theirs [ms]; at least 2 x heartbeat_ms")
    rpdo_timeout_ms: int = _f(20, lo=1, hi=65_535,
                              doc="RPDO deadline monitoring of every joint (event timer 0x1400+n sub 5), "
                                  "real time only [ms]")
    sync_watchdog_ms: int = _f(20, lo=1, hi=65_535,
                               doc="SYNC watchdog of every joint (0x2010): no SYNC for this long is SYNC loss, "
                                   "real time only [ms]")
    rx_deadline_fraction: float = _f(0.5, lo=0.05, hi=0.95,
                                     doc="receive deadline after SYNC, as a fraction of the period")
    record_frames: bool = _f(False, doc="log raw frames to /can/frames")
    wire_time: bool = _f(False, doc="the sim target emulates wire time at the bit rate: frames take their "
                                    "worst-case-stuffed duration on a shared bus, its own sent in arbitration order")
    faults: tuple[BusFault, ...] = _f(factory=tuple, doc="CAN error states put on stations during the run "
                                                         "(error passive, bus-off, error frames), in any order")
    loss: BusLoss = _f(factory=lambda: BusLoss(), doc="cyclic frames lost on the wire, seeded (lock-step on the "
                                                      "in-process bus only): bus.loss.tpdo, bus.loss.rpdo")

    @property
    def hub_node_id(self) -> int | None:
        """The CAN FD arm hub's node id when this bus has one (bus.fd and bus.fd_arm_tpdo), else None."""
        return self.fd_hub_node_id if self.fd and self.fd_arm_tpdo else None


@dataclass(frozen=True, kw_only=True)
class RunConfig:
    rate_hz: float = _f(lo=1.0, hi=10_000.0, doc="control rate [Hz]")
    duration_s: float = _f(10.0, lo=0.0, lo_open=True, hi=86_400.0, doc="run length [s]")
    mode: Literal["lockstep", "realtime"] = _f("lockstep", doc="DESIGN 3.4 time mode")
    tare_s: float = _f(0.5, lo=0.0, hi=60.0, doc="zero-force window at the start for the F/T tare [s]")
    seed: int = _f(0, lo=0, doc="random seed of the sim (noise)")

    @property
    def period_ns(self) -> int:
        """Control period in integer ns (333 Hz -> 3,003,003 ns)."""
        return period_ns_of(self.rate_hz)


@dataclass(frozen=True, kw_only=True)
class ImpedanceConfig:
    stiffness: tuple[float, ...] = _f(lo=0.0, doc="K, diagonal, per task axis [N/m]")
    damping: tuple[float, ...] = _f(lo=0.0, doc="D, diagonal, per task axis [N s/m]")
    nullspace_damping: float = _f(1.0, lo=0.0, doc="D_n (eq. 7) or k_nv (eq. 10) [N m s/rad or 1/s]")
    nullspace_stiffness: float = _f(0.0, lo=0.0, doc="K_n (eq. 7 only): xi_c += -K_n (q - q_start), "
                                                    "holds the posture in the null space [N m/rad]")
    position_desired: tuple[float, ...] | None = _f(None, doc="p_D [m]; default: EE position at start")


@dataclass(frozen=True, kw_only=True)
class NricConfig:
    enabled: bool = _f(True, doc="add the auxiliary input tau_a (eq. 24)")
    gamma: float = _f(0.3, lo=0.0, lo_open=True, doc="L2-gain bound gamma (eq. 25)")
    k_aux: tuple[float, ...] = _f(lo=0.0, doc="K_a of eq. 24 (the paper's K), diagonal, per joint [N m s/rad]")
    k_p: tuple[float, ...] = _f(lo=0.0, lo_open=True, doc="K_P of s = de_RN + K_P e_RN (eq. 19), diagonal [1/s]")
    delay_matched: bool = _f(True, doc="integrate the nominal plant with the torque the arm received (one-cycle delay)")


@dataclass(frozen=True, kw_only=True)
class NominalConfig:
    mass_scale: float = _f(1.0, lo=0.0, lo_open=True, doc="controller's link masses relative to the URDF")
    armature: tuple[float, ...] | None = _f(None, lo=0.0, doc="reflected rotor inertia the controller assumes, per joint [kg m^2]")


@dataclass(frozen=True, kw_only=True)
class DobConfig:
    bandwidth_hz: float = _f(20.0, lo=0.0, lo_open=True, doc="Q-filter bandwidth of the joint-space disturbance "
                                                           "observer (compensation dob) [Hz]")


@dataclass(frozen=True, kw_only=True)
class FrictionFfConfig:
    coulomb: tuple[float, ...] | None = _f(None, lo=0.0, doc="the controller's nominal Coulomb friction, joint side, "
                                                             "per joint (compensation friction_ff) [N m]")
    viscous: tuple[float, ...] | None = _f(None, lo=0.0, doc="the controller's nominal viscous friction, joint side, "
                                                             "per joint (compensation friction_ff) [N m s/rad]")
    velocity_eps: float = _f(0.01, lo=0.0, lo_open=True, doc="tanh smoothing of the Coulomb term [rad/s]")
    stiction: tuple[float, ...] | None = _f(None, lo=0.0, doc="the controller's breakaway friction, joint side, per "
                                                              "joint (default: the Coulomb values, no Stribeck "
                                                              "term) [N m]")
    stribeck_velocity: tuple[float, ...] | None = _f(None, lo=0.0, lo_open=True,
                                                     doc="the controller's Stribeck velocity, joint side, per joint "
                                                         "[rad/s] (with stiction)")
    scale: float = _f(1.0, lo=0.0, doc="the whole feed-forward times this (a sweep of the model's size)")


@dataclass(frozen=True, kw_only=True)
class SafetyConfig:
    torque_rate_limit: float = _f(1e5, lo=0.0, lo_open=True, doc="max |d tau / dt| per joint [N m/s]")
    torque_limit_fraction: float = _f(1.0, lo=0.0, lo_open=True, hi=1.0, doc="fraction of the joint's rated torque")
    max_stale_ms: float = _f(20.0, lo=0.0, hi=10_000.0,
                             doc="stale-TPDO time: a node's last value is reused (each use counted) while it "
                                 "has been missing for less than this, from the first SYNC it left unanswered "
                                 "(at most one period per SYNC), then the run stops, real time only [ms]")


COMPENSATIONS = ("nric", "none", "dob", "friction_ff")
"""The compensations of DESIGN 3.5 (``--compensation``): NRIC's auxiliary input (24) on the
impedance law, the impedance law alone, a joint-space disturbance observer, model-based
friction feed-forward (the controllers: ``controller.baselines.controller_factory``)."""


@dataclass(frozen=True, kw_only=True)
class ControllerConfig:
    impedance: ImpedanceConfig = _f(doc="desired impedance (eq. 5)")
    nric: NricConfig = _f(doc="NRIC gains (eq. 24)")
    law: Literal["nonredundant", "projection", "parameterization"] = _f(
        "projection", doc="eq. 5 (non-redundant), eq. 7 (null-space projection), eq. 10 (parameterization)")
    passive: bool = _f(False, doc="passive variant: Coriolis terms not cancelled")
    nominal: NominalConfig = _f(factory=lambda: NominalConfig(), doc="controller's nominal model")
    dob: DobConfig = _f(factory=lambda: DobConfig(), doc="disturbance-observer baseline (compensation dob)")
    friction_ff: FrictionFfConfig = _f(factory=lambda: FrictionFfConfig(),
                                       doc="friction-feedforward baseline (compensation friction_ff): the "
                                           "controller's own nominal friction model")
    safety: SafetyConfig = _f(factory=lambda: SafetyConfig(), doc="safety chain")


@dataclass(frozen=True, kw_only=True)
class DriveConfig:
    gear_ratio: float = _f(lo=1.0, doc="N, motor revolutions per joint revolution")
    rotor_inertia: float = _f(lo=0.0, doc="J_m, motor side [kg m^2] (reflected: N^2 J_m)")
    torque_constant: float = _f(lo=0.0, lo_open=True, doc="k_t [N m/A]")
    resistance: float = _f(lo=0.0, lo_open=True, doc="phase-to-phase winding resistance [ohm]")
    supply_voltage: float = _f(lo=0.0, lo_open=True, doc="DC bus [V]")
    current_limit: float = _f(lo=0.0, lo_open=True, doc="peak current [A]")
    current_bandwidth_hz: float = _f(2000.0, lo=1.0, doc="closed current-loop bandwidth [Hz]")
    efficiency: float = _f(1.0, lo=0.0, lo_open=True, hi=1.0, doc="gear efficiency")
    torque_scale: float = _f(0.01, lo=0.0, lo_open=True, hi=0.05, doc="PDO torque scale [N m/count]")
    rated_torque: float = _f(lo=0.0, lo_open=True, doc="joint torque limit [N m]")


@dataclass(frozen=True, kw_only=True)
class FrictionConfig:
    coulomb: float = _f(0.0, lo=0.0, doc="motor-side Coulomb friction [N m]")
    stiction: float = _f(0.0, lo=0.0, doc="motor-side breakaway (static) friction [N m], >= coulomb")
    stribeck_velocity: float = _f(1.0, lo=0.0, lo_open=True, doc="motor-side Stribeck velocity [rad/s]")
    viscous: float = _f(0.0, lo=0.0, doc="motor-side viscous friction [N m s/rad]")
    sigma0: float = _f(1e3, lo=0.0, lo_open=True, doc="LuGre bristle stiffness, motor side [N m/rad]")
    sigma1: float = _f(1.0, lo=0.0, doc="LuGre bristle damping, motor side [N m s/rad]")
    joint_damping: float = _f(0.0, lo=0.0, doc="joint-side viscous damping [N m s/rad]")


ENCODER_COUNTS_MIN = 16
"""The coarsest encoder plant.encoder_counts takes [counts per joint revolution] (a quantum of 22.5 deg)."""
ENCODER_COUNTS_MAX = 1 << 24
"""The finest [counts per joint revolution]: a quantum of 0.37 urad, below the PDO's 1 urad."""


@dataclass(frozen=True, kw_only=True)
class PlantConfig:
    ideal: bool = _f(False, doc="ideal torque sources, no friction, no motor (paper Fig. 3a)")
    mass_scale: float = _f(1.0, lo=0.0, lo_open=True, doc="true link masses relative to the URDF")
    drives: tuple[DriveConfig, ...] | None = _f(None, doc="per joint drive train (required unless ideal)")
    friction: tuple[FrictionConfig, ...] | None = _f(None, doc="per joint friction (default: none)")
    friction_scale: float = _f(1.0, lo=0.0, doc="every joint's Coulomb, breakaway and viscous friction times this "
                                                 "(a robustness study's common scale; the controller's own "
                                                 "friction model is not scaled)")
    delay_cycles: int = _f(1, lo=1, hi=10, doc="control cycles from a SYNC to the torque commanded after it "
                                               "acting: 1 = the bus's own (the command of SYNC k acts from "
                                               "SYNC k+1), n > 1 holds it n - 1 more periods in the drives")
    delay_jitter_cycles: int = _f(0, lo=0, hi=10, doc="a delay that varies from cycle to cycle: each command acts "
                                                      "from delay_cycles - 1 + x SYNCs after the one that latched it, "
                                                      "x uniform in {0, ..., delay_jitter_cycles} (seeded from "
                                                      "run.seed), never before the command latched before it (a bus "
                                                      "keeps one sender's frames in order); 0: no jitter")
    substep_s: float = _f(1e-4, lo=1e-6, hi=2e-4, doc="internal integration step [s] (<= 0.2 ms)")
    encoder_counts: int = _f(0, lo=0, hi=ENCODER_COUNTS_MAX,
                             doc="every joint's encoder resolution [counts per joint revolution, joint side]: "
                                 "the position each drive samples is rounded to the quantum 2 pi / counts [rad] "
                                 "and the velocity it reports is the difference of two such samples over the "
                                 "time between them (one period in lock-step), as a drive derives it; 0: no "
                                 "encoder quantisation (the plant's q and dq, then the PDO's 1 urad and "
                                 f"1 mrad/s); else at least {ENCODER_COUNTS_MIN}")


@dataclass(frozen=True, kw_only=True)
class ForceProfile:
    kind: Literal["sines", "operator", "constant", "wall"] = _f(doc="profile type")
    axis: Literal["x", "y", "z"] = _f(doc="task axis (base frame)")
    amplitude: tuple[float, ...] = _f(factory=tuple, doc="sines: amplitude per component [N]; operator: hand motion [m]; constant: force [N]")
    frequency: tuple[float, ...] = _f(factory=tuple, lo=0.0, doc="per component [Hz]")
    phase: tuple[float, ...] = _f(factory=tuple, doc="per component [rad]; default 0")
    start_s: float = _f(0.0, lo=0.0, doc="profile starts at [s] (after the tare window)")
    ramp_s: float = _f(0.5, lo=0.0, doc="smooth ramp-in time [s]")
    stiffness: float = _f(0.0, lo=0.0, doc="operator hand / wall stiffness [N/m]")
    damping: float = _f(0.0, lo=0.0, doc="operator hand / wall damping [N s/m]")
    position: float = _f(0.0, doc="wall: surface offset from the start position along axis [m]")


DRIFT_N_S_MAX = 100.0
"""|world.sensor.drift_n_s| at most [N/s] (a sensor drifting faster is broken, not drifting)."""


@dataclass(frozen=True, kw_only=True)
class SensorConfig:
    noise_n: float = _f(0.0, lo=0.0, doc="force noise standard deviation [N]")
    noise_nm: float = _f(0.0, lo=0.0, doc="torque noise standard deviation [N m]")
    offset_n: tuple[float, ...] = _f((0.0, 0.0, 0.0), doc="force offset (tared by the controller) [N]")
    drift_n_s: tuple[float, ...] = _f((0.0, 0.0, 0.0), lo=-DRIFT_N_S_MAX, hi=DRIFT_N_S_MAX,
                                      doc="force bias drift after the tare, sensor frame Fx, Fy, Fz [N/s]: the "
                                          "sample reads offset_n + drift_n_s (t - t_1 - run.tare_s) from the end "
                                          "of the controller's tare window on (t_1 the first SYNC's sim time: 0 in "
                                          "lock-step, after the bring-up in real time), which the controller's "
                                          "tare (the mean over the window) cannot see")


@dataclass(frozen=True, kw_only=True)
class WorldConfig:
    forces: tuple[ForceProfile, ...] = _f(factory=tuple, doc="external force profiles at the end effector")
    sensor: SensorConfig = _f(factory=lambda: SensorConfig(), doc="simulated F/T sensor")
    phase_spread: float = _f(0.0, lo=0.0, hi=1.0, doc="every sines/operator component's phase plus this times "
                                                      "a draw uniform in [0, 2 pi) from run.seed (a stream of "
                                                      "its own beside the sensor noise's): 1 = seeds that vary "
                                                      "the excitation's phases, 0 = the phases as given")


@dataclass(frozen=True, kw_only=True)
class Scenario:
    name: str = _f(doc="scenario name")
    robot: RobotConfig = _f(doc="robot section")
    run: RunConfig = _f(doc="run section")
    controller: ControllerConfig = _f(doc="controller section")
    description: str = _f("", doc="one line for 'hil scenarios'")
    bus: BusConfig = _f(factory=lambda: BusConfig(), doc="bus section")
    plant: PlantConfig = _f(factory=lambda: PlantConfig(), doc="true plant (sim only)")
    world: WorldConfig = _f(factory=lambda: WorldConfig(), doc="external forces (sim only)")
    source: str = field(default="", compare=False, metadata={"internal": True})
    """the file this scenario was loaded from"""


@dataclass(frozen=True, kw_only=True)
class ControllerView:
    """What the controller process may see: no ``plant``, no ``world`` (DESIGN 3.6)."""

    name: str
    robot: RobotConfig
    bus: BusConfig
    run: RunConfig
    controller: ControllerConfig
    source: str = ""


def controller_view(s: Scenario) -> ControllerView:
    return ControllerView(name=s.name, robot=s.robot, bus=s.bus, run=s.run,
                          controller=s.controller, source=s.source)


# --------------------------------------------------------------------------- validation

def _check_range(doc, node, path, value, md) -> None:
    lo, hi = md.get("lo"), md.get("hi")
    if lo is not None and (value < lo or (md.get("lo_open") and value == lo)):
        op = ">" if md.get("lo_open") else ">="
        raise doc.err(node, path, f"expected a value {op} {lo}, got {value}")
    if hi is not None and value > hi:
        raise doc.err(node, path, f"expected a value <= {hi}, got {value}")


def _convert(doc: YamlDoc, node: yaml.Node, tp: Any, path: str, md: dict) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin in (Union, types.UnionType):
        non_none = [a for a in args if a is not type(None)]
        if is_null(node):
            return None
        return _convert(doc, node, non_none[0], path, md)
    if origin is Literal:
        v = doc.scalar(node, path)
        if v not in args:
            raise doc.err(node, path, f"expected one of {', '.join(map(repr, args))}, got {v!r}")
        return v
    if origin is tuple:
        if not isinstance(node, yaml.SequenceNode):
            raise doc.err(node, path, f"expected a list, got a {kind(node)}")
        elem = args[0]
        return tuple(_convert(doc, n, elem, f"{path}[{i}]", md) for i, n in enumerate(node.value))
    if dataclasses.is_dataclass(tp):
        return _build(doc, node, tp, path)
    v = doc.scalar(node, path)
    if tp is bool:
        if not isinstance(v, bool):
            raise doc.err(node, path, f"expected true or false, got {v!r}")
        return v
    if tp is int:
        if isinstance(v, bool) or not isinstance(v, int):
            raise doc.err(node, path, f"expected an integer, got {v!r}")
        _check_range(doc, node, path, v, md)
        return v
    if tp is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise doc.err(node, path, f"expected a number, got {v!r}")
        v = float(v)
        if not math.isfinite(v):
            raise doc.err(node, path, f"expected a finite number, got {v!r}")
        _check_range(doc, node, path, v, md)
        return v
    if tp is str:
        if not isinstance(v, str):
            raise doc.err(node, path, f"expected a string, got {v!r}")
        return v
    raise TypeError(f"schema type {tp!r} not supported")  # a bug in the schema, not the input


def _build(doc: YamlDoc, node: yaml.Node, cls: type, path: str) -> Any:
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if not f.metadata.get("internal")}
    seen: dict[str, Any] = {}
    for key, knode, vnode in doc.mapping(node, path, f"a mapping (section {cls.__name__})"):
        kpath = f"{path}.{key}" if path else key
        if key not in fields:
            raise doc.err(knode, kpath, f"unknown key; expected one of {', '.join(sorted(fields))}")
        seen[key] = _convert(doc, vnode, hints[key], kpath, dict(fields[key].metadata))
    for name, f in fields.items():
        if name not in seen and f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise doc.err(node, f"{path}.{name}" if path else name,
                          f"missing required key ({f.metadata.get('doc', '')})")
    return cls(**seen)


def _cross_checks(doc: YamlDoc, root: yaml.Node, s: Scenario) -> None:
    """Checks that span fields: lengths against the robot's joints and task axes."""
    def node_at(*keys):
        return walk(root, *keys)[0]

    def given(*keys) -> bool:
        return walk(root, *keys)[1]

    dof, tdim = s.robot.dof, s.robot.task_dim
    imp = s.controller.impedance

    def need_len(value, n, keys, what):
        if value is not None and len(value) != n:
            raise doc.err(node_at(*keys), ".".join(keys), f"expected {n} values ({what}), got {len(value)}")

    if imp.nullspace_stiffness and s.controller.law != "projection":
        raise doc.err(node_at("controller", "impedance", "nullspace_stiffness"), "controller.impedance.nullspace_stiffness",
                      f"only law projection (7) has a null-space posture stiffness (law is {s.controller.law}); "
                      "expected 0 or no key")
    need_len(imp.stiffness, tdim, ("controller", "impedance", "stiffness"), f"one per task axis of {s.robot.model}")
    need_len(imp.damping, tdim, ("controller", "impedance", "damping"), f"one per task axis of {s.robot.model}")
    need_len(imp.position_desired, 3, ("controller", "impedance", "position_desired"), "x, y, z")
    need_len(s.controller.nric.k_aux, dof, ("controller", "nric", "k_aux"), f"one per joint of {s.robot.model}")
    need_len(s.controller.nric.k_p, dof, ("controller", "nric", "k_p"), f"one per joint of {s.robot.model}")
    need_len(s.controller.nominal.armature, dof, ("controller", "nominal", "armature"), "one per joint")
    need_len(s.controller.friction_ff.coulomb, dof, ("controller", "friction_ff", "coulomb"), "one per joint")
    need_len(s.controller.friction_ff.viscous, dof, ("controller", "friction_ff", "viscous"), "one per joint")
    need_len(s.controller.friction_ff.stiction, dof, ("controller", "friction_ff", "stiction"), "one per joint")
    need_len(s.controller.friction_ff.stribeck_velocity, dof, ("controller", "friction_ff", "stribeck_velocity"),
             "one per joint")
    need_len(s.robot.node_ids, dof, ("robot", "node_ids"), f"one per joint of {s.robot.model}")
    need_len(s.robot.q0, dof, ("robot", "q0"), f"one per joint of {s.robot.model}")
    need_len(s.plant.drives, dof, ("plant", "drives"), "one per joint")
    need_len(s.plant.friction, dof, ("plant", "friction"), "one per joint")
    need_len(s.world.sensor.offset_n, 3, ("world", "sensor", "offset_n"), "Fx, Fy, Fz")
    need_len(s.world.sensor.drift_n_s, 3, ("world", "sensor", "drift_n_s"), "Fx, Fy, Fz [N/s]")
    if 0 < s.plant.encoder_counts < ENCODER_COUNTS_MIN:
        raise doc.err(node_at("plant", "encoder_counts"), "plant.encoder_counts",
                      f"expected 0 (no encoder quantisation) or at least {ENCODER_COUNTS_MIN} counts per joint "
                      f"revolution, got {s.plant.encoder_counts}")
    if s.robot.node_ids is not None:
        ids = list(s.robot.node_ids) + [s.robot.ft_node_id]
        if len(set(ids)) != len(ids):
            raise doc.err(node_at("robot", "node_ids"), "robot.node_ids",
                          f"node ids must be unique (F/T sensor is {s.robot.ft_node_id}), got {ids}")
    if not s.plant.ideal and s.plant.drives is None:
        raise doc.err(node_at("plant"), "plant.drives", "required when plant.ideal is false (one per joint)")
    # a watchdog shorter than two periods trips on one late cycle (the machine's, not a fault)
    period_ms = s.run.period_ns / 1e6
    for keys, value in ((("bus", "rpdo_timeout_ms"), s.bus.rpdo_timeout_ms),
                        (("bus", "sync_watchdog_ms"), s.bus.sync_watchdog_ms),
                        (("controller", "safety", "max_stale_ms"), s.controller.safety.max_stale_ms)):
        if value < 2 * period_ms:
            raise doc.err(node_at(*keys), ".".join(keys), f"expected at least two periods "
                          f"({2 * period_ms:g} ms at {s.run.rate_hz:g} Hz), got {value:g} ms")

    if s.bus.fd and s.bus.packed_rpdo:
        raise doc.err(node_at("bus", "packed_rpdo"), "bus.packed_rpdo",
                      "packed RPDOs are the classic-CAN packing; with bus.fd: true every joint's torque goes in "
                      "the one CAN FD arm RPDO: expected bus.packed_rpdo: false (or bus.fd: false)")
    if not s.bus.fd and given("bus", "data_bitrate"):
        raise doc.err(node_at("bus", "data_bitrate"), "bus.data_bitrate",
                      "a data-phase bit rate exists only on CAN FD: expected bus.fd: true with it "
                      "(classic CAN has one bit rate, bus.bitrate)")
    if not s.bus.fd and given("bus", "fd_arm_tpdo"):
        raise doc.err(node_at("bus", "fd_arm_tpdo"), "bus.fd_arm_tpdo",
                      "the arm hub's one TPDO for the whole arm is a CAN FD frame (up to 64 bytes): expected "
                      "bus.fd: true with it (on classic CAN every joint sends its own TPDO1)")
    if given("bus", "fd_hub_node_id") and not (s.bus.fd and s.bus.fd_arm_tpdo):
        raise doc.err(node_at("bus", "fd_hub_node_id"), "bus.fd_hub_node_id",
                      "the CAN FD arm hub exists only with bus.fd: true and bus.fd_arm_tpdo: true: expected "
                      "both with it, or no bus.fd_hub_node_id")
    if s.bus.hub_node_id in (*s.robot.joint_ids, s.robot.ft_node_id):
        raise doc.err(node_at("bus", "fd_hub_node_id") if given("bus", "fd_hub_node_id") else node_at("bus"),
                      "bus.fd_hub_node_id",
                      f"the CAN FD arm hub needs a node id of its own: {s.bus.fd_hub_node_id} is taken by "
                      f"{'the F/T sensor' if s.bus.fd_hub_node_id == s.robot.ft_node_id else 'a joint'} "
                      f"(joints {', '.join(map(str, s.robot.joint_ids))}, F/T {s.robot.ft_node_id}): expected "
                      "another bus.fd_hub_node_id")
    if s.bus.heartbeat_consumer_ms < 2 * s.bus.heartbeat_ms:
        raise doc.err(node_at("bus", "heartbeat_consumer_ms"), "bus.heartbeat_consumer_ms",
                      f"expected at least 2 x bus.heartbeat_ms ({2 * s.bus.heartbeat_ms} ms), so that one late "
                      f"heartbeat is no fault; got {s.bus.heartbeat_consumer_ms} ms")
    for i, bf in enumerate(s.bus.faults):
        p = f"bus.faults[{i}]"
        at = walk(root, "bus", "faults")[0].value[i]

        def key(k: str, at=at) -> yaml.Node:
            return walk(at, k)[0]
        if bf.master and bf.node is not None:
            raise doc.err(at, p, f"one station a fault: node {bf.node} or the master, not both; expected node or "
                                 "master: true (neither: every station)")
        if bf.node is not None and bf.node not in (*s.robot.joint_ids, s.robot.ft_node_id, s.bus.hub_node_id):
            raise doc.err(key("node"), p + ".node", f"no node {bf.node} on this bus: expected one of the arm's "
                          f"(joints {', '.join(map(str, s.robot.joint_ids))}, F/T {s.robot.ft_node_id}"
                          f"{f', CAN FD hub {s.bus.hub_node_id}' if s.bus.hub_node_id is not None else ''})")
        if bf.restart_ms is not None and bf.state != "bus_off":
            raise doc.err(key("restart_ms"), p + ".restart_ms", f"a restart time belongs to a bus-off: expected state bus_off "
                          f"with it, or no restart_ms (state is {bf.state})")
        if bf.at_s >= s.run.duration_s:
            raise doc.err(key("at_s"), p + ".at_s", f"expected a time within the run, less than run.duration_s "
                          f"({s.run.duration_s:g} s), got {bf.at_s:g} s")
    if s.bus.loss.any and s.run.mode != "lockstep":
        raise doc.err(node_at("bus", "loss"), "bus.loss",
                      "frame loss is drawn on the in-process lock-step bus of 'hil run' (sim_target/inline.py); "
                      f"expected run.mode: lockstep with it (run.mode is {s.run.mode}), or no bus.loss")
    if s.run.tare_s >= s.run.duration_s:
        raise doc.err(node_at("run", "tare_s"), "run.tare_s",
                      f"expected less than run.duration_s ({s.run.duration_s} s)")
    for i, fr in enumerate(s.plant.friction or ()):
        if fr.stiction < fr.coulomb:
            raise doc.err(node_at("plant", "friction"), f"plant.friction[{i}].stiction",
                          f"expected >= coulomb ({fr.coulomb}), got {fr.stiction}")
    for i, fp in enumerate(s.world.forces):
        p = f"world.forces[{i}]"
        if fp.kind in ("sines", "operator"):
            if not fp.amplitude or len(fp.amplitude) != len(fp.frequency):
                raise doc.err(node_at("world", "forces"), p,
                              "expected amplitude and frequency lists of the same, non-zero length")
            if fp.phase and len(fp.phase) != len(fp.amplitude):
                raise doc.err(node_at("world", "forces"), p + ".phase", "expected one phase per amplitude")
        if fp.kind == "constant" and len(fp.amplitude) != 1:
            raise doc.err(node_at("world", "forces"), p + ".amplitude", "constant: expected one value [N]")
        if fp.kind in ("operator", "wall") and fp.stiffness <= 0:
            raise doc.err(node_at("world", "forces"), p + ".stiffness", f"{fp.kind}: expected a stiffness > 0")
        if s.robot.model == "planar3" and fp.axis == "z":
            raise doc.err(node_at("world", "forces"), p + ".axis", "planar3 moves in x-y: expected x or y")


def load_scenario(name_or_path: str | Path, overrides: "typing.Iterable[Override | str]" = ()) -> Scenario:
    """Load and validate a shipped scenario by name, or a YAML file by path.

    ``overrides``: keys replaced by their dotted path before validation (``--set
    KEY=VALUE`` strings or :class:`Override`), in order; the result is validated exactly
    like the file, and an error in an overridden value names the override."""
    ovs = [o if isinstance(o, Override) else Override.parse(o) for o in overrides]
    path = scenario_path(name_or_path)
    doc = load_yaml(path, empty="expected a mapping with robot, run, controller, ...")
    file, root = doc.file, doc.root
    for ov in ovs:
        root = ov.apply(root)
    try:
        scen = _build(doc, root, Scenario, "")
        _cross_checks(doc, root, scen)
    except ConfigError as exc:
        if ovs and not any(exc.file == o.origin for o in ovs):  # the file's key is at fault only with the overrides
            raise ConfigError(f"{exc.detail} (with {', '.join(o.origin for o in ovs)})", exc.file, exc.line,
                              exc.path) from None
        raise
    if scen.robot.urdf is not None:
        urdf = (path.parent / scen.robot.urdf).resolve()
        if not urdf.is_file():
            raise doc.err(walk(root, "robot", "urdf")[0], "robot.urdf", f"URDF file not found: {urdf}")
        scen = dataclasses.replace(scen, robot=dataclasses.replace(scen.robot, urdf=str(urdf)))
    return dataclasses.replace(scen, source=file)


def scenario_names() -> list[str]:
    """Names of the shipped scenarios."""
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.yaml"))


def scenario_path(name_or_path: str | Path) -> Path:
    """A shipped scenario name -> its file; anything else is taken as a path."""
    s = str(name_or_path)
    if s in scenario_names():
        return SCENARIO_DIR / f"{s}.yaml"
    p = Path(s)
    if not p.suffix and not p.exists():
        raise ConfigError(
            f"unknown scenario {s!r}: expected one of {', '.join(scenario_names())} or a path to a YAML file"
        )
    return p


def flatten(obj: Any, prefix: str = "") -> dict[str, str]:
    """Flatten a config dataclass (or a nested dict of results) to ``{"controller.nric.gamma":
    "0.3", ...}`` (MCAP metadata)."""
    out: dict[str, str] = {}
    if dataclasses.is_dataclass(obj):
        for f in dataclasses.fields(obj):
            if not _present(obj, f):
                continue  # as in to_plain: e.g. bus.data_bitrate exists only with bus.fd
            out.update(flatten(getattr(obj, f.name), f"{prefix}.{f.name}" if prefix else f.name))
    elif isinstance(obj, dict):
        for k, v in obj.items():
            out.update(flatten(v, f"{prefix}.{k}" if prefix else str(k)))
    elif isinstance(obj, tuple) and any(dataclasses.is_dataclass(x) for x in obj):
        for i, x in enumerate(obj):
            out.update(flatten(x, f"{prefix}[{i}]"))
    else:
        out[prefix] = "null" if obj is None else (
            "[" + ", ".join(map(repr, obj)) + "]" if isinstance(obj, tuple) else str(obj))
    return out


# --------------------------------------------------------------------------- overrides

_INDEX = re.compile(r"\[(\d+)\]")


def split_key(key: str) -> list[str | int]:
    """``"plant.friction.0.coulomb"`` or ``"plant.friction[0].coulomb"`` -> ``["plant",
    "friction", 0, "coulomb"]`` (a list index as an int)."""
    parts: list[str | int] = []
    for seg in _INDEX.sub(r".\1", key.strip()).split("."):
        if not seg or not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_]*|\d+", seg):
            raise ValueError(f"expected a dotted scenario path such as controller.nric.gamma or "
                             f"plant.friction.0.coulomb, got {key!r}")
        parts.append(int(seg) if seg.isdigit() else seg)
    if isinstance(parts[0], int):
        raise ValueError(f"a scenario path starts with a section name (robot, bus, run, controller, plant, "
                         f"world), got {key!r}")
    return parts


@dataclass(frozen=True)
class Override:
    """One scenario key replaced by its dotted path: ``--set KEY=VALUE`` or a sweep point.
    ``value`` is a plain (YAML) value; ``origin`` is how an error names it."""

    key: str
    value: Any
    origin: str = ""

    def __post_init__(self):
        if not self.origin:
            object.__setattr__(self, "origin", f"--set {self.key}={_yaml_text(self.value)}")

    @classmethod
    def parse(cls, text: str) -> "Override":
        """``"controller.nric.gamma=0.2"``: the value is read as YAML (``0.2``, ``true``,
        ``[50, 500]``, ``lockstep``), as it would be in the file."""
        origin = f"--set {text}"
        key, sep, raw = text.partition("=")
        if not sep or not key.strip():
            raise ConfigError("expected KEY=VALUE with KEY a dotted scenario path, e.g. --set controller.nric.gamma=0.2",
                              origin)
        try:
            split_key(key)
        except ValueError as exc:
            raise ConfigError(str(exc), origin, None, key.strip()) from None
        try:
            value = yaml.safe_load(raw)
        except yaml.YAMLError as exc:
            raise ConfigError(f"the value is not valid YAML ({getattr(exc, 'problem', exc)}); expected a number, "
                              "true/false, a string or a [list]", origin, None, key.strip()) from None
        return cls(key.strip(), value, origin)

    def apply(self, root: yaml.Node) -> yaml.Node:
        """A copy of the tree ``root`` with this key replaced (the nodes along the path are
        copied: the file's anchors and aliases share nodes, which must not all change)."""
        try:
            parts = split_key(self.key)
        except ValueError as exc:
            raise ConfigError(str(exc), self.origin, None, self.key) from None
        mark = OriginMark(self.origin)

        def put(node: yaml.Node | None, i: int) -> yaml.Node:
            if i == len(parts):
                return plain_node(self.value, self.origin)
            here = _join(parts[:i]) or "<top>"
            head = parts[i]
            if isinstance(head, int):
                if not isinstance(node, yaml.SequenceNode):
                    what = "absent" if is_null(node) else f"a {kind(node)}"
                    raise ConfigError(f"index {head}: {here} is {what}, not a list; expected the whole list, "
                                      f"e.g. --set {here}=[...]", self.origin, None, _join(parts[:i + 1]))
                if head >= len(node.value):
                    raise ConfigError(f"index {head} out of range: {here} has {len(node.value)} entries "
                                      f"(0..{len(node.value) - 1})", self.origin, None, _join(parts[:i + 1]))
                items = list(node.value)
                items[head] = put(items[head], i + 1)
                return yaml.SequenceNode(node.tag, items, node.start_mark, node.end_mark, node.flow_style)
            if is_null(node):
                node = yaml.MappingNode("tag:yaml.org,2002:map", [], mark, mark)
            if not isinstance(node, yaml.MappingNode):
                raise ConfigError(f"{here} is a {kind(node)}, not a section: {self.key} has no key {head!r} there",
                                  self.origin, None, _join(parts[:i + 1]))
            pairs = list(node.value)
            at = next((j for j, (k, _) in enumerate(pairs) if isinstance(k, yaml.ScalarNode) and k.value == head), None)
            if at is None:
                pairs.append((yaml.ScalarNode("tag:yaml.org,2002:str", head, mark, mark), put(None, i + 1)))
            else:
                pairs[at] = (pairs[at][0], put(pairs[at][1], i + 1))
            return yaml.MappingNode(node.tag, pairs, node.start_mark, node.end_mark, node.flow_style)

        return put(root, 0)


def _join(parts: list[str | int]) -> str:
    out = ""
    for p in parts:
        out += f"[{p}]" if isinstance(p, int) else (f".{p}" if out else p)
    return out


def _yaml_text(value: Any) -> str:
    """A value as one line of YAML flow text (how an override is shown)."""
    return yaml.safe_dump(value, default_flow_style=True, width=10_000).strip().removesuffix("...").strip()


def to_plain(obj: Any) -> Any:
    """A config dataclass as plain YAML values (dicts, lists, scalars), internal fields left out."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)
                if not f.metadata.get("internal") and _present(obj, f)}
    if isinstance(obj, tuple):
        return [to_plain(x) for x in obj]
    return obj


def scenario_yaml(s: Scenario) -> str:
    """A resolved scenario as a scenario file (loading it gives an equal :class:`Scenario`;
    the URDF path is already absolute): how overrides reach a separate process."""
    return yaml.safe_dump(to_plain(s), sort_keys=False)
