"""Weighted least squares with a Schur complement: the one engine of the adjustments.

Both adjustments of the project have the same structure: a few *group* unknowns
(the six elements of each photo in the strip bundle of stage 3, the five unknowns
of each station in the direction network of stage 5) and many *point* unknowns
(``k = 3`` or ``2`` coordinates each), every observation tying one point to one or
two groups. For a linearised model ``A dx = r`` (residuals ``r = observed -
computed``) with weights ``W`` the normal equations ``N dx = b``, ``N = A^T W A``,
``b = A^T W r``, are split into the group part ``s`` and the point part ``p``::

    | Nss  Nsp | | dxs |   | bs |
    | Nps  Npp | | dxp | = | bp |          Npp block diagonal (k x k per point)

and the points are eliminated (the Schur complement)::

    B = Npp^-1 Nps,   (Nss - Nsp B) dxs = bs - Nsp Npp^-1 bp,   dxp = Npp^-1 (bp - Nps dxs).

The reduced system is scaled to a unit diagonal and factorised by SuperLU without
pivoting (symmetric positive definite: its pivots are those of the Cholesky factor
squared, so a near-zero pivot is a datum defect or a group without enough
observations). Held group unknowns (a datum) keep their values: their rows and
columns of the reduced system become the identity.

The cofactor matrix ``Q = N^-1`` is recovered in the same blocks: ``Qss`` the inverse
of the reduced system, ``Qpp = Npp^-1 + B Qss B^T`` per point, and for any
observation row ``a = (a_s, a_p)`` touching one point, ``a Q a^T = u Qss u^T +
a_p Npp^-1 a_p^T`` with ``u = a_s - B^T a_p`` (:func:`cofactor_diagonal`), which gives
the redundancy numbers ``r_i = 1 - w_i a_i Q a_i^T`` and the standardised residuals.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from pipeline.geometry import block_diagonal

__all__ = ["SingularSystem", "ReducedSolution", "normal_equations", "solve_reduced",
           "point_covariances", "cofactor_diagonal", "redundancy_numbers", "sigma0",
           "robust_sigma_factors", "MIN_PIVOT"]

MIN_PIVOT = 1e-13
"""Least pivot of the unit-diagonal reduced normals (a Cholesky pivot squared) that
counts as regular."""


class SingularSystem(ValueError):
    """The normal equations are singular: ``what`` is ``'points'`` (``count`` point
    blocks not determined) or ``'groups'`` (the reduced system; a datum defect)."""

    def __init__(self, what: str, count: int = 0):
        super().__init__(f"singular normal equations ({what}, {count})")
        self.what, self.count = what, count


@dataclass(frozen=True)
class ReducedSolution:
    """A solved system (see the module docstring)."""

    dx: np.ndarray                   # (n_s + k P,) corrections, groups first
    n_s: int                         # number of group unknowns
    k: int                           # unknowns per point
    B: sp.csr_matrix                 # (k P, n_s) Npp^-1 Nps
    Npp_inv: np.ndarray              # (P, k, k)
    Qss: np.ndarray | None = None    # (n_s, n_s), with ``want_q``

    @property
    def dx_groups(self) -> np.ndarray:
        return self.dx[:self.n_s]

    @property
    def dx_points(self) -> np.ndarray:
        return self.dx[self.n_s:].reshape(-1, self.k)


def normal_equations(A: sp.spmatrix, W: sp.spmatrix | np.ndarray, r: np.ndarray):
    """``N = A^T W A`` (sparse csr) and ``b = A^T W r``; ``W`` sparse, or a vector of
    the weights of uncorrelated rows."""
    A = sp.csr_matrix(A)
    WA = (sp.diags(np.asarray(W, float)) if not sp.issparse(W) else W) @ A
    return (A.T @ WA).tocsr(), np.asarray(WA.T @ r).ravel()


def _point_blocks(Npp: sp.spmatrix, k: int) -> np.ndarray:
    P = Npp.shape[0] // k
    if P == 0:
        return np.zeros((0, k, k))
    D = sp.csr_matrix(Npp)
    i = np.arange(P)[:, None, None] * k
    r = np.broadcast_to(i + np.arange(k)[None, :, None], (P, k, k))
    c = np.broadcast_to(i + np.arange(k)[None, None, :], (P, k, k))
    return np.asarray(D[r.ravel(), c.ravel()]).reshape(P, k, k)


def solve_reduced(N: sp.spmatrix, b: np.ndarray, n_s: int, k: int, held=(),
                  want_q: bool = False, weak_ratio: float = 1e-10) -> ReducedSolution:
    """Solve ``N dx = b`` by eliminating the points (see the module docstring).

    Parameters
    ----------
    N, b : the normal equations, group unknowns first, then ``k`` per point.
    n_s, k : number of group unknowns; unknowns per point.
    held : group unknowns kept at their values (a datum).
    want_q : also recover ``Qss`` (for covariances and redundancy numbers).
    weak_ratio : a point block whose determinant is below this times the product of
        its diagonal is not determined.

    Raises
    ------
    SingularSystem
    """
    N = sp.csr_matrix(N)
    b = np.asarray(b, float)
    Nss = N[:n_s, :n_s].toarray()
    Nsp = N[:n_s, n_s:]
    blocks = _point_blocks(N[n_s:, n_s:], k)
    diag = np.einsum("nii->ni", blocks)
    det = np.linalg.det(blocks) if len(blocks) else np.zeros(0)
    weak = det <= weak_ratio * np.maximum(np.prod(diag, axis=1), 1e-300)
    if weak.any():
        raise SingularSystem("points", int(weak.sum()))
    Npp_inv = np.linalg.inv(blocks) if len(blocks) else blocks
    Ninv = block_diagonal(Npp_inv)
    B = (Ninv @ Nsp.T).tocsr()
    S = Nss - (Nsp @ B).toarray()
    bs = b[:n_s] - Nsp @ (Ninv @ b[n_s:])
    held = np.asarray(held, int)
    if len(held):
        S[held, :] = 0.0
        S[:, held] = 0.0
        S[held, held] = 1.0
        bs[held] = 0.0
    dxs, Qss = _solve_groups(S, bs, want_q)
    if Qss is not None and len(held):
        Qss[held, :] = 0.0
        Qss[:, held] = 0.0
    dxp = Ninv @ (b[n_s:] - Nsp.T @ dxs)
    return ReducedSolution(np.concatenate([dxs, dxp]), n_s, k, B, Npp_inv, Qss)


def _solve_groups(S: np.ndarray, bs: np.ndarray, want_q: bool):
    """The reduced system, scaled to a unit diagonal, by SuperLU without pivoting.

    SuperLU rather than a dense LAPACK call: on a machine shared by many processes
    a multi-threaded LAPACK factorisation of a few hundred unknowns can take seconds.
    """
    from scipy.sparse.linalg import splu

    if len(bs) == 0:
        return np.zeros(0), (np.zeros((0, 0)) if want_q else None)
    dsc = 1.0 / np.sqrt(np.maximum(np.diag(S), 1e-300))
    Sn = S * dsc[:, None] * dsc[None, :]
    try:
        lu = splu(sp.csc_matrix(Sn), permc_spec="NATURAL", diag_pivot_thresh=0.0,
                  options={"SymmetricMode": True})
        ok = bool(np.min(lu.U.diagonal()) > MIN_PIVOT)
    except RuntimeError:
        ok = False
    if not ok:
        raise SingularSystem("groups")
    dx = dsc * lu.solve(dsc * bs)
    Q = None
    if want_q:
        Q = dsc[:, None] * lu.solve(np.eye(len(bs))) * dsc[None, :]
        Q = 0.5 * (Q + Q.T)
    return dx, Q


def point_covariances(sol: ReducedSolution, chunk: int = 4000) -> np.ndarray:
    """The ``k x k`` blocks of ``Qpp = Npp^-1 + B Qss B^T`` (cofactors of the points)."""
    k, P = sol.k, len(sol.Npp_inv)
    out = sol.Npp_inv.copy()
    for p0 in range(0, P, chunk):
        p1 = min(P, p0 + chunk)
        Bc = sol.B[k * p0:k * p1]
        BQ = np.asarray(Bc @ sol.Qss).reshape(p1 - p0, k, -1)
        Bd = Bc.toarray().reshape(p1 - p0, k, -1)
        out[p0:p1] += np.einsum("nis,njs->nij", BQ, Bd)
    return out


def cofactor_diagonal(A: sp.spmatrix, sol: ReducedSolution, chunk: int = 4000) -> np.ndarray:
    """``a_i Q a_i^T`` of every row of ``A`` that touches at most one point."""
    A = sp.csr_matrix(A)
    As, Ap = A[:, :sol.n_s], A[:, sol.n_s:]
    U = (As - Ap @ sol.B).tocsr()
    Ninv = block_diagonal(sol.Npp_inv)
    out = np.asarray((Ap @ Ninv).multiply(Ap).sum(axis=1)).ravel()
    for r0 in range(0, A.shape[0], chunk):
        Uc = U[r0:r0 + chunk]
        out[r0:r0 + chunk] += np.asarray(Uc.multiply(Uc @ sol.Qss).sum(axis=1)).ravel()
    return out


def redundancy_numbers(A: sp.spmatrix, weights: np.ndarray, sol: ReducedSolution,
                       chunk: int = 4000) -> np.ndarray:
    """``r_i = 1 - w_i a_i Q a_i^T`` of uncorrelated rows (their sum is the redundancy)."""
    return 1.0 - np.asarray(weights, float) * cofactor_diagonal(A, sol, chunk)


def sigma0(omega: float, redundancy: int) -> float:
    """``sqrt(v^T W v / redundancy)``; the a-priori 1.0 where there is no redundancy."""
    return float(np.sqrt(omega / redundancy)) if redundancy > 0 else 1.0


def robust_sigma_factors(standardised: np.ndarray, threshold: float) -> np.ndarray:
    """Re-weighting of one round: the standard error of a row whose standardised
    residual exceeds ``threshold`` is multiplied by ``(|w| / threshold)^2`` (its
    weight falls with the fourth power of ``w``: redescending), 1 elsewhere."""
    return np.maximum(1.0, np.abs(standardised) / threshold) ** 2
