"""Strip formation and the transformation to ground control (stage 5b, sequential).

The sequential method after Hallert (1957): each overlapping pair gives a model in
its own base frame (:func:`pipeline.stages.radial.triangulate_pair`); consecutive
models are joined by 2D similarity transformations through their common points (the
triple-overlap points and the shared nadir point), so the whole strip lands in the
first model's frame (:func:`form_strip`); two or more ground control points then
carry it into the ground system (:func:`fit_ground`). :func:`triangulate` is the
single entry point for the batch orchestrator and also runs the simultaneous
network adjustment (:mod:`pipeline.stages.network`).

Error propagation is linear and rigorous: every strip coordinate carries its sparse
derivative with respect to all image observations (``StripModel.jacobian``), so the
correlations created by shared nadir points and by the chain of transformations are
kept. For very large strips the full chain would make that matrix dense; then
(``covariance='approximate'``) each transformation's error enters as an independent
source with its propagated 4 x 4 covariance, and only its correlation with the
other errors is dropped (a note says so).

Plane transformations are linear in their parameters ``theta``::

    similarity   X + iY = (a + ib) z + (tx + i ty)
    polynomial2  X + iY = (a + ib) z + (tx + i ty) + (a2 + i b2) z^2

with ``z = ((x, y) - centre) / scale`` (a fixed conditioning of the source
coordinates). Weighted least squares with full 2 x 2 weights; the derivatives of
the estimate with respect to source and target points (for the propagation) are
derived from the normal equations ``N theta = sum A^T W q``::

    d theta / d q_i = N^-1 A_i^T W_i
    d theta / d p_i = N^-1 ( (dA_i/dp)^T W_i r_i - A_i^T W_i dT/dp_i )
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.sparse as sp

from pipeline.stages.radial import (NADIR_PREFIX, PairModel, TriangulationError,
                                    observation_covariance, observation_index,
                                    point_covariance_blocks, triangulate_pair)
from pipeline.types import Adjustment, ControlPoint, VerticalPhotoCoordinates

__all__ = [
    "StripModel",
    "TransformFit",
    "fit_transform",
    "form_strip",
    "fit_ground",
    "triangulate",
    "DEFAULT_CONTROL_SIGMA_M",
    "TriangulationError",
]

DEFAULT_CONTROL_SIGMA_M = 0.05
"""Default standard error of one ground control coordinate (X or Y), metres: the
level of a good historical geodetic or map-derived control point. ``ControlPoint``
carries no precision of its own; pass ``control_sigma_m`` to change it."""

_EXACT_NNZ_BUDGET = 20_000_000   # beyond this the chain's Jacobian would be too dense


# ---------------------------------------------------------------- transforms
def _design(model: str, z: np.ndarray) -> np.ndarray:
    """Design matrix ``A`` (..., n, 2, P) of the transformation at ``z`` (..., n, 2)."""
    x, y = z[..., 0], z[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    r0, r1 = [x, -y, one, zero], [y, x, zero, one]
    if model == "polynomial2":
        r0 += [x * x - y * y, -2 * x * y]
        r1 += [2 * x * y, x * x - y * y]
    return np.stack([np.stack(r0, -1), np.stack(r1, -1)], -2)


def _design_d(model: str, z: np.ndarray):
    """``dA/dx`` and ``dA/dy`` (each (..., n, 2, P)) at ``z``."""
    x, y = z[..., 0], z[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    ax0, ax1 = [one, zero, zero, zero], [zero, one, zero, zero]
    ay0, ay1 = [zero, -one, zero, zero], [one, zero, zero, zero]
    if model == "polynomial2":
        ax0 += [2 * x, -2 * y]; ax1 += [2 * y, 2 * x]
        ay0 += [-2 * y, -2 * x]; ay1 += [2 * x, -2 * y]
    st = lambda a, b: np.stack([np.stack(a, -1), np.stack(b, -1)], -2)  # noqa: E731
    return st(ax0, ax1), st(ay0, ay1)


_NPARAM = {"similarity": 4, "polynomial2": 6}


@dataclass(frozen=True)
class TransformFit:
    """A fitted plane transformation ``dst ~ T(src)`` (see the module docstring).

    ``theta`` refers to the conditioned source ``z = (src - centre) / scale``;
    :attr:`similarity_params` gives ``(a, b, tx, ty)`` of ``X = a x - b y + tx``,
    ``Y = b x + a y + ty`` on the raw source. ``residual`` is ``T(src) - dst``.
    """

    model: str
    theta: np.ndarray                # (P,)
    centre: np.ndarray               # (2,)
    scale: float
    residual: np.ndarray             # (n, 2)
    sigma0: float                    # sqrt(v^T W v / redundancy); 1.0 where redundancy is 0
    redundancy: int
    cov_theta: np.ndarray            # (P, P) = N^-1 (a priori, weights absolute)

    def apply(self, xy: np.ndarray) -> np.ndarray:
        """Transform points ``(..., n, 2)``."""
        return _apply(self.model, self.theta, self.centre, self.scale, xy)

    def jacobian_xy(self, xy: np.ndarray) -> np.ndarray:
        """d T / d (x, y), shape (n, 2, 2)."""
        return _jac_xy(self.model, self.theta, self.centre, self.scale, xy)

    @property
    def similarity_params(self) -> tuple[float, float, float, float]:
        if self.model != "similarity":
            raise TriangulationError("similarity_params: the transformation is a polynomial")
        a, b, tx, ty = self.theta
        a, b = a / self.scale, b / self.scale
        cx, cy = self.centre
        return float(a), float(b), float(tx - (a * cx - b * cy)), float(ty - (b * cx + a * cy))


def _apply(model, theta, centre, scale, xy):
    z = (np.asarray(xy, dtype=float) - centre) / scale
    return np.einsum("...nij,...j->...ni", _design(model, z), theta)


def _jac_xy(model, theta, centre, scale, xy):
    z = (np.asarray(xy, dtype=float) - centre) / scale
    ax, ay = _design_d(model, z)
    return np.stack([ax @ theta, ay @ theta], -1) / scale


def _solve_fit(model, src, dst, W, centre, scale):
    """Batched weighted LS; src, dst (..., n, 2), W (n, 2, 2) -> theta (..., P)."""
    A = _design(model, (src - centre) / scale)
    AtW = np.einsum("...nip,nij->...npj", A, W)
    N = np.einsum("...npj,...njq->...pq", AtW, A)
    rhs = np.einsum("...npj,...nj->...p", AtW, dst)
    return np.linalg.solve(N, rhs[..., None])[..., 0], N


def _check_geometry(model, src, what):
    n_min = {"similarity": 2, "polynomial2": 3}[model]
    if len(src) < n_min:
        raise TriangulationError(f"{what}: a {model} transformation needs at least {n_min} points, "
                                 f"got {len(src)}")
    d = src - src.mean(axis=0)
    spread = np.sqrt((d ** 2).sum(axis=1).max())
    if not spread > 0:
        raise TriangulationError(f"{what}: the points are coincident")
    if model == "polynomial2":
        sv = np.linalg.svd(d / spread, compute_uv=False)
        if sv[-1] < 1e-6:
            raise TriangulationError(f"{what}: the points are collinear; a polynomial needs a spread in 2D")
    return spread


def fit_transform(src, dst, model: str = "similarity", weights=None,
                  what: str = "transformation") -> TransformFit:
    """Weighted least-squares plane transformation ``dst ~ T(src)``.

    Parameters
    ----------
    src, dst : array_like, shape (n, 2)
        Corresponding points (any units).
    model : {'similarity', 'polynomial2'}
        4-parameter similarity (Helmert) or the second-degree conformal polynomial.
    weights : ndarray, shape (n, 2, 2) or (n,), optional
        Weight matrices of the target points (inverse covariances); default unit.
    what : str
        Name used in error messages.

    Returns
    -------
    TransformFit

    Raises
    ------
    TriangulationError
        Too few, coincident or (for the polynomial) collinear points.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if model not in _NPARAM:
        raise TriangulationError(f"{what}: unknown model {model!r}; use 'similarity' or 'polynomial2'")
    if len(src) != len(dst):
        raise TriangulationError(f"{what}: src and dst differ in length")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise TriangulationError(f"{what}: non-finite coordinates")
    W = _weights(weights, len(src))
    centre = src.mean(axis=0)
    scale = _check_geometry(model, src, what)
    theta, N = _solve_fit(model, src, dst, W, centre, scale)
    if np.linalg.cond(N) > 1e12:
        raise TriangulationError(f"{what}: degenerate point configuration")
    res = _apply(model, theta, centre, scale, src) - dst
    red = 2 * len(src) - _NPARAM[model]
    omega = float(np.einsum("ni,nij,nj->", res, W, res))
    s0 = float(np.sqrt(omega / red)) if red > 0 else 1.0
    return TransformFit(model, theta, centre, float(scale), res, s0, red, np.linalg.inv(N))


def _weights(weights, n):
    if weights is None:
        return np.broadcast_to(np.eye(2), (n, 2, 2)).copy()
    w = np.asarray(weights, dtype=float)
    if w.shape == (n,):
        return w[:, None, None] * np.eye(2)
    if w.shape != (n, 2, 2):
        raise TriangulationError(f"weights must be (n,) or (n,2,2), got {w.shape}")
    return w


def _fit_derivatives(fit: TransformFit, src, W):
    """d theta / d src (P, n, 2) and d theta / d dst (P, n, 2) at the estimate."""
    z = (src - fit.centre) / fit.scale
    A = _design(fit.model, z)
    ax, ay = _design_d(fit.model, z)
    Ninv = fit.cov_theta
    u = np.einsum("nij,nj->ni", W, -fit.residual)          # W r with r = dst - T(src)
    Tp = _jac_xy(fit.model, fit.theta, fit.centre, fit.scale, src)   # (n,2,2)
    AtW = np.einsum("nip,nij->npj", A, W)
    term_x = np.einsum("nip,ni->np", ax, u) / fit.scale
    term_y = np.einsum("nip,ni->np", ay, u) / fit.scale
    dp = np.stack([term_x, term_y], -1) - np.einsum("npj,njk->npk", AtW, Tp)   # (n,P,2)
    Dp = np.einsum("pq,nqk->pnk", Ninv, dp)
    Dq = np.einsum("pq,nqk->pnk", Ninv, AtW)
    return Dp, Dq


# ---------------------------------------------------------------- linear error bookkeeping
def _pad(J: sp.csr_matrix, ncols: int) -> sp.csr_matrix:
    J = sp.csr_matrix(J)
    return sp.csr_matrix((J.data, J.indices, J.indptr), shape=(J.shape[0], ncols))


def _rows(J: sp.csr_matrix, idx: np.ndarray) -> sp.csr_matrix:
    """The 2-row blocks of points ``idx``."""
    r = np.stack([2 * idx, 2 * idx + 1], -1).ravel()
    return J[r]


def _left_blocks(B: np.ndarray) -> sp.csr_matrix:
    """Block-diagonal sparse matrix of (n, 2, 2) blocks."""
    return observation_covariance(B)


def _param_jacobian(Dp, Dq, Jp, Jq):
    """Sparse d theta / d sources from the fit derivatives and the points' Jacobians."""
    P = Dp.shape[0]
    Dp2 = sp.csr_matrix(Dp.reshape(P, -1))
    Dq2 = sp.csr_matrix(Dq.reshape(P, -1))
    return (Dp2 @ Jp + Dq2 @ Jq).tocsr()


def _transform_jacobian(fit: TransformFit, xy, Jp, Jtheta):
    """Jacobian of ``T(p)`` from that of ``p`` and of ``theta``."""
    Tp = fit.jacobian_xy(xy)
    A = _design(fit.model, (xy - fit.centre) / fit.scale)      # (n, 2, P)
    return (_left_blocks(Tp) @ Jp + sp.csr_matrix(A.reshape(-1, A.shape[-1])) @ Jtheta).tocsr()


# ---------------------------------------------------------------- strip
@dataclass(frozen=True)
class StripModel:
    """The whole strip in the frame of the first pair model.

    ``xy`` in model units of the first pair (its base ``b`` between the first two
    nadir points). ``point_id`` includes the nadir points ``nadir:<image>`` (the
    stations). ``jacobian`` is d(xy.ravel()) / d(sources), the sources being all
    image coordinates of the input (``2M`` columns, covariance the block diagonal of
    the input's ``cov_mm2``) followed, in the approximate mode, by 4 columns per
    transformation; ``source_cov`` is their covariance, so ``J S J^T`` is the full
    covariance of the strip and ``cov_xy`` its 2 x 2 blocks.
    """

    images: tuple[str, ...]
    point_id: np.ndarray             # (P,) str
    xy: np.ndarray                   # (P, 2) strip (first model) units
    cov_xy: np.ndarray               # (P, 2, 2)
    n_models: np.ndarray             # (P,) int: pair models that contain the point
    n_photos: np.ndarray             # (P,) int: photos that observed the point
    models: tuple[PairModel, ...]
    transforms: np.ndarray           # (K, 4) (a, b, tx, ty) of each model into the strip
    transform_cov: np.ndarray        # (K, 4, 4) their covariances (zero for the first)
    common_id: tuple[np.ndarray, ...]        # per model, the points used to join it
    common_residual: tuple[np.ndarray, ...]  # per model, T(p) - strip, (n_k, 2)
    link_sigma0: np.ndarray          # (K,) a-posteriori sigma0 of each join (1.0 where no redundancy)
    jacobian: sp.csr_matrix          # (2P, n_sources)
    source_cov: sp.csr_matrix        # (n_sources, n_sources)
    covariance_mode: str             # 'exact' | 'approximate'
    notes: tuple[str, ...] = ()
    plan: tuple = field(default=(), repr=False, compare=False)  # for batched re-evaluation


def form_strip(models: list[PairModel], covariance: str = "auto") -> StripModel:
    """Join consecutive pair models into one strip by 2D similarity transformations.

    Model ``k`` is fitted onto the points already in the strip that it shares
    (the triple-overlap points and the shared nadir point), by weighted least
    squares (weights: inverse of the summed 2 x 2 covariances of both sides) with
    residuals; where a point is in several models its strip coordinates are the
    mean of its transformed estimates.

    Parameters
    ----------
    models : list of PairModel
        In strip order, all from the same ``VerticalPhotoCoordinates``.
    covariance : {'auto', 'exact', 'approximate'}
        Propagation mode (see the module docstring); 'auto' chooses 'exact' unless
        its Jacobian would exceed about 2e7 non-zeros.

    Returns
    -------
    StripModel

    Raises
    ------
    TriangulationError
        No models, or a model shares fewer than two points with the strip before it
        (a disconnected strip); the message names the pair and the common points.
    """
    if not models:
        raise TriangulationError("form_strip: no pair models")
    if covariance not in ("auto", "exact", "approximate"):
        raise TriangulationError(f"form_strip: unknown covariance mode {covariance!r}")
    nobs = models[0].jacobian.shape[1]
    if any(m.jacobian.shape[1] != nobs for m in models):
        raise TriangulationError("form_strip: the pair models come from different observation sets")
    if covariance == "auto":
        est = sum(2 * len(m.point_id) * (2 * sum(len(mm.point_id) for mm in models[:k + 1]) * 3)
                  for k, m in enumerate(models) if k > 0)
        covariance = "exact" if est < _EXACT_NNZ_BUDGET else "approximate"
    src = _Sources(_source_cov_of(models[0]))
    m0 = models[0]
    placed_xy = [m0.xy]
    placed_J = [m0.jacobian]
    placed_ids = [m0.point_id]
    placed_cov = [m0.cov_xy]
    transforms = [np.array([1.0, 0.0, 0.0, 0.0])]
    tcov = [np.zeros((4, 4))]
    common_ids = [np.array([], dtype=str)]
    common_res = [np.zeros((0, 2))]
    link_s0 = [1.0]
    plan = [None]
    where: dict[str, list[int]] = {}          # point id -> its rows in the placed models
    for i, p in enumerate(m0.point_id):
        where.setdefault(p, []).append(i)
    offsets = [0]
    total = len(m0.point_id)
    for k in range(1, len(models)):
        m = models[k]
        allxy = np.vstack(placed_xy)
        in_m = {p: i for i, p in enumerate(m.point_id)}
        com = sorted(p for p in m.point_id if p in where)
        name = f"pair {m.left!r}-{m.right!r}"
        if len(com) < 2:
            raise TriangulationError(
                f"{name} shares {len(com)} point(s) with the strip before it "
                f"({', '.join(com) if com else 'none'}); at least two are needed to carry "
                "scale and azimuth (the strip is disconnected here)")
        # averaging operator: strip estimate of each common point = mean of its placed estimates
        lists = [where[p] for p in com]
        counts_c = np.array([len(r) for r in lists])
        rows_sel = np.concatenate(lists)
        col = np.repeat(np.arange(len(com)), counts_c)
        model_of = np.searchsorted(offsets, rows_sel, side="right") - 1
        order = np.argsort(model_of, kind="stable")
        rows_sel, col, model_of = rows_sel[order], col[order], model_of[order]
        local_of = rows_sel - np.asarray(offsets)[model_of]
        wts = 1.0 / counts_c[col]
        Avg = sp.csr_matrix((wts, (col, rows_sel)), shape=(len(com), total))
        Avg_sel = sp.csr_matrix((wts, (col, np.arange(len(rows_sel)))), shape=(len(com), len(rows_sel)))
        q = Avg @ allxy
        # only the rows of the placed points that are common enter (not the whole strip)
        Jsel = sp.vstack([_pad(_rows(placed_J[j], local_of[model_of == j]), src.n)
                          for j in np.unique(model_of)]).tocsr()
        Jq = (sp.kron(Avg_sel, sp.eye(2)) @ Jsel).tocsr()
        mi = np.array([in_m[p] for p in com])
        p_xy = m.xy[mi]
        Jp = _pad(_rows(m.jacobian, mi), src.n)
        # weights only (constants of the estimator; the propagation below stays rigorous):
        # the model's own covariances, and the placed estimates' as if independent
        Cp = m.cov_xy[mi]
        Csel = np.concatenate([placed_cov[j][local_of[model_of == j]] for j in np.unique(model_of)]
                              ).reshape(-1, 4)
        Cq = (Avg_sel.power(2) @ Csel).reshape(-1, 2, 2)
        pre = fit_transform(p_xy, q, "similarity", what=name)
        Tp = pre.jacobian_xy(p_xy)
        Csum = np.einsum("nij,njk,nlk->nil", Tp, Cp, Tp) + Cq
        W = _inverse_with_floor(Csum)
        fit = fit_transform(p_xy, q, "similarity", W, what=name)
        Dp, Dq = _fit_derivatives(fit, p_xy, W)
        Jth = _param_jacobian(Dp, Dq, Jp, Jq)
        Cth = src.dense(Jth)
        if covariance == "approximate":
            # Keep exactly the dependence of the transformation on this model's four
            # nadir rows (the base direction, shared by all its points: the largest
            # correlation); the rest of its error becomes an independent source.
            cols = np.concatenate([2 * np.array([m.plan.o_l, m.plan.t_l, m.plan.o_r, m.plan.t_r])[:, None]
                                   + np.arange(2)]).ravel()
            keep = np.zeros(src.n)
            keep[cols] = 1.0
            JthS = (Jth @ sp.diags(keep)).tocsr()
            JthS.eliminate_zeros()
            src.add(src.dense(Jth - JthS))
            Jth = (_pad(JthS, src.n)
                   + sp.csr_matrix((np.ones(4), (np.arange(4), np.arange(src.n - 4, src.n))),
                                   shape=(4, src.n))).tocsr()
        Jm = _transform_jacobian(fit, m.xy, _pad(m.jacobian, src.n), Jth)
        placed_xy.append(fit.apply(m.xy))
        placed_J.append(Jm)
        Tm = fit.jacobian_xy(m.xy)
        placed_cov.append(np.einsum("nij,njk,nlk->nil", Tm, m.cov_xy, Tm))
        placed_ids.append(m.point_id)
        offsets.append(total)
        for i, p in enumerate(m.point_id):
            where.setdefault(p, []).append(total + i)
        total += len(m.point_id)
        transforms.append(np.array(fit.similarity_params))
        tcov.append(Cth)
        common_ids.append(np.array(com, dtype=str))
        common_res.append(fit.residual)
        link_s0.append(fit.sigma0)
        plan.append((mi, Avg, W, fit.centre, fit.scale))
    allid = np.concatenate(placed_ids)
    uniq, inv = np.unique(allid, return_inverse=True)
    counts = np.bincount(inv)
    Avg = sp.csr_matrix((1.0 / counts[inv], (inv, np.arange(len(allid)))), shape=(len(uniq), len(allid)))
    xy = Avg @ np.vstack(placed_xy)
    J = (sp.kron(Avg, sp.eye(2)) @ sp.vstack([_pad(Jk, src.n) for Jk in placed_J])).tocsr()
    S = src.matrix()
    n_photos = _count_photos(models, uniq)
    notes = []
    if covariance == "approximate":
        notes.append("strip covariances: approximate mode (each similarity transformation keeps "
                     "its exact dependence on its own model's nadir rows; the correlation of the rest "
                     "of its error with the other errors is neglected)")
    return StripModel(models[0].images or _images(models),
                      uniq, xy, point_covariance_blocks(J, S), counts, n_photos, tuple(models),
                      np.array(transforms), np.array(tcov), tuple(common_ids), tuple(common_res),
                      np.array(link_s0), J, S, covariance, tuple(notes), (tuple(plan), Avg))


class _Sources:
    """Covariance of the error sources: the observations, then independent 4 x 4 blocks."""

    def __init__(self, obs: sp.csr_matrix):
        self.obs = obs
        self.n_obs = obs.shape[0]
        self.virtual: list[np.ndarray] = []

    @property
    def n(self) -> int:
        return self.n_obs + 4 * len(self.virtual)

    def add(self, C: np.ndarray) -> None:
        self.virtual.append(0.5 * (C + C.T))

    def matrix(self) -> sp.csr_matrix:
        if not self.virtual:
            return self.obs
        return sp.block_diag([self.obs, self._virtual()], format="csr")

    def _virtual(self) -> sp.csr_matrix:
        cache = getattr(self, "_vcache", None)
        if cache is None or cache[1] != len(self.virtual):
            V = np.array(self.virtual)                       # (K, 4, 4)
            k = np.arange(len(V))[:, None, None]
            r = 4 * k + np.arange(4)[None, :, None] + 0 * np.arange(4)[None, None, :]
            c = 4 * k + 0 * np.arange(4)[None, :, None] + np.arange(4)[None, None, :]
            M = sp.csr_matrix((V.ravel(), (r.ravel(), c.ravel())), shape=(4 * len(V), 4 * len(V)))
            self._vcache = cache = (M, len(self.virtual))
        return cache[0]

    def _split(self, J):
        J = sp.csc_matrix(_pad(J, self.n))
        return J[:, :self.n_obs], J[:, self.n_obs:]

    def blocks(self, J) -> np.ndarray:
        if not self.virtual:
            return point_covariance_blocks(_pad(J, self.n), self.obs)
        Jo, Jv = self._split(J)
        return (point_covariance_blocks(Jo.tocsr(), self.obs)
                + point_covariance_blocks(Jv.tocsr(), self._virtual()))

    def dense(self, J) -> np.ndarray:
        if not self.virtual:
            return _dense_cov(_pad(J, self.n), self.obs)
        Jo, Jv = self._split(J)
        return _dense_cov(Jo, self.obs) + _dense_cov(Jv, self._virtual())


def _images(models):
    names = {}
    for m in models:
        names[m.left_index] = m.left
        names[m.right_index] = m.right
    return tuple(names[i] for i in sorted(names))


def _source_cov_of(m: PairModel) -> sp.csr_matrix:
    return observation_covariance(m.obs_cov_mm2)


def _count_photos(models, ids):
    seen: dict[str, set] = {}
    for m in models:
        for p in m.point_id:
            seen.setdefault(p, set()).update((m.left_index, m.right_index))
    return np.array([len(seen[p]) for p in ids], dtype=int)


def _dense_cov(J, S):
    J = sp.csr_matrix(J)
    return np.asarray((J @ S @ J.T).todense())


def _inverse_with_floor(C):
    tr = np.einsum("nii->n", C)
    pos = tr[tr > 0]
    floor = 1e-6 * (np.median(pos) if len(pos) else 1.0)
    return np.linalg.inv(C + floor * np.eye(2))


# ---------------------------------------------------------------- ground control
def _control_lists(strip_ids, control: list[ControlPoint]):
    ids = [c.id for c in control]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise TriangulationError(f"control list: duplicate ids {dup}")
    for c in control:
        if c.role not in ("control", "check"):
            raise TriangulationError(f"control point {c.id!r}: role must be 'control' or 'check', got {c.role!r}")
        if not (np.isfinite(c.X_m) and np.isfinite(c.Y_m)):
            raise TriangulationError(f"control point {c.id!r}: non-finite ground coordinates")
    present = set(strip_ids)
    used = [c for c in control if c.role == "control" and c.id in present]
    check = [c for c in control if c.role == "check" and c.id in present]
    missing = [str(c.id) for c in control if c.id not in present]
    if len(used) < 2:
        raise TriangulationError(
            f"fewer than two ground control points in the strip ({len(used)}: "
            f"{[str(c.id) for c in used]}); missing from the strip: {missing}; at least two are needed")
    XY = np.array([[c.X_m, c.Y_m] for c in used])
    d = np.hypot(*(XY[:, None, :] - XY[None, :, :]).transpose(2, 0, 1))
    iu = np.triu_indices(len(used), 1)
    span = d.max()
    close = [(str(used[i].id), str(used[j].id)) for i, j in zip(*iu) if d[i, j] <= 1e-6 * max(span, 1.0)]
    if close:
        raise TriangulationError(f"coincident ground control points: {close}")
    return used, check, missing


def _collinear(XY: np.ndarray, tol: float = 1e-3) -> bool:
    d = XY - XY.mean(axis=0)
    sv = np.linalg.svd(d, compute_uv=False)
    return len(XY) < 3 or sv[-1] <= tol * sv[0]


def fit_ground(strip: StripModel, control: list[ControlPoint], model: str = "similarity",
               control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
               significance: float = 0.05) -> Adjustment:
    """Transform the strip into the ground system through the control points.

    Parameters
    ----------
    strip : StripModel
    control : list of ControlPoint
        ``role='control'`` points enter the fit; ``role='check'`` points never do and
        are reported with their differences (triangulated minus given).
    model : {'similarity', 'polynomial2', 'auto'}
        'similarity' (default): the 4-parameter Helmert transformation (>= 2
        control). 'polynomial2': the second-degree conformal polynomial strip
        correction (>= 4 control, non-collinear, so that it has redundancy);
        'auto': the polynomial only where it is significant against the similarity
        (F-test at ``significance``), else the similarity.
    control_sigma_m : float
        Standard error of one control coordinate, m (default
        :data:`DEFAULT_CONTROL_SIGMA_M`).
    significance : float
        Level of the F-test for the polynomial terms.

    Returns
    -------
    Adjustment
        ``method='sequential'``; covariances are a-priori (absolute weights: image
        covariances and ``control_sigma_m``), ``sigma0`` the a-posteriori standard
        error of unit weight of the ground fit (1.0 where there is no redundancy).

    Raises
    ------
    TriangulationError
        Fewer than two control points in the strip, coincident control, or a
        polynomial without the control to support it.
    """
    return _fit_ground(strip, control, model, control_sigma_m, significance)[0]


def _fit_ground(strip, control, model, control_sigma_m, significance):
    if model not in ("similarity", "polynomial2", "auto"):
        raise TriangulationError(f"fit_ground: unknown model {model!r}")
    if not control_sigma_m >= 0:
        raise TriangulationError(f"fit_ground: control_sigma_m must be >= 0, got {control_sigma_m}")
    used, check, missing = _control_lists(strip.point_id, control)
    pos = {p: i for i, p in enumerate(strip.point_id)}
    ci = np.array([pos[c.id] for c in used])
    src = strip.xy[ci]
    dst = np.array([[c.X_m, c.Y_m] for c in used])
    nC = len(used)
    # cross-covariance of every strip point with the control points (2P x 2C)
    Jc = _rows(strip.jacobian, ci)
    Cpc = np.asarray((strip.jacobian @ (strip.source_cov @ Jc.T)).todense())
    Csrc = strip.cov_xy[ci]
    notes = list(strip.notes)
    if missing:
        notes.append(f"control/check points not in the strip (not used): {missing}")
    pre = fit_transform(src, dst, "similarity", what="ground control")
    Tp = pre.jacobian_xy(src)
    W = np.linalg.inv(np.einsum("nij,njk,nlk->nil", Tp, Csrc, Tp)
                      + (control_sigma_m ** 2 + 1e-12 * np.einsum("nii->n", Csrc).max()
                         * np.max(np.abs(Tp)) ** 2 + 1e-30) * np.eye(2))
    sim = fit_transform(src, dst, "similarity", W, what="ground control")
    fit, ftest = sim, {}
    if model in ("polynomial2", "auto"):
        if nC < 4 or _collinear(dst):
            why = (f"{nC} control points" if nC < 4 else "collinear control points")
            if model == "polynomial2":
                raise TriangulationError(
                    f"polynomial strip correction needs at least 4 non-collinear control points "
                    f"(redundancy), got {why}")
            notes.append(f"polynomial strip correction not tried: {why}")
        else:
            poly = fit_transform(src, dst, "polynomial2", W, what="ground control")
            om_s = sim.sigma0 ** 2 * sim.redundancy
            om_p = poly.sigma0 ** 2 * poly.redundancy
            F = ((om_s - om_p) / 2) / (om_p / poly.redundancy) if om_p > 0 else np.inf
            from scipy import stats   # imported here: scipy.stats is slow to import
            pval = float(stats.f.sf(F, 2, poly.redundancy)) if np.isfinite(F) else 0.0
            ftest = {"F": float(F) if np.isfinite(F) else 1e300, "p_value": pval,
                     "significant": bool(pval < significance), "level": significance}
            if model == "polynomial2" or pval < significance:
                fit = poly
                if not ftest["significant"]:
                    notes.append(f"polynomial strip correction forced although not significant (p = {pval:.3g})")
            else:
                notes.append(f"polynomial strip correction not significant (p = {pval:.3g}); similarity used")
    Dp, Dq = _fit_derivatives(fit, src, W)
    npar = Dp.shape[0]
    Dp2, Dq2 = Dp.reshape(npar, -1), Dq.reshape(npar, -1)
    cc = np.stack([2 * ci, 2 * ci + 1], -1).ravel()
    Cth = Dp2 @ Cpc[cc] @ Dp2.T + control_sigma_m ** 2 * Dq2 @ Dq2.T   # control coords independent
    X = (Cpc @ Dp2.T).reshape(-1, 2, npar)                             # cov(strip point, theta)
    Tp = fit.jacobian_xy(strip.xy)
    A = _design(fit.model, (strip.xy - fit.centre) / fit.scale)
    TX = np.einsum("nij,njp,nkp->nik", Tp, X, A)
    cov = (np.einsum("nij,njk,nlk->nil", Tp, strip.cov_xy, Tp)
           + np.einsum("nip,pq,njq->nij", A, Cth, A) + TX + TX.transpose(0, 2, 1))
    XY = fit.apply(strip.xy)
    adj = _assemble_adjustment("sequential", strip, XY, cov, control, used, check, fit, notes)
    extra = dict(adj.extra)
    extra.update({"ground_model": fit.model, "ground_theta": fit.theta.tolist(),
                  "ground_centre": fit.centre.tolist(), "ground_scale": fit.scale,
                  "polynomial_test": ftest, "control_sigma_m": control_sigma_m,
                  "covariance_mode": strip.covariance_mode,
                  "link_sigma0": strip.link_sigma0.tolist()})
    adj = _replace(adj, extra=extra)
    plan = {"ci": ci, "dst": dst, "W": W, "model": fit.model, "centre": fit.centre,
            "scale": fit.scale}
    return adj, plan


def _replace(adj: Adjustment, **kw) -> Adjustment:
    from dataclasses import replace
    return replace(adj, **kw)


def _assemble_adjustment(method, strip, XY, cov, control, used, check, fit, notes,
                         sigma0=None, redundancy=None):
    role = {c.id: c.role for c in control}
    is_station = np.char.startswith(strip.point_id.astype(str), NADIR_PREFIX)
    pos = {p: i for i, p in enumerate(strip.point_id)}
    stations = []
    for img in strip.images:
        sid = NADIR_PREFIX + img
        if sid not in pos:
            raise TriangulationError(f"the nadir point of image {img!r} is not in the strip")
        stations.append(XY[pos[sid]])
    keep = ~is_station
    pid = strip.point_id[keep]
    kind = np.array([role.get(p, "tie") for p in pid], dtype="<U7")
    chk_xy = np.array([XY[pos[c.id]] - (c.X_m, c.Y_m) for c in check]).reshape(-1, 2)
    rmse = float(np.sqrt((chk_xy ** 2).sum(axis=1).mean())) if len(check) else 0.0
    extra = {"check_rmse_m": rmse,
             "check_rmse_XY_m": np.sqrt((chk_xy ** 2).mean(axis=0)).tolist() if len(check) else [0.0, 0.0],
             "n_check": len(check)}
    return Adjustment(method, pid, kind, XY[keep], cov[keep], strip.n_photos[keep],
                      float(fit.sigma0 if sigma0 is None else sigma0),
                      int(fit.redundancy if redundancy is None else redundancy),
                      np.array([c.id for c in used], dtype=str), fit.residual,
                      np.array([c.id for c in check], dtype=str), chk_xy,
                      np.array(stations), tuple(notes), extra)


# ---------------------------------------------------------------- batched re-evaluation (Monte Carlo)
def _strip_batch(strip: StripModel, xy_mm: np.ndarray) -> np.ndarray:
    """Strip coordinates (S, P, 2) for a batch of observation sets (S, M, 2).

    Repeats exactly the computation of :func:`form_strip` (same points, weights and
    conditioning), vectorised over the batch, for Monte Carlo checks.
    """
    from pipeline.stages.radial import _pair_xy_batch
    plans, Avg_final = strip.plan
    placed = []
    for k, m in enumerate(strip.models):
        inner = _pair_xy_batch(xy_mm, m.plan, m.base)
        fixed = np.broadcast_to(m.xy[:2], inner.shape[:-2] + (2, 2))
        local = np.concatenate([fixed, inner], axis=-2)
        if k == 0:
            placed.append(local)
            continue
        mi, Avg, W, centre, scale = plans[k]
        allxy = np.concatenate(placed, axis=-2)
        q = np.einsum("cp,...pi->...ci", Avg.toarray(), allxy)
        theta, _ = _solve_fit("similarity", local[..., mi, :], q, W, centre, scale)
        placed.append(_apply("similarity", theta, centre, scale, local))
    return np.einsum("up,...pi->...ui", Avg_final.toarray(), np.concatenate(placed, axis=-2))


def _ground_batch(plan: dict, strip_xy: np.ndarray) -> np.ndarray:
    """Ground coordinates (S, P, 2) of a batch of strips (S, P, 2) (control fixed)."""
    src = strip_xy[..., plan["ci"], :]
    dst = np.broadcast_to(plan["dst"], src.shape)
    theta, _ = _solve_fit(plan["model"], src, dst, plan["W"], plan["centre"], plan["scale"])
    return _apply(plan["model"], theta, plan["centre"], plan["scale"], strip_xy)


# ---------------------------------------------------------------- entry point
def strip_pairs(vertical: VerticalPhotoCoordinates) -> list[tuple[int, int]]:
    """Consecutive pairs in strip order."""
    return [(i, i + 1) for i in range(len(vertical.images) - 1)]


def triangulate(vertical: VerticalPhotoCoordinates, control: list[ControlPoint],
                method: str = "network", polynomial: str = "off",
                control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
                covariance: str = "auto", debug_dir: Path | None = None) -> Adjustment:
    """The radial triangulation of one strip: the batch orchestrator's entry point.

    Runs the sequential method (pair models, strip formation, ground control) and,
    for ``method='network'``, the simultaneous direction-network adjustment started
    from it.

    Parameters
    ----------
    vertical : VerticalPhotoCoordinates
        Stage 4 output (mm, covariances mm^2, ``nadir:<image>`` rows).
    control : list of ControlPoint
        Control (>= 2 in the strip) and check points, ground metres.
    method : {'network', 'sequential'}
    polynomial : {'off', 'auto', 'on'}
        The sequential method's second-degree conformal strip correction: never
        ('off', default), where significant ('auto'), or always ('on', needs >= 4
        control points).
    control_sigma_m : float
        Standard error of one control coordinate, m.
    covariance : {'auto', 'exact', 'approximate'}
        Propagation mode of the sequential method (see :func:`form_strip`).
    debug_dir : Path, optional
        Where to write ``strip_debug.png``: the points on the ground with the
        displacement from the sequential to the final solution (exaggerated, factor
        in the legend), the rays of flagged directions, control and check points.

    Returns
    -------
    Adjustment
        ``extra`` holds ``sequential_check_rmse_m`` and ``sequential_sigma0`` (for
        the report) besides the method's own figures.

    Raises
    ------
    TriangulationError
        For every bad input (too little control, coincident control, missing nadir
        transfers, disconnected strips), naming the problem.
    """
    if method not in ("network", "sequential"):
        raise TriangulationError(f"triangulate: unknown method {method!r}; use 'network' or 'sequential'")
    gm = {"off": "similarity", "auto": "auto", "on": "polynomial2"}.get(polynomial)
    if gm is None:
        raise TriangulationError(f"triangulate: polynomial must be 'off', 'auto' or 'on', got {polynomial!r}")
    if len(vertical.images) < 2:
        raise TriangulationError("triangulate: a strip needs at least two photos")
    index = observation_index(vertical)
    models = [triangulate_pair(vertical, i, j, index=index) for i, j in strip_pairs(vertical)]
    strip = form_strip(models, covariance)
    seq = fit_ground(strip, control, gm, control_sigma_m)
    extra = dict(seq.extra)
    extra.update({"sequential_check_rmse_m": seq.extra["check_rmse_m"],
                  "sequential_sigma0": seq.sigma0})
    seq = _replace(seq, extra=extra)
    if method == "sequential":
        if debug_dir is not None:
            draw_debug(seq, None, Path(debug_dir))
        return seq
    from pipeline.stages.network import adjust_network
    net = adjust_network(vertical, control, initial=seq, control_sigma_m=control_sigma_m)
    extra = dict(net.extra)
    extra.update({"sequential_check_rmse_m": seq.extra["check_rmse_m"],
                  "sequential_sigma0": seq.sigma0})
    net = _replace(net, extra=extra)
    if debug_dir is not None:
        draw_debug(seq, net, Path(debug_dir))
    return net


def draw_debug(seq: Adjustment, net: Adjustment | None, debug_dir: Path,
               width_px: int = 1600) -> Path:
    """Write ``strip_debug.png`` (see :func:`triangulate`); returns its path."""
    import cv2

    from pipeline import debug as dbg

    final = net if net is not None else seq
    xy = np.asarray(final.XY_m, float)
    st = np.asarray(final.stations_XY_m, float)
    allxy = np.vstack([xy, st])
    lo, hi = allxy.min(0), allxy.max(0)
    margin, legend_h = 60, 130
    s = (width_px - 2 * margin) / max(hi[0] - lo[0], 1e-9)
    height = int(min(max((hi[1] - lo[1]) * s + 2 * margin + legend_h, 400), 3 * width_px))
    s = min(s, (height - 2 * margin - legend_h) / max(hi[1] - lo[1], 1e-9))
    img = np.full((height, width_px, 3), 250, np.uint8)

    def px(p):
        p = np.atleast_2d(p)
        return np.column_stack([margin + (p[:, 0] - lo[0]) * s, height - margin - (p[:, 1] - lo[1]) * s])

    lines = [(f"{final.method}: {len(xy)} points, sigma0 {final.sigma0:.3f}, redundancy {final.redundancy}",
              dbg.COLOURS["text"])]
    P = px(xy)
    for p in P:
        dbg.draw_marker(img, p, "dot", 1.2, dbg.COLOURS["tie"])
    if net is not None:
        pos = {p: i for i, p in enumerate(seq.point_id)}
        both = [(i, pos[p]) for i, p in enumerate(net.point_id) if p in pos]
        if both:
            a, b = np.array(both).T
            d = net.XY_m[a] - seq.XY_m[b]
            k = dbg.exaggeration_for(np.hypot(*d.T), 25.0, s)
            for p, v in zip(P[a], d):
                q = p + v * [1, -1] * k * s
                if np.hypot(*(q - p)) >= 1.0:
                    cv2.arrowedLine(img, tuple(np.round(p).astype(int)), tuple(np.round(q).astype(int)),
                                    dbg.COLOURS["vector"], 1, cv2.LINE_AA, 0, 0.25)
            lines.append((f"network minus sequential, x{k:g} (RMS {np.sqrt((d ** 2).sum(1).mean()):.3f} m)",
                          dbg.COLOURS["vector"]))
        bl = net.extra.get("blunders", [])
        ids = {p: i for i, p in enumerate(net.point_id)}
        stations = list(net.extra.get("station_images", []))
        for b_ in bl:
            j = ids.get(b_["id"])
            if j is None or b_["image"] not in stations:
                continue
            i = stations.index(b_["image"])
            q0, q1 = px(st[i])[0], P[j]
            cv2.line(img, tuple(np.round(q0).astype(int)), tuple(np.round(q1).astype(int)),
                     dbg.COLOURS["bad"], 1, cv2.LINE_AA)
        lines.append((f"{len(bl)} flagged directions (|w| > 3.29) drawn as rays", dbg.COLOURS["bad"]))
        lines.append((f"check RMSE: sequential {seq.extra['check_rmse_m']:.3f} m, "
                      f"network {net.extra['check_rmse_m']:.3f} m", dbg.COLOURS["check"]))
    else:
        lines.append((f"check RMSE {seq.extra['check_rmse_m']:.3f} m", dbg.COLOURS["check"]))
    index = {p: i for i, p in enumerate(final.point_id)}
    for pid in final.control_id:
        if pid in index:
            dbg.draw_marker(img, P[index[pid]], "triangle", 7, dbg.COLOURS["control"], 2)
    for pid in final.check_id:
        if pid in index:
            dbg.draw_marker(img, P[index[pid]], "square", 6, dbg.COLOURS["check"], 2)
    for q in px(st):
        dbg.draw_marker(img, q, "circle", 6, dbg.COLOURS["station"], 2)
    dbg.draw_legend(img, lines)
    dbg.draw_scale_bar(img, s, "m")
    debug_dir.mkdir(parents=True, exist_ok=True)
    return dbg.save_png(debug_dir / "strip_debug.png", img)
