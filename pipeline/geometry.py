"""Rotations and plane transformations in the conventions of the contract.

Conventions (stated once, here):

* A photo's rotation is ``R = Rx(omega) @ Ry(phi) @ Rz(kappa)`` in radians, and a
  ground point ``P`` and the projection centre ``C`` satisfy
  ``P - C = s * R @ (x - x0, y - y0, -f)`` with ``s > 0``. ``R`` therefore takes
  camera-frame vectors (photo x right, y up, z towards the viewer, i.e. away from
  the ground) into the ground frame (X east, Y north, Z up).
* Plane transformations act on row vectors of shape ``(N, 2)`` and are stored as
  3 x 3 homogeneous matrices ``H`` with ``[u, v, w]^T = H @ [x, y, 1]^T``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_matrix",
    "rotation_angles",
    "apply_homogeneous",
    "fit_plane_transform",
    "PLANE_MODELS",
    "block_diagonal",
    "TRANSFORM_PARAMETERS",
    "TransformFit",
    "fit_transform",
    "transform_apply",
    "transform_derivatives",
    "transform_design",
    "solve_transform",
    "parabolic_peak_offset",
    "subpixel_peak",
]


def rot_x(omega_rad: float) -> np.ndarray:
    """Rotation about the X axis, ``Rx(omega)`` of the contract."""
    c, s = np.cos(omega_rad), np.sin(omega_rad)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(phi_rad: float) -> np.ndarray:
    """Rotation about the Y axis, ``Ry(phi)`` of the contract."""
    c, s = np.cos(phi_rad), np.sin(phi_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(kappa_rad: float) -> np.ndarray:
    """Rotation about the Z axis, ``Rz(kappa)`` of the contract."""
    c, s = np.cos(kappa_rad), np.sin(kappa_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_matrix(omega_rad: float, phi_rad: float, kappa_rad: float) -> np.ndarray:
    """Return ``R = Rx(omega) @ Ry(phi) @ Rz(kappa)`` (camera frame to ground frame).

    Examples
    --------
    >>> np.allclose(rotation_matrix(0.0, 0.0, 0.0), np.eye(3))
    True
    """
    return rot_x(omega_rad) @ rot_y(phi_rad) @ rot_z(kappa_rad)


def rotation_angles(R: np.ndarray) -> tuple[float, float, float]:
    """Invert :func:`rotation_matrix`: return ``(omega, phi, kappa)`` in radians.

    ``R = Rx(w) Ry(p) Rz(k)`` has ``R[0, 2] = sin p``, ``R[1, 2] = -sin w cos p``,
    ``R[2, 2] = cos w cos p``, ``R[0, 0] = cos p cos k``, ``R[0, 1] = -cos p sin k``.
    Valid for ``|phi| < pi / 2``, which every aerial photo satisfies.
    """
    R = np.asarray(R, dtype=float)
    phi = float(np.arcsin(np.clip(R[0, 2], -1.0, 1.0)))
    omega = float(np.arctan2(-R[1, 2], R[2, 2]))
    kappa = float(np.arctan2(-R[0, 1], R[0, 0]))
    return omega, phi, kappa


def apply_homogeneous(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Apply a 3 x 3 homogeneous plane transformation to points of shape ``(N, 2)``."""
    xy = np.asarray(xy, dtype=float)
    flat = xy.reshape(-1, 2)
    uvw = flat @ H[:, :2].T + H[:, 2]
    out = uvw[:, :2] / uvw[:, 2:3]
    return out.reshape(xy.shape)


def block_diagonal(blocks: np.ndarray) -> sp.csr_matrix:
    """Sparse block-diagonal matrix of ``(n, k, k)`` blocks, shape ``(n k, n k)``.

    The one builder of the project (covariances of observations, inverted point
    blocks of the normal equations, independent error sources).

    Examples
    --------
    >>> block_diagonal(np.ones((2, 2, 2))).toarray().sum()
    8.0
    """
    B = np.asarray(blocks, dtype=float)
    n, k = B.shape[0], B.shape[-1]
    base = k * np.arange(n)[:, None, None]
    r = np.broadcast_to(base + np.arange(k)[None, :, None], B.shape)
    c = np.broadcast_to(base + np.arange(k)[None, None, :], B.shape)
    return sp.csr_matrix((B.ravel(), (r.ravel(), c.ravel())), shape=(n * k, n * k))


PLANE_MODELS = {"similarity": 2, "affine": 3, "projective": 4}
"""Plane transformation models and the least number of point pairs each needs."""


def fit_plane_transform(src: np.ndarray, dst: np.ndarray, model: str = "affine") -> np.ndarray:
    """Least-squares plane transformation taking ``src`` to ``dst``.

    Parameters
    ----------
    src, dst : ndarray, shape (N, 2)
        Corresponding points.
    model : {'similarity', 'affine', 'projective'}
        Similarity (4 parameters), affine (6) or projective (8, fitted by the
        normalised DLT followed by Gauss-Newton on the geometric error).

    Returns
    -------
    H : ndarray, shape (3, 3)
        Homogeneous matrix with ``dst ~ H @ [src, 1]``.

    Raises
    ------
    ValueError
        With too few points for the model, or a degenerate configuration.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if model not in PLANE_MODELS:
        raise ValueError(f"unknown plane model {model!r}; use one of {sorted(PLANE_MODELS)}")
    n_min = PLANE_MODELS[model]
    if len(src) < n_min:
        raise ValueError(f"a {model} transformation needs at least {n_min} points, got {len(src)}")
    if model != "projective":
        fit = fit_transform(src, dst, model, what=f"a {model} transformation")
        return fit.matrix
    # Condition the problem: centre and scale both point sets.
    Ts, Td = _normaliser(src), _normaliser(dst)
    Hn = _fit_projective(apply_homogeneous(Ts, src), apply_homogeneous(Td, dst))
    H = np.linalg.inv(Td) @ Hn @ Ts
    return H / H[2, 2]


def _normaliser(xy: np.ndarray) -> np.ndarray:
    centre = xy.mean(axis=0)
    spread = np.sqrt(((xy - centre) ** 2).sum(axis=1).mean())
    if not np.isfinite(spread) or spread == 0.0:
        raise ValueError("points are coincident: no plane transformation is defined")
    k = np.sqrt(2.0) / spread
    return np.array([[k, 0.0, -k * centre[0]], [0.0, k, -k * centre[1]], [0.0, 0.0, 1.0]])


def _fit_projective(s: np.ndarray, d: np.ndarray) -> np.ndarray:
    n = len(s)
    A = np.zeros((2 * n, 9))
    A[0::2, 0:2], A[0::2, 2] = s, 1.0
    A[0::2, 6:8], A[0::2, 8] = -d[:, :1] * s, -d[:, 0]
    A[1::2, 3:5], A[1::2, 5] = s, 1.0
    A[1::2, 6:8], A[1::2, 8] = -d[:, 1:] * s, -d[:, 1]
    _, sv, vt = np.linalg.svd(A)
    if n > 4 and sv[-2] < 1e-9 * sv[0]:
        raise ValueError("degenerate point configuration for a projective transformation")
    H = vt[-1].reshape(3, 3)
    H = H / H[2, 2]
    # Gauss-Newton on the transfer error: the DLT minimises an algebraic error only.
    h = H.reshape(-1)[:8].copy()
    for _ in range(10):
        Hc = np.append(h, 1.0).reshape(3, 3)
        uvw = s @ Hc[:, :2].T + Hc[:, 2]
        w = uvw[:, 2]
        pred = uvw[:, :2] / w[:, None]
        r = (d - pred).reshape(-1)
        J = np.zeros((2 * n, 8))
        J[0::2, 0:2], J[0::2, 2] = s / w[:, None], 1.0 / w
        J[1::2, 3:5], J[1::2, 5] = s / w[:, None], 1.0 / w
        J[0::2, 6:8] = -pred[:, :1] * s / w[:, None]
        J[1::2, 6:8] = -pred[:, 1:] * s / w[:, None]
        step = np.linalg.lstsq(J, r, rcond=None)[0]
        h += step
        if np.max(np.abs(step)) < 1e-14:
            break
    return np.append(h, 1.0).reshape(3, 3)


# ---------------------------------------------------------------- weighted plane transformations
# Linear in their parameters ``theta`` on the conditioned source ``z = (xy - centre) / scale``:
#
#     similarity   X + iY = (a + ib) z + (tx + i ty)
#     affine       X = p0 zx + p1 zy + p2,  Y = p3 zx + p4 zy + p5
#     polynomial2  X + iY = (a + ib) z + (tx + i ty) + (a2 + i b2) z^2
#
# Weighted least squares with full 2 x 2 weights; the derivatives of the estimate with
# respect to source and target points (for error propagation) follow from the normal
# equations ``N theta = sum A^T W q``:
#
#     d theta / d q_i = N^-1 A_i^T W_i
#     d theta / d p_i = N^-1 ( (dA_i/dp)^T W_i r_i - A_i^T W_i dT/dp_i )

TRANSFORM_PARAMETERS = {"similarity": 4, "affine": 6, "polynomial2": 6}
"""The linear plane transformations of :func:`fit_transform` and their numbers of parameters."""


def transform_design(model: str, z: np.ndarray) -> np.ndarray:
    """Design matrix ``A`` (..., n, 2, P) of the transformation at conditioned ``z`` (..., n, 2)."""
    x, y = z[..., 0], z[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    if model == "affine":
        r0, r1 = [x, y, one, zero, zero, zero], [zero, zero, zero, x, y, one]
    else:
        r0, r1 = [x, -y, one, zero], [y, x, zero, one]
        if model == "polynomial2":
            r0 += [x * x - y * y, -2 * x * y]
            r1 += [2 * x * y, x * x - y * y]
    return np.stack([np.stack(r0, -1), np.stack(r1, -1)], -2)


def _design_d(model: str, z: np.ndarray):
    """``dA/dx`` and ``dA/dy`` (each (..., n, 2, P)) at ``z``."""
    x, y = z[..., 0], z[..., 1]
    one, zero = np.ones_like(x), np.zeros_like(x)
    if model == "affine":
        ax0, ax1 = [one, zero, zero, zero, zero, zero], [zero, zero, zero, one, zero, zero]
        ay0, ay1 = [zero, one, zero, zero, zero, zero], [zero, zero, zero, zero, one, zero]
    else:
        ax0, ax1 = [one, zero, zero, zero], [zero, one, zero, zero]
        ay0, ay1 = [zero, -one, zero, zero], [one, zero, zero, zero]
        if model == "polynomial2":
            ax0 += [2 * x, -2 * y]
            ax1 += [2 * y, 2 * x]
            ay0 += [-2 * y, -2 * x]
            ay1 += [2 * x, -2 * y]

    def st(a, b):
        return np.stack([np.stack(a, -1), np.stack(b, -1)], -2)
    return st(ax0, ax1), st(ay0, ay1)


@dataclass(frozen=True)
class TransformFit:
    """A fitted plane transformation ``dst ~ T(src)`` (see :func:`fit_transform`).

    ``theta`` refers to the conditioned source ``z = (src - centre) / scale``;
    :attr:`matrix` is the 3 x 3 homogeneous matrix on the raw source (similarity,
    affine). ``residual`` is ``T(src) - dst``.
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
        return transform_apply(self.model, self.theta, self.centre, self.scale, xy)

    def jacobian_xy(self, xy: np.ndarray) -> np.ndarray:
        """d T / d (x, y), shape (n, 2, 2)."""
        z = (np.asarray(xy, dtype=float) - self.centre) / self.scale
        ax, ay = _design_d(self.model, z)
        return np.stack([ax @ self.theta, ay @ self.theta], -1) / self.scale

    @property
    def matrix(self) -> np.ndarray:
        """``H`` (3 x 3) with ``T(src) = H @ [src, 1]`` (similarity and affine only)."""
        t = self.theta
        if self.model == "similarity":
            M, c = np.array([[t[0], -t[1]], [t[1], t[0]]]), t[2:4]
        elif self.model == "affine":
            M, c = np.array([[t[0], t[1]], [t[3], t[4]]]), t[[2, 5]]
        else:
            raise ValueError("TransformFit.matrix: a polynomial is not a homogeneous matrix")
        M = M / self.scale
        return np.vstack([np.column_stack([M, c - M @ self.centre]), [0.0, 0.0, 1.0]])

    @property
    def similarity_params(self) -> tuple[float, float, float, float]:
        """``(a, b, tx, ty)`` of ``X = a x - b y + tx``, ``Y = b x + a y + ty`` on the raw source."""
        if self.model != "similarity":
            raise ValueError("similarity_params: the transformation is not a similarity")
        H = self.matrix
        return float(H[0, 0]), float(H[1, 0]), float(H[0, 2]), float(H[1, 2])


def transform_apply(model, theta, centre, scale, xy):
    """``T(xy)`` for parameters ``theta`` (..., P) on the conditioning ``centre``, ``scale``."""
    z = (np.asarray(xy, dtype=float) - centre) / scale
    return np.einsum("...nij,...j->...ni", transform_design(model, z), theta)


def solve_transform(model, src, dst, W, centre, scale):
    """Batched weighted least squares; src, dst (..., n, 2), W (n, 2, 2) -> theta (..., P), N."""
    A = transform_design(model, (src - centre) / scale)
    AtW = np.einsum("...nip,nij->...npj", A, W)
    N = np.einsum("...npj,...njq->...pq", AtW, A)
    rhs = np.einsum("...npj,...nj->...p", AtW, dst)
    return np.linalg.solve(N, rhs[..., None])[..., 0], N


def _check_geometry(model, src, what):
    n_min = {"similarity": 2, "affine": 3, "polynomial2": 3}[model]
    if len(src) < n_min:
        raise ValueError(f"{what}: a {model} transformation needs at least {n_min} points, got {len(src)}")
    d = src - src.mean(axis=0)
    spread = np.sqrt((d ** 2).sum(axis=1).max())
    if not spread > 0:
        raise ValueError(f"{what}: the points are coincident")
    if model != "similarity":
        sv = np.linalg.svd(d / spread, compute_uv=False)
        if sv[-1] < 1e-6:
            raise ValueError(f"{what}: degenerate point configuration for a {model} transformation "
                             "(the points are collinear; it needs a spread in 2D)")
    return spread


def fit_transform(src, dst, model: str = "similarity", weights=None,
                  what: str = "transformation") -> TransformFit:
    """Weighted least-squares plane transformation ``dst ~ T(src)``.

    Parameters
    ----------
    src, dst : array_like, shape (n, 2)
        Corresponding points (any units).
    model : {'similarity', 'affine', 'polynomial2'}
        4-parameter similarity (Helmert), 6-parameter affine, or the second-degree
        conformal polynomial.
    weights : ndarray, shape (n, 2, 2) or (n,), optional
        Weight matrices of the target points (inverse covariances); default unit.
    what : str
        Name used in error messages.

    Returns
    -------
    TransformFit

    Raises
    ------
    ValueError
        Too few, coincident or (affine, polynomial) collinear points.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if model not in TRANSFORM_PARAMETERS:
        raise ValueError(f"{what}: unknown model {model!r}; use one of {sorted(TRANSFORM_PARAMETERS)}")
    if len(src) != len(dst):
        raise ValueError(f"{what}: src and dst differ in length")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise ValueError(f"{what}: non-finite coordinates")
    W = _weights(weights, len(src))
    centre = src.mean(axis=0)
    scale = _check_geometry(model, src, what)
    theta, N = solve_transform(model, src, dst, W, centre, scale)
    if np.linalg.cond(N) > 1e12:
        raise ValueError(f"{what}: degenerate point configuration")
    res = transform_apply(model, theta, centre, scale, src) - dst
    red = 2 * len(src) - TRANSFORM_PARAMETERS[model]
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
        raise ValueError(f"weights must be (n,) or (n,2,2), got {w.shape}")
    return w


def transform_derivatives(fit: TransformFit, src, W):
    """d theta / d src (P, n, 2) and d theta / d dst (P, n, 2) at the estimate."""
    z = (src - fit.centre) / fit.scale
    A = transform_design(fit.model, z)
    ax, ay = _design_d(fit.model, z)
    Ninv = fit.cov_theta
    u = np.einsum("nij,nj->ni", W, -fit.residual)          # W r with r = dst - T(src)
    Tp = fit.jacobian_xy(src)                                # (n,2,2)
    AtW = np.einsum("nip,nij->npj", A, W)
    term_x = np.einsum("nip,ni->np", ax, u) / fit.scale
    term_y = np.einsum("nip,ni->np", ay, u) / fit.scale
    dp = np.stack([term_x, term_y], -1) - np.einsum("npj,njk->npk", AtW, Tp)   # (n,P,2)
    Dp = np.einsum("pq,nqk->pnk", Ninv, dp)
    Dq = np.einsum("pq,nqk->pnk", Ninv, AtW)
    return Dp, Dq


# ---------------------------------------------------------------- sub-pixel peaks
def parabolic_peak_offset(minus, centre, plus, eps: float = 0.0):
    """Offset (-0.5 .. 0.5) of the vertex of the parabola through three samples at
    -1, 0, +1 from ``centre`` (a maximum); 0 where they do not bend down by more than
    ``eps``. Floats, numpy arrays or torch tensors (element-wise, no torch import).

    Examples
    --------
    >>> float(parabolic_peak_offset(0.0, 1.0, 0.5))
    0.16666666666666666
    """
    den = minus - 2 * centre + plus
    if hasattr(den, "clamp"):                       # a torch tensor
        ok = den < -eps
        safe = den.where(ok, den.new_full((), -1.0))
        return (0.5 * (minus - plus) / safe * ok).clamp(-0.5, 0.5)
    den = np.asarray(den, dtype=float)
    ok = den < -eps
    out = np.clip(np.where(ok, 0.5 * (np.asarray(minus) - np.asarray(plus)) / np.where(ok, den, -1.0), 0.0),
                  -0.5, 0.5)
    return float(out) if out.ndim == 0 else out


def subpixel_peak(score: np.ndarray) -> tuple[float, float, float]:
    """Position ``(col, row)`` and value of the maximum of a 2D score, refined by a
    parabola per axis (:func:`parabolic_peak_offset`)."""
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    best = float(score[r, c])
    dc = parabolic_peak_offset(score[r, c - 1], best, score[r, c + 1]) if 0 < c < score.shape[1] - 1 else 0.0
    dr = parabolic_peak_offset(score[r - 1, c], best, score[r + 1, c]) if 0 < r < score.shape[0] - 1 else 0.0
    return float(c) + dc, float(r) + dr, best
