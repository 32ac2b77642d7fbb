"""Your own controller against the simulated arm: a joint-space PD hold with gravity
compensation, tau = g(q) + K_p (q_0 - q) - K_d dq, q_0 the pose at the first cycle.

    .venv/bin/python docs/examples/joint_pd.py [SCENARIO] [--duration S] [--out LOG.mcap]

The daemon's loop owns time and the bus (read, update, write); a controller is one
object with ``compute(measured, period_s) -> (Command, Internals | None)``
(``controller.api.Controller``). ``hil.run.run(..., controller=factory)`` runs it against
the simulated arm in lock-step on an in-process bus, with the project's tare step, safety
chain (saturation, rate limit, position and velocity limits) and log (``/arm/measured``,
``/arm/command``, ``/ee/wrench``, ``/loop/timing``, ``/sim/truth``: ``hil inspect`` reads it).
"""
from __future__ import annotations

import argparse
import sys

import numpy as np

from controller.api import Command, Controller, Measured
from controller.nominal_model import NominalModel
from hil.run import run

K_P = np.array([600.0, 600.0, 300.0, 300.0, 100.0, 100.0, 50.0])
"""stiffness per joint [N m/rad] (LWA3; the first three for the planar arm)"""
K_D = np.array([40.0, 40.0, 20.0, 20.0, 5.0, 5.0, 2.0])
"""damping per joint [N m s/rad]"""


class JointPdHold(Controller):
    def __init__(self, model: NominalModel):
        self.model = model
        self.kp, self.kd = K_P[:model.nq], K_D[:model.nq]
        self.q_hold: np.ndarray | None = None

    def restart(self) -> None:
        self.q_hold = None  # hold the pose of the first real cycle, not the warm-up's

    def compute(self, measured: Measured, period_s: float) -> tuple[Command, None]:
        if self.q_hold is None:
            self.q_hold = measured.q.copy()
        g = self.model.compute(measured.q, np.zeros_like(measured.q)).g  # gravity of the nominal model
        tau = g + self.kp * (self.q_hold - measured.q) - self.kd * measured.dq
        return Command(tau, tau, np.zeros_like(tau)), None  # no internals: nothing more to log


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", nargs="?", default="lwa3-sinusoid")
    ap.add_argument("--duration", type=float, default=3.0, help="run length [s]")
    ap.add_argument("--out", help="MCAP to write (default logs/<timestamp>-<scenario>.mcap)")
    a = ap.parse_args(argv)
    return run(a.scenario, bus="virtual:joint-pd-example", duration=a.duration, mode="lockstep", out=a.out,
               controller=JointPdHold)


if __name__ == "__main__":
    sys.exit(main())
