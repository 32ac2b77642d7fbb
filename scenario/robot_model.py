"""The one construction of a robot's Pinocchio model from its URDF, the same for the sim
target (true parameters), the controller (nominal parameters) and the bus demo. Part of
the scenario leaf: it imports nothing of the project, only Pinocchio and numpy (which is
why :mod:`scenario` does not import it itself)."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin


def build_model(urdf: str | Path, *, gravity: bool = True, mass_scale: float = 1.0,
                armature=None) -> pin.Model:
    """URDF -> pin.Model with every link's mass and inertia scaled by ``mass_scale``,
    gravity switched off if the arm lies in a horizontal plane, and the reflected rotor
    inertia per joint (N^2 J_m) as ``armature`` [kg m^2]."""
    model = pin.buildModelFromUrdf(str(urdf))
    if mass_scale != 1.0:
        for i in range(1, model.njoints):
            inert = model.inertias[i]
            model.inertias[i] = pin.Inertia(inert.mass * mass_scale, inert.lever, inert.inertia * mass_scale)
    if not gravity:
        model.gravity.linear[:] = 0.0
    if armature is not None:
        model.armature = np.asarray(armature, dtype=float).copy()
    return model
