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
    # Condition the problem: centre and scale both point sets.
    Ts, Td = _normaliser(src), _normaliser(dst)
    s = apply_homogeneous(Ts, src)
    d = apply_homogeneous(Td, dst)
    if model == "similarity":
        A = np.zeros((2 * len(s), 4))
        A[0::2] = np.column_stack([s[:, 0], -s[:, 1], np.ones(len(s)), np.zeros(len(s))])
        A[1::2] = np.column_stack([s[:, 1], s[:, 0], np.zeros(len(s)), np.ones(len(s))])
        p = _lstsq_checked(A, d.reshape(-1), model)
        Hn = np.array([[p[0], -p[1], p[2]], [p[1], p[0], p[3]], [0.0, 0.0, 1.0]])
    elif model == "affine":
        A = np.column_stack([s, np.ones(len(s))])
        P = np.column_stack([_lstsq_checked(A, d[:, k], model) for k in range(2)])
        Hn = np.vstack([P.T, [0.0, 0.0, 1.0]])
    else:
        Hn = _fit_projective(s, d)
    H = np.linalg.inv(Td) @ Hn @ Ts
    return H / H[2, 2]


def _normaliser(xy: np.ndarray) -> np.ndarray:
    centre = xy.mean(axis=0)
    spread = np.sqrt(((xy - centre) ** 2).sum(axis=1).mean())
    if not np.isfinite(spread) or spread == 0.0:
        raise ValueError("points are coincident: no plane transformation is defined")
    k = np.sqrt(2.0) / spread
    return np.array([[k, 0.0, -k * centre[0]], [0.0, k, -k * centre[1]], [0.0, 0.0, 1.0]])


def _lstsq_checked(A: np.ndarray, b: np.ndarray, model: str) -> np.ndarray:
    sv = np.linalg.svd(A, compute_uv=False)
    if sv[-1] < 1e-9 * sv[0]:
        raise ValueError(f"degenerate point configuration for a {model} transformation "
                         "(collinear or coincident points)")
    return np.linalg.lstsq(A, b, rcond=None)[0]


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
