"""Rotations and plane transformations in the conventions of the contract.

Conventions (stated once, here):

* A photo's rotation is ``R = Rx(omega) @ Ry(phi) @ Rz(kappa)`` in radians, and a
  ground point ``P`` and the projection centre ``C`` satisfy
  ``P - C = s * R @ (x - x0, y - y0, -f)`` with ``s > 0``. ``R`` therefore takes
  camera-frame vectors (photo x right, y up, z towards the viewer, i.e. away from
  the ground) into the ground frame (X east, Y north, Z up).
* Plane transformations act on row vectors of shape ``(N, 2)`` and are stored as
  3 x 3 homogeneous matrices ``H`` with ``[u, v, w]^T = H @ [x, y, 1]^T``.

The plane transformations are one family (:func:`fit_transform` and its
:class:`TransformFit`): similarity, affine, projective (and the second-degree conformal
polynomial of the strip), each estimated by weighted least squares (optionally with
full 2 x 2 weights), with its residuals, covariance, inverse, Jacobian, and its
scikit-image transform (:meth:`TransformFit.to_skimage`). Degenerate input raises
:class:`DegenerateTransformError` (a ``ValueError``) naming the reason.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import scipy.sparse as sp       # imported where used: scipy.sparse/optimize cost 0.5-1 s at start-up

__all__ = [
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_matrix",
    "rotation_angles",
    "apply_homogeneous",
    "homography_jacobian",
    "DegenerateTransformError",
    "fit_plane_transform",
    "fit_similarity_3d",
    "PLANE_MODELS",
    "block_diagonal",
    "TRANSFORM_PARAMETERS",
    "LINEAR_MODELS",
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


def homography_jacobian(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """``d(H(xy)) / d(xy)`` of a 3 x 3 homogeneous transformation at points ``(N, 2)``,
    shape ``(N, 2, 2)`` (row: output coordinate, column: input coordinate).

    ``d(u/w)/dp = (H[:2, :2] - H(p) H[2, :2]) / w``; constant for similarity and affine.
    The one homography Jacobian of the project (error propagation through the interior
    orientation, the tie points' predicted windows).

    Examples
    --------
    >>> homography_jacobian(np.diag([2.0, 3.0, 1.0]), np.zeros((1, 2)))[0]
    array([[2., 0.],
           [0., 3.]])
    """
    H = np.asarray(H, dtype=float)
    p = np.asarray(xy, dtype=float).reshape(-1, 2)
    uvw = p @ H[:, :2].T + H[:, 2]
    w = uvw[:, 2]
    out = uvw[:, :2] / w[:, None]
    return (H[None, :2, :2] - out[:, :, None] * H[None, 2:3, :2]) / w[:, None, None]


class DegenerateTransformError(ValueError):
    """The points do not determine the plane transformation: too few for the model,
    coincident, collinear (affine, projective), non-finite, or a singular normal matrix.
    ``reason`` is the message without the caller's name for the fit."""

    def __init__(self, what: str, reason: str):
        super().__init__(f"{what}: {reason}")
        self.what, self.reason = what, reason


def block_diagonal(blocks: np.ndarray) -> sp.csr_matrix:
    """Sparse block-diagonal matrix of ``(n, k, k)`` blocks, shape ``(n k, n k)``.

    The one builder of the project (covariances of observations, inverted point
    blocks of the normal equations, independent error sources).

    Examples
    --------
    >>> block_diagonal(np.ones((2, 2, 2))).toarray().sum()
    8.0
    """
    import scipy.sparse as sp

    B = np.asarray(blocks, dtype=float)
    n, k = B.shape[0], B.shape[-1]
    base = k * np.arange(n)[:, None, None]
    r = np.broadcast_to(base + np.arange(k)[None, :, None], B.shape)
    c = np.broadcast_to(base + np.arange(k)[None, None, :], B.shape)
    return sp.csr_matrix((B.ravel(), (r.ravel(), c.ravel())), shape=(n * k, n * k))


PLANE_MODELS = {"similarity": 2, "affine": 3, "projective": 4}
"""Plane transformation models and the least number of point pairs each needs."""


def fit_plane_transform(src: np.ndarray, dst: np.ndarray, model: str = "affine") -> np.ndarray:
    """Least-squares plane transformation taking ``src`` to ``dst``, as its matrix.

    The matrix of :func:`fit_transform` (unit weights).

    Parameters
    ----------
    src, dst : ndarray, shape (N, 2)
        Corresponding points.
    model : {'similarity', 'affine', 'projective'}
        Similarity (4 parameters), affine (6) or projective (8, least squares on the
        transfer error).

    Returns
    -------
    H : ndarray, shape (3, 3)
        Homogeneous matrix with ``dst ~ H @ [src, 1]`` and ``H[2, 2] == 1``.

    Raises
    ------
    DegenerateTransformError
        With too few points for the model, or a degenerate configuration.
    """
    if model not in PLANE_MODELS:
        raise ValueError(f"unknown plane model {model!r}; use one of {sorted(PLANE_MODELS)}")
    return fit_transform(src, dst, model, what=f"a {model} transformation").matrix


def fit_similarity_3d(src: np.ndarray, dst: np.ndarray) -> tuple[float, np.ndarray, np.ndarray]:
    """Least-squares 3D similarity ``dst ~ s R src + t`` (Umeyama, by scikit-image).

    Returns
    -------
    s : float
        Scale.
    R : ndarray, shape (3, 3)
        Rotation (``det R = +1``).
    t : ndarray, shape (3,)
        Translation.

    Raises
    ------
    DegenerateTransformError
        Fewer than three points, non-finite, or points on a line.
    """
    src = np.asarray(src, dtype=float).reshape(-1, 3)
    dst = np.asarray(dst, dtype=float).reshape(-1, 3)
    what = "a 3D similarity"
    if len(src) < 3 or len(src) != len(dst):
        raise DegenerateTransformError(what, f"needs at least 3 point pairs, got {len(src)} and {len(dst)}")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise DegenerateTransformError(what, "non-finite coordinates")
    sv = np.linalg.svd(src - src.mean(axis=0), compute_uv=False)
    if not sv[0] > 0 or sv[1] < 1e-9 * sv[0]:
        raise DegenerateTransformError(what, "the points are coincident or on a line")
    from skimage.transform import SimilarityTransform

    tf = SimilarityTransform.from_estimate(src, dst)
    if not tf:
        raise DegenerateTransformError(what, str(tf))
    M = tf.params[:3, :3]
    scale = float(np.cbrt(np.linalg.det(M)))
    return scale, M / scale, tf.params[:3, 3].copy()


# ---------------------------------------------------------------- weighted plane transformations
# Parameters ``theta`` on the conditioned source ``z = (xy - centre) / scale``:
#
#     similarity   X + iY = (a + ib) z + (tx + i ty)
#     affine       X = p0 zx + p1 zy + p2,  Y = p3 zx + p4 zy + p5
#     polynomial2  X + iY = (a + ib) z + (tx + i ty) + (a2 + i b2) z^2
#     projective   (X, Y) = (h0 zx + h1 zy + h2, h3 zx + h4 zy + h5) / (h6 zx + h7 zy + 1)
#
# The first three are linear in theta and solved in one step (below); the projective one
# starts from scikit-image's normalised DLT and is refined on the weighted transfer error
# by scipy's Levenberg-Marquardt (the DLT minimises an algebraic error only).
#
# Weighted least squares with full 2 x 2 weights; the derivatives of the estimate with
# respect to source and target points (for error propagation) follow from the normal
# equations ``N theta = sum A^T W q``:
#
#     d theta / d q_i = N^-1 A_i^T W_i
#     d theta / d p_i = N^-1 ( (dA_i/dp)^T W_i r_i - A_i^T W_i dT/dp_i )

TRANSFORM_PARAMETERS = {"similarity": 4, "affine": 6, "polynomial2": 6, "projective": 8}
"""The plane transformations of :func:`fit_transform` and their numbers of parameters."""

LINEAR_MODELS = ("similarity", "affine", "polynomial2")
"""The models linear in their parameters (:func:`transform_design`, :func:`solve_transform`,
:func:`transform_derivatives`)."""

_MIN_POINTS = {"similarity": 2, "affine": 3, "polynomial2": 3, "projective": 4}
_MAX_CONDITION = 1e12       # of the unit-diagonal normal matrix: beyond it, a degenerate configuration


def transform_design(model: str, z: np.ndarray) -> np.ndarray:
    """Design matrix ``A`` (..., n, 2, P) of a linear model (:data:`LINEAR_MODELS`) at
    conditioned ``z`` (..., n, 2)."""
    _linear_only(model, "transform_design")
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
    """``dA/dx`` and ``dA/dy`` (each (..., n, 2, P)) at ``z`` (linear models)."""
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
    affine, projective). ``residual`` is ``T(src) - dst``; ``cov_theta`` the inverse of
    the normal matrix at the estimate (the covariance of ``theta`` when the weights are
    the inverse covariances of the target points; multiply by ``sigma0 ** 2`` for the
    a-posteriori one).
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

    def residuals(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        """``T(src) - dst`` (n, 2) of any point pairs (their lengths: ``np.hypot(*r.T)``)."""
        return self.apply(src) - np.asarray(dst, dtype=float)

    def inverse(self, xy: np.ndarray) -> np.ndarray:
        """``T^-1(xy)`` for points ``(n, 2)`` of the target frame (not for ``polynomial2``)."""
        return apply_homogeneous(np.linalg.inv(self.matrix), xy)

    def jacobian_xy(self, xy: np.ndarray) -> np.ndarray:
        """d T / d (x, y), shape (n, 2, 2)."""
        if self.model == "projective":
            return homography_jacobian(self.matrix, xy)
        z = (np.asarray(xy, dtype=float) - self.centre) / self.scale
        ax, ay = _design_d(self.model, z)
        return np.stack([ax @ self.theta, ay @ self.theta], -1) / self.scale

    @property
    def matrix(self) -> np.ndarray:
        """``H`` (3 x 3) with ``T(src) ~ H @ [src, 1]`` and ``H[2, 2] == 1`` (not for
        ``polynomial2``)."""
        t = self.theta
        if self.model == "projective":
            C = np.array([[1.0, 0.0, -self.centre[0]], [0.0, 1.0, -self.centre[1]],
                          [0.0, 0.0, self.scale]]) / self.scale
            H = _projective_matrix(t) @ C
            # H[2, 2] is 0 only where the vanishing line passes through the origin of src
            return H / H[2, 2] if abs(H[2, 2]) > 1e-12 * np.abs(H).max() else H
        if self.model == "similarity":
            M, c = np.array([[t[0], -t[1]], [t[1], t[0]]]), t[2:4]
        elif self.model == "affine":
            M, c = np.array([[t[0], t[1]], [t[3], t[4]]]), t[[2, 5]]
        else:
            raise ValueError("TransformFit.matrix: a polynomial is not a homogeneous matrix")
        M = M / self.scale
        return np.vstack([np.column_stack([M, c - M @ self.centre]), [0.0, 0.0, 1.0]])

    def to_skimage(self):
        """The transformation as scikit-image's ``SimilarityTransform``, ``AffineTransform``
        or ``ProjectiveTransform`` (for ``skimage.transform.warp`` and friends)."""
        from skimage.transform import AffineTransform, ProjectiveTransform, SimilarityTransform

        cls = {"similarity": SimilarityTransform, "affine": AffineTransform,
               "projective": ProjectiveTransform}.get(self.model)
        if cls is None:
            raise ValueError(f"TransformFit.to_skimage: scikit-image has no {self.model} transformation")
        return cls(matrix=self.matrix)

    @property
    def similarity_params(self) -> tuple[float, float, float, float]:
        """``(a, b, tx, ty)`` of ``X = a x - b y + tx``, ``Y = b x + a y + ty`` on the raw source."""
        if self.model != "similarity":
            raise ValueError("similarity_params: the transformation is not a similarity")
        H = self.matrix
        return float(H[0, 0]), float(H[1, 0]), float(H[0, 2]), float(H[1, 2])


def _linear_only(model: str, name: str) -> None:
    if model not in LINEAR_MODELS:
        raise ValueError(f"{name}: {model!r} is not linear in its parameters; use one of {LINEAR_MODELS}")


def _projective_matrix(theta: np.ndarray) -> np.ndarray:
    """3 x 3 matrices (..., 3, 3) of projective parameters (..., 8) (``H[2, 2] = 1``)."""
    h = np.asarray(theta, dtype=float)
    return np.concatenate([h, np.ones(h.shape[:-1] + (1,))], -1).reshape(h.shape[:-1] + (3, 3))


def _projective_design(theta: np.ndarray, z: np.ndarray) -> np.ndarray:
    """d T / d theta (n, 2, 8) of the projective model at conditioned ``z`` (n, 2)."""
    pred = transform_apply("projective", theta, 0.0, 1.0, z)
    H = _projective_matrix(theta)
    w = z @ H[2, :2] + 1.0
    J = np.zeros((len(z), 2, 8))
    J[:, 0, 0:2], J[:, 0, 2] = z / w[:, None], 1.0 / w
    J[:, 1, 3:5], J[:, 1, 5] = z / w[:, None], 1.0 / w
    J[:, :, 6:8] = -pred[:, :, None] * (z / w[:, None])[:, None, :]
    return J


def transform_apply(model, theta, centre, scale, xy):
    """``T(xy)`` for parameters ``theta`` (..., P) on the conditioning ``centre``, ``scale``."""
    z = (np.asarray(xy, dtype=float) - centre) / scale
    if model == "projective":
        H = _projective_matrix(theta)
        uvw = np.einsum("...ij,...nj->...ni", H[..., :, :2], z) + H[..., None, :, 2]
        return uvw[..., :2] / uvw[..., 2:3]
    return np.einsum("...nij,...j->...ni", transform_design(model, z), theta)


def solve_transform(model, src, dst, W, centre, scale):
    """Batched weighted least squares of a linear model; src, dst (..., n, 2), W (n, 2, 2)
    -> theta (..., P), N."""
    A = transform_design(model, (src - centre) / scale)
    AtW = np.einsum("...nip,nij->...npj", A, W)
    N = np.einsum("...npj,...njq->...pq", AtW, A)
    rhs = np.einsum("...npj,...nj->...p", AtW, dst)
    return np.linalg.solve(N, rhs[..., None])[..., 0], N


def _check_geometry(model, src, what):
    n_min = _MIN_POINTS[model]
    if len(src) < n_min:
        raise DegenerateTransformError(what, f"a {model} transformation needs at least {n_min} points, "
                                             f"got {len(src)}")
    d = src - src.mean(axis=0)
    spread = np.sqrt((d ** 2).sum(axis=1).max())
    if not spread > 1e-12 * np.abs(src).max():       # the mean of equal numbers is not always exact
        raise DegenerateTransformError(what, "the points are coincident")
    if model != "similarity":
        sv = np.linalg.svd(d / spread, compute_uv=False)
        if sv[-1] < 1e-6:
            raise DegenerateTransformError(what, f"degenerate point configuration for a {model} "
                                                 "transformation (the points are collinear; it needs a "
                                                 "spread in 2D)")
    return spread


def _check_normals(N: np.ndarray, model: str, what: str) -> None:
    """A normal matrix near singular (scaled to a unit diagonal: each parameter in its own
    units) is a degenerate configuration, e.g. three of four points on a line."""
    d = np.sqrt(np.abs(np.diag(N)))
    if not (np.all(np.isfinite(N)) and np.all(d > 0)) or np.linalg.cond(N / np.outer(d, d)) > _MAX_CONDITION:
        raise DegenerateTransformError(what, f"degenerate point configuration for a {model} transformation")


def fit_transform(src, dst, model: str = "similarity", weights=None,
                  what: str = "transformation") -> TransformFit:
    """Weighted least-squares plane transformation ``dst ~ T(src)``.

    Parameters
    ----------
    src, dst : array_like, shape (n, 2)
        Corresponding points (any units).
    model : {'similarity', 'affine', 'projective', 'polynomial2'}
        4-parameter similarity (Helmert), 6-parameter affine, 8-parameter projective
        (least squares on the weighted transfer error, started from scikit-image's
        normalised DLT), or the second-degree conformal polynomial.
    weights : ndarray, shape (n, 2, 2) or (n,), optional
        Weight matrices of the target points (inverse covariances); default unit.
    what : str
        Name used in error messages.

    Returns
    -------
    TransformFit

    Raises
    ------
    DegenerateTransformError
        Too few, non-finite, coincident or (affine, projective, polynomial) collinear
        points, or a near-singular normal matrix (e.g. three of four points on a line).
    ValueError
        An unknown model, ``src`` and ``dst`` of different lengths, weights of the wrong shape.

    Examples
    --------
    >>> fit = fit_transform([[0, 0], [1, 0], [0, 1]], [[1, 1], [1, 3], [-1, 1]])
    >>> np.round(fit.matrix, 12) + 0.0
    array([[ 0., -2.,  1.],
           [ 2.,  0.,  1.],
           [ 0.,  0.,  1.]])
    >>> np.round(fit.inverse([[1, 3]]), 12) + 0.0
    array([[1., 0.]])
    """
    src = np.asarray(src, dtype=float).reshape(-1, 2)
    dst = np.asarray(dst, dtype=float).reshape(-1, 2)
    if model not in TRANSFORM_PARAMETERS:
        raise ValueError(f"{what}: unknown model {model!r}; use one of {sorted(TRANSFORM_PARAMETERS)}")
    if len(src) != len(dst):
        raise ValueError(f"{what}: src and dst differ in length")
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        raise DegenerateTransformError(what, "non-finite coordinates")
    W = _weights(weights, len(src))
    centre = src.mean(axis=0)
    scale = _check_geometry(model, src, what)
    if model == "projective":
        theta, N = _solve_projective((src - centre) / scale, dst, W, weights is not None, what)
    else:
        try:
            theta, N = solve_transform(model, src, dst, W, centre, scale)
        except np.linalg.LinAlgError:
            raise DegenerateTransformError(what, f"degenerate point configuration for a {model} "
                                                 "transformation (singular normal matrix)") from None
    _check_normals(N, model, what)
    res = transform_apply(model, theta, centre, scale, src) - dst
    red = 2 * len(src) - TRANSFORM_PARAMETERS[model]
    omega = float(np.einsum("ni,nij,nj->", res, W, res))
    s0 = float(np.sqrt(omega / red)) if red > 0 else 1.0
    return TransformFit(model, theta, centre, float(scale), res, s0, red, np.linalg.inv(N))


def _solve_projective(z, dst, W, weighted: bool, what: str):
    """Projective parameters on ``z`` and the normal matrix ``J^T W J`` at them."""
    from scipy.optimize import least_squares     # here: scipy.optimize costs 0.5 s of a start-up
    from skimage.transform import ProjectiveTransform

    sw = np.trace(W, axis1=1, axis2=2) / 2 if weighted else None
    start = ProjectiveTransform.from_estimate(z, dst, weights=sw)
    H0 = start.params if start else None
    if H0 is None or not np.all(np.isfinite(H0)) or abs(H0[2, 2]) < 1e-12 * np.abs(H0).max():
        raise DegenerateTransformError(what, "degenerate point configuration for a projective "
                                             f"transformation ({start if not start else 'H[2, 2] = 0'})")
    # Whitened residuals S r with S = W^(1/2) (symmetric; zero weights allowed)
    lam, V = np.linalg.eigh(W)
    S = np.einsum("nij,nj,nkj->nik", V, np.sqrt(np.clip(lam, 0.0, None)), V)

    def fun(h):
        return np.einsum("nij,nj->ni", S, transform_apply("projective", h, 0.0, 1.0, z) - dst).ravel()

    def jac(h):
        return np.einsum("nij,njp->nip", S, _projective_design(h, z)).reshape(-1, 8)

    h = least_squares(fun, (H0 / H0[2, 2]).ravel()[:8], jac=jac, method="lm",
                      xtol=1e-15, ftol=1e-15, gtol=1e-15).x
    J = _projective_design(h, z)
    return h, np.einsum("nip,nij,njq->pq", J, W, J)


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
    """d theta / d src (P, n, 2) and d theta / d dst (P, n, 2) at the estimate (linear models)."""
    _linear_only(fit.model, "transform_derivatives")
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
