"""The loop and the robot interface between it and the bus (``controller.robot``): the
lifecycle's order, the time the controller is told, a controller ending the motion
(``Command.finished``), the safe stop on a fault from the interface, and ``hil bus-demo``
on the same loop with the safety chain.

The loop runs with a robot of the test's own (:class:`ScriptedRobot`: a unit-inertia
double integrator per joint, no bus), so what the loop does with an interface is seen
call by call; the bus demo runs the real one (``CanArm``) against the simulated arm."""
from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from controller.api import Command, Controller, Measured
from controller.daemon import ControlLoop, StopFlag, run_loop
from controller.robot import CanArm, Reading, RobotInterface
from drivers.errors import NodeTimeout
from drivers.master.state import ArmState, DriverStats, JointInfo
from scenario import controller_view, load_scenario


class ScriptedRobot(RobotInterface):
    """Three joints, each a unit inertia driven by the torque written (lock-step: one
    period per read), every call logged in order; ``fail_at``: read raises NodeTimeout."""

    def __init__(self, period_s: float, q0, fail_at: int | None = None):
        self.period_s, self.fail_at = period_s, fail_at
        self.q, self.dq = np.array(q0, float), np.zeros(len(q0))
        self.tau = np.zeros(len(q0))
        self.calls: list[str] = []
        self.written: list[np.ndarray] = []
        self.stats = DriverStats()
        self.joints = [JointInfo(i + 1, 1.0, 0.01, 5.0, -3.0, 3.0, 10.0, f"j{i + 1}") for i in range(len(q0))]
        self.cycle = -1

    def configure(self):
        self.calls.append("configure")
        return self.joints

    def activate(self):
        self.calls.append("activate")

    def read(self):
        self.calls.append("read")
        self.cycle += 1
        if self.fail_at is not None and self.cycle == self.fail_at:
            raise NodeTimeout(f"cycle {self.cycle}: node 2 missed its TPDO (scripted)")
        self.dq = self.dq + self.period_s * self.tau  # the torque latched at the last SYNC acts
        self.q = self.q + self.period_s * self.dq
        st = ArmState(self.cycle, self.q.copy(), self.dq.copy(), self.tau.copy(), np.zeros(3), np.zeros(3),
                      (0x0237,) * len(self.q), 1000)
        return Reading(st, 0, 0)

    def write(self, tau):
        self.calls.append("write")
        self.tau = np.array(tau, float)
        self.written.append(self.tau.copy())

    def deactivate(self, hold_torque=None):
        self.calls.append("deactivate")
        return []

    def fault_stop(self):
        self.calls.append("fault_stop")
        return []


class Recording(Controller):
    """Holds nothing (zero torque) and keeps what it was told; ``finish_at_s``: the
    command of the first cycle at or after that time says the motion is finished;
    ``tau``: a constant torque instead."""

    def __init__(self, finish_at_s: float | None = None, tau: float = 0.0):
        self.finish_at_s, self.tau_value = finish_at_s, tau
        self.t: list[float] = []
        self.periods: list[float] = []

    def restart(self):
        self.t.clear()
        self.periods.clear()

    def compute(self, measured: Measured, period_s: float):
        self.t.append(measured.t_s)
        self.periods.append(period_s)
        tau = np.full(np.shape(measured.q), self.tau_value)
        done = self.finish_at_s is not None and measured.t_s >= self.finish_at_s - 1e-12
        return Command(tau, tau, np.zeros_like(tau), finished=done), None


def _loop(robot, ctl, cycles, view):
    made = []

    def factory(_model):
        made.append(ctl)
        return ctl
    res = run_loop(view, robot, None, factory, "test", lockstep=True, duration_s=cycles * view.run.period_ns * 1e-9,
                   stop=StopFlag(), log=lambda *a: None)
    assert made == [ctl]  # built once, by the loop, before configure
    return res


@pytest.fixture(scope="module")
def view():
    return controller_view(load_scenario("planar-ideal"))


def test_the_loop_runs_the_lifecycle_in_order_and_tells_the_time(view):
    period = view.run.period_ns * 1e-9
    robot = ScriptedRobot(period, view.robot.home)
    ctl = Recording()
    res = _loop(robot, ctl, 50, view)
    assert res.exit_code == 0 and res.cycles == 50, res.reason
    assert robot.calls == ["configure", "activate"] + ["read", "write"] * 50 + ["deactivate"]
    # the controller's clock: cycle x period in lock-step, given, from the first cycle
    assert ctl.t == pytest.approx([k * period for k in range(50)], abs=1e-12)
    assert ctl.periods == pytest.approx([period] * 50)


def test_a_controller_ends_the_motion_and_the_run_stops_cleanly_after_its_command(view):
    period = view.run.period_ns * 1e-9
    robot = ScriptedRobot(period, view.robot.home)
    ctl = Recording(finish_at_s=0.02, tau=0.5)
    res = _loop(robot, ctl, 1000, view)
    k_end = math.ceil(0.02 / period - 1e-9)
    assert res.exit_code == 0 and f"finished the motion at cycle {k_end}" in res.reason, res.reason
    assert res.cycles == k_end + 1
    # the finishing cycle's command was written, then the clean stop: nothing after it
    assert robot.calls[-3:] == ["read", "write", "deactivate"] and len(robot.written) == k_end + 1


def test_the_safety_chain_stands_between_the_controller_and_the_interface(view):
    """A controller asking 10x the joints' 5 N m limit: the interface gets the limit."""
    period = view.run.period_ns * 1e-9
    robot = ScriptedRobot(period, view.robot.home)
    res = _loop(robot, Recording(tau=50.0), 20, view)
    assert res.exit_code == 0
    limit = 5.0 * view.controller.safety.torque_limit_fraction
    assert max(np.abs(w).max() for w in robot.written) <= limit + 1e-9
    assert res.saturated > 0


def test_a_fault_from_the_interface_is_a_safe_stop_naming_it(view):
    robot = ScriptedRobot(view.run.period_ns * 1e-9, view.robot.home, fail_at=7)
    res = _loop(robot, Recording(), 100, view)
    assert res.exit_code == 1 and "NodeTimeout" in res.reason and "node 2" in res.reason
    assert robot.calls[-2:] == ["read", "fault_stop"] and "deactivate" not in robot.calls
    assert robot.calls.count("write") == 7


def test_can_arm_configures_without_enabling_and_activate_opens_the_brakes():
    """The real interface on the simulated arm: after configure the drives are not
    enabled (the sim's joints hold their brakes), after activate they are."""
    from drivers.bus import open_bus
    from sim_target.arm import SimArm
    from sim_target.runner import SimRunner
    scen = load_scenario("planar-ideal")
    ch = "virtual:robot-interface-test"
    sim_bus, bus = open_bus(ch), open_bus(ch)
    arm = SimArm(scen, lockstep=True)
    runner = SimRunner(sim_bus, arm).start()
    try:
        robot = CanArm(controller_view(scen), bus, lockstep=True, boot_timeout_s=3.0)
        with pytest.raises(Exception, match="enable before bring-up"):
            robot.activate()
        joints = robot.configure()
        assert [j.node_id for j in joints] == list(scen.robot.joint_ids)
        assert not any(io.brake_released for io in arm.joint_io)
        robot.activate()
        st = robot.read().state
        assert all(sw & 0x6F == 0x27 for sw in st.statuswords), [hex(s) for s in st.statuswords]  # operation enabled
        robot.write(np.zeros(len(joints)))
        robot.read()
        assert all(io.brake_released for io in arm.joint_io)
        assert robot.deactivate(hold_torque=np.zeros(len(joints))) == []
    finally:
        runner.stop()
        sim_bus.shutdown()
        bus.shutdown()


def test_bus_demo_runs_on_the_loop_with_the_safety_chain(capsys):
    from hil.busdemo import JointPdHold, run
    assert run("planar3", "virtual:bus-demo-test", 600, 300) == 0
    out = capsys.readouterr().out
    assert out.count("operation enabled") >= 3 * 3 and "600 cycles" in out and "0 saturated" in out
    rows = [ln.split() for ln in out.splitlines() if ln.strip().startswith("1 ") and "enabled" in ln]
    q1 = [float(r[1]) for r in rows]
    assert q1[-1] - q1[0] > 0.05  # joint 1 follows its set point: +0.1 rad sin(2 pi 0.5 t) at t ~ 0.6 s
    # the same demo asking for far more than the joints can give: the loop's safety chain clips it
    rc = run("planar3", "virtual:bus-demo-test-2", 200, 100,
             controller=lambda m: JointPdHold(m, bandwidth_hz=400.0))
    out = capsys.readouterr()
    saturated = [ln for ln in out.out.splitlines() if "saturated by the safety chain" in ln]
    assert (rc == 0 and saturated and not saturated[0].split("; ")[-1].startswith("0 ")) or \
        (rc == 1 and "limit" in out.err), (rc, out.out[-500:], out.err[-500:])


def test_a_fault_the_bring_up_found_and_reset_is_said(view):
    """A joint the interface found in fault at configure (left from the last run, reset by
    the bring-up, ``JointInfo.fault_at_start``) is told to the user, not passed over."""
    period = view.run.period_ns * 1e-9
    robot = ScriptedRobot(period, view.robot.home)
    robot.joints[1] = replace(robot.joints[1], fault_at_start=0x8130)
    said: list[str] = []
    res = run_loop(view, robot, None, lambda _m: Recording(), "test", lockstep=True, duration_s=5 * period,
                   stop=StopFlag(), log=said.append)
    assert res.exit_code == 0
    assert [ln for ln in said if "warning" in ln] == [
        "controller: warning: joint 2 was in fault 0x8130 at start (left from the last run or its stop); "
        "bring-up reset it"]
