"""``hil bus-demo``: bring up the simulated arm over the bus and show a live joint table.

The master side is the real :class:`drivers.master.driver.ArmDriver`; the torques are a joint PD
hold around the start pose with gravity compensation from the robot's URDF (Pinocchio),
and the first joint's set point moves on a slow 0.1 rad sinusoid, so the table shows the
arm moving. (The impedance controller is the controller daemon's job, not this demo's.) On an in-process virtual bus the sim target runs in a
thread of this process; on socketcan / udp_multicast it is started as its own process.
"""
from __future__ import annotations

import math
import subprocess
import sys
import time

import numpy as np
import pinocchio as pin

from drivers.bus import open_bus, resolve_bus_spec
from drivers.master.driver import ArmDriver
from drivers.protocol.ds402 import state_from_statusword
from scenario import load_scenario
from scenario.robot_model import build_model

SCENARIO_FOR = {"planar3": "planar-ideal", "lwa3": "lwa3-sinusoid"}


def table(drv: ArmDriver, st, t_s: float) -> str:
    lines = [f"cycle {st.cycle:6d}  t = {t_s:7.3f} s  SYNC->last TPDO {st.rx_ns / 1000:7.1f} us  "
             f"misses {drv.stats.deadline_misses}",
             " node  q [rad]   dq [rad/s]  tau [N m]  state"]
    for i, j in enumerate(drv.joints):
        lines.append(f" {j.node_id:4d} {st.q[i]:+9.4f} {st.dq[i]:+10.4f} {st.tau[i]:+10.3f}  "
                     f"{state_from_statusword(st.statuswords[i]).value}")
    f = st.force
    lines.append(f" F/T  force [N] {f[0]:+7.2f} {f[1]:+7.2f} {f[2]:+7.2f}")
    return "\n".join(lines)


def run(robot: str, bus_spec: str, cycles: int, every: int, python: str = sys.executable) -> int:
    scenario = load_scenario(SCENARIO_FOR[robot])
    spec, note = resolve_bus_spec(bus_spec, standalone=False, virtual_fallback="hil-bus-demo")
    if note:
        print(note)
    child = None
    runner = None
    lockstep = True
    if spec.interface == "virtual":
        from sim_target.arm import SimArm
        from sim_target.runner import SimRunner
        runner = SimRunner(open_bus(spec), SimArm(scenario, lockstep=lockstep)).start()
    else:
        child = subprocess.Popen([python, "-m", "sim_target", "--robot", robot, "--bus", str(spec),
                                  "--lockstep"])
    bus = open_bus(spec)
    model = build_model(scenario.robot.urdf_path, gravity=scenario.robot.gravity)
    data = model.createData()
    period_s = scenario.run.period_ns * 1e-9
    try:
        with ArmDriver(bus, scenario.robot.joint_ids, scenario.robot.ft_node_id,
                       period_ns=scenario.run.period_ns, lockstep=lockstep,
                       boot_timeout_s=30.0 if child else 3.0) as drv:
            t0 = time.perf_counter()
            drv.bring_up()
            print(f"bring-up of {len(drv.joints)} joints + F/T on {spec}: "
                  f"{(time.perf_counter() - t0) * 1000:.0f} ms")
            for j in drv.joints:
                print(f"  node {j.node_id}: {j.name}, gear {j.gear_ratio:g}:1, rated {j.rated_torque:g} N m, "
                      f"torque scale {j.torque_scale:g} N m/count")
            tau = np.zeros(len(drv.joints))
            rated = np.array([j.rated_torque for j in drv.joints])
            kp, kd = 0.05 * rated, 0.01 * rated  # [N m/rad], [N m s/rad]
            q_home = None
            st = None
            for k in range(cycles):
                drv.sync()
                st = drv.collect()
                if q_home is None:
                    q_home = st.q.copy()
                q_set = q_home.copy()
                q_set[0] += 0.1 * math.sin(2 * math.pi * 0.5 * k * period_s)
                tau = pin.computeGeneralizedGravity(model, data, st.q) + kp * (q_set - st.q) - kd * st.dq
                tau = np.clip(tau, -rated, rated)
                drv.send_torques(tau)
                if k % every == 0 or k == cycles - 1:
                    print(table(drv, st, (k + 1) * period_s), flush=True)
            problems = drv.shutdown(hold_torque=tau)
            print("shutdown: brakes closed, drives disabled, nodes stopped" +
                  (f" ({'; '.join(problems)})" if problems else ""))
    finally:
        bus.shutdown()
        if runner is not None:
            runner.stop()
            runner.bus.shutdown()
        if child is not None:
            child.terminate()
            child.wait(10)
    return 0
