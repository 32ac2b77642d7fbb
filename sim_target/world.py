"""External forces on the end effector (the scenario's ``world`` section), world frame [N].

Profiles, each along one base axis, summed:
- ``sines``: sum of sinusoids A_j sin(2 pi f_j t + phi_j) [N] (the paper's Fig. 2(b));
- ``operator``: a human hand modelled as a spring-damper whose rest point moves
  sinusoidally about the start position, f = k (x_hand - x) + d (xdot_hand - xdot), with
  x_hand = x_0 + sum A_j sin(2 pi f_j t + phi_j) [m] (the paper's Fig. 5);
- ``constant``: a push of A [N] (ramped in over ``ramp_s``);
- ``wall``: a unilateral spring-damper at x_0 + position along the axis: pushes back with
  k * penetration + d * penetration rate when the end effector goes beyond it. Unlike the
  others it is evaluated at every plant substep (``wall_force``, from the substep's own
  end-effector position and velocity), not held over the control period: a stiff wall's
  force held for a 3 ms period would feed energy into the contact (a zero-order hold of a
  spring of stiffness k_w lags it by half a period, a negative damping of about k_w T / 2:
  150 N s/m for 1e5 N/m at 333 Hz, half the LWA3's desired D), an instability of the
  simulation, not of the controller under test. The F/T sensor reads a wall's force at
  the sample (the state the interval ended in), /sim/truth its mean over the interval's
  substeps (``SimArm.f_sample``, ``SimArm.f_ext``); a wall's ramp is taken at the
  interval's start.

Phases: each component's ``phase`` (default 0), plus ``world.phase_spread`` times a draw
uniform in [0, 2 pi) from the run's seed (PHASE_STREAM: its own stream, so the sensor
noise of a seed is the same with or without it), drawn once per run in profile order.

Every profile is zero before max(start_s, run.tare_s): each scenario starts with a
zero-force window in which the controller tares its F/T sensor. A smooth ramp
(1 - cos) over ``ramp_s`` avoids a step at the start.
"""
from __future__ import annotations

import math

import numpy as np

AXIS = {"x": 0, "y": 1, "z": 2}
PHASE_STREAM = 1
"""The second word of the phase draws' seed ([run.seed, PHASE_STREAM])."""


def phases(world_cfg, seed: int) -> list[tuple[float, ...]]:
    """Per profile, the phase of each component [rad]: the given ones plus
    ``world_cfg.phase_spread`` x U[0, 2 pi) from ``seed`` (sines and operator only)."""
    rng = np.random.default_rng([seed, PHASE_STREAM])
    out = []
    for pr in world_cfg.forces:
        given = pr.phase or (0.0,) * len(pr.amplitude)
        if pr.kind in ("sines", "operator") and world_cfg.phase_spread:
            draw = rng.uniform(0.0, 2 * math.pi, len(given))
            given = tuple(float(ph + world_cfg.phase_spread * d) for ph, d in zip(given, draw))
        out.append(tuple(given))
    return out


class World:
    def __init__(self, world_cfg, p0: np.ndarray, tare_s: float, seed: int = 0):
        self.profiles = world_cfg.forces
        self.phases = phases(world_cfg, seed)
        self.has_walls = any(pr.kind == "wall" for pr in self.profiles)
        """whether a profile is a wall (evaluated at every plant substep; fixed at construction)"""
        self.p0 = np.asarray(p0, dtype=float).copy()
        self.tare_s = tare_s

    def _ramp(self, t: float, start: float, ramp: float) -> float:
        if t < start:
            return 0.0
        if ramp <= 0 or t >= start + ramp:
            return 1.0
        return 0.5 * (1 - math.cos(math.pi * (t - start) / ramp))

    def force(self, t: float, p: np.ndarray, pdot: np.ndarray) -> np.ndarray:
        """External force on the end effector at time t [s], position p, velocity pdot:
        every profile, walls included (one pass over them)."""
        return self._force(t, p, pdot, walls=None)

    def held_force(self, t: float, p: np.ndarray, pdot: np.ndarray) -> np.ndarray:
        """The profiles but the walls (the part held over a control period)."""
        return self._force(t, p, pdot, walls=False)

    def wall_force(self, t: float, p: np.ndarray, pdot: np.ndarray) -> np.ndarray:
        """The walls' force alone (the part evaluated at every plant substep)."""
        return self._force(t, p, pdot, walls=True)

    def _force(self, t: float, p: np.ndarray, pdot: np.ndarray, walls: bool | None) -> np.ndarray:
        """The profiles' force: only the walls (``walls`` True), all but them (False), every one (None)."""
        f = np.zeros(3)
        for pr, phase in zip(self.profiles, self.phases):
            if walls is not None and (pr.kind == "wall") != walls:
                continue
            start = max(pr.start_s, self.tare_s)
            w = self._ramp(t, start, pr.ramp_s)
            if w == 0.0:
                continue
            a = AXIS[pr.axis]
            tt = t - start
            if pr.kind == "sines":
                f[a] += w * sum(A * math.sin(2 * math.pi * fr * tt + ph) for A, fr, ph in
                                zip(pr.amplitude, pr.frequency, phase))
            elif pr.kind == "operator":
                ph = phase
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
