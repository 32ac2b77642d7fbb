"""The loop's values as the log's typed records (``logformat.records``): the one place where
the controller's types meet the log's fields, value by value (a renamed field breaks here,
at import or at the first cycle, not silently in the recorder child)."""
from __future__ import annotations

from logformat import records as lr

from controller.api import Command, Internals, LoopTiming, Wrench
from drivers.master.state import ArmState


def cycle_record(state: ArmState, wrench: Wrench, command: Command, timing: LoopTiming) -> lr.CycleRecord:
    """What every cycle logs: the measured joints, the command as sent, the tared wrench
    and the loop's timing."""
    return lr.CycleRecord(
        lr.ArmMeasured(q=state.q, dq=state.dq, tau=state.tau),
        lr.ArmCommand(tau=command.tau, tau_c=command.tau_c, tau_a=command.tau_a),
        lr.EeWrench(force=wrench.force, torque=wrench.torque),
        lr.LoopTiming(wake_late_ns=timing.wake_late_ns, compute_ns=timing.compute_ns, rx_ns=timing.rx_ns,
                      deadline_missed=timing.deadline_missed, stale_nodes=timing.stale_nodes,
                      late_frames=timing.late_frames))


def internals_record(internals: Internals | None) -> lr.InternalsRecord | None:
    """The controller's internals as logged (None: none this cycle)."""
    if internals is None:
        return None
    pose, pose_n = internals.pose, internals.pose_nominal
    return lr.InternalsRecord(
        lr.ArmNominal(q=internals.nominal.q, dq=internals.nominal.dq, resyncs=internals.resyncs),
        lr.EePose(position=pose.position, position_desired=pose.position_desired, velocity=pose.velocity),
        lr.EePoseNominal(position=pose_n.position, velocity=pose_n.velocity))
