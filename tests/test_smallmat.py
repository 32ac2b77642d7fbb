"""The controller's compiled small-matrix helpers agree with numpy on the shapes the laws
use (2-7 rows), and the inverse refuses a singular matrix as numpy does."""
from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.smallmat import inv, mm, mm_t, mtv, mv, symmetric_from_upper

dims = st.integers(min_value=1, max_value=7)
seeds = st.integers(min_value=0, max_value=2**32 - 1)


@settings(max_examples=60, deadline=None)
@given(n=dims, k=dims, m=dims, seed=seeds)
def test_products_match_numpy(n, k, m, seed):
    rng = np.random.default_rng(seed)
    A, B, Bt = rng.normal(size=(n, k)), rng.normal(size=(k, m)), rng.normal(size=(m, k))
    x, y = rng.normal(size=k), rng.normal(size=n)
    np.testing.assert_allclose(mm(A, B), A @ B, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mm_t(A, Bt), A @ Bt.T, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mv(A, x), A @ x, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(mtv(A, y), A.T @ y, rtol=1e-12, atol=1e-12)


@settings(max_examples=60, deadline=None)
@given(n=dims, seed=seeds)
def test_inverse_matches_numpy_on_well_conditioned_matrices(n, seed):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(n, n)) + n * np.eye(n)  # diagonally dominant: well conditioned
    np.testing.assert_allclose(inv(A), np.linalg.inv(A), rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(mm(A, inv(A)), np.eye(n), atol=1e-12)


def test_inverse_pivots_a_zero_diagonal():
    A = np.array([[0.0, 2.0], [3.0, 0.0]])  # no inverse without a row swap
    np.testing.assert_allclose(inv(A), np.linalg.inv(A), rtol=1e-15)


@pytest.mark.parametrize("A", [np.zeros((3, 3)), np.array([[1.0, 2.0], [2.0, 4.0]]), np.zeros((1, 1))])
def test_inverse_of_a_singular_matrix_raises_linalgerror(A):
    with pytest.raises(np.linalg.LinAlgError):
        inv(A)


def test_symmetric_from_upper_mirrors_the_upper_triangle():
    U = np.triu(np.arange(16.0).reshape(4, 4)) + np.tril(np.full((4, 4), -99.0), -1)  # junk below
    S = symmetric_from_upper(U)
    np.testing.assert_array_equal(S, S.T)
    np.testing.assert_array_equal(np.triu(S), np.triu(U))
