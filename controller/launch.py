"""One run of a scenario's controller daemon: the robot interface and the controller
composed for the loop (``controller.daemon``), which builds neither.

``run(view, bus, recorder, ...)`` is what ``python -m controller`` and ``hil run`` call: the
CANopen arm on ``bus`` (``controller.robot.CanArm``) and the scenario's controller (NRIC
or a baseline, ``controller.baselines``) or your own, then :func:`controller.daemon.run_loop`.
"""
from __future__ import annotations

import can

from controller.baselines import controller_factory
from controller.daemon import ControllerFactory, RunResult, StopFlag, run_loop
from logformat.recorder import Recorder
from controller.robot import CanArm


def run(view, bus: can.BusABC, recorder: Recorder | None, *, lockstep: bool, nric: bool = True, duration_s: float,
        stop: StopFlag, realtime_setup=None, log=print, progress=None,
        controller: ControllerFactory | None = None, compensation: str | None = None,
        poll_rx: bool = False) -> RunResult:
    """One run of the scenario ``view`` (``scenario.controller_view``) on ``bus``.

    ``controller``: a factory from the nominal model to a :class:`controller.api.Controller`;
    default the scenario's impedance controller with NRIC on or off (``nric``).
    ``compensation``: one of ``controller.baselines.COMPENSATIONS`` (``--compensation``:
    nric, none, dob, friction_ff; all with the scenario's impedance law), overrides ``nric``;
    an unknown name or a missing parameter raises ValueError before the bus is touched.
    ``duration_s``: the run's length [s]; ``math.inf`` runs until ``stop`` is set (SIGTERM/SIGINT).
    ``progress(k, missed)`` is called after every cycle, ``log(line)`` for what to tell the user.
    ``poll_rx``: real time, the receive window polled (``ArmDriver.poll_rx``), for a daemon
    with a CPU of its own (``python -m controller`` sets it with the real-time set-up)."""
    if controller is None:  # before the bus is touched: a bad name or a missing parameter fails here
        comp = compensation if compensation is not None else ("nric" if nric else "none")
        controller = controller_factory(view.controller, comp)
        label = {"nric": "NRIC on", "none": "NRIC off"}.get(comp, f"compensation {comp}")
    else:
        label = "own controller"
    robot = CanArm(view, bus, lockstep=lockstep, poll_rx=poll_rx)
    return run_loop(view, robot, recorder, controller, label, lockstep=lockstep, duration_s=duration_s, stop=stop,
                    realtime_setup=realtime_setup, log=log, progress=progress)
