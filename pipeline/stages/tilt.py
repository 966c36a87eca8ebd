"""Stage 4: the correction of the photo coordinates to truly vertical photos.

:func:`correct_tilts` (a pure function over arrays) puts the ideal photo
coordinates (:func:`pipeline.stages.photo.photo_coordinates`) of every observation
on the equivalent truly vertical photo of the same projection centre and focal length,
  with the nadir point as origin and the axes turned about the vertical only (the
  photo keeps its kappa), plus ``nadir:<image>`` rows for each image's nadir point
  in its own photo and in its neighbours.

Conventions (those of the contract): a camera-frame ray of an ideal photo point
``(x, y)`` about the principal point is ``v = (x, y, -f)``; a photo rotation
``R = Rx(omega) Ry(phi) Rz(kappa)`` takes it into the ground frame (X east, Y north,
Z up). The equivalent vertical photo has the rotation ``Rz(kappa)``, so a ray ``v``
of the tilted photo is ``q = Rz(kappa)^T R v`` in the vertical photo's frame and
its vertical coordinates are ``(-f q_x / q_z, -f q_y / q_z)``.

Photos of different cameras (a block whose strips were flown with cameras of
their own): each photo's ray is ``(x, y, -f_k)`` with its own focal length, and
every equivalent vertical photo has the first photo's focal length ``f``
(``VerticalPhotoCoordinates.focal_mm``): the radial triangulation uses only
directions about the nadir points, which do not depend on the principal distance,
and one principal distance keeps the image bases of all photos in one scale.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from collections.abc import Sequence

from pipeline.camera import Camera
from pipeline.geometry import rot_x, rot_y, rot_z
from pipeline.stages.photo import cameras_per_image
from pipeline.types import (NADIR_PREFIX, InteriorOrientation, PhotoCoordinates,
                            VerticalPhotoCoordinates)

__all__ = ["correct_tilts"]


# ---------------------------------------------------------------- tilt correction
def _to_vertical(T: np.ndarray, xy: np.ndarray, f: float, f_photo: float | None = None):
    """Vertical coordinates (at focal length ``f``) of tilted ``xy`` (of a photo of focal
    length ``f_photo``, default ``f``) under ``q = T v``; with d(xv)/d(xy) and d(xv)/dq."""
    v = np.column_stack([xy, np.full(len(xy), -(f if f_photo is None else f_photo))])
    q = v @ T.T
    qz = q[:, 2]
    xv = -f * q[:, :2] / qz[:, None]
    dxv_dq = np.zeros((len(xy), 2, 3))
    dxv_dq[:, 0, 0] = -f / qz
    dxv_dq[:, 1, 1] = -f / qz
    dxv_dq[:, :, 2] = f * q[:, :2] / qz[:, None] ** 2
    return xv, dxv_dq @ T[:, :2], dxv_dq, v


def _drot(angle: float, axis: str) -> np.ndarray:
    c, s = np.cos(angle), np.sin(angle)
    if axis == "x":
        return np.array([[0.0, 0, 0], [0, -s, -c], [0, c, -s]])
    return np.array([[-s, 0, c], [0, 0, 0], [-c, 0, -s]])


def correct_tilts(coords: PhotoCoordinates, photos, camera: Camera | Sequence[Camera], *,
                  include_orientation_uncertainty: bool = False,
                  pairs: list[tuple[int, int]] | None = None,
                  debug_dir: Path | None = None) -> VerticalPhotoCoordinates:
    """Photo coordinates on the equivalent truly vertical photos.

    Parameters
    ----------
    coords : PhotoCoordinates
        Ideal photo coordinates of every observation (:func:`photo_coordinates`).
    photos : sequence of PhotoOrientation
        The absolute orientation of every image (same order as ``coords.images``).
    camera : Camera or sequence of Camera
        The certificate (its focal length is the vertical photo's), or one per
        image (photos of different cameras: the first one's focal length is every
        vertical photo's).
    include_orientation_uncertainty : bool
        Also add the effect of the standard errors of phi and omega to every row's
        covariance, as a marginal. Off by default: that error is common to all rows
        of a photo, and its main part, the displacement of the nadir point by
        ``f * error``, is always carried by the ``nadir:`` rows, which the direction
        network adjusts as the nadir's position in its photo. Adding it to every
        row as well counts it twice (the network's sigma0 then falls to about 0.5).
        Kappa's error is left out: it turns a whole bundle, which the radial method
        determines from the base lines.
    pairs : list of (int, int), optional
        The pairs whose nadir points are transferred into each other (indices into
        the images); by default the consecutive pairs of a strip. A block passes its
        forward pairs: across the side lap a neighbour's nadir point lies outside
        the photo.
    debug_dir : Path, optional
        Where to draw each photo's tilt displacement field.

    Returns
    -------
    VerticalPhotoCoordinates
        Every input row transformed, then ``nadir:<image>`` rows: each image's nadir
        at ``(0, 0)`` of its own photo, and in each neighbour at the image of the
        vertical below the projection centre (on the radial line along the
        horizontal base, at the height of the terrain around the nadir, found by a
        forward intersection of the pair with the corrected rays). ``nadir_px`` is
        each nadir point in its own scan.

    Raises
    ------
    ValueError
        When ``photos`` does not match the images, or a pair has too few common
        points to place the nadir points.
    """
    photos = tuple(photos)
    names = tuple(p.image for p in photos)
    if names != tuple(coords.images):
        raise ValueError(f"correct_tilts: orientations are for {names}, the coordinates for "
                         f"{tuple(coords.images)}")
    for p in photos:
        vals = (p.omega_rad, p.phi_rad, p.kappa_rad, p.sigma_omega_rad, p.sigma_phi_rad)
        if not all(np.isfinite(vals)):
            raise ValueError(f"correct_tilts: the orientation of {p.image} is not finite: {vals}")
    n_img = len(photos)
    cams = cameras_per_image(camera, n_img)
    f = float(cams[0].focal_mm) if cams else float(coords.focal_mm)
    T = [rot_z(p.kappa_rad).T @ p.rotation() for p in photos]
    xy_v = np.empty_like(coords.xy_mm)
    cov_v = np.empty_like(coords.cov_mm2)
    for k, p in enumerate(photos):
        m = coords.image_index == k
        if not np.any(m):
            continue
        xv, J, dxv_dq, v = _to_vertical(T[k], coords.xy_mm[m], f, float(cams[k].focal_mm))
        xy_v[m] = xv
        cov = J @ coords.cov_mm2[m] @ np.swapaxes(J, 1, 2)
        if include_orientation_uncertainty:
            Rz = rot_z(p.kappa_rad)
            for dR, s in ((Rz.T @ _drot(p.omega_rad, "x") @ rot_y(p.phi_rad) @ Rz, p.sigma_omega_rad),
                          (Rz.T @ rot_x(p.omega_rad) @ _drot(p.phi_rad, "y") @ Rz, p.sigma_phi_rad)):
                g = dxv_dq @ (v @ dR.T)[:, :, None]          # (N, 2, 1)
                cov = cov + s ** 2 * g @ np.swapaxes(g, 1, 2)
        cov_v[m] = cov
    # -- nadir points -------------------------------------------------------
    nadir_ids, nadir_img, nadir_xy, nadir_cov = [], [], [], []
    for k, p in enumerate(photos):
        m = coords.image_index == k
        floor = np.median(coords.cov_mm2[m], axis=0) if np.any(m) else np.eye(2) * 1e-6
        # a tilt error moves the nadir against the image content by f * error
        c = floor + np.diag([(f * p.sigma_phi_rad) ** 2, (f * p.sigma_omega_rad) ** 2])
        nadir_ids.append(NADIR_PREFIX + p.image)
        nadir_img.append(k)
        nadir_xy.append(np.zeros(2))
        nadir_cov.append(c)
    for a, b in (pairs if pairs is not None else [(k, k + 1) for k in range(n_img - 1)]):
        for src, dst, xy, cov in _nadirs_of_pair(coords, xy_v, cov_v, photos, a, b, f):
            nadir_ids.append(NADIR_PREFIX + photos[src].image)
            nadir_img.append(dst)
            nadir_xy.append(xy)
            nadir_cov.append(cov)
    nadir_px = np.array([_nadir_pixel(coords.ios[k], T[k], float(cams[k].focal_mm), cams[k])
                         for k in range(n_img)])
    out = VerticalPhotoCoordinates(
        images=tuple(coords.images),
        point_id=np.concatenate([coords.point_id.astype(object), np.array(nadir_ids, dtype=object)]).astype(str),
        image_index=np.concatenate([coords.image_index, np.array(nadir_img, dtype=int)]),
        xy_mm=np.concatenate([xy_v, np.array(nadir_xy).reshape(-1, 2)]),
        cov_mm2=np.concatenate([cov_v, np.array(nadir_cov).reshape(-1, 2, 2)]),
        focal_mm=f, nadir_px=nadir_px)
    if debug_dir is not None:
        _draw_tilt_fields(coords, xy_v, photos, out, Path(debug_dir))
    return out


def _nadir_pixel(io: InteriorOrientation, T: np.ndarray, f: float, camera: Camera) -> np.ndarray:
    """The nadir point (vertical origin) in the scan: the tilted image (focal length ``f``,
    the photo's) of the vertical ray."""
    v = T.T @ np.array([0.0, 0.0, -f])
    xy = -f * v[:2] / v[2]
    rec = camera.distort_mm((xy + camera.principal_point_mm)[None])
    return io.mm_to_px(rec)[0]


def _nadirs_of_pair(coords, xy_v, cov_v, photos, a, b, f):
    """Place the nadir of photo a in photo b and that of b in a.

    The base direction is the one vector perpendicular to the normals of all
    epipolar planes of the corrected rays (smallest eigenvector), its sign from a
    positive depth; the heights of the terrain below both centres come from the
    forward intersection of the pair with this unit base.
    """
    ma = np.flatnonzero(coords.image_index == a)
    mb = np.flatnonzero(coords.image_index == b)
    ida, idb = coords.point_id[ma], coords.point_id[mb]
    common, ia, ib = np.intersect1d(ida, idb, return_indices=True)
    if len(common) < 5:
        raise ValueError(f"correct_tilts: only {len(common)} common points in "
                         f"{photos[a].image} / {photos[b].image}; cannot place the nadir points")
    ia, ib = ma[ia], mb[ib]
    Ra, Rb = rot_z(photos[a].kappa_rad), rot_z(photos[b].kappa_rad)
    da = np.column_stack([xy_v[ia], np.full(len(ia), -f)]) @ Ra.T
    db = np.column_stack([xy_v[ib], np.full(len(ib), -f)]) @ Rb.T
    da /= np.linalg.norm(da, axis=1, keepdims=True)
    db /= np.linalg.norm(db, axis=1, keepdims=True)
    n = np.cross(da, db)
    M = n.T @ n
    evals, evecs = np.linalg.eigh(M)
    base = evecs[:, 0]
    # depths of a ray pair with this base; flip when most are negative
    s, t = _ray_params(da, db, base)
    if np.median(s) < 0:
        base = -base
        s, t = -s, -t
    good = (s > 0) & (t > 0)
    P = 0.5 * ((s[:, None] * da) + (base + t[:, None] * db))
    # cov of the base azimuth: residual variance over the eigen-gap in the horizontal
    sigma_e2 = evals[0] / max(len(common) - 2, 1)
    horiz = np.array([-base[1], base[0], 0.0])
    hn = np.linalg.norm(horiz)
    var_az = sigma_e2 / max(float(horiz @ M @ horiz) / hn ** 2, 1e-300) if hn > 0 else 0.0
    out = []
    for src, dst, xy_src_rows, C_src, C_dst, Rdst, p_dst in (
            (b, a, xy_v[ib], base, np.zeros(3), Ra, photos[a]),
            (a, b, xy_v[ia], np.zeros(3), base, Rb, photos[b])):
        near = good & (np.hypot(xy_src_rows[:, 0], xy_src_rows[:, 1]) < 0.2 * float(np.min(coords.format_mm)))
        if np.count_nonzero(near) < 3:
            near = good
        Z = P[near, 2]
        z_ground = float(np.median(Z))
        z_spread = 1.4826 * float(np.median(np.abs(Z - z_ground))) if len(Z) > 1 else 0.0
        N = C_src.copy()
        N[2] = z_ground
        q = Rdst.T @ (N - C_dst)
        xy = -f * q[:2] / q[2]
        r = float(np.hypot(*xy))
        # along the radial line: the spread of the terrain around the nadir; across: base azimuth
        dq = Rdst.T @ np.array([0.0, 0.0, 1.0])
        dxy_dz = -f * (dq[:2] * q[2] - q[:2] * dq[2]) / q[2] ** 2
        e_along = xy / r if r > 0 else np.array([1.0, 0.0])
        e_across = np.array([-e_along[1], e_along[0]])
        cov = (np.outer(dxy_dz, dxy_dz) * z_spread ** 2
               + np.outer(e_across, e_across) * r ** 2 * var_az)
        cov = cov + np.median(cov_v[coords.image_index == dst], axis=0)
        if p_dst is not None:
            cov = cov + np.diag([(f * p_dst.sigma_phi_rad) ** 2, (f * p_dst.sigma_omega_rad) ** 2])
        out.append((src, dst, xy, cov))
    return out


def _ray_params(da: np.ndarray, db: np.ndarray, base: np.ndarray):
    """Closest-approach parameters of rays ``s da`` (from 0) and ``base + t db``."""
    a = np.sum(da * da, 1)
    b = np.sum(da * db, 1)
    c = np.sum(db * db, 1)
    d = da @ base
    e = db @ base
    den = a * c - b * b
    s = (d * c - b * e) / den
    t = (b * d - a * e) / den
    return s, t


def _draw_tilt_fields(coords, xy_v, photos, vpc, out_dir: Path) -> None:
    import cv2

    from pipeline.debug import save_png  # the project's PNG level, written atomically

    out_dir.mkdir(parents=True, exist_ok=True)
    size = 800
    half = 0.5 * float(np.max(coords.format_mm))
    scale = (size / 2 - 20) / half
    for k, p in enumerate(photos):
        img = np.full((size, size, 3), 255, np.uint8)
        m = coords.image_index == k
        a = coords.xy_mm[m]
        d = xy_v[m] - a
        dmax = float(np.max(np.hypot(d[:, 0], d[:, 1]))) if len(d) else 0.0
        gain = (0.06 * size / (dmax * scale)) if dmax > 0 else 1.0
        step = max(1, len(a) // 600)
        for (x, y), (dx, dy) in zip(a[::step], d[::step]):
            p0 = (int(size / 2 + x * scale), int(size / 2 - y * scale))
            p1 = (int(size / 2 + (x + gain * dx) * scale), int(size / 2 - (y + gain * dy) * scale))
            cv2.arrowedLine(img, p0, p1, (160, 60, 0), 1, tipLength=0.25)
        nm = (vpc.image_index == k) & np.char.startswith(vpc.point_id.astype(str), NADIR_PREFIX)
        for (x, y) in vpc.xy_mm[nm]:
            cv2.drawMarker(img, (int(size / 2 + x * scale), int(size / 2 - y * scale)),
                           (0, 0, 220), cv2.MARKER_CROSS, 14, 2)
        cv2.putText(img, f"{p.image}: tilt displacement x{gain:.0f} (max {dmax * 1000:.0f} um)",
                    (10, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        cv2.putText(img, f"omega {p.omega_rad:+.5f} phi {p.phi_rad:+.5f} kappa {p.kappa_rad:+.4f} rad",
                    (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1)
        save_png(out_dir / f"tilt_{k:03d}_{Path(p.image).stem}.png", img)
