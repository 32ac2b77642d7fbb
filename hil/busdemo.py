"""``hil bus-demo``: bring up the simulated arm over the bus and show a live joint table.

It runs on the daemon's own loop (``controller.daemon.run_loop``) with the real robot
interface (``controller.robot.CanArm``: the master, its bring-up and watchdogs) and the
safety chain, in lock-step, without a log. The controller is a joint PD hold around the
start pose with gravity compensation from the controller's nominal model (Pinocchio, the
robot's URDF): :class:`JointPdHold`, the first joint's set point on a slow 0.1 rad
sinusoid, so the table shows the arm moving. (The impedance controller is the controller
daemon's job, not this demo's.) On an in-process virtual bus the sim target runs in a
thread of this process; on socketcan / udp_multicast it is started as its own process.
"""
from __future__ import annotations

import math
import signal
import subprocess
import sys

import numpy as np

from controller.api import Command, Controller, Measured
from controller.daemon import ControlLoop, StopFlag
from controller.nominal_model import NominalModel
from controller.robot import CanArm
from drivers.bus import open_bus, resolve_bus_spec
from drivers.protocol.ds402 import state_from_statusword
from scenario import controller_view, load_scenario

SCENARIO_FOR = {"planar3": "planar-ideal", "lwa3": "lwa3-sinusoid"}


class JointPdHold(Controller):
    """tau = g(q) + K_p (q_set - q) - K_d dq around the first measured pose, with
    q_set,1 = q_1(0) + 0.1 rad sin(2 pi 0.5 Hz t). The gains give each joint a
    ``bandwidth_hz`` second-order response on its own inertia at the start pose
    (K_p = M_ii w^2, K_d = 2 zeta w M_ii, zeta 0.7; M from the nominal model, the rotor
    inertia through the gear included): stiff enough to move a joint against its
    friction, soft enough for the safety chain's limits."""

    def __init__(self, model: NominalModel, bandwidth_hz: float = 2.0, amplitude_rad: float = 0.1,
                 frequency_hz: float = 0.5):
        self.model = model
        self.w = 2 * math.pi * bandwidth_hz  # [rad/s]
        self.amplitude_rad, self.frequency_hz = amplitude_rad, frequency_hz
        self.q_home: np.ndarray | None = None
        self.kp = self.kd = None

    def restart(self) -> None:
        self.q_home = None

    def compute(self, measured: Measured, period_s: float):
        q, dq = np.asarray(measured.q, float), np.asarray(measured.dq, float)
        dyn = self.model.compute(q, np.zeros_like(q))
        if self.q_home is None:
            self.q_home = q.copy()
            m_ii = np.diag(dyn.M)
            self.kp, self.kd = m_ii * self.w ** 2, 2 * 0.7 * self.w * m_ii  # [N m/rad], [N m s/rad]
        q_set = self.q_home.copy()
        q_set[0] += self.amplitude_rad * math.sin(2 * math.pi * self.frequency_hz * measured.t_s)
        tau = dyn.g + self.kp * (q_set - q) - self.kd * dq
        return Command(tau, tau, np.zeros_like(tau)), None


def table(loop: ControlLoop) -> str:
    st, robot = loop.state, loop.robot
    lines = [f"cycle {st.cycle:6d}  t = {(loop.k + 1) * loop.period_s:7.3f} s  SYNC->last TPDO {st.rx_ns / 1000:7.1f} us  "
             f"misses {robot.stats.deadline_misses}",
             " node  q [rad]   dq [rad/s]  tau [N m]  state"]
    for i, j in enumerate(robot.joints):
        lines.append(f" {j.node_id:4d} {st.q[i]:+9.4f} {st.dq[i]:+10.4f} {st.tau[i]:+10.3f}  "
                     f"{state_from_statusword(st.statuswords[i]).value}")
    f = st.force
    lines.append(f" F/T  force [N] {f[0]:+7.2f} {f[1]:+7.2f} {f[2]:+7.2f}")
    return "\n".join(lines)


def run(robot: str, bus_spec: str, cycles: int, every: int, python: str = sys.executable,
        controller=JointPdHold) -> int:
    """The demo; ``controller``: a factory from the nominal model (default :class:`JointPdHold`)."""
    if cycles < 1 or every < 1:
        print(f"hil bus-demo: --cycles {cycles} and --every {every} must be >= 1", file=sys.stderr)
        return 2
    scenario = load_scenario(SCENARIO_FOR[robot])
    view = controller_view(scenario)
    spec, note = resolve_bus_spec(bus_spec, standalone=False, virtual_fallback="hil-bus-demo")
    if note:
        print(note)
    child = runner = None
    if spec.interface == "virtual":
        from sim_target.arm import SimArm
        from sim_target.runner import SimRunner
        runner = SimRunner(open_bus(spec), SimArm(scenario, lockstep=True)).start()
    else:
        child = subprocess.Popen([python, "-m", "sim_target", "--robot", robot, "--bus", str(spec), "--lockstep"])
    bus = open_bus(spec)
    arm = CanArm(view, bus, lockstep=True, boot_timeout_s=30.0 if child else 3.0)
    loop = None

    def show(k: int, _missed: int) -> None:
        if k == 0:
            for j in arm.joints:
                print(f"  node {j.node_id}: {j.name}, gear {j.gear_ratio:g}:1, rated {j.rated_torque:g} N m, "
                      f"torque scale {j.torque_scale:g} N m/count")
        if k % every == 0 or k == cycles - 1:
            print(table(loop), flush=True)

    stop = StopFlag()
    old = signal.signal(signal.SIGINT, stop)
    try:
        loop = ControlLoop(view, arm, None, lockstep=True, log=print, progress=show)
        res = loop.run(controller, "joint PD hold (bus demo)", cycles * loop.period_s, stop)
    finally:
        signal.signal(signal.SIGINT, old)
        bus.shutdown()
        if runner is not None:
            runner.stop()
            runner.bus.shutdown()
        if child is not None:
            child.terminate()
            child.wait(10)
    if res.exit_code:
        print(f"hil bus-demo: fault: {res.reason}", file=sys.stderr)
    else:
        print(f"hil bus-demo: {res.cycles} cycles; shutdown: brakes closed, drives disabled, nodes stopped "
              f"({res.reason}; {res.saturated} saturated by the safety chain)")
    return res.exit_code
