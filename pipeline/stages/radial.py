"""Hallert's analytical radial intersection of one overlapping pair (stage 5a).

Frame of one pair (Hallert 1957, Figure 1): the left photo's coordinates
``x', y'`` have the left nadir point as origin and the ``x'`` axis towards the image
``2'`` of the right nadir point; the right photo's ``x'', y''`` have the right nadir
point as origin and ``x''`` parallel to ``x'`` (so the left nadir point lies at
``x'' = -b'``). The model frame has the left nadir point as origin, ``x`` towards the
right nadir point, which lies at ``(b, 0)``; ``b`` sets the scale of the model.

The rays from both nadir points along the radial directions ``(x', y')`` and
``(x'', y'')`` meet at the model point::

    D = x' y'' - y' x''            (cross product of the two radial directions)
    x = b x' y'' / D               (7): x = b / (1 - y' x'' / (x' y''))
    y = b y' y'' / D               (8): y = b / (x'/y' - x''/y'')

Only the directions ``y'/x'`` and ``y''/x''`` enter: radial image errors (radial
distortion, a uniform film scale, relief displacement on vertical photos, the flying
height) leave ``x, y`` unchanged.

Derivatives (derived here; they agree with Hallert's (9) and the corrected (10)
when ``y' = y''``, and are checked against numerical differentiation in the tests)::

    dx/db  = x / b                     dy/db  = y / b
    dx/dx' = -b y' x'' y'' / D^2       dy/dx' = -b y' y''^2 / D^2
    dx/dy' =  b x' x'' y'' / D^2       dy/dy' =  b x' y''^2 / D^2
    dx/dx''=  b x' y' y'' / D^2        dy/dx''=  b y'^2 y'' / D^2
    dx/dy''= -b x' y' x'' / D^2        dy/dy''= -b y'^2 x'' / D^2

Image-coordinate cofactors (19)-(24), from independent measurements of equal
standard error ``mu`` of the point and of the two nadir points that fix the frame
(``x' = u - u1 + v (v2 - v1) / b'``, ``y' = v - v1 - u (v2 - v1) / b'``)::

    Q_x'x'   = 2 (b'^2 + y'^2) / b'^2          Q_y'y'   = 2 (b'^2 + x'^2 - b' x') / b'^2
    Q_x'y'   = -2 x' y' / b'^2 + y' / b'
    Q_x''x'' = 2 (b'^2 + y''^2) / b'^2         Q_y''y'' = 2 (b'^2 + x''^2 + b' x'') / b'^2
    Q_x''y'' = -2 x'' y'' / b'^2 - y'' / b'

Left and right coordinates are uncorrelated (different photos).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import scipy.sparse as sp

from pipeline.geometry import block_diagonal
from pipeline.types import NADIR_PREFIX, VerticalPhotoCoordinates

__all__ = [
    "TriangulationError",
    "Intersection",
    "PairModel",
    "intersect_pair",
    "pair_jacobian",
    "hallert_cofactors",
    "pair_covariance",
    "triangulate_pair",
    "observation_index",
]

MIN_INTERSECTION_ANGLE_DEG = 3.0
"""Default least angle between the two rays (and least angle short of 180 degrees
for points between the nadir points, on the base line). Below it the error of the
intersection grows beyond ``1 / sin(3 deg) = 19`` times the directions' errors."""


class TriangulationError(ValueError):
    """Bad or insufficient input to the radial triangulation (names the problem)."""


class Intersection(NamedTuple):
    """Result of :func:`intersect_pair` (unpack as ``x, y, ok, reason``)."""

    x: np.ndarray        # (N,) model units (those of ``base``); NaN where not ok
    y: np.ndarray        # (N,)
    ok: np.ndarray       # (N,) bool
    reason: np.ndarray   # (N,) str, '' where ok


def intersect_pair(x1_mm, y1_mm, x2_mm, y2_mm, base: float = 1.0,
                   min_angle_deg: float = MIN_INTERSECTION_ANGLE_DEG) -> Intersection:
    """Intersect the radial directions of a pair, Hallert's (7) and (8) in general form.

    Parameters
    ----------
    x1_mm, y1_mm : array_like, shape (N,)
        ``x', y'`` in the left photo's pair frame (nadir origin, ``x'`` towards the
        right nadir point), mm (any unit: only directions enter).
    x2_mm, y2_mm : array_like, shape (N,)
        ``x'', y''`` in the right photo's pair frame, mm.
    base : float
        The base ``b`` between the nadir points in the model, model units.
    min_angle_deg : float
        Points whose rays cross at less than this angle (near-parallel rays) or at
        more than ``180 - min_angle_deg`` (near the base line between the nadir
        points) are flagged; so are points at a nadir point (no direction).

    Returns
    -------
    Intersection
        ``x, y`` (N,) in model units, ``ok`` (N,) bool and ``reason`` (N,) str. Rows
        that are not ok hold NaN in ``x, y`` and name the reason; no inf is returned.
    """
    x1, y1, x2, y2 = (np.asarray(a, dtype=float).ravel() for a in (x1_mm, y1_mm, x2_mm, y2_mm))
    if not (len(x1) == len(y1) == len(x2) == len(y2)):
        raise TriangulationError("intersect_pair: x', y', x'', y'' must have the same length")
    if not np.isfinite(base) or base <= 0:
        raise TriangulationError(f"intersect_pair: the base must be positive and finite, got {base}")
    r1 = np.hypot(x1, y1)
    r2 = np.hypot(x2, y2)
    D = x1 * y2 - y1 * x2
    dot = x1 * x2 + y1 * y2
    reason = np.full(len(x1), "", dtype=object)
    finite = np.isfinite(x1) & np.isfinite(y1) & np.isfinite(x2) & np.isfinite(y2)
    reason[~finite] = "non-finite image coordinates"
    tiny = 1e-12 * np.maximum(1.0, np.maximum(r1, r2))
    at_nadir = finite & ((r1 <= tiny) | (r2 <= tiny))
    reason[at_nadir] = "at a nadir point (no radial direction)"
    with np.errstate(invalid="ignore", divide="ignore"):
        sin_gamma = np.abs(D) / (r1 * r2)
    weak = finite & ~at_nadir & ~(sin_gamma >= np.sin(np.radians(min_angle_deg)))
    reason[weak & (dot < 0)] = "near the base line (rays nearly opposite)"
    reason[weak & (dot >= 0)] = "near-parallel rays"
    ok = reason == ""
    x = np.full(len(x1), np.nan)
    y = np.full(len(x1), np.nan)
    x[ok] = base * x1[ok] * y2[ok] / D[ok]
    y[ok] = base * y1[ok] * y2[ok] / D[ok]
    return Intersection(x, y, ok, reason.astype(str))


def pair_jacobian(x1_mm, y1_mm, x2_mm, y2_mm, base: float = 1.0) -> np.ndarray:
    """Derivatives of the model coordinates of (7), (8) (Hallert's (9), (10)).

    Parameters
    ----------
    x1_mm, y1_mm, x2_mm, y2_mm : array_like, shape (N,)
        Pair-frame image coordinates as in :func:`intersect_pair`, mm.
    base : float
        Model base ``b``.

    Returns
    -------
    J : ndarray, shape (N, 2, 5)
        ``d(x, y) / d(b, x', y', x'', y'')``; rows ``x`` and ``y``, in model units
        per model unit (column ``b``) and per mm (the others).
    """
    x1, y1, x2, y2 = (np.asarray(a, dtype=float).ravel() for a in (x1_mm, y1_mm, x2_mm, y2_mm))
    D = x1 * y2 - y1 * x2
    with np.errstate(invalid="ignore", divide="ignore"):
        k = base / D ** 2
        J = np.empty((len(x1), 2, 5))
        J[:, 0, 0] = x1 * y2 / D
        J[:, 1, 0] = y1 * y2 / D
    J[:, 0, 1] = -k * y1 * x2 * y2
    J[:, 0, 2] = k * x1 * x2 * y2
    J[:, 0, 3] = k * x1 * y1 * y2
    J[:, 0, 4] = -k * x1 * y1 * x2
    J[:, 1, 1] = -k * y1 * y2 ** 2
    J[:, 1, 2] = k * x1 * y2 ** 2
    J[:, 1, 3] = k * y1 ** 2 * y2
    J[:, 1, 4] = -k * y1 ** 2 * x2
    return J


def hallert_cofactors(x1_mm, y1_mm, x2_mm, y2_mm, image_base_mm) -> np.ndarray:
    """Cofactors of the pair-frame image coordinates, Hallert's (19)-(24).

    Every comparator coordinate (of the point and of the two nadir points that fix
    each photo's frame) is measured independently with the same standard error
    ``mu``; the covariance is ``mu**2 * Q``.

    Parameters
    ----------
    x1_mm, y1_mm, x2_mm, y2_mm : array_like, shape (N,)
        ``x', y', x'', y''``, mm.
    image_base_mm : float or (2,) array_like
        ``b'``: the image base (distance between the nadir points in the photo), mm;
        one value for both photos or ``(b'_left, b'_right)``.

    Returns
    -------
    Q : ndarray, shape (N, 4, 4)
        Cofactor matrix of ``(x', y', x'', y'')`` (dimensionless); the left and
        right blocks are uncorrelated.
    """
    x1, y1, x2, y2 = (np.asarray(a, dtype=float).ravel() for a in (x1_mm, y1_mm, x2_mm, y2_mm))
    bl, br = np.broadcast_to(np.asarray(image_base_mm, dtype=float), (2,)) \
        if np.ndim(image_base_mm) else (float(image_base_mm),) * 2
    if bl <= 0 or br <= 0:
        raise TriangulationError(f"hallert_cofactors: image base must be positive, got {image_base_mm}")
    Q = np.zeros((len(x1), 4, 4))
    Q[:, 0, 0] = 2 * (bl ** 2 + y1 ** 2) / bl ** 2
    Q[:, 1, 1] = 2 * (bl ** 2 + x1 ** 2 - bl * x1) / bl ** 2
    Q[:, 0, 1] = Q[:, 1, 0] = -2 * x1 * y1 / bl ** 2 + y1 / bl
    Q[:, 2, 2] = 2 * (br ** 2 + y2 ** 2) / br ** 2
    Q[:, 3, 3] = 2 * (br ** 2 + x2 ** 2 + br * x2) / br ** 2
    Q[:, 2, 3] = Q[:, 3, 2] = -2 * x2 * y2 / br ** 2 - y2 / br
    return Q


def pair_covariance(x1_mm, y1_mm, x2_mm, y2_mm, base: float = 1.0, *,
                    mu_mm: float | None = None, image_base_mm=None,
                    image_cov_mm2: np.ndarray | None = None,
                    sigma_base: float = 0.0) -> np.ndarray:
    """Covariance of each intersected point's model ``x, y`` (law of propagation).

    Give either ``mu_mm`` (with ``image_base_mm``: Hallert's cofactors (19)-(24)) or
    per-point image covariances ``image_cov_mm2``.

    Parameters
    ----------
    x1_mm, y1_mm, x2_mm, y2_mm : array_like, shape (N,)
        Pair-frame image coordinates, mm.
    base : float
        Model base ``b``.
    mu_mm : float, optional
        Standard error of one measured image coordinate, mm.
    image_base_mm : float or (2,), optional
        ``b'`` (mm) for the cofactors, one value or ``(b'_left, b'_right)``;
        required with ``mu_mm``.
    image_cov_mm2 : ndarray, shape (N, 4, 4) or (N, 2, 2, 2), optional
        Covariance of ``(x', y', x'', y'')`` per point, mm^2; shape ``(N, 2, 2, 2)``
        means the left and the right 2 x 2 blocks (uncorrelated).
    sigma_base : float
        Standard error of ``b`` (model units), uncorrelated with the image errors.

    Returns
    -------
    cov : ndarray, shape (N, 2, 2)
        Covariance of ``(x, y)``, model units squared.
    """
    x1, y1, x2, y2 = (np.asarray(a, dtype=float).ravel() for a in (x1_mm, y1_mm, x2_mm, y2_mm))
    if (mu_mm is None) == (image_cov_mm2 is None):
        raise TriangulationError("pair_covariance: give exactly one of mu_mm or image_cov_mm2")
    if mu_mm is not None:
        if image_base_mm is None:
            raise TriangulationError("pair_covariance: mu_mm needs image_base_mm (b')")
        C = mu_mm ** 2 * hallert_cofactors(x1, y1, x2, y2, image_base_mm)
    else:
        C = np.asarray(image_cov_mm2, dtype=float)
        if C.shape == (len(x1), 2, 2, 2):
            C4 = np.zeros((len(x1), 4, 4))
            C4[:, :2, :2], C4[:, 2:, 2:] = C[:, 0], C[:, 1]
            C = C4
        if C.shape != (len(x1), 4, 4):
            raise TriangulationError(f"pair_covariance: image_cov_mm2 must be (N,4,4) or (N,2,2,2), got {C.shape}")
    J = pair_jacobian(x1, y1, x2, y2, base)
    cov = np.einsum("nij,njk,nlk->nil", J[:, :, 1:], C, J[:, :, 1:])
    cov += sigma_base ** 2 * np.einsum("ni,nj->nij", J[:, :, 0], J[:, :, 0])
    return cov


# ---------------------------------------------------------------- the pair model
@dataclass(frozen=True)
class PairModel:
    """Model coordinates of one pair in Hallert's base frame.

    ``xy`` has the left nadir point at ``(0, 0)`` and the right one at ``(base, 0)``
    (both included, ids ``nadir:<left>``, ``nadir:<right>``, with zero covariance:
    they define the frame). ``jacobian`` is the sparse derivative of ``xy.ravel()``
    with respect to the input's ``vertical.xy_mm.ravel()`` (all its rows), so that
    the full covariance of the model is ``J @ Sigma @ J.T`` with ``Sigma`` the
    block diagonal of ``vertical.cov_mm2``; ``cov_xy`` are its 2 x 2 diagonal blocks.
    """

    left: str
    right: str
    left_index: int
    right_index: int
    base: float                      # model units
    point_id: np.ndarray             # (N,) str
    xy: np.ndarray                   # (N, 2) model units
    cov_xy: np.ndarray               # (N, 2, 2) model units^2
    jacobian: sp.csr_matrix          # (2N, 2M) model units per mm
    image_base_mm: tuple[float, float]  # b' in the left and in the right photo
    y_parallax_mm: np.ndarray        # (N,) y' - y'' (zero for equal flying heights, no errors)
    rejected: dict = field(default_factory=dict)   # point id -> reason
    images: tuple[str, ...] = ()     # the strip's images (``vertical.images``)
    obs_cov_mm2: np.ndarray = field(default=None, repr=False)  # (M, 2, 2) the input's covariances
    plan: object = field(default=None, repr=False, compare=False)  # row indices, for re-evaluation


def observation_index(vertical: VerticalPhotoCoordinates) -> list[dict]:
    """Per image, a dict point id -> row index in ``vertical`` (duplicates raise)."""
    out: list[dict] = [dict() for _ in vertical.images]
    for row, (pid, img) in enumerate(zip(vertical.point_id, vertical.image_index)):
        d = out[int(img)]
        if pid in d:
            raise TriangulationError(
                f"point {pid!r} is observed twice in image {vertical.images[int(img)]!r}")
        d[str(pid)] = row
    return out


def _unit_direction_jac(d: np.ndarray):
    """Angle of ``d`` (N,2) and d(angle)/d(d) (N,2)."""
    r2 = (d ** 2).sum(axis=-1)
    return np.arctan2(d[..., 1], d[..., 0]), np.stack([-d[..., 1], d[..., 0]], axis=-1) / r2[..., None]


def _rot(theta: np.ndarray) -> np.ndarray:
    """Rz(-theta) as (..., 2, 2): takes photo coordinates into the pair frame."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, s], -1), np.stack([-s, c], -1)], -2)


class _PairPlan(NamedTuple):
    ids: np.ndarray        # (N,) the intersected points (not the pair's own nadirs)
    rows_l: np.ndarray     # (N,) rows in vertical, left image
    rows_r: np.ndarray     # (N,)
    o_l: int               # left own nadir row
    t_l: int               # right nadir transferred into the left image
    o_r: int
    t_r: int


def _pair_plan(vertical, index, left: int, right: int) -> _PairPlan:
    names = vertical.images
    nl, nr = NADIR_PREFIX + names[left], NADIR_PREFIX + names[right]
    il, ir = index[left], index[right]
    for img, nad, d in ((left, nl, il), (right, nr, ir)):
        if nad not in d:
            raise TriangulationError(f"image {names[img]!r} lacks its own nadir row {nad!r}")
    if nr not in il:
        raise TriangulationError(
            f"pair {names[left]!r}-{names[right]!r}: the nadir point of {names[right]!r} "
            f"({nr!r}) is not transferred into {names[left]!r}; the base direction is unknown")
    if nl not in ir:
        raise TriangulationError(
            f"pair {names[left]!r}-{names[right]!r}: the nadir point of {names[left]!r} "
            f"({nl!r}) is not transferred into {names[right]!r}; the base direction is unknown")
    common = sorted((set(il) & set(ir)) - {nl, nr})
    ids = np.array(common, dtype=str)
    return _PairPlan(ids, np.array([il[p] for p in common], dtype=int),
                     np.array([ir[p] for p in common], dtype=int),
                     il[nl], il[nr], ir[nr], ir[nl])


def _pair_frame(xy_mm: np.ndarray, plan: _PairPlan):
    """Pair-frame coordinates for a batch ``xy_mm`` (..., M, 2) of observations.

    Returns ``(p1, p2, th_l, th_r, v, w, d, e)``: ``p1, p2`` (..., N, 2) in the
    pair frame, the frame angles, and the reduced vectors (for the Jacobian).
    """
    oL, tL = xy_mm[..., plan.o_l, :], xy_mm[..., plan.t_l, :]
    oR, tR = xy_mm[..., plan.o_r, :], xy_mm[..., plan.t_r, :]
    d = tL - oL                     # left photo: towards the right nadir point
    e = oR - tR                     # right photo: from the left nadir point onwards
    th_l = np.arctan2(d[..., 1], d[..., 0])
    th_r = np.arctan2(e[..., 1], e[..., 0])
    v = xy_mm[..., plan.rows_l, :] - oL[..., None, :]
    w = xy_mm[..., plan.rows_r, :] - oR[..., None, :]
    p1 = np.einsum("...ij,...nj->...ni", _rot(th_l), v)
    p2 = np.einsum("...ij,...nj->...ni", _rot(th_r), w)
    return p1, p2, th_l, th_r, v, w, d, e


def pair_xy_batch(xy_mm: np.ndarray, plan: _PairPlan, base: float) -> np.ndarray:
    """Model xy (..., N, 2) of the plan's points for a batch of observations."""
    p1, p2, *_ = _pair_frame(xy_mm, plan)
    D = p1[..., 0] * p2[..., 1] - p1[..., 1] * p2[..., 0]
    return np.stack([base * p1[..., 0] * p2[..., 1] / D, base * p1[..., 1] * p2[..., 1] / D], -1)


def triangulate_pair(vertical: VerticalPhotoCoordinates, left: int, right: int,
                     base: float = 1.0,
                     min_angle_deg: float = MIN_INTERSECTION_ANGLE_DEG,
                     index: list[dict] | None = None) -> PairModel:
    """Radial intersection of all points common to two photos, with full covariances.

    Each photo's vertical-photo coordinates are reduced to its own nadir row and
    turned into Hallert's pair frame by the direction to the other nadir point (the
    ``nadir:<other>`` row); the errors of all four nadir rows enter the covariance,
    so the uncertainty of the base direction is carried.

    Parameters
    ----------
    vertical : VerticalPhotoCoordinates
        All observations of the strip (mm, with 2 x 2 covariances in mm^2).
    left, right : int
        Image indices of the pair.
    base : float
        Model base ``b`` (model units).
    min_angle_deg : float
        See :func:`intersect_pair`; flagged points go to ``rejected``.
    index : list of dict, optional
        :func:`observation_index` of ``vertical`` (pass it when triangulating many
        pairs of one strip, to build it once).

    Returns
    -------
    PairModel

    Raises
    ------
    TriangulationError
        When a nadir row is missing, or the pair has no intersectable common point.
    """
    names = vertical.images
    if left == right or not (0 <= left < len(names) and 0 <= right < len(names)):
        raise TriangulationError(f"triangulate_pair: bad image indices {left}, {right}")
    if index is None:
        index = observation_index(vertical)
    plan = _pair_plan(vertical, index, left, right)
    pairname = f"{names[left]!r}-{names[right]!r}"
    xy_mm = np.asarray(vertical.xy_mm, dtype=float)
    if len(plan.ids) == 0:
        raise TriangulationError(f"pair {pairname}: no common points besides the nadir points")
    p1, p2, th_l, th_r, v, w, d, e = _pair_frame(xy_mm, plan)
    bl, br = float(np.hypot(*d)), float(np.hypot(*e))
    if bl <= 1e-9 or br <= 1e-9:
        raise TriangulationError(f"pair {pairname}: the nadir points coincide in the photos (zero image base)")
    inter = intersect_pair(p1[:, 0], p1[:, 1], p2[:, 0], p2[:, 1], base, min_angle_deg)
    ok = inter.ok
    rejected = {str(p): str(r) for p, r, k in zip(plan.ids, inter.reason, ok) if not k}
    if not ok.any():
        raise TriangulationError(f"pair {pairname}: none of the {len(ok)} common points can be "
                                 f"intersected ({next(iter(rejected.values()))})")
    plan = plan._replace(ids=plan.ids[ok], rows_l=plan.rows_l[ok], rows_r=plan.rows_r[ok])
    p1, p2, v, w = p1[ok], p2[ok], v[ok], w[ok]
    n = len(plan.ids)
    Jint = pair_jacobian(p1[:, 0], p1[:, 1], p2[:, 0], p2[:, 1], base)[:, :, 1:]  # (n,2,4)
    J1, J2 = Jint[:, :, :2], Jint[:, :, 2:]                                     # d xy / d p1, d p2
    Rl, Rr = _rot(th_l), _rot(th_r)
    _, g_l = _unit_direction_jac(d)            # d th_l / d d
    _, g_r = _unit_direction_jac(e)
    dp1_dth = np.stack([p1[:, 1], -p1[:, 0]], -1)   # d(Rz(-th) v)/d th
    dp2_dth = np.stack([p2[:, 1], -p2[:, 0]], -1)
    A_pt_l = J1 @ Rl                                            # d xy / d (point row, left)
    A_tl = np.einsum("nij,nj,k->nik", J1, dp1_dth, g_l)         # d xy / d t_l
    A_pt_r = J2 @ Rr
    A_e = np.einsum("nij,nj,k->nik", J2, dp2_dth, g_r)          # d xy / d e (e = oR - tR)
    blocks = [(plan.rows_l, A_pt_l),
              (np.full(n, plan.o_l), -A_pt_l - A_tl),
              (np.full(n, plan.t_l), A_tl),
              (plan.rows_r, A_pt_r),
              (np.full(n, plan.o_r), -A_pt_r + A_e),
              (np.full(n, plan.t_r), -A_e)]
    M = len(xy_mm)
    J = _assemble_jacobian(n, 2 * M, blocks)
    # The pair's own nadir points: exact by definition of the frame.
    ids = np.concatenate([[NADIR_PREFIX + names[left], NADIR_PREFIX + names[right]], plan.ids])
    xy = np.vstack([[[0.0, 0.0], [base, 0.0]], np.column_stack([inter.x[ok], inter.y[ok]])])
    J = sp.vstack([sp.csr_matrix((4, 2 * M)), J]).tocsr()
    # each point's six rows are distinct rows of the input: its covariance is a sum
    C_obs = np.asarray(vertical.cov_mm2, dtype=float)
    cov = np.zeros((n + 2, 2, 2))
    for rows, Ab in blocks:
        cov[2:] += np.einsum("nij,njk,nlk->nil", Ab, C_obs[rows], Ab)
    return PairModel(names[left], names[right], int(left), int(right), float(base), ids, xy, cov, J,
                     (bl, br), np.concatenate([[0.0, 0.0], p1[:, 1] - p2[:, 1]]), rejected,
                     tuple(names), np.asarray(vertical.cov_mm2, dtype=float), plan)


def _assemble_jacobian(n: int, ncols: int, blocks) -> sp.csr_matrix:
    """Sparse (2n, ncols) from blocks (obs rows (n,), d xy / d obs (n,2,2))."""
    rr, cc, vv = [], [], []
    base_rows = 2 * np.arange(n)
    for rows, A in blocks:
        for i in range(2):
            for j in range(2):
                rr.append(base_rows + i)
                cc.append(2 * rows + j)
                vv.append(A[:, i, j])
    return sp.csr_matrix((np.concatenate(vv), (np.concatenate(rr), np.concatenate(cc))),
                         shape=(2 * n, ncols))


def block_covariance(J: sp.spmatrix, cov_mm2: np.ndarray) -> np.ndarray:
    """2 x 2 diagonal blocks of ``J Sigma J^T``, ``Sigma`` = block diag of ``cov_mm2``.

    Parameters
    ----------
    J : sparse matrix, shape (2P, 2M)
    cov_mm2 : ndarray, shape (M, 2, 2)

    Returns
    -------
    ndarray, shape (P, 2, 2)
    """
    return point_covariance_blocks(J, observation_covariance(cov_mm2))


def point_covariance_blocks(J, S) -> np.ndarray:
    """The 2 x 2 diagonal blocks of ``J S J^T`` (one per point), without forming it.

    ``J`` is (2P, 2M) sparse, ``S`` the (2M, 2M) sparse covariance of the
    observations; returns shape (P, 2, 2).
    """
    JS = (J @ S).tocsr()
    J = sp.csr_matrix(J)
    c00 = np.asarray(JS[0::2].multiply(J[0::2]).sum(axis=1)).ravel()
    c11 = np.asarray(JS[1::2].multiply(J[1::2]).sum(axis=1)).ravel()
    c01 = np.asarray(JS[0::2].multiply(J[1::2]).sum(axis=1)).ravel()
    return np.stack([np.stack([c00, c01], -1), np.stack([c01, c11], -1)], -2)


def observation_covariance(cov_mm2: np.ndarray) -> sp.csr_matrix:
    """Block-diagonal sparse (2M, 2M) covariance of all observation coordinates."""
    return block_diagonal(cov_mm2)
