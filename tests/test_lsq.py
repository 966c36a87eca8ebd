"""Tests of the least-squares engine (pipeline.lsq) against textbook values and
dense solutions; its two users (the strip bundle of stage 3 and the direction
network of stage 5) are checked by Monte Carlo in test_parallax.py and
test_network.py."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.sparse as sp

from pipeline import lsq


def test_helmert_textbook_example_through_the_engine():
    """The widely reproduced 2D Helmert example: E = a x - b y + Tx, N = b x + a y + Ty
    from three points; four group unknowns, no points."""
    xy = np.array([[121.622, -128.066], [141.228, 187.718], [175.802, 135.728]])
    EN = np.array([[1049422.40, 51089.20], [1049413.95, 49659.30], [1049244.95, 49884.95]])
    A = np.zeros((6, 4))
    A[0::2] = np.column_stack([xy[:, 0], -xy[:, 1], np.ones(3), np.zeros(3)])
    A[1::2] = np.column_stack([xy[:, 1], xy[:, 0], np.zeros(3), np.ones(3)])
    N, b = lsq.normal_equations(sp.csr_matrix(A), np.ones(6), EN.ravel())
    sol = lsq.solve_reduced(N, b, n_s=4, k=2, want_q=True)
    a, bb, tx, ty = sol.dx_groups
    assert round(a, 5) == -4.51249 and round(bb, 5) == -0.25371
    assert round(tx, 3) == 1050003.715 and round(ty, 3) == 50542.131
    v = A @ sol.dx - EN.ravel()
    assert round(lsq.sigma0(float(v @ v), 6 - 4), 3) == 0.140
    red = lsq.redundancy_numbers(sp.csr_matrix(A), np.ones(6), sol)
    assert red.sum() == pytest.approx(2.0)
    Q = np.linalg.inv(A.T @ A)
    np.testing.assert_allclose(sol.Qss, Q, rtol=1e-8, atol=1e-12 * np.abs(Q).max())


def _random_problem(seed=0, S=4, k=2, P=12, per_point=3):
    """Groups of 3 unknowns, points of k; each point observed from ``per_point`` groups
    (k rows each), plus weak priors on every group (a regular system)."""
    rng = np.random.default_rng(seed)
    n_s = 3 * S
    rows, w = [], []
    for j in range(P):
        for g in rng.choice(S, per_point, replace=False):
            for _ in range(k):
                a = np.zeros(n_s + k * P)
                a[3 * g:3 * g + 3] = rng.normal(size=3)
                a[n_s + k * j:n_s + k * j + k] = rng.normal(size=k)
                rows.append(a)
                w.append(rng.uniform(0.5, 2.0))
    for i in range(n_s):
        a = np.zeros(n_s + k * P)
        a[i] = 1.0
        rows.append(a)
        w.append(0.01)
    A = np.array(rows)
    return A, np.array(w), rng.normal(size=len(rows)), n_s


@pytest.mark.parametrize("k", [2, 3])
def test_schur_solution_covariances_and_redundancy_equal_the_dense_ones(k):
    A, w, r, n_s = _random_problem(k=k)
    N, b = lsq.normal_equations(sp.csr_matrix(A), w, r)
    sol = lsq.solve_reduced(N, b, n_s=n_s, k=k, want_q=True)
    Nd = A.T @ (w[:, None] * A)
    Q = np.linalg.inv(Nd)
    np.testing.assert_allclose(sol.dx, Q @ (A.T @ (w * r)), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(sol.Qss, Q[:n_s, :n_s], rtol=1e-9, atol=1e-12)
    P = (A.shape[1] - n_s) // k
    Qpp = np.stack([Q[n_s + k * j:n_s + k * j + k, n_s + k * j:n_s + k * j + k] for j in range(P)])
    np.testing.assert_allclose(lsq.point_covariances(sol, chunk=5), Qpp, rtol=1e-9, atol=1e-12)
    red = lsq.redundancy_numbers(sp.csr_matrix(A), w, sol, chunk=7)
    np.testing.assert_allclose(red, 1 - w * np.einsum("ij,jk,ik->i", A, Q, A), rtol=1e-9, atol=1e-12)
    assert red.sum() == pytest.approx(len(r) - A.shape[1])


def test_held_unknowns_keep_their_values_and_the_rest_is_the_reduced_problem():
    A, w, r, n_s = _random_problem(seed=3)
    held = [0, 4]
    N, b = lsq.normal_equations(sp.csr_matrix(A), w, r)
    sol = lsq.solve_reduced(N, b, n_s=n_s, k=2, held=held, want_q=True)
    keep = np.setdiff1d(np.arange(A.shape[1]), held)
    Ak = A[:, keep]
    Qk = np.linalg.inv(Ak.T @ (w[:, None] * Ak))
    assert np.all(sol.dx[held] == 0.0)
    np.testing.assert_allclose(sol.dx[keep], Qk @ (Ak.T @ (w * r)), rtol=1e-9, atol=1e-12)
    assert np.all(sol.Qss[held] == 0.0) and np.all(sol.Qss[:, held] == 0.0)


def test_singular_systems_are_named():
    A, w, r, n_s = _random_problem(seed=4)
    A[-n_s:] = 0.0                                     # drop the priors: a datum defect remains
    A[:, 0] = 0.0
    N, b = lsq.normal_equations(sp.csr_matrix(A), w, r)
    with pytest.raises(lsq.SingularSystem) as e:
        lsq.solve_reduced(N, b, n_s=n_s, k=2)
    assert e.value.what == "groups"
    A, w, r, n_s = _random_problem(seed=5)
    A[:, n_s:n_s + 2] = 0.0                            # the first point is not observed
    N, b = lsq.normal_equations(sp.csr_matrix(A), w, r)
    with pytest.raises(lsq.SingularSystem) as e:
        lsq.solve_reduced(N, b, n_s=n_s, k=2)
    assert e.value.what == "points" and e.value.count == 1


def test_robust_factors_and_sigma0():
    f = lsq.robust_sigma_factors(np.array([0.0, 3.0, -6.58]), 3.29)
    np.testing.assert_allclose(f, [1.0, 1.0, 4.0])
    assert lsq.sigma0(8.0, 2) == 2.0 and lsq.sigma0(5.0, 0) == 1.0
