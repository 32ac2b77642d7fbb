"""External forces on the end effector (the scenario's ``world`` section), world frame [N].

Profiles, each along one base axis, summed:
- ``sines``: sum of sinusoids A_j sin(2 pi f_j t + phi_j) [N] (the paper's Fig. 2(b));
- ``operator``: a human hand modelled as a spring-damper whose rest point moves
  sinusoidally about the start position, f = k (x_hand - x) + d (xdot_hand - xdot), with
  x_hand = x_0 + sum A_j sin(2 pi f_j t + phi_j) [m] (the paper's Fig. 5);
- ``constant``: a push of A [N] (ramped in over ``ramp_s``);
- ``wall``: a unilateral spring-damper at x_0 + position along the axis: pushes back with
  k * penetration + d * penetration rate when the end effector goes beyond it.

Every profile is zero before max(start_s, run.tare_s): each scenario starts with a
zero-force window in which the controller tares its F/T sensor. A smooth ramp
(1 - cos) over ``ramp_s`` avoids a step at the start.
"""
from __future__ import annotations

import math

import numpy as np

AXIS = {"x": 0, "y": 1, "z": 2}


class World:
    def __init__(self, world_cfg, p0: np.ndarray, tare_s: float):
        self.profiles = world_cfg.forces
        self.p0 = np.asarray(p0, dtype=float).copy()
        self.tare_s = tare_s

    def _ramp(self, t: float, start: float, ramp: float) -> float:
        if t < start:
            return 0.0
        if ramp <= 0 or t >= start + ramp:
            return 1.0
        return 0.5 * (1 - math.cos(math.pi * (t - start) / ramp))

    def force(self, t: float, p: np.ndarray, pdot: np.ndarray) -> np.ndarray:
        """External force on the end effector at time t [s], position p, velocity pdot."""
        f = np.zeros(3)
        for pr in self.profiles:
            start = max(pr.start_s, self.tare_s)
            w = self._ramp(t, start, pr.ramp_s)
            if w == 0.0:
                continue
            a = AXIS[pr.axis]
            tt = t - start
            if pr.kind == "sines":
                f[a] += w * sum(A * math.sin(2 * math.pi * fr * tt + ph) for A, fr, ph in
                                zip(pr.amplitude, pr.frequency, pr.phase or (0.0,) * len(pr.amplitude)))
            elif pr.kind == "operator":
                ph = pr.phase or (0.0,) * len(pr.amplitude)
                x_h = sum(A * math.sin(2 * math.pi * fr * tt + phi) for A, fr, phi in zip(pr.amplitude, pr.frequency, ph))
                v_h = sum(A * 2 * math.pi * fr * math.cos(2 * math.pi * fr * tt + phi)
                          for A, fr, phi in zip(pr.amplitude, pr.frequency, ph))
                f[a] += w * (pr.stiffness * (self.p0[a] + x_h - p[a]) + pr.damping * (v_h - pdot[a]))
            elif pr.kind == "constant":
                f[a] += w * pr.amplitude[0]
            elif pr.kind == "wall":
                surface = self.p0[a] + pr.position
                # the wall faces the start position: penetration is going past it from there
                direction = 1.0 if pr.position >= 0 else -1.0
                pen = direction * (p[a] - surface)
                if pen > 0:
                    f[a] -= direction * w * (pr.stiffness * pen + pr.damping * max(0.0, direction * pdot[a]))
        return f
