"""Compiled products and inverses of the controller's small matrices (2-7 rows).

The laws (5), (7), (10) and the nominal model's terms are chains of 20-40 products of
2x2 to 7x7 matrices. In numpy each costs about 1 us of call overhead for nanoseconds of
arithmetic, which made the law most of the controller's cycle (docs/BENCHMARKS.md); numba
compiles these helpers and the law kernels that use them (in :mod:`controller.impedance`
and :mod:`controller.nominal_model`) to plain loops. Pure functions of their arguments,
float64 throughout; a sum may round differently from numpy's BLAS in the last bit.

numba's own ``@``/``np.linalg`` need SciPy's BLAS/LAPACK and cost ~0.6 us per call on
these sizes; the loops here cost a few tens of ns.
"""
from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def mm(A, B):
    """A @ B."""
    n, k = A.shape
    m = B.shape[1]
    out = np.zeros((n, m))
    for i in range(n):
        for l in range(k):
            a = A[i, l]
            for j in range(m):
                out[i, j] += a * B[l, j]
    return out


@njit(cache=True)
def mm_t(A, B):
    """A @ B.T."""
    n, k = A.shape
    m = B.shape[0]
    out = np.zeros((n, m))
    for i in range(n):
        for j in range(m):
            s = 0.0
            for l in range(k):
                s += A[i, l] * B[j, l]
            out[i, j] = s
    return out


@njit(cache=True)
def mv(A, x):
    """A @ x."""
    n, k = A.shape
    out = np.zeros(n)
    for i in range(n):
        s = 0.0
        for l in range(k):
            s += A[i, l] * x[l]
        out[i] = s
    return out


@njit(cache=True)
def mtv(A, x):
    """A.T @ x."""
    k, n = A.shape
    out = np.zeros(n)
    for l in range(k):
        a = x[l]
        for i in range(n):
            out[i] += A[l, i] * a
    return out


@njit(cache=True)
def inv(A):
    """A^-1 by Gauss-Jordan elimination with partial pivoting; raises
    ``np.linalg.LinAlgError`` on an exactly singular matrix (a zero pivot), as numpy's
    ``inv`` does."""
    n = A.shape[0]
    a = A.copy()
    out = np.eye(n)
    for c in range(n):
        p = c
        best = abs(a[c, c])
        for r in range(c + 1, n):
            if abs(a[r, c]) > best:
                best, p = abs(a[r, c]), r
        if best == 0.0:
            raise np.linalg.LinAlgError("singular matrix")
        if p != c:
            for j in range(n):
                a[c, j], a[p, j] = a[p, j], a[c, j]
                out[c, j], out[p, j] = out[p, j], out[c, j]
        d = 1.0 / a[c, c]
        for j in range(n):
            a[c, j] *= d
            out[c, j] *= d
        for r in range(n):
            if r != c:
                f = a[r, c]
                if f != 0.0:
                    for j in range(n):
                        a[r, j] -= f * a[c, j]
                        out[r, j] -= f * out[c, j]
    return out


@njit(cache=True)
def symmetric_from_upper(A):
    """A copy of A with its strict lower triangle mirrored from the upper one (Pinocchio's
    crba and computeMinverse fill the upper triangle only)."""
    n = A.shape[0]
    out = A.copy()
    for i in range(n):
        for j in range(i):
            out[i, j] = A[j, i]
    return out
