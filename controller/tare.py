"""The F/T tare step: the sensor's offset, estimated over the scenario's zero-force window
at the start of the run (DESIGN 3.2), then removed and the wrench rotated to the base frame."""
from __future__ import annotations

import numpy as np

from controller.api import Wrench


class FtTare:
    def __init__(self, n_cycles: int):
        if n_cycles < 1:
            raise ValueError(f"the tare window needs at least 1 cycle, got {n_cycles}")
        self.n_cycles = n_cycles
        self.count = 0
        self._sum = np.zeros(6)
        self.offset_force = np.zeros(3)
        """sensor-frame force offset [N] (known once the window is over)"""
        self.offset_torque = np.zeros(3)
        """sensor-frame torque offset [N m]"""

    def apply(self, force: np.ndarray, torque: np.ndarray, R: np.ndarray) -> tuple[Wrench, str | None]:
        """The raw sensor-frame wrench of one cycle -> (the tared base-frame wrench, zero
        inside the window; a line to log when the window has just ended, else None).
        ``R`` rotates the sensor (end-effector) frame to the base frame."""
        if self.count < self.n_cycles:
            self.count += 1
            self._sum[:3] += force
            self._sum[3:] += torque
            zero = np.zeros(3)
            if self.count < self.n_cycles:
                return Wrench(zero, zero), None
            self.offset_force, self.offset_torque = self._sum[:3] / self.n_cycles, self._sum[3:] / self.n_cycles
            return Wrench(zero, zero), (f"F/T tared over {self.n_cycles} cycles: force offset "
                                        f"{np.round(self.offset_force, 3).tolist()} N")
        return Wrench(R @ (force - self.offset_force), R @ (torque - self.offset_torque)), None
