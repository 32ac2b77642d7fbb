"""A robot model's rigid-body terms in one compiled call: a serial chain of revolute joints.

Why (docs/BENCHMARKS.md, issue 30): per state the controller called eight Pinocchio passes
from Python, per substep of its nominal plant (18) one ABA, and the sim's plant one ABA per
substep too; each call costs a few us of Python around a few us of arithmetic, and the
Python around them was half the controller's cycle. Here the same terms of a serial chain
(joint i's parent is joint i-1: both arms of the project) come from one numba call, so that
the controller's step (``controller.nric``, ``controller.nominal_model``) and the plant's
substeps (``sim_target.plant``) each run as one kernel. Computed in the world frame with
6x6 spatial matrices, linear rows first as in Pinocchio:

- kinematics: oM_i = oM_(i-1) * jointPlacement_i * exp(axis_i q_i);
- S_i = (p_i x a_i, a_i): joint i's motion axis a_i (world) through its origin p_i, as a
  spatial velocity at the world origin; the body velocity v_i = sum_(j<=i) S_j dq_j and
  dS_i = v_i x S_i (Pinocchio's ``J`` and ``dJ``);
- the composite inertias Ic_i = sum_(l>=i) I_l (world frame): M_ij = S_i^T Ic_max(i,j) S_j
  (CRBA) plus the armature on the diagonal, g_i = S_i^T Ic_i a_0 with a_0 = -gravity;
- C by Pinocchio's ``computeCoriolisMatrix`` algorithm (the same factorisation, Mdot = C +
  C^T, so that law (10)'s terms are the same), C dq the Coriolis and centrifugal torques;
- the end effector's position Jacobian in LOCAL_WORLD_ALIGNED and its time variation along
  dq (``getFrameJacobianTimeVariation``'s formula).

Forward dynamics solve (M + armature) ddq = tau - C dq - g (RNEA with ddq = 0, CRBA,
Cholesky), where Pinocchio runs ABA: the same ddq to rounding.

Pinocchio stays the truth: the models are built by it (``scenario.robot_model.build_model``)
and their parameters read from its ``Model``; tests/test_chain_dynamics.py compares every
term with Pinocchio's at random states of both arms, and the plant's and the controller's
reference paths (``compiled=False``) are Pinocchio's calls. A model that is not such a chain
is refused here (:class:`ChainError`), and its users keep Pinocchio's passes.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin
from numba import njit

_AXES = {"JointModelRX": (1.0, 0.0, 0.0), "JointModelRY": (0.0, 1.0, 0.0), "JointModelRZ": (0.0, 0.0, 1.0)}


class ChainError(ValueError):
    """The model is not a serial chain of 1-dof revolute joints."""


@dataclass(frozen=True)
class Chain:
    """A Pinocchio model's parameters as the kernels' typed arrays (joint i = Pinocchio's i+1)."""

    R0: np.ndarray
    """(n, 3, 3) rotation of jointPlacement_i (parent joint frame to joint i's at q_i = 0)"""
    p0: np.ndarray
    """(n, 3) translation of jointPlacement_i [m]"""
    axis: np.ndarray
    """(n, 3) unit axis of joint i in its own frame"""
    mass: np.ndarray
    """(n,) body masses [kg]"""
    lever: np.ndarray
    """(n, 3) centre of mass in the joint frame [m]"""
    inertia: np.ndarray
    """(n, 3, 3) rotational inertia about the centre of mass, joint frame [kg m^2]"""
    armature: np.ndarray
    """(n,) added to M's diagonal [kg m^2]"""
    a0: np.ndarray
    """(6,) the base's spatial acceleration standing in for gravity, -gravity [m/s^2]"""
    ee_joint: int
    """the end-effector frame's parent joint (0-based)"""
    ee_R: np.ndarray
    """(3, 3) the frame's placement in its joint's frame: rotation"""
    ee_p: np.ndarray
    """(3,) and translation [m]"""

    @classmethod
    def from_model(cls, model: "pin.Model", ee_frame: int) -> "Chain":
        n = model.njoints - 1
        if n < 1 or model.nq != n or model.nv != n:
            raise ChainError(f"{n} joints with nq={model.nq}, nv={model.nv}: expected one coordinate per joint")
        axes = []
        for i in range(1, n + 1):
            if model.parents[i] != i - 1:
                raise ChainError(f"joint {model.names[i]!r}: parent {model.parents[i]}, expected {i - 1} (a serial chain)")
            jm = model.joints[i]
            name = jm.shortname()
            if name in _AXES:
                axes.append(_AXES[name])
            elif name == "JointModelRevoluteUnaligned":
                axes.append(tuple(np.asarray(jm.extract().axis, float)))
            else:
                raise ChainError(f"joint {model.names[i]!r}: {name}, expected a revolute joint (RX, RY, RZ, RevoluteUnaligned)")
        frame = model.frames[ee_frame]
        if frame.parentJoint < 1:
            raise ChainError(f"frame {frame.name!r} is on the base, expected a frame on a joint")
        pl = [model.jointPlacements[i] for i in range(1, n + 1)]
        Y = [model.inertias[i] for i in range(1, n + 1)]
        a0 = np.zeros(6)
        a0[:3] = -np.asarray(model.gravity.linear, float)
        a0[3:] = -np.asarray(model.gravity.angular, float)
        arr = lambda xs: np.ascontiguousarray(np.array(xs, float))
        return cls(R0=arr([p.rotation for p in pl]), p0=arr([p.translation for p in pl]), axis=arr(axes),
                   mass=arr([y.mass for y in Y]), lever=arr([y.lever for y in Y]), inertia=arr([y.inertia for y in Y]),
                   armature=arr(model.armature), a0=a0, ee_joint=int(frame.parentJoint) - 1,
                   ee_R=arr(frame.placement.rotation), ee_p=arr(frame.placement.translation))

    @classmethod
    def if_possible(cls, model: "pin.Model", ee_frame: int, compiled: bool) -> tuple["Chain | None", str]:
        """(the model's chain, "") with ``compiled`` when it is one; else (None, why not:
        "compiled=False" or the :class:`ChainError`'s words), and its user keeps Pinocchio."""
        if not compiled:
            return None, "compiled=False"
        try:
            return cls.from_model(model, ee_frame), ""
        except ChainError as exc:
            return None, str(exc)

    def terms(self, q: np.ndarray, dq: np.ndarray):
        """(M with the armature, C, g, J6, Jdot6, ee rotation, ee position): J6 and Jdot6 are the end effector's 6 x n Jacobian and its
        time variation along dq, LOCAL_WORLD_ALIGNED, linear rows first."""
        return chain_terms(self.R0, self.p0, self.axis, self.mass, self.lever, self.inertia, self.armature,
                           self.a0, self.ee_joint, self.ee_R, self.ee_p, q, dq)

    @property
    def args(self) -> tuple:
        """The kernels' leading arguments, in their order."""
        return (self.R0, self.p0, self.axis, self.mass, self.lever, self.inertia, self.armature, self.a0,
                self.ee_joint, self.ee_R, self.ee_p)

    def forward_dynamics(self, q: np.ndarray, dq: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """ddq of (M + armature) ddq + C dq + g = tau."""
        return chain_aba(self.R0, self.p0, self.axis, self.mass, self.lever, self.inertia, self.armature,
                         self.a0, q, dq, tau)


# ---------------------------------------------------------------- the kernels
# Written without temporaries: every array is allocated once per call at the top (numba's
# small allocations, ~40 ns each, were most of a first version's time: 12 us for the terms
# against Pinocchio's 15 us from Python), and the 3- and 6-vector algebra is spelled out on
# scalars into them.

@njit(cache=True)
def _forward(R0, p0, axis, mass, lever, inertia, q, dq, Rw, pw, S, V, dS, Y, inertias):
    """Per joint i, into the given arrays: its world rotation Rw[i] and origin pw[i], S_i,
    the body velocity V[i] = sum_(j<=i) S_j dq_j, dS_i = V_i x S_i, and (with ``inertias``;
    without, kinematics only: mass, lever, inertia and Y are not read) the body's spatial
    inertia at the world origin Y[i] = [[m E, -m [c]x], [m [c]x, Ic - m [c]x [c]x]] (c its
    centre of mass, Ic its inertia about c, world axes)."""
    n = q.shape[0]
    A = np.empty((3, 3))  # Rw[i-1] R0[i]
    for i in range(n):
        # the joint's frame: oM_i = oM_(i-1) jointPlacement_i exp(axis q_i)
        for r in range(3):
            if i == 0:
                pw[i, r] = p0[i, r]
                for c in range(3):
                    A[r, c] = R0[i, r, c]
            else:
                pw[i, r] = pw[i - 1, r] + Rw[i - 1, r, 0] * p0[i, 0] + Rw[i - 1, r, 1] * p0[i, 1] + Rw[i - 1, r, 2] * p0[i, 2]
                for c in range(3):
                    A[r, c] = Rw[i - 1, r, 0] * R0[i, 0, c] + Rw[i - 1, r, 1] * R0[i, 1, c] + Rw[i - 1, r, 2] * R0[i, 2, c]
        x, y, z = axis[i, 0], axis[i, 1], axis[i, 2]
        co, si = np.cos(q[i]), np.sin(q[i])
        t = 1.0 - co  # Rodrigues: exp([axis]x q)
        e00, e01, e02 = co + x * x * t, x * y * t - z * si, x * z * t + y * si
        e10, e11, e12 = y * x * t + z * si, co + y * y * t, y * z * t - x * si
        e20, e21, e22 = z * x * t - y * si, z * y * t + x * si, co + z * z * t
        for r in range(3):
            a0_, a1_, a2_ = A[r, 0], A[r, 1], A[r, 2]
            Rw[i, r, 0] = a0_ * e00 + a1_ * e10 + a2_ * e20
            Rw[i, r, 1] = a0_ * e01 + a1_ * e11 + a2_ * e21
            Rw[i, r, 2] = a0_ * e02 + a1_ * e12 + a2_ * e22
        R = Rw[i]
        ax = R[0, 0] * x + R[0, 1] * y + R[0, 2] * z  # the axis in the world (fixed by the joint's own turn)
        ay = R[1, 0] * x + R[1, 1] * y + R[1, 2] * z
        az = R[2, 0] * x + R[2, 1] * y + R[2, 2] * z
        px, py, pz = pw[i, 0], pw[i, 1], pw[i, 2]
        S[i, 0], S[i, 1], S[i, 2] = py * az - pz * ay, pz * ax - px * az, px * ay - py * ax  # p x a
        S[i, 3], S[i, 4], S[i, 5] = ax, ay, az
        for r in range(6):
            V[i, r] = (V[i - 1, r] if i > 0 else 0.0) + S[i, r] * dq[i]
        vl0, vl1, vl2, va0, va1, va2 = V[i, 0], V[i, 1], V[i, 2], V[i, 3], V[i, 4], V[i, 5]
        sl0, sl1, sl2 = S[i, 0], S[i, 1], S[i, 2]
        # dS = V x S: (va x sl + vl x sa, va x sa)
        dS[i, 0] = va1 * sl2 - va2 * sl1 + vl1 * az - vl2 * ay
        dS[i, 1] = va2 * sl0 - va0 * sl2 + vl2 * ax - vl0 * az
        dS[i, 2] = va0 * sl1 - va1 * sl0 + vl0 * ay - vl1 * ax
        dS[i, 3] = va1 * az - va2 * ay
        dS[i, 4] = va2 * ax - va0 * az
        dS[i, 5] = va0 * ay - va1 * ax
        if not inertias:
            continue
        # the body's inertia at the world origin
        m = mass[i]
        cx = px + R[0, 0] * lever[i, 0] + R[0, 1] * lever[i, 1] + R[0, 2] * lever[i, 2]
        cy = py + R[1, 0] * lever[i, 0] + R[1, 1] * lever[i, 1] + R[1, 2] * lever[i, 2]
        cz = pz + R[2, 0] * lever[i, 0] + R[2, 1] * lever[i, 1] + R[2, 2] * lever[i, 2]
        Yi = Y[i]
        for r in range(3):  # Ic = R I R^T, into the angular block
            for c in range(3):
                acc = 0.0
                for u in range(3):
                    Ru = R[r, u]
                    for w in range(3):
                        acc += Ru * inertia[i, u, w] * R[c, w]
                Yi[3 + r, 3 + c] = acc
        cc = cx * cx + cy * cy + cz * cz
        cv = (cx, cy, cz)
        for r in range(3):
            for c in range(3):
                Yi[r, c] = m if r == c else 0.0
                Yi[3 + r, 3 + c] += m * ((cc if r == c else 0.0) - cv[r] * cv[c])
        # m [c]x in the lower left, -m [c]x in the upper right
        Yi[3, 0], Yi[3, 1], Yi[3, 2] = 0.0, -m * cz, m * cy
        Yi[4, 0], Yi[4, 1], Yi[4, 2] = m * cz, 0.0, -m * cx
        Yi[5, 0], Yi[5, 1], Yi[5, 2] = -m * cy, m * cx, 0.0
        for r in range(3):
            for c in range(3):
                Yi[r, 3 + c] = -Yi[3 + r, c]


@njit(cache=True)
def _mv6_into(A, x, out):
    for r in range(6):
        acc = 0.0
        for c in range(6):
            acc += A[r, c] * x[c]
        out[r] = acc


@njit(cache=True)
def _mass_column(S, Yi, i, armature, M, Ag):
    """CRBA's column i: Ag = Ic_i S_i (Yi: the composite inertia of i's subtree), M_ji =
    M_ij = S_j^T Ag for j <= i, the armature on the diagonal."""
    _mv6_into(Yi, S[i], Ag)
    for j in range(i + 1):
        M[j, i] = _dot6(S[j], Ag)
        M[i, j] = M[j, i]
    M[i, i] += armature[i]


@njit(cache=True)
def _dot6(a, b):
    return a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3] + a[4] * b[4] + a[5] * b[5]


@njit(cache=True)
def _coriolis_B(Y, V, B):
    """Pinocchio's forward step of computeCoriolisMatrix, per body: B = dY/dt at half the
    body velocity h = V/2 plus (Y h) x*: with X = h x* Y (column by column), dY/dt = X + X^T
    (Y symmetric: Y (h x) = -(h x* Y)^T), and (f x*) the matrix of m -> m x* f."""
    n = V.shape[0]
    f = np.empty(6)
    for i in range(n):
        Yi, Bi = Y[i], B[i]
        hl0, hl1, hl2 = 0.5 * V[i, 0], 0.5 * V[i, 1], 0.5 * V[i, 2]
        ha0, ha1, ha2 = 0.5 * V[i, 3], 0.5 * V[i, 4], 0.5 * V[i, 5]
        for c in range(6):  # X[:, c] = h x* Y[:, c] = (ha x yl, hl x yl + ha x ya)
            yl0, yl1, yl2, ya0, ya1, ya2 = Yi[0, c], Yi[1, c], Yi[2, c], Yi[3, c], Yi[4, c], Yi[5, c]
            Bi[0, c] = ha1 * yl2 - ha2 * yl1
            Bi[1, c] = ha2 * yl0 - ha0 * yl2
            Bi[2, c] = ha0 * yl1 - ha1 * yl0
            Bi[3, c] = hl1 * yl2 - hl2 * yl1 + ha1 * ya2 - ha2 * ya1
            Bi[4, c] = hl2 * yl0 - hl0 * yl2 + ha2 * ya0 - ha0 * ya2
            Bi[5, c] = hl0 * yl1 - hl1 * yl0 + ha0 * ya1 - ha1 * ya0
        for r in range(6):  # X + X^T
            for c in range(r + 1):
                t = Bi[r, c] + Bi[c, r]
                Bi[r, c] = t
                Bi[c, r] = t
        for r in range(6):  # f = Y h
            acc = 0.0
            for c in range(6):
                acc += Yi[r, c] * V[i, c]
            f[r] = 0.5 * acc
        # += [[0, -[fl]x], [-[fl]x, -[fa]x]]
        _sub_skew(Bi, 0, 3, f[0], f[1], f[2])
        _sub_skew(Bi, 3, 0, f[0], f[1], f[2])
        _sub_skew(Bi, 3, 3, f[3], f[4], f[5])


@njit(cache=True)
def _sub_skew(X, r0, c0, v0, v1, v2):
    """X[r0:r0+3, c0:c0+3] -= [v]x, where -[v]x = [[0, v2, -v1], [-v2, 0, v0], [v1, -v0, 0]]."""
    X[r0, c0 + 1] += v2
    X[r0, c0 + 2] -= v1
    X[r0 + 1, c0] -= v2
    X[r0 + 1, c0 + 2] += v0
    X[r0 + 2, c0] += v1
    X[r0 + 2, c0 + 1] -= v0


@njit(cache=True)
def chain_terms(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q, dq):
    """M (armature included), C, g, J6, Jdot6, the end effector's rotation and position
    (see :meth:`Chain.terms`)."""
    n = q.shape[0]
    Rw, pw = np.empty((n, 3, 3)), np.empty((n, 3))
    S, V, dS = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6))
    Y, B = np.empty((n, 6, 6)), np.zeros((n, 6, 6))
    _forward(R0, p0, axis, mass, lever, inertia, q, dq, Rw, pw, S, V, dS, Y, True)
    M, C, g = np.zeros((n, n)), np.zeros((n, n)), np.zeros(n)
    _coriolis_B(Y, V, B)
    dFdv = np.zeros((n, 6))
    Ag, SB, t6 = np.empty(6), np.empty(6), np.empty(6)
    for i in range(n - 1, -1, -1):  # backward: Y[i], B[i] are the composites of i's subtree
        _mass_column(S, Y[i], i, armature, M, Ag)
        g[i] = _dot6(Ag, a0)  # S_i^T Ic_i a_0 (Ic symmetric)
        _mv6_into(Y[i], dS[i], dFdv[i])
        _mv6_into(B[i], S[i], t6)
        for r in range(6):
            dFdv[i, r] += t6[r]
        for j in range(i, n):
            C[i, j] = _dot6(S[i], dFdv[j])
        for c in range(6):  # SB = B_i^T S_i
            acc = 0.0
            for r in range(6):
                acc += B[i, r, c] * S[i, r]
            SB[c] = acc
        for j in range(i):
            C[i, j] = _dot6(Ag, dS[j]) + _dot6(SB, S[j])
        if i > 0:
            for r in range(6):
                for c in range(6):
                    Y[i - 1, r, c] += Y[i, r, c]
                    B[i - 1, r, c] += B[i, r, c]
    R_ee, p_ee = np.empty((3, 3)), np.empty(3)
    J6, Jdot6 = np.zeros((6, n)), np.zeros((6, n))
    _end_effector(Rw, pw, S, V, dS, ee_joint, ee_R, ee_p, R_ee, p_ee, J6, Jdot6, True)
    return M, C, g, J6, Jdot6, R_ee, p_ee


@njit(cache=True)
def _end_effector(Rw, pw, S, V, dS, ee_joint, ee_R, ee_p, R_ee, p_ee, J6, Jdot6, rate):
    """The end effector's rotation and position, its LOCAL_WORLD_ALIGNED Jacobian J6 and
    (with ``rate``) that Jacobian's time variation along dq (Pinocchio's
    getFrameJacobianTimeVariation: dS shifted to the frame's origin, less pdot_ee x a)."""
    Rj, pj = Rw[ee_joint], pw[ee_joint]
    for r in range(3):
        p_ee[r] = pj[r] + Rj[r, 0] * ee_p[0] + Rj[r, 1] * ee_p[1] + Rj[r, 2] * ee_p[2]
        for c in range(3):
            R_ee[r, c] = Rj[r, 0] * ee_R[0, c] + Rj[r, 1] * ee_R[1, c] + Rj[r, 2] * ee_R[2, c]
    ex, ey, ez = p_ee[0], p_ee[1], p_ee[2]
    vj = V[ee_joint]
    # pdot_ee = v_lin + omega x p_ee
    ux = vj[0] + vj[4] * ez - vj[5] * ey
    uy = vj[1] + vj[5] * ex - vj[3] * ez
    uz = vj[2] + vj[3] * ey - vj[4] * ex
    for j in range(ee_joint + 1):
        ax, ay, az = S[j, 3], S[j, 4], S[j, 5]
        # S_lin - p_ee x a
        J6[0, j] = S[j, 0] - (ey * az - ez * ay)
        J6[1, j] = S[j, 1] - (ez * ax - ex * az)
        J6[2, j] = S[j, 2] - (ex * ay - ey * ax)
        J6[3, j], J6[4, j], J6[5, j] = ax, ay, az
        if rate:
            bx, by, bz = dS[j, 3], dS[j, 4], dS[j, 5]
            Jdot6[0, j] = dS[j, 0] - (ey * bz - ez * by) - (uy * az - uz * ay)
            Jdot6[1, j] = dS[j, 1] - (ez * bx - ex * bz) - (uz * ax - ux * az)
            Jdot6[2, j] = dS[j, 2] - (ex * by - ey * bx) - (ux * ay - uy * ax)
            Jdot6[3, j], Jdot6[4, j], Jdot6[5, j] = bx, by, bz


@njit(cache=True)
def _bias_and_mass(S, V, dS, Y, dq, a0, armature, tau, M):
    """RNEA with ddq = 0 into tau (C dq + g): a_i = a_0 + sum_(j<=i) dS_j dq_j,
    f_i = Y_i a_i + V_i x* (Y_i V_i), tau_i = S_i^T sum_(l>=i) f_l; then CRBA into M
    (M_ij = S_i^T Ic_max(i,j) S_j, armature on the diagonal; Y summed in place)."""
    n = S.shape[0]
    F = np.zeros((n, 6))
    a, h, t6 = a0.copy(), np.empty(6), np.empty(6)
    for i in range(n):
        for r in range(6):
            a[r] += dS[i, r] * dq[i]
        _mv6_into(Y[i], a, t6)
        _mv6_into(Y[i], V[i], h)
        vl0, vl1, vl2, va0, va1, va2 = V[i, 0], V[i, 1], V[i, 2], V[i, 3], V[i, 4], V[i, 5]
        # V x* h = (va x hl, vl x hl + va x ha)
        F[i, 0] = t6[0] + va1 * h[2] - va2 * h[1]
        F[i, 1] = t6[1] + va2 * h[0] - va0 * h[2]
        F[i, 2] = t6[2] + va0 * h[1] - va1 * h[0]
        F[i, 3] = t6[3] + vl1 * h[2] - vl2 * h[1] + va1 * h[5] - va2 * h[4]
        F[i, 4] = t6[4] + vl2 * h[0] - vl0 * h[2] + va2 * h[3] - va0 * h[5]
        F[i, 5] = t6[5] + vl0 * h[1] - vl1 * h[0] + va0 * h[4] - va1 * h[3]
    for i in range(n - 1, -1, -1):
        tau[i] = _dot6(S[i], F[i])
        _mass_column(S, Y[i], i, armature, M, t6)
        if i > 0:
            for r in range(6):
                F[i - 1, r] += F[i, r]
                for c in range(6):
                    Y[i - 1, r, c] += Y[i, r, c]


@njit(cache=True)
def cholesky_solve(A, b):
    """x of A x = b for a symmetric positive definite A (Cholesky). An A that is not (a
    mass matrix of a state that is NaN or inf: a loop that ran away) gives NaN throughout,
    as Pinocchio's ``aba`` does there, and the caller's checks see it (the controller's
    resync, the safety chain)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return np.full(n, np.nan)
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    x = np.empty(n)
    for i in range(n):
        t = b[i]
        for k in range(i):
            t -= L[i, k] * x[k]
        x[i] = t / L[i, i]
    for i in range(n - 1, -1, -1):
        t = x[i]
        for k in range(i + 1, n):
            t -= L[k, i] * x[k]
        x[i] = t / L[i, i]
    return x


@njit(cache=True)
def chain_aba(R0, p0, axis, mass, lever, inertia, armature, a0, q, dq, tau):
    """ddq of (M + armature) ddq + C dq + g = tau (what Pinocchio's ``aba`` gives, here by
    RNEA, CRBA and Cholesky)."""
    n = q.shape[0]
    Rw, pw = np.empty((n, 3, 3)), np.empty((n, 3))
    S, V, dS, Y = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6, 6))
    _forward(R0, p0, axis, mass, lever, inertia, q, dq, Rw, pw, S, V, dS, Y, True)
    bias, M = np.empty(n), np.zeros((n, n))
    _bias_and_mass(S, V, dS, Y, dq, a0, armature, bias, M)
    return cholesky_solve(M, tau - bias)


@njit(cache=True)
def add_jt_f(out, tau, J, f) -> None:
    """out = tau + J[:3]^T f: the joint torques of a force f [N] at the end effector, J its
    6 x n LOCAL_WORLD_ALIGNED Jacobian (the linear rows)."""
    for j in range(out.size):
        out[j] = tau[j] + (J[0, j] * f[0] + J[1, j] * f[1] + J[2, j] * f[2])


@njit(cache=True)
def chain_aba_force(R0, p0, axis, mass, lever, inertia, armature, a0, ee_joint, ee_R, ee_p, q, dq, tau, f):
    """ddq of (M + armature) ddq + C dq + g = tau + J(q)^T f, f [N] a force at the end
    effector (world axes): :func:`chain_aba` with J from the same forward pass."""
    n = q.shape[0]
    Rw, pw = np.empty((n, 3, 3)), np.empty((n, 3))
    S, V, dS, Y = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6, 6))
    _forward(R0, p0, axis, mass, lever, inertia, q, dq, Rw, pw, S, V, dS, Y, True)
    R_ee, p_ee, J6 = np.empty((3, 3)), np.empty(3), np.zeros((6, n))
    _end_effector(Rw, pw, S, V, dS, ee_joint, ee_R, ee_p, R_ee, p_ee, J6, J6, False)
    rhs = np.empty(n)
    add_jt_f(rhs, tau, J6, f)
    bias, M = np.empty(n), np.zeros((n, n))
    _bias_and_mass(S, V, dS, Y, dq, a0, armature, bias, M)
    return cholesky_solve(M, rhs - bias)


@njit(cache=True)
def chain_kinematics(R0, p0, axis, ee_joint, ee_R, ee_p, q):
    """(the end effector's rotation, position, 6 x n LOCAL_WORLD_ALIGNED Jacobian) at q."""
    n = q.shape[0]
    Rw, pw = np.empty((n, 3, 3)), np.empty((n, 3))
    S, V, dS, Y = np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty((1, 6, 6))
    z = np.zeros(n)
    _forward(R0, p0, axis, z, p0, R0, q, z, Rw, pw, S, V, dS, Y, False)  # kinematics only: no inertia read
    R_ee, p_ee, J6 = np.empty((3, 3)), np.empty(3), np.zeros((6, n))
    _end_effector(Rw, pw, S, V, dS, ee_joint, ee_R, ee_p, R_ee, p_ee, J6, J6, False)
    return R_ee, p_ee, J6
