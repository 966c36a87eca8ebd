"""Stage 3: y-parallaxes, relative orientation of each pair, and the tilts of the strip.

The digital stand-in for the mirror stereoscope and the parallax bar.

Conventions. Photo coordinates are ideal millimetres about the principal point
(:func:`pipeline.stages.photo.photo_coordinates`); the camera-frame ray of a point is
``v = (x, y, -f)``. A photo rotation takes camera-frame vectors into the ground
(or model) frame, ``R = Rx(omega) Ry(phi) Rz(kappa)`` (the contract's convention).

Relative orientation (:func:`relative_orientation`) is *dependent*: the left photo
stays fixed, the right photo gets a rotation ``R_rel`` (right camera frame into the
left camera frame, ``R_rel = Rx(omega) Ry(phi) Rz(kappa)``) and a base direction
``b = B0 (1, by, bz) / |.|`` in the left camera frame, with ``B0`` the horizontal
frame of the approximate base (x along the flight in the left photo, z the left
photo's z axis). The coplanarity condition ``b . (v' x R_rel v'') = 0`` is written as
the y-parallax of the normal-case images: both rays are turned into the base frame
``B = [b, e_y, e_z]`` (``e_z`` the left z axis made perpendicular to ``b``) and
``p_y = y'_n - y''_n`` with ``y_n = -f q_y / q_z``, which is zero exactly when the
rays are coplanar with the base. It is adjusted by weighted least squares (each
point's weight from the propagated covariance of its four image coordinates),
iterated from near-vertical starting values.

Strip (:func:`orient_strip`): the relative orientations are chained, the scale
carried through the triple overlaps, the points forward-intersected into a 3D strip
model, the model levelled by a 3D similarity to height control (>= 3 points) or on
the best-fitting plane of the terrain, and finally all rotations and centres are
refined together in one bundle adjustment of the strip whose covariance gives the
standard errors of every phi, omega and kappa.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import scipy.sparse as sp

from pipeline import lsq
from pipeline.geometry import (block_diagonal, fit_similarity_3d, fit_transform, rot_x, rot_y, rot_z,
                               rotation_angles, rotation_matrix)
from pipeline.types import (DEFAULT_CONTROL_SIGMA_M, ControlPoint, PhotoCoordinates, PhotoOrientation, control_sigma,
                            RelativeOrientation, StripOrientation)

__all__ = ["relative_orientation", "orient_strip", "orient_block", "y_parallax_mm",
           "RO_PARAMETERS", "focal_check", "FOCAL_TOLERANCE_REL", "FOCAL_K_SIGMA"]

RO_PARAMETERS = ("by", "bz", "omega", "phi", "kappa")
"""Parameters of the dependent relative orientation (see the module docstring)."""

_REJECT_K = 4.0      # blunder threshold, in robust standard deviations of the normalised y-parallax
_HUBER_K = 2.0       # Huber's constant for the robust iterations
_MIN_CONTROL_SPREAD = 0.05  # control nearer to a line than this cannot level the strip
# A relative orientation whose inliers scatter more than this many times their own
# standard errors does not fit its tie points (most of the matches wrong, the robust
# step broken down): good pairs, rendered and real, give 0.5-1.
RO_MAX_SIGMA0 = 20.0
FOCAL_TOLERANCE_REL = 0.005
"""A focal length (principal distance) off by more than this fraction is named
(:func:`focal_check`): on the rendered 1:10,000 strips 1 % moves the levelled phi and
omega by 2.6-2.7e-4 rad (10 of their standard errors) and the heights by about 1 % of
the relief, so 0.5 % is about the 1.2e-4 rad the tilts are asked to keep
(docs/parallax.md, "A wrong focal length")."""
FOCAL_K_SIGMA = 3.0
"""... and by more than this many of its standard errors (both must hold)."""
_FOCAL_P = 0.0027
"""Where the free focal lengths do not settle: the chance (two-sided 3 sigma) that the
sum of squares falls by more than the chi-square quantile for the unknowns freed."""
FOCAL_TIE_CELLS = 4
FOCAL_TIE_SYSTEMATIC_PX = 0.007
"""The matched tie points' errors are alike over areas of a photo: averaged in cells
of a quarter of the format a side (``FOCAL_TIE_CELLS``), they exceed what their noise
gives by 0.0064 / 0.0074 px RMS (x / y) on the rendered 3 x 4 block (1,400 px) and
0.0081 / 0.0064 on the 2 x 3 block (800 px), against truth (scripts/focal_check_ties.py
--cells-only). The focal
check's standard error allows for such an error in every cell, independent from cell
to cell (:func:`_tie_systematic_sd`): without it the right camera of the 3 x 4 block
read +0.47 % at 1.8 sigma in every strip, a false alarm with a little more control
(docs/parallax.md, "The tie points' systematic errors")."""
TERRAIN_SLOPE_SIGMA_RAD = 0.015
"""Without height control the strip is levelled on the terrain's best-fitting plane:
the assumed standard deviation of that plane's true slope (about X and about Y,
0.86 degrees), the uncertainty of the vertical common to all photos."""


# ================================================================ one pair
def _pair_rows(coords: PhotoCoordinates, left: int, right: int):
    ml = np.flatnonzero(coords.image_index == left)
    mr = np.flatnonzero(coords.image_index == right)
    ids, il, ir = np.intersect1d(coords.point_id[ml], coords.point_id[mr], return_indices=True)
    return ids, ml[il], mr[ir]


def _base_frame(b: np.ndarray) -> np.ndarray:
    """Columns ``[b, e_y, e_z]``: ``e_z`` the left z axis made perpendicular to ``b``."""
    b = b / np.linalg.norm(b)
    ez = np.array([0.0, 0.0, 1.0]) - b[2] * b
    ez /= np.linalg.norm(ez)
    return np.column_stack([b, np.cross(ez, b), ez])


def _ro_model(params: np.ndarray, B0: np.ndarray):
    by, bz, w, p, k = params
    b = B0 @ np.array([1.0, by, bz])
    b /= np.linalg.norm(b)
    return rotation_matrix(w, p, k), b


def y_parallax_mm(xl: np.ndarray, xr: np.ndarray, R_rel: np.ndarray, base: np.ndarray,
                  f: float, grad: bool = False):
    """Y-parallax of the normal-case images, ``p_y = y'_n - y''_n`` (mm).

    Parameters
    ----------
    xl, xr : ndarray, shape (N, 2)
        Ideal photo coordinates in the left and right photo (mm about the principal point).
    R_rel : ndarray, shape (3, 3)
        Right camera frame into the left camera frame.
    base : ndarray, shape (3,)
        Left-to-right base direction in the left camera frame.
    f : float
        Focal length, mm.
    grad : bool
        Also return ``d p_y / d(x', y', x'', y'')``, shape (N, 4).

    Returns
    -------
    py : ndarray, shape (N,)
    """
    B = _base_frame(np.asarray(base, float))
    vl = np.column_stack([xl, np.full(len(xl), -f)])
    vr = np.column_stack([xr, np.full(len(xr), -f)])
    Ml = B.T
    Mr = B.T @ R_rel
    u = vl @ Ml.T
    w = vr @ Mr.T
    py = f * (w[:, 1] / w[:, 2] - u[:, 1] / u[:, 2])
    if not grad:
        return py
    # d(q_y/q_z)/dq = (0, 1/q_z, -q_y/q_z^2)
    gu = np.column_stack([np.zeros(len(u)), 1.0 / u[:, 2], -u[:, 1] / u[:, 2] ** 2])
    gw = np.column_stack([np.zeros(len(w)), 1.0 / w[:, 2], -w[:, 1] / w[:, 2] ** 2])
    G = np.column_stack([-f * gu @ Ml[:, 0], -f * gu @ Ml[:, 1], f * gw @ Mr[:, 0], f * gw @ Mr[:, 1]])
    return py, G


def _py_variance(G: np.ndarray, cov_l: np.ndarray, cov_r: np.ndarray) -> np.ndarray:
    gl, gr = G[:, :2], G[:, 2:]
    return (np.einsum("ni,nij,nj->n", gl, cov_l, gl) + np.einsum("ni,nij,nj->n", gr, cov_r, gr))


def _initial_values(xl: np.ndarray, xr: np.ndarray):
    """Near-vertical start: both photos vertical, the relative kappa and base from a 2D similarity.

    For vertical photos ``x'' ~ s Rz(-kappa_rel) x' + t`` and the base in the left frame
    is along ``-Rz(kappa_rel) t``. Fitted twice, the second time without the points
    that are far off the first fit (blunders, strong relief).
    """
    keep = np.ones(len(xl), bool)
    for _ in range(2):
        fit = fit_transform(xl[keep], xr[keep], "similarity", what="near-vertical start")
        sol = np.array(fit.similarity_params)
        res = np.hypot(*fit.residuals(xl, xr).T)
        mad = np.median(res[keep]) * 1.4826 + 1e-12
        keep = res < 5 * mad
        if keep.sum() < 6:
            keep = np.ones(len(xl), bool)
    kappa_rel = -float(np.arctan2(sol[1], sol[0]))
    t = sol[2:]
    bdir = -(rot_z(kappa_rel)[:2, :2] @ t)
    az = float(np.arctan2(bdir[1], bdir[0]))
    B0 = rot_z(az)
    return np.array([0.0, 0.0, 0.0, 0.0, kappa_rel]), B0


def _ro_jacobian(xl, xr, params, B0, f):
    """``p_y`` and its analytic derivatives by the five parameters (N, 5).

    With ``u = B^T v'``, ``w = B^T R v''`` and ``p_y = f (w_y / w_z - u_y / u_z)``:
    the rotation parameters change ``w`` by ``B^T dR v''``; the base parameters change
    the base frame ``B = [b, e_y, e_z]`` (``b = n / |n|``, ``n = B0 (1, by, bz)``;
    ``e_z`` the z axis made perpendicular to ``b``, ``e_y = e_z x b``) and so both.
    """
    by, bz, om, ph, ka = params
    R, b = _ro_model(params, B0)
    B = _base_frame(b)
    vl = np.column_stack([xl, np.full(len(xl), -f)])
    vr = np.column_stack([xr, np.full(len(xr), -f)]) @ R.T          # R v''
    u, w = vl @ B, vr @ B
    py = f * (w[:, 1] / w[:, 2] - u[:, 1] / u[:, 2])

    def d_ratio(q, dq):
        return (dq[:, 1] * q[:, 2] - q[:, 1] * dq[:, 2]) / q[:, 2] ** 2

    J = np.empty((len(xl), 5))
    n = B0 @ np.array([1.0, by, bz])
    nn = np.linalg.norm(n)
    ez_raw = np.array([0.0, 0.0, 1.0]) - b[2] * b
    m = np.linalg.norm(ez_raw)
    ez = ez_raw / m
    for j, dn in enumerate((B0[:, 1], B0[:, 2])):
        db = (dn - b * (b @ dn)) / nn
        dm = -db[2] * b - b[2] * db
        dez = (dm - ez * (ez @ dm)) / m
        dB = np.column_stack([db, np.cross(dez, b) + np.cross(ez, db), dez])
        J[:, j] = f * (d_ratio(w, vr @ dB) - d_ratio(u, vl @ dB))
    vr0 = np.column_stack([xr, np.full(len(xr), -f)])
    for j, dR in enumerate(_dR(om, ph, ka)):
        J[:, 2 + j] = f * d_ratio(w, vr0 @ dR.T @ B)
    return py, J


def _solve_ro(xl, xr, cl, cr, f, p0, B0, robust: bool, max_iter: int = 50):
    """Gauss-Newton on the y-parallaxes through the engine (:mod:`pipeline.lsq`),
    optionally re-weighted by :func:`pipeline.lsq.robust_sigma_factors` (normalised
    y-parallaxes beyond ``_HUBER_K`` robust standard deviations); returns the
    parameters, their cofactor matrix, the y-parallaxes, their variances and the
    iterations."""
    p = p0.copy()
    it = 0
    for it in range(1, max_iter + 1):
        R, b = _ro_model(p, B0)
        _, G = y_parallax_mm(xl, xr, R, b, f, grad=True)
        var = _py_variance(G, cl, cr)
        py, J = _ro_jacobian(xl, xr, p, B0, f)
        wgt = 1.0 / var
        if robust:
            r = py / np.sqrt(var)
            s = 1.4826 * np.median(np.abs(r)) + 1e-300
            wgt = wgt / lsq.robust_sigma_factors(r / s, _HUBER_K) ** 2
        N, rhs = lsq.normal_equations(sp.csr_matrix(J), wgt, -py)
        try:
            step = lsq.solve_reduced(N, rhs, 5, 3).dx_groups
        except lsq.SingularSystem:
            raise np.linalg.LinAlgError("singular relative orientation") from None
        p = p + step
        if np.max(np.abs(step)) < 1e-12:
            break
    R, b = _ro_model(p, B0)
    py, G = y_parallax_mm(xl, xr, R, b, f, grad=True)
    var = _py_variance(G, cl, cr)
    _, J = _ro_jacobian(xl, xr, p, B0, f)
    N, rhs = lsq.normal_equations(sp.csr_matrix(J), 1.0 / var, -py)
    try:
        Q = lsq.solve_reduced(N, rhs, 5, 3, want_q=True).Qss
    except lsq.SingularSystem:
        raise np.linalg.LinAlgError("singular relative orientation") from None
    return p, Q, py, var, it


def _robust_ro(xl, xr, cl, cr, f, p0, B0, left_name, right_name):
    """Huber-weighted start, then hard rejection and a plain weighted solution, until stable."""
    p, _, py, var, it_total = _solve_ro(xl, xr, cl, cr, f, p0, B0, robust=True)
    inl = np.ones(len(xl), bool)
    for _ in range(6):
        r = py / np.sqrt(var)
        s = 1.4826 * np.median(np.abs(r[inl]))
        new = np.abs(r) <= _REJECT_K * max(s, 1e-300)
        if inl.sum() and np.array_equal(new, inl) and _ > 0:
            break
        inl = new
        if inl.sum() < 12:
            raise ValueError(f"relative_orientation: {left_name} / {right_name}: the robust "
                             f"step left only {inl.sum()} points")
        p, Q, py_i, var_i, it = _solve_ro(xl[inl], xr[inl], cl[inl], cr[inl], f, p, B0,
                                          robust=False)
        it_total += it
        R, b = _ro_model(p, B0)
        py, G = y_parallax_mm(xl, xr, R, b, f, grad=True)
        var = _py_variance(G, cl, cr)
    return p, Q, py, var, inl, it_total


def relative_orientation(coords: PhotoCoordinates, left: int, right: int, *,
                         debug_dir: Path | None = None) -> RelativeOrientation:
    """Dependent relative orientation of photo ``right`` to photo ``left`` from y-parallaxes.

    Parameters
    ----------
    coords : PhotoCoordinates
        Ideal photo coordinates of all observations of the strip.
    left, right : int
        Indices into ``coords.images``.
    debug_dir : Path, optional
        Where to draw the y-parallax fields before and after, and the residuals.

    Returns
    -------
    RelativeOrientation
        ``rotation`` (right camera frame to left), ``base_unit`` (left camera frame),
        the parameters :data:`RO_PARAMETERS` with their covariance (``sigma0^2 N^-1``),
        the y-parallax of every common point before (photos as vertical, each turned
        so that x is along the base) and after (residual), the inlier flags of the
        robust blunder removal, and in ``von_gruber`` the classical six-point
        solution from the points nearest the standard positions.

    Raises
    ------
    ValueError
        With fewer than 12 common points, when the adjustment does not converge, or
        when its sigma0 exceeds :data:`RO_MAX_SIGMA0` (the tie points fit no orientation).
    """
    f = coords.focal_of(left)
    names = coords.images
    ids, il, ir = _pair_rows(coords, left, right)
    if len(ids) < 12:
        raise ValueError(f"relative_orientation: {names[left]} / {names[right]} share only "
                         f"{len(ids)} points (at least 12 are needed)")
    xl, xr = coords.xy_mm[il], coords.xy_mm[ir]
    cl, cr = coords.cov_mm2[il], coords.cov_mm2[ir]
    if coords.focal_of(right) != f:
        # photos of two cameras: the right photo's points scaled to the left's focal length
        # are the same rays (x'', y'', -f'') ~ (x'' f / f'', y'' f / f'', -f), so the
        # orientation is solved at one focal length (its y-parallaxes are the left's)
        k = f / coords.focal_of(right)
        xr, cr = k * xr, k * k * cr
    det = np.minimum(np.linalg.det(cl), np.linalg.det(cr))
    if np.any(~(det > 0)):
        i = int(np.flatnonzero(~(det > 0))[0])
        raise ValueError(f"relative_orientation: {names[left]} / {names[right]}: the covariance of "
                         f"point {ids[i]!r} is not positive definite")
    p0, B0 = _initial_values(xl, xr)
    R0, b0 = _ro_model(p0, B0)
    py_before = y_parallax_mm(xl, xr, R0, b0, f)

    try:
        p, Q, py, var, inl, it_total = _robust_ro(xl, xr, cl, cr, f, p0, B0, names[left], names[right])
    except np.linalg.LinAlgError:
        raise ValueError(f"relative_orientation: {names[left]} / {names[right]}: the normal equations "
                         "are singular (are the tie points all on a line?)") from None
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(py))):
        raise ValueError(f"relative_orientation: {names[left]} / {names[right]} did not converge")
    n_in = int(inl.sum())
    vtpv = float(np.sum(py[inl] ** 2 / var[inl]))
    sigma0 = float(np.sqrt(vtpv / (n_in - 5)))
    if not sigma0 <= RO_MAX_SIGMA0:
        raise ValueError(f"relative_orientation: {names[left]} / {names[right]}: the tie points do not "
                         f"fit one relative orientation (sigma0 {sigma0:.1f} > {RO_MAX_SIGMA0:g}, residual "
                         f"y-parallax {np.sqrt(np.mean(py[inl] ** 2)):.3g} mm RMS over {n_in} points): "
                         "are most of the pair's matches wrong?")
    cov = sigma0 ** 2 * Q
    R, b = _ro_model(p, B0)
    vg = _von_gruber(ids[inl], xl[inl], xr[inl], f, B0, p0, coords.format_mm, R)
    ro = RelativeOrientation(
        left=names[left], right=names[right], rotation=R, base_unit=b,
        parameters=RO_PARAMETERS, values=p, covariance=cov, sigma0=sigma0,
        point_id=ids, y_parallax_before_um=1e3 * py_before, y_parallax_after_um=1e3 * py,
        inlier=inl, y_parallax_rms_um=float(1e3 * np.sqrt(np.mean(py[inl] ** 2))),
        iterations=it_total, von_gruber=vg)
    if debug_dir is not None:
        _draw_pair(ro, xl, f, B0, vg, coords.format_mm, Path(debug_dir))
    return ro


def relative_rotation_sigma_rad(ro: RelativeOrientation) -> np.ndarray:
    """Standard errors of the relative omega, phi, kappa (rad)."""
    return np.sqrt(np.diag(ro.covariance)[2:5])


# ---------------------------------------------------------------- von Gruber
def _von_gruber(ids, xl, xr, f, B0, p0, format_mm, R_rig):
    """The classical six-point solution, for the cross-check.

    In the base frame of the near-vertical start the linearised y-parallax of the
    dependent orientation (right photo: by, bz, omega, phi, kappa about the base
    frame's axes) is ``p_y = by px + bz y px / f + omega (f + y^2 / f) - phi x'' y / f
    + kappa x''`` (``px = x' - x''``). It is solved from the six points nearest the
    standard positions (both principal points and +-d across the base from them),
    and repeated with the y-parallaxes left over, as was done with the parallax bar.
    """
    u = np.column_stack([xl, np.full(len(xl), -f)]) @ B0          # base-frame rays, left
    R0, _ = _ro_model(p0, B0)
    bl = B0.T @ R0
    u2 = np.column_stack([xr, np.full(len(xr), -f)]) @ bl.T
    xb = -f * u[:, :2] / u[:, 2:3]
    xb2 = -f * u2[:, :2] / u2[:, 2:3]
    px_mm = xb[:, 0] - xb2[:, 0]
    b_img = float(np.median(px_mm))
    d = min(b_img, 0.4 * float(np.min(format_mm)))
    std = np.array([[0, 0], [0, d], [0, -d], [b_img, 0], [b_img, d], [b_img, -d]])
    sel, dist = [], []
    for s in std:
        dd = np.hypot(*(xb - s).T)
        dd[sel] = np.inf
        j = int(np.argmin(dd))
        sel.append(j)
        dist.append(float(dd[j]))
    sel = np.array(sel)
    dtheta = np.zeros(3)
    dby = dbz = 0.0
    for _ in range(30):
        dR = rotation_matrix(*dtheta)
        b = np.array([1.0, dby, dbz])
        w = np.column_stack([xb2[sel], np.full(6, -f)]) @ dR.T
        # y-parallax with the current solution, measured in the normal-case images
        py = y_parallax_mm(xb[sel], (-f * w[:, :2] / w[:, 2:3]), np.eye(3), b, f)
        x2, y, px = xb2[sel, 0], xb[sel, 1], px_mm[sel]
        A = np.column_stack([px, y * px / f, f + y ** 2 / f, -x2 * y / f, x2])
        sol = np.linalg.lstsq(A, py, rcond=None)[0]
        dby, dbz = dby + sol[0], dbz + sol[1]
        dtheta = dtheta + sol[2:]
        if np.max(np.abs(sol)) < 1e-12:
            break
    R_vg = B0 @ rotation_matrix(*dtheta) @ B0.T @ R0
    dR = R_vg.T @ R_rig
    diff = float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
    return {"difference_to_least_squares_rad": diff,
            "omega_rad": float(dtheta[0]), "phi_rad": float(dtheta[1]), "kappa_rad": float(dtheta[2]),
            "by": float(dby), "bz": float(dbz),
            "max_residual_um": float(1e3 * np.max(np.abs(py))),
            "frame": "base frame of the near-vertical start (x along the base in the left photo)",
            "point_id": [str(i) for i in ids[sel]],
            "distance_to_standard_mm": [round(v, 3) for v in dist],
            "y_parallax_um": [round(float(v), 3) for v in
                              1e3 * y_parallax_mm(xb[sel], xb2[sel], np.eye(3), np.array([1.0, 0, 0]), f)],
            "standard_positions_mm": std.round(3).tolist(),
            "rotation": R_vg.tolist()}


# ---------------------------------------------------------------- drawing
def _draw_pair(ro, xl, f, B0, vg, format_mm, out_dir: Path) -> None:
    import cv2

    from pipeline.debug import save_png  # the project's PNG level, written atomically

    out_dir.mkdir(parents=True, exist_ok=True)
    size, pad = 700, 30
    half = 0.5 * float(np.max(format_mm))
    scale = (size / 2 - pad) / half
    stem = f"{Path(ro.left.replace('/', '_')).stem}_{Path(ro.right.replace('/', '_')).stem}"
    panels = []
    vmax = float(np.percentile(np.abs(ro.y_parallax_before_um), 98)) + 1e-9
    rmax = float(np.percentile(np.abs(ro.y_parallax_after_um[ro.inlier]), 98)) + 1e-9
    for title, vals, lim in (("y-parallax before (photos vertical)", ro.y_parallax_before_um, vmax),
                             ("y-parallax after (same scale)", ro.y_parallax_after_um, vmax),
                             ("residual y-parallax (own scale)", ro.y_parallax_after_um, rmax)):
        img = np.full((size, size, 3), 255, np.uint8)
        t = np.clip(vals / lim, -1, 1)
        # diverging colours: blue negative, red positive; arrows along y in the left photo
        for (x, y), tt, inl in zip(xl, t, ro.inlier):
            c = (int(255 * (1 - max(tt, 0))), int(255 * (1 - abs(tt))), int(255 * (1 + min(tt, 0))))
            p0 = (int(size / 2 + x * scale), int(size / 2 - y * scale))
            p1 = (p0[0], int(p0[1] - 25 * tt))
            if inl:
                cv2.line(img, p0, p1, c, 1)
                cv2.circle(img, p0, 1, (150, 150, 150), -1)
            else:
                cv2.drawMarker(img, p0, (0, 0, 0), cv2.MARKER_TILTED_CROSS, 7, 1)
        for pid in vg.get("point_id", []):
            j = int(np.flatnonzero(ro.point_id == pid)[0])
            x, y = xl[j]
            cv2.circle(img, (int(size / 2 + x * scale), int(size / 2 - y * scale)), 8, (0, 140, 0), 2)
        cv2.putText(img, title, (10, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        cv2.putText(img, f"{ro.left} / {ro.right}: colour/arrow full scale {lim:.1f} um",
                    (10, 36), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        if title.startswith("residual"):
            cv2.putText(img, f"RMS {ro.y_parallax_rms_um:.2f} um, sigma0 {ro.sigma0:.2f}, "
                        f"rejected {int((~ro.inlier).sum())}", (10, size - 12),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.45, (0, 0, 0), 1)
        panels.append(img)
    save_png(out_dir / f"parallax_{stem}.png", np.hstack(panels))
    # residual histogram, normalised
    hist = np.full((300, 500, 3), 255, np.uint8)
    r = ro.y_parallax_after_um[ro.inlier]
    h, edges = np.histogram(r, bins=50)
    for i, c in enumerate(h):
        hh = int(270 * c / max(h.max(), 1))
        cv2.rectangle(hist, (i * 10, 290 - hh), (i * 10 + 8, 290), (120, 80, 0), -1)
    cv2.putText(hist, f"residual y-parallax {edges[0]:.1f} .. {edges[-1]:.1f} um", (10, 18),
                cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    save_png(out_dir / f"residuals_{stem}.png", hist)


# ================================================================ the strip
def _intersect(centers: np.ndarray, dirs: np.ndarray, groups: np.ndarray, n_groups: int):
    """Least-squares intersection of rays ``centers + s dirs`` grouped by point index."""
    d = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    P = np.eye(3)[None] - d[:, :, None] * d[:, None, :]
    A = np.zeros((n_groups, 3, 3))
    rhs = np.zeros((n_groups, 3))
    np.add.at(A, groups, P)
    np.add.at(rhs, groups, np.einsum("nij,nj->ni", P, centers))
    return np.linalg.solve(A + 1e-12 * np.eye(3), rhs[:, :, None])[:, :, 0]


def _rays(coords: PhotoCoordinates, rows: np.ndarray, R: np.ndarray) -> np.ndarray:
    v = np.column_stack([coords.xy_mm[rows], -coords.row_focal_mm(rows)])
    return v @ R.T


def orient_strip(coords: PhotoCoordinates, ros: list[RelativeOrientation],
                 control: list[ControlPoint], *, control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
                 debug_dir: Path | None = None) -> StripOrientation:
    """Absolute tilts of every photo of the strip.

    Parameters
    ----------
    coords : PhotoCoordinates
        Ideal photo coordinates of all observations (tie points and control/check points).
    ros : list of RelativeOrientation
        One per consecutive pair, in strip order (``images[k]`` / ``images[k+1]``).
    control : list of ControlPoint
        Control and check points; only ``role == 'control'`` points with a height
        and measured in at least two photos level the strip.
    control_sigma_m : float
        Standard error of each control coordinate (X, Y, Z), metres, in the joint
        adjustment (0 holds them exact). The contract gives none; the default is
        the radial core's default for X and Y.
    debug_dir : Path, optional
        Where to draw the strip model and the residuals of the final adjustment.

    Returns
    -------
    StripOrientation
        ``photos`` with omega, phi, kappa and their standard errors (from the
        covariance of the final joint adjustment), ``levelling`` ('control' or
        'terrain-plane') and ``notes`` saying what was done.

    Raises
    ------
    ValueError
        When the relative orientations do not match the strip, or a triple overlap
        has too few points to carry the scale.
    """
    images = coords.images
    n = len(images)
    if len(ros) != n - 1:
        raise ValueError(f"orient_strip: {n} images need {n - 1} relative orientations, got {len(ros)}")
    for k, ro in enumerate(ros):
        if (ro.left, ro.right) != (images[k], images[k + 1]):
            raise ValueError(f"orient_strip: relative orientation {k} is {ro.left}/{ro.right}, "
                             f"expected {images[k]}/{images[k + 1]}")
    return _orient(coords, ros, control, control_sigma_m, debug_dir, _chain, "orient_strip")


def orient_block(coords: PhotoCoordinates, ros: list[RelativeOrientation],
                 control: list[ControlPoint], *, control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
                 debug_dir: Path | None = None) -> StripOrientation:
    """Absolute tilts of every photo of a block: :func:`orient_strip` for any connected
    set of overlapping pairs (forward and side lap, strips flown either way).

    ``ros`` holds one relative orientation per overlapping pair, in any order
    (``left``/``right`` name images of ``coords.images``). The photos are placed
    along a spanning tree of the pairs (in the order of ``ros``, from the first
    image): each new photo from the relative orientation that joins it to a photo
    already placed, its base length from the points it shares with the placed photos
    (:func:`_graph_scale`). The model is levelled and adjusted as one bundle of the
    whole block, exactly as a strip (:func:`orient_strip`): one least-squares
    solution of all the pairs' tie points through :mod:`pipeline.lsq`.

    Raises
    ------
    ValueError
        When a relative orientation names an image not in ``coords``, the pairs do
        not connect every photo, or a photo shares too few points to carry the scale.
    """
    return _orient(coords, ros, control, control_sigma_m, debug_dir, _chain_graph, "orient_block")


def _orient(coords, ros, control, control_sigma_m, debug_dir, chain, who: str) -> StripOrientation:
    """Chain (``chain(coords, ros, use)``), levelling, the bundle, the terrain-plane frame;
    ``who`` (the public function) names the failures."""
    images = coords.images
    n = len(images)
    notes: list[str] = []
    use = _rows_without_blunders(coords, ros, notes)
    Rs, Cs, scales = chain(coords, ros, use)
    pid, XYZ = _strip_points(coords, use, Rs, Cs)          # the strip model by forward intersection
    levelling, Rs, Cs, XYZ, fixed = _level(pid, XYZ, Rs, Cs, control, notes)
    try:
        ba = _bundle(coords, use, Rs, Cs, pid, XYZ, fixed, free_datum=(levelling != "control"),
                     control_sigma_m=control_sigma_m, own_sigma=_own_sigmas(control, control_sigma_m))
    except np.linalg.LinAlgError:
        raise ValueError(f"{who}: the joint adjustment of {images[0]} .. {images[-1]} is "
                         "singular (a photo without enough points, or wrong tie points that diverged it?)") from None
    if not (np.all(np.isfinite(ba["R"])) and np.all(np.isfinite(ba["angle_cov"]))):
        raise ValueError(f"{who}: the joint adjustment of {images[0]} .. {images[-1]} "
                         "did not converge")
    notes.extend(ba["notes"])
    extra = {"bundle_sigma0": ba["sigma0"], "bundle_iterations": ba["iterations"],
             "bundle_rejected": ba["n_rejected"], "n_points": int(len(pid)),
             "n_observations": ba["n_obs"]}
    if fixed:      # the height control's residuals: of the levelling's similarity, after the bundle
        at = {p: i for i, p in enumerate(pid)}
        given = np.array(list(fixed.values()))
        extra["levelling_rms_m"] = np.sqrt(np.mean((XYZ[[at[p] for p in fixed]] - given) ** 2, 0)).tolist()
        extra["control_rms_m"] = np.sqrt(np.mean((ba["XYZ"][[at[p] for p in fixed]] - given) ** 2, 0)).tolist()
    extra["focal_check"] = focal_check(coords, ba, levelling, fixed)
    notes.append(extra["focal_check"]["text"])
    Rs, Cs, XYZ = ba["R"], ba["C"], ba["XYZ"]
    angle_cov = ba["angle_cov"]
    vertical_cov = np.zeros((2, 2))
    if levelling == "terrain-plane":
        Rs, Cs, XYZ, angle_cov, vertical_cov = _terrain_plane_frame(Rs, Cs, XYZ, angle_cov, notes, extra)
    photos = []
    for k in range(n):
        w, p, kap = rotation_angles(Rs[k])
        sd = np.sqrt(np.maximum(np.diag(angle_cov[k]), 0.0))
        photos.append(PhotoOrientation(image=images[k], omega_rad=w, phi_rad=p, kappa_rad=kap,
                                       sigma_omega_rad=float(sd[0]), sigma_phi_rad=float(sd[1]),
                                       sigma_kappa_rad=float(sd[2]), levelling=levelling))
    so = StripOrientation(photos=tuple(photos), levelling=levelling, notes=tuple(notes),
                          centers=Cs, rotation_covariance=angle_cov, point_id=pid,
                          points_XYZ=XYZ, sigma0=ba["sigma0"], scales=np.array(scales), extra=extra,
                          vertical_cov_rad2=vertical_cov)
    if debug_dir is not None:
        _draw_strip(so, Path(debug_dir))
    return so


def _rows_without_blunders(coords, ros, notes) -> np.ndarray:
    """The observation rows of points that no relative orientation rejected."""
    rejected = set()
    for ro in ros:
        rejected.update(ro.point_id[~ro.inlier].tolist())
    if not rejected:
        return np.ones(len(coords), bool)
    notes.append(f"{len(rejected)} points rejected as blunders in the relative orientations "
                 "are left out of the strip")
    return ~np.isin(coords.point_id, list(rejected))


def _chain(coords, ros, use):
    """Rotations and centres of the photos in the first photo's frame, the first base
    of unit length, each later base scaled through its triple overlap."""
    Rs, Cs, scales = [np.eye(3)], [np.zeros(3)], []
    for k, ro in enumerate(ros):
        b = Rs[k] @ ro.base_unit
        s = 1.0 if k == 0 else _triple_scale(coords, use, k, Rs, Cs, ro, coords.images)
        scales.append(s)
        Rs.append(Rs[k] @ ro.rotation)
        Cs.append(Cs[k] + s * b)
    return np.array(Rs), np.array(Cs), scales


def _chain_graph(coords, ros, use):
    """Rotations and centres of the photos along a spanning tree of the pairs (a block)."""
    index = {name: i for i, name in enumerate(coords.images)}
    for ro in ros:
        if ro.left not in index or ro.right not in index:
            raise ValueError(f"orient_block: relative orientation {ro.left}/{ro.right} names an image "
                             "that is not in the block")
    n = len(coords.images)
    Rs, Cs = np.full((n, 3, 3), np.nan), np.full((n, 3), np.nan)
    Rs[0], Cs[0] = np.eye(3), np.zeros(3)
    placed, scales = {0}, []
    while len(placed) < n:
        edge = next(((ro, index[ro.left], index[ro.right]) for ro in ros
                     if (index[ro.left] in placed) != (index[ro.right] in placed)), None)
        if edge is None:
            missing = [coords.images[i] for i in range(n) if i not in placed]
            raise ValueError(f"orient_block: the overlapping pairs do not join {missing} to the block")
        ro, a, b = edge
        if a in placed:          # b joins: R_b = R_a R_rel, C_b = C_a + s R_a b
            k, j, R_rel, base = a, b, ro.rotation, ro.base_unit
        else:                    # a joins from b: the inverse orientation
            k, j, R_rel, base = b, a, ro.rotation.T, -ro.rotation.T @ ro.base_unit
        s = 1.0 if len(placed) == 1 else _graph_scale(coords, use, k, j, Rs, Cs, R_rel, base, placed)
        Rs[j] = Rs[k] @ R_rel
        Cs[j] = Cs[k] + s * Rs[k] @ base
        placed.add(j)
        scales.append(s)
    return Rs, Cs, scales


def _graph_scale(coords, use, k, j, Rs, Cs, R_rel, base, placed) -> float:
    """Length of the base from placed photo ``k`` to new photo ``j`` in the model's units.

    The points that ``j`` shares with ``k`` and with at least one other placed photo
    are intersected twice: by all the placed photos that see them, and in the pair
    ``k, j`` with a unit base; the median ratio of their distances from the centre of
    ``k`` is the scale (the triple overlap of a strip, generalised).
    """
    ok = use & np.isin(coords.image_index, list(placed))
    seen_j = set(coords.point_id[use & (coords.image_index == j)].tolist())
    seen_k = set(coords.point_id[ok & (coords.image_index == k)].tolist())
    others = coords.point_id[ok & (coords.image_index != k)]
    common = np.array(sorted(seen_j & seen_k & set(others.tolist())))
    names = coords.images
    if len(common) < 3:
        raise ValueError(f"orient_block: only {len(common)} points join {names[j]} to {names[k]} and "
                         "another photo of the block; the scale cannot be carried")
    rows = np.flatnonzero(ok & np.isin(coords.point_id, common))
    grp = np.searchsorted(common, coords.point_id[rows])
    cen = Cs[coords.image_index[rows]]
    dirs = np.empty((len(rows), 3))
    for i in np.unique(coords.image_index[rows]):
        m = coords.image_index[rows] == i
        dirs[m] = _rays(coords, rows[m], Rs[i])
    Xa = _intersect(cen, dirs, grp, len(common))
    rk = np.flatnonzero(use & (coords.image_index == k) & np.isin(coords.point_id, common))
    rj = np.flatnonzero(use & (coords.image_index == j) & np.isin(coords.point_id, common))
    rk = rk[np.argsort(coords.point_id[rk], kind="stable")]
    rj = rj[np.argsort(coords.point_id[rj], kind="stable")]
    if len(rk) != len(common) or len(rj) != len(common):
        raise ValueError(f"orient_block: a point is measured twice in {names[k]} or {names[j]}")
    g2 = np.r_[np.arange(len(common)), np.arange(len(common))]
    bn = Rs[k] @ base
    Xb = _intersect(np.r_[np.repeat(Cs[k][None], len(common), 0), np.repeat((Cs[k] + bn)[None], len(common), 0)],
                    np.r_[_rays(coords, rk, Rs[k]), _rays(coords, rj, Rs[k] @ R_rel)], g2, len(common))
    ratio = np.linalg.norm(Xa - Cs[k], axis=1) / np.linalg.norm(Xb - Cs[k], axis=1)
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    if len(ratio) < 3:
        raise ValueError(f"orient_block: the scale cannot be carried from {names[k]} to {names[j]} "
                         "(degenerate common points)")
    return float(np.median(ratio))


def _level(pid, XYZ, Rs, Cs, control, notes):
    """A 3D similarity onto three or more control points with heights (not on a line),
    else the best-fitting plane of the terrain; returns the levelling, the levelled
    rotations, centres and points, and the control points held in the bundle."""
    ctrl = {c.id: c for c in control if c.role == "control" and c.Z_m is not None}
    have = [i for i, p in enumerate(pid) if p in ctrl]
    spread = _planar_spread([[ctrl[pid[i]].X_m, ctrl[pid[i]].Y_m] for i in have])
    if len(have) >= 3 and spread < _MIN_CONTROL_SPREAD:
        notes.append(f"the {len(have)} control points with heights lie nearly on a line (spread "
                     f"ratio {spread:.3f} < {_MIN_CONTROL_SPREAD}): the tilt about that line is not "
                     "fixed by them, so they are not used for the levelling")
        have = []
    if len(have) >= 3:
        src = XYZ[have]
        dst = np.array([[ctrl[pid[i]].X_m, ctrl[pid[i]].Y_m, ctrl[pid[i]].Z_m] for i in have])
        s, Rsim, t = fit_similarity_3d(src, dst)
        res = dst - (s * src @ Rsim.T + t)
        notes.append(f"levelled by a 3D similarity to {len(have)} control points with heights "
                     f"(RMS {np.sqrt(np.mean(np.sum(res ** 2, 1))):.3f} m); kappa is relative to ground X")
        return ("control", np.einsum("ij,njk->nik", Rsim, Rs), s * Cs @ Rsim.T + t, s * XYZ @ Rsim.T + t,
                {pid[i]: dst[j] for j, i in enumerate(have)})
    notes.append(f"only {len(have)} control points with heights are measured in two photos: "
                 "levelled on the best-fitting plane of the terrain (phi and omega are "
                 "relative to that plane, kappa relative to the strip's first photo)")
    Rlev = _plane_levelling(XYZ)
    return "terrain-plane", np.einsum("ij,njk->nik", Rlev, Rs), Cs @ Rlev.T, XYZ @ Rlev.T, {}


def _terrain_plane_frame(Rs, Cs, XYZ, angle_cov, notes, extra):
    """After the bundle: the terrain's plane horizontal again, the first photo's kappa
    zero, the plane's slope errors added to phi and omega, and the prior of the
    terrain's mean slope as the covariance of the vertical common to all photos."""
    Rlev = _plane_levelling(XYZ)
    Rs = np.einsum("ij,njk->nik", Rlev, Rs)
    Cs = Cs @ Rlev.T
    XYZ = XYZ @ Rlev.T
    # the turn about the vertical that gives the first photo kappa = 0 (iterated:
    # with tilts, turning about the vertical is not quite turning about the camera axis)
    Raz = np.eye(3)
    for _ in range(6):
        Raz = rot_z(-rotation_angles(Raz @ Rs[0])[2]) @ Raz
    Rs = np.einsum("ij,njk->nik", Raz, Rs)
    Cs = Cs @ Raz.T
    XYZ = XYZ @ Raz.T
    # uncertainty of the plane's slopes, taking the terrain's departures from the
    # plane as random: an honest lower bound only, the terrain is what it is
    sx, sy, rms = _plane_slope_sigma(XYZ)
    angle_cov = angle_cov.copy()
    angle_cov[:, 1, 1] += sx ** 2
    angle_cov[:, 0, 0] += sy ** 2
    notes.append(f"terrain departs from its plane by {rms:.4f} (RMS, units of the first base); "
                 f"plane slope standard errors {sx:.1e}, {sy:.1e} rad added to phi, omega; "
                 "a terrain that is not flat biases phi and omega by its mean slope: taken as "
                 f"0 +- {TERRAIN_SLOPE_SIGMA_RAD} rad about each axis, common to all photos "
                 "(not in their standard errors, which are relative to the plane)")
    extra["terrain_plane_rms"] = rms
    return Rs, Cs, XYZ, angle_cov, TERRAIN_SLOPE_SIGMA_RAD ** 2 * np.eye(2)


def _planar_spread(XY) -> float:
    """Smaller over larger singular value of the centred plan positions (0 = on a line)."""
    XY = np.asarray(XY, float).reshape(-1, 2)
    if len(XY) < 3:
        return 0.0
    sv = np.linalg.svd(XY - XY.mean(0), compute_uv=False)
    return float(sv[1] / sv[0]) if sv[0] > 0 else 0.0


def _triple_scale(coords, use, k, Rs, Cs, ro, images) -> float:
    """Length of base k (from photo k to k+1) in the units of the strip so far.

    The points seen in photos k-1, k and k+1 are intersected twice: in the strip
    (photos k-1, k) and in the new pair with a unit base; the median ratio of their
    distances from the centre of photo k is the scale.
    """
    ids = [set(coords.point_id[(coords.image_index == j) & use].tolist()) for j in (k - 1, k, k + 1)]
    triple = np.array(sorted(ids[0] & ids[1] & ids[2]))
    if len(triple) < 3:
        raise ValueError(f"orient_strip: only {len(triple)} points in the triple overlap of "
                         f"{images[k - 1]}, {images[k]}, {images[k + 1]}; the scale cannot be carried")
    def rows(j):
        m = np.flatnonzero((coords.image_index == j) & use)
        order = np.argsort(coords.point_id[m])
        srt = coords.point_id[m][order]
        return m[order[np.searchsorted(srt, triple)]]
    r0, r1, r2 = rows(k - 1), rows(k), rows(k + 1)
    grp = np.r_[np.arange(len(triple)), np.arange(len(triple))]
    Xa = _intersect(np.r_[np.repeat(Cs[k - 1][None], len(triple), 0), np.repeat(Cs[k][None], len(triple), 0)],
                    np.r_[_rays(coords, r0, Rs[k - 1]), _rays(coords, r1, Rs[k])], grp, len(triple))
    Rn = Rs[k] @ ro.rotation
    bn = Rs[k] @ ro.base_unit
    Xb = _intersect(np.r_[np.repeat(Cs[k][None], len(triple), 0), np.repeat((Cs[k] + bn)[None], len(triple), 0)],
                    np.r_[_rays(coords, r1, Rs[k]), _rays(coords, r2, Rn)], grp, len(triple))
    ratio = np.linalg.norm(Xa - Cs[k], axis=1) / np.linalg.norm(Xb - Cs[k], axis=1)
    ratio = ratio[np.isfinite(ratio) & (ratio > 0)]
    if len(ratio) < 3:
        raise ValueError(f"orient_strip: the scale cannot be carried through {images[k - 1]}, "
                         f"{images[k]}, {images[k + 1]} (degenerate triple-overlap points)")
    return float(np.median(ratio))


def _strip_points(coords, use, Rs, Cs):
    rows = np.flatnonzero(use)
    pid_all = coords.point_id[rows]
    uniq, inv, counts = np.unique(pid_all, return_inverse=True, return_counts=True)
    keep = counts[inv] >= 2
    rows, inv = rows[keep], inv[keep]
    uniq2, inv2 = np.unique(uniq[inv], return_inverse=True)
    dirs = np.empty((len(rows), 3))
    cen = np.empty((len(rows), 3))
    for k in range(len(Rs)):
        m = coords.image_index[rows] == k
        dirs[m] = _rays(coords, rows[m], Rs[k])
        cen[m] = Cs[k]
    return uniq2, _intersect(cen, dirs, inv2, len(uniq2))


def _plane_levelling(XYZ: np.ndarray) -> np.ndarray:
    """The smallest rotation that makes the best-fitting plane of ``XYZ`` horizontal."""
    c = XYZ - XYZ.mean(0)
    nrm = np.linalg.svd(c, full_matrices=False)[2][2]
    if nrm[2] < 0:
        nrm = -nrm
    z = np.array([0.0, 0.0, 1.0])
    ax = np.cross(nrm, z)
    s = np.linalg.norm(ax)
    if s < 1e-15:
        return np.eye(3)
    ax /= s
    ang = np.arctan2(s, nrm @ z)
    K = np.array([[0, -ax[2], ax[1]], [ax[2], 0, -ax[0]], [-ax[1], ax[0], 0]])
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def _plane_slope_sigma(XYZ: np.ndarray):
    A = np.column_stack([np.ones(len(XYZ)), XYZ[:, 0] - XYZ[:, 0].mean(), XYZ[:, 1] - XYZ[:, 1].mean()])
    sol, *_ = np.linalg.lstsq(A, XYZ[:, 2], rcond=None)
    res = XYZ[:, 2] - A @ sol
    s2 = float(res @ res / max(len(XYZ) - 3, 1))
    Q = np.linalg.inv(A.T @ A)
    return float(np.sqrt(s2 * Q[1, 1])), float(np.sqrt(s2 * Q[2, 2])), float(np.sqrt(s2))


# ---------------------------------------------------------------- bundle adjustment
def _dR(w, p, k):
    """Derivatives of ``Rx(w) Ry(p) Rz(k)`` by w, p, k."""
    def d(a, axis):
        c, s = np.cos(a), np.sin(a)
        if axis == 0:
            return np.array([[0.0, 0, 0], [0, -s, -c], [0, c, -s]])
        if axis == 1:
            return np.array([[-s, 0, c], [0, 0, 0], [-c, 0, -s]])
        return np.array([[-s, -c, 0], [c, -s, 0], [0, 0, 0.0]])
    return (d(w, 0) @ rot_y(p) @ rot_z(k), rot_x(w) @ d(p, 1) @ rot_z(k), rot_x(w) @ rot_y(p) @ d(k, 2))


def _own_sigmas(control, control_sigma_m) -> dict:
    """Standard errors (X, Y, Z) of the control points that have their own
    (automatic control from a modern reference), by id."""
    return {c.id: (control_sigma(c, control_sigma_m),) * 2 + (control_sigma(c, control_sigma_m, z=True),)
            for c in control if c.sigma_m is not None or c.sigma_z_m is not None}


def _bundle(coords, use, Rs, Cs, pid, XYZ, fixed: dict, free_datum: bool, control_sigma_m: float = 0.0,
            max_iter: int = 15, own_sigma: dict | None = None):
    """Bundle adjustment of the strip through the least-squares engine (points eliminated).

    Unknowns: omega, phi, kappa, X, Y, Z per photo and the coordinates of every
    point. The points in ``fixed`` (control points with heights) are observed at
    their ground coordinates with ``control_sigma_m`` in X, Y and Z (held when it is
    0). With ``free_datum`` the first photo's six elements and the
    largest component of the second centre are held (the strip model's datum).
    Observations: the ideal photo coordinates with their 2 x 2 covariances; image
    observations beyond 5 sigma are rejected once (never those of control points).
    Returns the refined R, C, points, and the covariance of each photo's
    (omega, phi, kappa) as ``sigma0^2`` times the cofactors of the reduced normals.
    """
    bp = _bundle_problem(coords, use, pid, XYZ, fixed, control_sigma_m, own_sigma or {})
    ang = np.array([rotation_angles(R) for R in Rs])
    C = Cs.copy()
    X = bp["X"]
    n_cam = len(Rs)
    held = np.zeros(6 * n_cam, bool)
    if free_datum:
        held[:6] = True
        held[6 + 3 + int(np.argmax(np.abs(C[1] - C[0])))] = True
    held = np.flatnonzero(held)
    active = np.ones(len(bp["rows"]), bool)
    notes, n_rej, it = [], 0, 0
    for rnd in range(2):
        for it in range(1, max_iter + 1):
            sol = _bundle_solve(bp, ang, C, X, active, held)
            dcc = sol.dx_groups.reshape(n_cam, 6)
            dX = sol.dx_points
            ang += dcc[:, :3]
            C += dcc[:, 3:]
            X += dX
            if np.max(np.abs(dcc)) < 1e-11 and np.max(np.abs(dX)) < 1e-9 * max(1.0, np.max(np.abs(X))):
                break
        chi, sigma0 = _bundle_fit(bp, ang, C, X, active, len(held))
        if rnd == 0:
            bad, more = _bundle_outliers(bp, chi, sigma0, active)
            notes += more
            if not np.any(bad):
                break
            n_rej = int(bad.sum())
            active = active & ~bad
            notes.append(f"joint adjustment: {n_rej} image observations rejected beyond 5 sigma")
    notes += _bundle_control_moves(bp, X, sigma0, control_sigma_m)
    try:
        sol = _bundle_solve(bp, ang, C, X, active, held, want_q=True)
    except np.linalg.LinAlgError:
        raise np.linalg.LinAlgError("reduced normal equations ill-conditioned") from None
    cov = sigma0 ** 2 * sol.Qss
    angle_cov = np.array([cov[6 * c:6 * c + 3, 6 * c:6 * c + 3] for c in range(n_cam)])
    R = np.array([rotation_matrix(*a) for a in ang])
    is_fixed, has_prior = bp["is_fixed"], bp["has_prior"]
    notes.append(f"joint adjustment of the strip: sigma0 {sigma0:.3f}, {int(active.sum())} image "
                 f"observations, {int((~is_fixed).sum())} points"
                 + (f", {int(is_fixed.sum())} control points held" if is_fixed.any() else
                    f", {int(has_prior.sum())} control points observed at {control_sigma_m:g} m"
                    if has_prior.any() else "; datum: first photo and the first base's length held"))
    return {"R": R, "C": C, "XYZ": X, "angle_cov": angle_cov, "sigma0": sigma0,
            "iterations": it, "n_rejected": n_rej, "n_obs": int(active.sum()), "notes": notes,
            "problem": bp, "angles": ang, "active": active, "held": held}


def _bundle_problem(coords, use, pid, XYZ, fixed, control_sigma_m, own_sigma=None) -> dict:
    """The observations of the bundle: rows, their photo and point, weights, and the
    control points (held, or observed with ``control_sigma_m``)."""
    idx = {p: i for i, p in enumerate(pid)}
    rows = np.flatnonzero(use & np.isin(coords.point_id, pid))
    is_fixed = np.zeros(len(pid), bool)
    has_prior = np.zeros(len(pid), bool)
    X = XYZ.copy()
    X0 = np.zeros_like(X)
    for p, xyz in fixed.items():
        (has_prior if control_sigma_m > 0 else is_fixed)[idx[p]] = True
        X[idx[p]] = xyz
        X0[idx[p]] = xyz
    return {"rows": rows, "pt": np.array([idx[p] for p in coords.point_id[rows]], dtype=int),
            "cam": coords.image_index[rows], "obs": coords.xy_mm[rows],
            "Wt": np.linalg.inv(coords.cov_mm2[rows]), "f": coords.row_focal_mm(rows), "pid": pid,
            "X": X, "X0": X0, "is_fixed": is_fixed, "has_prior": has_prior,
            "w_prior": _prior_weights(pid, has_prior, control_sigma_m, own_sigma or {})}


def _prior_weights(pid, has_prior, control_sigma_m, own_sigma) -> np.ndarray:
    """(n_prior, 3) weights of the observed control coordinates: their own
    standard errors where they have them, else ``control_sigma_m``."""
    if not control_sigma_m > 0:
        return np.zeros((int(has_prior.sum()), 3))
    s = np.array([own_sigma.get(p, (control_sigma_m,) * 3) for p in np.asarray(pid)[has_prior]], float)
    return 1.0 / s.reshape(-1, 3) ** 2


def _bundle_residuals(bp, ang, C, X):
    """Rotations, ``R^T (X - C)`` per observation and the residuals observed - computed."""
    R = np.array([rotation_matrix(*a) for a in ang])
    d = X[bp["pt"]] - C[bp["cam"]]
    q = np.einsum("nji,nj->ni", R[bp["cam"]], d)          # R^T d
    pred = -bp["f"][:, None] * q[:, :2] / q[:, 2:3]
    return R, d, q, bp["obs"] - pred


def _bundle_design(bp, ang, C, X):
    """d pred / d (photo elements) (M, 2, 6) and d pred / d point (M, 2, 3); residuals."""
    R, d, q, r = _bundle_residuals(bp, ang, C, X)
    cam, f = bp["cam"], bp["f"]
    dR = [np.array([_dR(*a)[j] for a in ang]) for j in range(3)]
    qz = q[:, 2]
    Jq = np.zeros((len(q), 2, 3))                   # d pred / d q
    Jq[:, 0, 0] = -f / qz
    Jq[:, 1, 1] = -f / qz
    Jq[:, :, 2] = f[:, None] * q[:, :2] / qz[:, None] ** 2
    Jp = Jq @ np.swapaxes(R[cam], 1, 2)             # d pred / d X
    Jc = np.empty((len(q), 2, 6))
    for j in range(3):
        Jc[:, :, j] = np.einsum("nij,nj->ni", Jq, np.einsum("nji,nj->ni", dR[j][cam], d))
    Jc[:, :, 3:] = -Jp
    return Jc, Jp, r


def _image_rows(bp, ang, C, X, focal_group=None, io: bool = False):
    """The image rows' derivatives by the photos' unknowns of :func:`_bundle_solve`
    (six per photo, then one per focal group, then with ``io`` six IO corrections per
    photo): columns (M, w) and values (M, 2, w); d pred / d point (M, 2, 3), zero for
    held points; residuals (M, 2)."""
    Jc, Jp, r = _bundle_design(bp, ang, C, X)
    cam, pt = bp["cam"], bp["pt"]
    n_cam, M = len(ang), len(pt)
    n_f = 0 if focal_group is None else int(np.max(focal_group)) + 1
    Jp[bp["is_fixed"][pt]] = 0.0
    cols = [np.broadcast_to((6 * cam)[:, None] + np.arange(6), (M, 6))]
    parts = [Jc]
    if n_f:
        # pred = -f q_xy / q_z: d pred / d f = pred / f
        cols.append((6 * n_cam + np.asarray(focal_group)[cam])[:, None])
        parts.append(((bp["obs"] - r) / bp["f"][:, None])[:, :, None])
    if io:
        cols.append(6 * n_cam + n_f + (6 * cam)[:, None] + np.arange(6))
        parts.append(_io_design(bp["obs"]))
    return np.concatenate(cols, 1), np.concatenate(parts, 2), Jp, r


def _bundle_solve(bp, ang, C, X, active, held, want_q=False, focal_group=None, io_prior=None,
                  damping: float = 0.0):
    """One Gauss-Newton step: image rows, control observations, held control points
    (identity rows) and a 1e-12 regularisation of every point (a point left with one
    ray keeps its place), through :func:`pipeline.lsq.solve_reduced`.

    ``focal_group`` (n_cam,) int: also one focal length per group of photos
    (unknowns after the photos' six, :func:`focal_check`); ``bp["f"]`` is then the
    current focal length of every row. ``io_prior`` (with ``focal_group``):
    ``(P, delta)``, per photo the weight (n_cam, 6, 6) and current value (n_cam, 6) of
    an affine correction of its photo coordinates (:func:`_io_priors`), six more
    unknowns per photo after the focal lengths. ``damping`` > 0: Levenberg-Marquardt's
    ``lambda diag(N)`` added to the photos' and focal lengths' normals (a step, never
    the solution nor its cofactors)."""
    pt = bp["pt"]
    n_cam, P = len(ang), len(bp["pid"])
    cs, vs, Jp, r = _image_rows(bp, ang, C, X, focal_group, io_prior is not None)
    n_f = 0 if focal_group is None else int(np.max(focal_group)) + 1
    n_io = 0 if io_prior is None else 6 * n_cam
    n_s, M = 6 * n_cam + n_f + n_io, len(pt)
    w = cs.shape[1] + 3
    cols = [cs, n_s + (3 * pt)[:, None] + np.arange(3)]
    parts = [vs, Jp]
    rr = np.repeat(np.arange(2 * M).reshape(M, 2), w, axis=1).reshape(M, 2, w)
    cc = np.broadcast_to(np.concatenate(cols, 1)[:, None, :], (M, 2, w))
    vals = np.concatenate(parts, axis=2)
    A_img = sp.csr_matrix((vals.ravel(), (rr.ravel(), cc.ravel())), shape=(2 * M, n_s + 3 * P))
    pts = np.arange(P)
    A_pts = sp.csr_matrix((np.ones(3 * P), (np.arange(3 * P), n_s + 3 * np.repeat(pts, 3) + np.tile(np.arange(3), P))),
                          shape=(3 * P, n_s + 3 * P))
    w_pts = np.full((P, 3), 1e-12)
    w_pts[bp["is_fixed"]] = 1.0
    w_pts[bp["has_prior"]] += bp["w_prior"]
    r_pts = np.where(bp["has_prior"][:, None], bp["X0"] - X, 0.0)
    A = sp.vstack([A_img, A_pts]).tocsr()
    W = sp.block_diag([block_diagonal(bp["Wt"] * active[:, None, None]), sp.diags(w_pts.ravel())],
                      format="csr")
    N, b = lsq.normal_equations(A, W, np.concatenate([(r * active[:, None]).ravel(), r_pts.ravel()]))
    if n_io:        # the corrections observed at zero with their weights
        Pio, delta = io_prior
        at = 6 * n_cam + n_f
        blk = block_diagonal(Pio).tocoo()
        N = (N + sp.csr_matrix((blk.data, (blk.row + at, blk.col + at)), shape=N.shape)).tocsr()
        b = b.copy()
        b[at:at + n_io] -= np.einsum("nij,nj->ni", Pio, delta).ravel()
    if damping > 0:
        dg = np.zeros(N.shape[0])
        dg[:n_s] = damping * N.diagonal()[:n_s]
        N = (N + sp.diags(dg)).tocsr()
    try:
        return lsq.solve_reduced(N, b, n_s, 3, held=held, want_q=want_q, weak_ratio=0.0)
    except lsq.SingularSystem:
        raise np.linalg.LinAlgError("the bundle's normal equations are singular") from None


def _bundle_fit(bp, ang, C, X, active, n_held):
    """chi^2 of every image observation and sigma0 of the adjustment."""
    r = _bundle_residuals(bp, ang, C, X)[3]
    chi = np.einsum("ni,nij,nj->n", r, bp["Wt"], r)
    has_prior, is_fixed = bp["has_prior"], bp["is_fixed"]
    chi_prior = float(np.sum(bp["w_prior"] * (bp["X0"][has_prior] - X[has_prior]) ** 2))
    n_unk = 6 * len(ang) - n_held + 3 * int((~is_fixed).sum())
    dof = 2 * int(active.sum()) + 3 * int(has_prior.sum()) - n_unk
    return chi, lsq.sigma0(float(np.sum(chi[active])) + chi_prior, dof)


def _bundle_outliers(bp, chi, sigma0, active):
    """Image observations beyond 5 sigma (to reject); control points' are only named."""
    ctl = (bp["is_fixed"] | bp["has_prior"])[bp["pt"]]
    far = np.sqrt(chi) > 5.0 * max(sigma0, 1e-300)
    notes = []
    if np.any(active & ctl & far):
        names = sorted(set(bp["pid"][bp["pt"][active & ctl & far]].tolist()))
        notes.append(f"control points {names} disagree with the images by more than 5 sigma "
                     f"(largest {np.sqrt(chi[active & ctl & far].max()):.1f}); check their coordinates "
                     "and measurements")
    return active & ~ctl & far, notes


def _bundle_control_moves(bp, X, sigma0, control_sigma_m):
    """Notes on control points that moved by more than 5 times their precision."""
    has_prior = bp["has_prior"]
    if not has_prior.any():
        return []
    dev = np.linalg.norm(X[has_prior] - bp["X0"][has_prior], axis=1)
    off = dev > 5.0 * control_sigma_m * max(sigma0, 1.0)
    if not np.any(off):
        return []
    return ["control points " + ", ".join(f"{p} ({d:.2f} m)" for p, d in zip(bp["pid"][has_prior][off], dev[off]))
            + f" moved by more than 5 x their {control_sigma_m:g} m in the joint "
              "adjustment: check their coordinates and measurements"]


def _height_relief_m(XYZ: np.ndarray) -> tuple[float, float]:
    """Peak-to-peak and RMS departure of the heights of ``XYZ`` (the height control)
    from their best-fitting plane, m: what tells a wrong focal length (a plane, even
    a sloping one, stretched in Z is another plane that a rotation fits)."""
    XYZ = np.asarray(XYZ, float).reshape(-1, 3)
    if len(XYZ) < 4:
        return 0.0, 0.0
    A = np.column_stack([np.ones(len(XYZ)), XYZ[:, :2] - XYZ[:, :2].mean(0)])
    res = XYZ[:, 2] - A @ np.linalg.lstsq(A, XYZ[:, 2], rcond=None)[0]
    return float(np.ptp(res)), float(np.sqrt(np.mean(res ** 2)))


_IO_UNIT_MM = 100.0     # the affine correction's linear terms per 100 mm (well scaled)


def _io_design(xy_mm: np.ndarray) -> np.ndarray:
    """d (x, y) / d (a0, a1, a2, b0, b1, b2) (M, 2, 6) of the affine correction
    ``dx = a0 + a1 x' + a2 y'``, ``dy = b0 + b1 x' + b2 y'`` (``x' = x / 100 mm``)."""
    x, y = (np.asarray(xy_mm, float) / _IO_UNIT_MM).T
    E = np.zeros((len(x), 2, 6))
    E[:, 0, 0] = E[:, 1, 3] = 1.0
    E[:, 0, 1], E[:, 0, 2], E[:, 1, 4], E[:, 1, 5] = x, y, x, y
    return E


def _io_priors(ios) -> np.ndarray | None:
    """Per photo the weight (6, 6) of the affine correction of its photo coordinates
    that its interior orientation leaves open: the affine fit's cofactors at its marks
    times the larger of its a-posteriori sigma0 and its RMS (at least 1 um). None
    where a photo has fewer than three marks with positions (no fit to take it from:
    an orientation given, not measured)."""
    out = []
    for io in ios:
        pts = [(m.col_px, m.row_px) for m in getattr(io, "marks", ()) if m.status == "ok"
               and np.isfinite(m.col_px) and np.isfinite(m.row_px)]
        if len(pts) < 3:
            return None
        E = _io_design(io.px_to_mm(np.array(pts, float))).reshape(-1, 6)
        s_mm = 1e-3 * max(float(np.nan_to_num(io.sigma0_um)), float(np.nan_to_num(io.rms_um)), 1.0)
        out.append(E.T @ E / s_mm ** 2)
    return np.array(out)


def _height_control_fit(bp, ang, C, X, active, sigma0: float, n_par: int) -> tuple[float, int]:
    """How well the height control agrees with the images' heights, after the bundle:
    ``sqrt(sum(d^2 / (s_img^2 + s_Z^2)) / dof)`` over the control points with heights
    and its degrees of freedom ``dof = n - n_par``, where ``d`` is the height of the
    point intersected from its rays alone (one Gauss-Newton step from the adjusted
    point, the photos as adjusted) minus its given height, ``s_img`` that height's
    standard error (``sigma0`` times the rays' cofactor) and ``s_Z`` the control's.
    About 1 when the model holds; larger where the photos carry errors the image
    observations' covariances do not say (interior orientation, film, lens)."""
    ctl = bp["has_prior"] | bp["is_fixed"]
    if not ctl.any():
        return 1.0, 0
    Jc, Jp, r = _bundle_design(bp, ang, C, X)
    rows = active & ctl[bp["pt"]]
    pt = bp["pt"][rows]
    JW = np.einsum("nki,nkl->nil", Jp[rows], bp["Wt"][rows])            # Jp^T W (n, 3, 2)
    A = np.zeros((len(ctl), 3, 3))
    b = np.zeros((len(ctl), 3))
    np.add.at(A, pt, JW @ Jp[rows])
    np.add.at(b, pt, np.einsum("nil,nl->ni", JW, r[rows]))
    idx = np.flatnonzero(ctl)
    idx = idx[np.linalg.det(A[idx]) > 0]
    if len(idx) == 0:
        return 1.0, 0
    Ainv = np.linalg.inv(A[idx])
    z_img = X[idx, 2] + np.einsum("nij,nj->ni", Ainv, b[idx])[:, 2]
    var_img = sigma0 ** 2 * Ainv[:, 2, 2]
    prior = np.zeros(len(ctl))
    w = bp["w_prior"][:, 2] if len(bp["w_prior"]) else np.zeros(0)
    prior[np.flatnonzero(bp["has_prior"])] = 1.0 / np.where(w > 0, w, np.inf)
    d = z_img - bp["X0"][idx, 2]
    dof = len(idx) - n_par
    if dof < 1:
        return 1.0, dof
    return float(np.sqrt(np.sum(d ** 2 / (var_img + prior[idx])) / dof)), dof


def _tie_systematic_sd(bp, ang, C, X, active, focal_group, io: bool, Q: np.ndarray, pixel_mm: np.ndarray,
                       sys_px: float = FOCAL_TIE_SYSTEMATIC_PX, cells: int = FOCAL_TIE_CELLS) -> np.ndarray:
    """Each focal length's standard error (mm) from the tie points' systematic errors
    (:func:`focal_check`).

    The estimate moves with the image rows as ``df = sum_i g_i' W_i r_i``: ``g_i`` is
    row ``i``'s change along the focal length's row of the photos' cofactor ``Q``
    (reduced by the points), less what its point takes up (its 3 x 3 normals). An
    error ``e`` common to the rays of one cell moves it by ``(sum_{i in c} W_i g_i)' e``.
    With such an error of ``sys_px`` (each axis, in the scan pixels of the photo:
    ``pixel_mm`` per photo) in every cell, independent from cell to cell, the variance
    is ``sys^2 sum_c |sum_{i in c} W_i g_i|^2``. A point's rays go to the cell of its
    first ray (``cells`` x ``cells`` over the photo coordinates of that photo); control
    points (held or with a prior) are left out: their errors are their own.
    """
    cs, vs, Jp, r = _image_rows(bp, ang, C, X, focal_group, io)
    cam, pt = bp["cam"], bp["pt"]
    P, n_cam = len(bp["pid"]), len(ang)
    Wt = bp["Wt"] * active[:, None, None]
    tie = active & ~(bp["is_fixed"] | bp["has_prior"])[pt]
    w_pts = np.full((P, 3), 1e-12)
    w_pts[bp["is_fixed"]] = 1.0
    w_pts[bp["has_prior"]] += bp["w_prior"]
    Npp = np.zeros((P, 3, 3))
    np.add.at(Npp, pt, np.einsum("mij,mik,mkl->mjl", Jp, Wt, Jp))
    Npp[:, [0, 1, 2], [0, 1, 2]] += w_pts
    rows = np.flatnonzero(active)[::-1]
    first = np.zeros(P, int)
    first[pt[rows]] = rows
    xy = bp["obs"][first[pt]]
    lo, hi = bp["obs"][active].min(0), bp["obs"][active].max(0)
    ij = np.clip(((xy - lo) / np.maximum(hi - lo, 1e-9) * cells).astype(int), 0, cells - 1)
    cluster = ((cam[first[pt]] * cells + ij[:, 0]) * cells + ij[:, 1])[tie]
    sys_mm = sys_px * pixel_mm[cam][tie]
    n_f = int(np.max(focal_group)) + 1
    out = np.zeros(n_f)
    for g in range(n_f):
        q = Q[:, 6 * n_cam + g]
        y = np.einsum("mik,mk->mi", vs, q[cs])
        b = np.zeros((P, 3))
        np.add.at(b, pt, np.einsum("mij,mik,mk->mj", Jp, Wt, y))
        v = np.linalg.solve(Npp, b[:, :, None])[:, :, 0]
        Wg = np.einsum("mij,mj->mi", Wt, y - np.einsum("mij,mj->mi", Jp, v[pt]))[tie]
        out[g] = np.sqrt(sum(np.sum(np.bincount(cluster, sys_mm * Wg[:, j]) ** 2) for j in (0, 1)))
    return out


def focal_check(coords: PhotoCoordinates, ba: dict, levelling: str, fixed: dict,
                max_iter: int = 100) -> dict:
    """Is the stated focal length (principal distance) the one the height control implies?

    With a wrong focal length ``f`` the strip model is stretched in Z by about
    ``f_true / f`` against its planimetry; the bundle on the height control (X, Y, Z
    observed) absorbs the stretch into the tilts and the heights of the centres,
    and the check points (radial directions) do not show it. Here the bundle's
    solution is adjusted once more with one more unknown per focal length of the
    photos (the strip's camera; in a block, each strip's): the focal length the
    observations and the height control imply, with its standard error from the
    same normal equations (``max(sigma0, 1)^2`` times the cofactor: never more precise
    than the observations' stated errors). Only the heights' departures from a
    plane tell it (:func:`_height_relief_m`); without height control or on flat
    control it cannot be told, and the result says so. The run's results are those
    of the bundle at the stated focal length; this only checks it.

    Returns
    -------
    dict
        ``status`` ``'ok'`` (every focal length within ``FOCAL_TOLERANCE_REL`` or
        ``FOCAL_K_SIGMA`` sigma, and the check could see the tolerance), ``'off'``
        (one is off by more than both: named in ``cameras[].off``) or ``'cannot be
        checked'``; ``reason``, ``text`` (one line), ``relief_m`` (peak-to-peak,
        RMS of the height control about its plane), ``n_height_control`` and
        ``cameras``: per camera (a block: per strip) its ``images``, ``focal_mm``
        (stated), ``estimate_mm``, ``sigma_mm``, ``ratio`` (estimate / stated), ``z``
        ((estimate - stated) / sigma), ``tilt_shift_rad`` (the largest change of
        phi or omega of its photos when the focal lengths are freed: what the stated
        one costs), ``off``, ``determined`` (``FOCAL_K_SIGMA`` sigma within the
        tolerance).
    """
    names = coords.images
    # one focal length per camera, and in a block per strip (``STRIP/SCAN``): a strip
    # flown with another cone than camera.json states is the block's likely mistake
    keys = [(coords.focal_of(i), n.split("/", 1)[0] if "/" in n else "") for i, n in enumerate(names)]
    order = list(dict.fromkeys(keys))
    group = np.array([order.index(k) for k in keys])
    stated = np.array([k[0] for k in order], float)
    cams = [{"images": [names[i] for i in np.flatnonzero(group == g)], "focal_mm": float(v)}
            for g, v in enumerate(stated)]
    out = {"status": "cannot be checked", "tolerance_rel": FOCAL_TOLERANCE_REL, "k_sigma": FOCAL_K_SIGMA,
           "n_height_control": len(fixed), "relief_m": None, "cameras": cams}
    tol = f"{100 * FOCAL_TOLERANCE_REL:g} %"
    if levelling != "control":
        why = ("no height control (fewer than three control points with heights, spread in plan, "
               "measured in two photos)")
        return {**out, "reason": why, "text": f"focal length cannot be checked: {why}"}
    ptp, rms = _height_relief_m(np.array(list(fixed.values())))
    out["relief_m"] = [ptp, rms]
    flat = (f"terrain too flat (the height control departs from its plane by {ptp:.1f} m peak to peak, "
            f"{rms:.1f} m RMS)")
    bp = dict(ba["problem"])
    ang, C, X = ba["angles"].copy(), ba["C"].copy(), ba["XYZ"].copy()
    active, held = ba["active"], ba["held"]
    # a point left with one ray (its other observations rejected) says nothing here, and
    # its block (1e-12 along the ray) spoils the reduced normals at 1e-5 of their diagonal:
    # on 20e's block the focal lengths' step was then refused and the damped one crawled
    # (not settled in 30 steps, while the minimum is a sharp one: 20k)
    rays = np.bincount(bp["pt"][active], minlength=len(bp["pid"]))
    lone = (rays < 2) & ~(bp["is_fixed"] | bp["has_prior"])
    active = active & ~lone[bp["pt"]]
    n_lone = int(np.count_nonzero(lone & (rays > 0)))
    n_cam, n_f = len(ang), len(stated)
    f = stated.astype(float).copy()
    # the interior orientations' own uncertainty: an affine correction per photo, observed
    # at zero with the weight its fiducial fit gives (a few micrometres move the heights
    # by tenths of a metre at 1:10,000, as much as a focal length 1 % off on 30 m of relief)
    io_P = _io_priors(coords.ios)
    obs0, cam = bp["obs"].copy(), bp["cam"]
    E0 = _io_design(obs0)
    delta = np.zeros((n_cam, 6))
    n_io = 0 if io_P is None else 6 * n_cam

    def solve(want_q=False, damping=0.0):
        bp["f"] = f[group[cam]]
        if n_io:
            bp["obs"] = obs0 - np.einsum("nij,nj->ni", E0, delta[cam])
        return _bundle_solve(bp, ang, C, X, active, held, want_q=want_q, focal_group=group,
                             io_prior=None if io_P is None else (io_P, delta), damping=damping)
    def objective():
        bp["f"] = f[group[cam]]
        if n_io:
            bp["obs"] = obs0 - np.einsum("nij,nj->ni", E0, delta[cam])
        r = _bundle_residuals(bp, ang, C, X)[3]
        hp = bp["has_prior"]
        out = float(np.einsum("ni,nij,nj->", r[active], bp["Wt"][active], r[active]))
        out += float(np.sum(bp["w_prior"] * (bp["X0"][hp] - X[hp]) ** 2))
        return out + (float(np.einsum("ni,nij,nj->", delta, io_P, delta)) if n_io else 0.0)

    # Levenberg-Marquardt: from the stated focal length the free one moves along the
    # valley of f / H (the heights of the centres and the focal lengths together), which
    # a plain Gauss-Newton step overshoots (20e's block: 33 % in one step, then singular)
    n_it, lam, unsettled = 0, 1e-4, None
    try:
        ss0 = cur = objective()
        for _ in range(max_iter):
            base = (ang, C, f, delta, X)
            for _ in range(12):
                try:
                    sol = solve(damping=lam)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                d, dX = sol.dx_groups, sol.dx_points
                ang = base[0] + d[:6 * n_cam].reshape(n_cam, 6)[:, :3]
                C = base[1] + d[:6 * n_cam].reshape(n_cam, 6)[:, 3:]
                f = base[2] + d[6 * n_cam:6 * n_cam + n_f]
                delta = base[3] + d[6 * n_cam + n_f:].reshape(n_cam, 6) if n_io else base[3]
                X = base[4] + dX
                new = objective() if np.all(f > 0) else np.inf
                if new <= cur * (1.0 + 1e-12):
                    lam = max(lam / 10.0, 1e-9)
                    break
                ang, C, f, delta, X = base
                lam *= 10.0
            else:
                raise np.linalg.LinAlgError("no step lowered its sum of squares")
            # along the valley a step falls short of its bottom (20e's block: a few % of the
            # way each, 107 steps to settle): go on in its direction while the sum falls;
            # not near the end (a step below 1e-4 of f), where it only delays the settling
            # (the nominal strip: 29 steps instead of 12)
            lm, d1 = (ang, C, f, delta, X), d
            far = np.max(np.abs(d[6 * n_cam:6 * n_cam + n_f]) / f) > 1e-4
            for k in (2.0, 4.0, 8.0, 16.0) if far else ():
                good = (ang, C, f, delta, X)
                ang, C, f, delta, X = (b + k * (s - b) for b, s in zip(base, lm))
                further = objective() if np.all(f > 0) else np.inf
                if not further < new:
                    ang, C, f, delta, X = good
                    break
                new, d = further, k * d1
            cur = new
            n_it += 1
            if (np.max(np.abs(d[6 * n_cam:6 * n_cam + n_f]) / f) < 1e-8
                    and np.max(np.abs(d[:6 * n_cam])) < 1e-8):
                break
        else:
            # not settled (the valley of f and flying height is long: 20e's block takes 63
            # steps): a value from half way is no estimate, but how far the sum of squares
            # fell on the way still tells whether the stated focal lengths fit (a likelihood
            # ratio against what freeing the focal lengths and IO corrections gives by chance)
            from scipy.stats import chi2

            cur = objective()          # also puts the current focal lengths into bp
            s0 = _bundle_fit(bp, ang, C, X, active, len(held) - n_f + 3 * n_lone)[1]
            unsettled = ((ss0 - cur) / max(s0, 1.0) ** 2, float(chi2.isf(_FOCAL_P, n_f + n_io)))
            if unsettled[0] <= unsettled[1]:
                why = (f"{flat}: freed, the focal length runs along the valley of focal length and flying "
                       f"height ({max_iter} steps, at " + ", ".join(f"{v:.2f}" for v in f) + " mm) while the "
                       f"sum of squares falls by {unsettled[0]:.1f} sigma0^2 only, less than the "
                       f"{unsettled[1]:.1f} chance gives: not determined by it")
                return {**out, "reason": why, "text": f"focal length cannot be checked: {why}",
                        "iterations": n_it, "determined": False}
        if not (np.all(np.isfinite(f)) and np.all(f > 0)):
            raise np.linalg.LinAlgError("diverged")
        Q = solve(want_q=True).Qss
        sigma0 = _bundle_fit(bp, ang, C, X, active, len(held) - n_f + 3 * n_lone)[1]
        var = max(sigma0, 1.0) ** 2 * np.maximum(np.diag(Q)[6 * n_cam:6 * n_cam + n_f], 0.0)
        # the matched tie points' errors are alike over areas of a photo (20m), which the
        # normals (independent errors) do not know: their share added
        pixel_mm = np.array([np.sqrt(abs(np.linalg.det(np.asarray(io.pixel_to_mm)[:2, :2]))) for io in coords.ios])
        sd_sys = _tie_systematic_sd(bp, ang, C, X, active, group, bool(n_io), Q, pixel_mm)
        sd = np.sqrt(var + sd_sys ** 2)
        fit, dof = _height_control_fit(bp, ang, C, X, active, max(sigma0, 1.0), 3 + n_f)
    except np.linalg.LinAlgError as exc:
        if "singular" in str(exc):
            why = f"{flat}: the focal length is not determined by it"
            return {**out, "reason": why, "text": f"focal length cannot be checked: {why}"}
        # with relief enough to try, the stated cameras and the height control do not settle
        # together: a sign in itself (20e's strip flown with a 21 cm cone stated as 15 cm)
        why = (f"the adjustment with free focal lengths did not converge ({exc}; the height control departs "
               f"from its plane by {ptp:.1f} m peak to peak; the bundle at the stated focal lengths has "
               f"sigma0 {ba['sigma0']:.2f})")
        return {**out, "reason": why, "text": f"focal length cannot be checked: {why}", "settled": False,
                "bundle_sigma0": float(ba["sigma0"])}
    out["height_control_fit"] = [fit, dof]
    out["iterations"] = n_it
    # the standard error from the image noise alone misses the model's systematic errors
    # (film, lens, the control's own): where the height control disagrees with the
    # images' heights more than their precisions say, the focal length is known only
    # that much less well. With fewer than two height points to spare that fit cannot
    # be judged: a focal length off is still named, a right one not confirmed.
    few = dof < 2
    sd = sd * max(fit, 1.0)
    # how far phi and omega move with the implied focal length: what the stated one costs
    shift = np.abs(ang - ba["angles"])[:, :2]
    for g, (c, fs, fh, s) in enumerate(zip(cams, stated, f, sd)):
        dev = fh - fs
        c.update(estimate_mm=float(fh), sigma_mm=float(s), ratio=float(fh / fs),
                 tie_systematic_mm=float(sd_sys[g] * max(fit, 1.0)),
                 tilt_shift_rad=float(shift[group == g].max()),
                 z=float(dev / s) if s > 0 else float("inf"),
                 off=bool(abs(dev) > FOCAL_K_SIGMA * s and abs(dev) > FOCAL_TOLERANCE_REL * fs),
                 determined=bool(FOCAL_K_SIGMA * s <= FOCAL_TOLERANCE_REL * fs))
    out["sigma0"] = float(sigma0)

    def one(c):
        return (f"{c['focal_mm']:g} mm stated, {c['estimate_mm']:.2f} +- {c['sigma_mm']:.2f} mm implied "
                f"({100 * (c['ratio'] - 1):+.2f} %, {c['z']:+.1f} sigma; phi, omega move by up to "
                f"{c['tilt_shift_rad']:.1e} rad with it)")
    off = [c for c in cams if c["off"]]
    if unsettled is not None:
        # the stated focal lengths do not fit (the sum fell beyond chance) but no value was
        # reached, and a value from half way names the wrong camera (20e's block after 10
        # steps: the right one at -4.9 sigma): none is named, none confirmed
        why = (f"the stated focal lengths do not fit the height control: freed, they lower the sum of squares by "
               f"{unsettled[0]:.0f} sigma0^2 where chance gives {unsettled[1]:.1f}; but the adjustment did not "
               f"settle in {max_iter} steps (at " + ", ".join(f"{v:.2f}" for v in f) + " mm), so which is wrong "
               "and by how much is not known: the tilts, the heights and the tilt-corrected coordinates are wrong")
        for c in cams:
            c.update(off=None, determined=False)
            for k in ("estimate_mm", "sigma_mm", "ratio", "z"):
                c.pop(k, None)
        return {**out, "status": "off", "settled": False, "sum_of_squares_drop": list(unsettled),
                "reason": why, "text": f"FOCAL LENGTH OFF: {why}", "bundle_sigma0": float(ba["sigma0"])}
    if off:
        out["status"] = "off"
        out["reason"] = (f"the height control implies another focal length (off by more than {tol} and "
                         f"{FOCAL_K_SIGMA:g} sigma): the tilts, the heights and the tilt-corrected coordinates "
                         "of those photos are wrong")
    elif few:
        out["reason"] = (f"too few height control points ({len(fixed)}) to check their fit to the images "
                         f"({3 + n_f} of them fix the datum's height and tilt and the focal lengths): not "
                         "confirmed, though within the bounds")
    elif not all(c["determined"] for c in cams):
        wide = max(FOCAL_K_SIGMA * c["sigma_mm"] / c["focal_mm"] for c in cams)
        out["reason"] = (f"the height control (departing from its plane by {ptp:.1f} m peak to peak, {rms:.1f} m "
                         f"RMS, {len(fixed)} points) fixes the focal length to +-{100 * wide:.2g} % "
                         f"({FOCAL_K_SIGMA:g} sigma) only, wider than the {tol} that matters: too flat or too "
                         "few or too imprecise to tell")
    else:
        out["status"] = "ok"
        out["reason"] = f"within {tol} and {FOCAL_K_SIGMA:g} sigma of the height control's"
    head = {"ok": "focal length checked", "off": "FOCAL LENGTH OFF",
            "cannot be checked": "focal length cannot be checked"}[out["status"]]
    out["text"] = f"{head}: {out['reason']}; " + "; ".join(
        (f"strip {k[1]}: " if k[1] else f"{c['images'][0]} .. {c['images'][-1]}: " if n_f > 1 else "") + one(c)
        for c, k in zip(cams, order))
    return out


def _draw_strip(so: StripOrientation, out_dir: Path) -> None:
    import cv2

    from pipeline.debug import save_png

    out_dir.mkdir(parents=True, exist_ok=True)
    W, H = 1000, 500
    img = np.full((H, W, 3), 255, np.uint8)
    pts = so.points_XYZ
    lo, hi = pts[:, :2].min(0), pts[:, :2].max(0)
    sc = min((W - 40) / (hi[0] - lo[0] + 1e-12), (H - 60) / (hi[1] - lo[1] + 1e-12))
    z = pts[:, 2]
    zn = (z - z.min()) / (np.ptp(z) + 1e-12)
    step = max(1, len(pts) // 5000)
    for (x, y), t in zip(pts[::step, :2], zn[::step]):
        cv2.circle(img, (int(20 + (x - lo[0]) * sc), int(H - 20 - (y - lo[1]) * sc)), 1,
                   (int(255 * (1 - t)), 80, int(255 * t)), -1)
    for p, c in zip(so.photos, so.centers):
        cv2.drawMarker(img, (int(20 + (c[0] - lo[0]) * sc), int(H - 20 - (c[1] - lo[1]) * sc)),
                       (0, 0, 0), cv2.MARKER_CROSS, 14, 2)
    cv2.putText(img, f"strip model ({so.levelling}), height as colour, centres +; sigma0 {so.sigma0:.2f}",
                (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
    save_png(out_dir / "strip_model.png", img)
