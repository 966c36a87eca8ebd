"""Ideal photo coordinates: scan pixels to photo millimetres (input of stages 3 and 4).

:func:`photo_coordinates` takes every observation row through its scan's interior
orientation (stage 1), reduces it to the principal point and corrects the
certificate's radial distortion; covariances are propagated from pixels.
"""

from __future__ import annotations

import numpy as np

from pipeline.camera import Camera
from pipeline.types import InteriorOrientation, Observations, PhotoCoordinates

__all__ = ["photo_coordinates"]


def photo_coordinates(obs: Observations, ios: list[InteriorOrientation],
                      camera: Camera) -> PhotoCoordinates:
    """Scan pixels to ideal photo millimetres about the principal point.

    Parameters
    ----------
    obs : Observations
        Image measurements (tie points, ``pp:`` transfers, control/check points).
    ios : list of InteriorOrientation
        One per image, in the order of ``obs.images`` (matched by ``io.image``).
    camera : Camera
        The calibration certificate (principal point, distortion table).

    Returns
    -------
    PhotoCoordinates
        ``xy_mm = camera.reduce_to_principal_point_mm(io.px_to_mm(px))`` per row, and
        ``cov_mm2 = J cov_px J^T`` with ``J`` the product of the interior orientation's
        Jacobian and the (numerically differentiated) distortion correction's.

    Raises
    ------
    ValueError
        When an image has no interior orientation, or a row is not finite.
    """
    by_name = {io.image: io for io in ios}
    missing = [im for im in obs.images if im not in by_name]
    if missing:
        raise ValueError(f"photo_coordinates: no interior orientation for image(s) {missing}")
    ordered = tuple(by_name[im] for im in obs.images)
    px = np.asarray(obs.px, dtype=float).reshape(-1, 2)
    cov_px = np.asarray(obs.cov_px, dtype=float).reshape(-1, 2, 2)
    bad = ~(np.all(np.isfinite(px), axis=1) & np.all(np.isfinite(cov_px), axis=(1, 2)))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(f"photo_coordinates: observation of {obs.point_id[i]!r} in "
                         f"{obs.images[obs.image_index[i]]} is not finite")
    xy = np.empty_like(px)
    cov = np.empty_like(cov_px)
    for k, io in enumerate(ordered):
        m = obs.image_index == k
        if not np.any(m):
            continue
        rec_mm = io.px_to_mm(px[m])
        xy[m] = camera.reduce_to_principal_point_mm(rec_mm)
        J = _distortion_jacobian(camera, rec_mm) @ io.jacobian_mm_per_px(px[m])
        cov[m] = J @ cov_px[m] @ np.swapaxes(J, 1, 2)
    return PhotoCoordinates(tuple(obs.images), np.asarray(obs.point_id).astype(str),
                            np.asarray(obs.image_index, dtype=int), xy, cov, px,
                            float(camera.focal_mm), np.asarray(camera.format_mm, float), ordered)


def _distortion_jacobian(camera: Camera, rec_mm: np.ndarray) -> np.ndarray:
    """d(ideal)/d(recorded) of the distortion correction, (N, 2, 2), by central differences."""
    h = 1e-4  # mm; the table varies over centimetres, so the error is ~1e-12
    J = np.empty((len(rec_mm), 2, 2))
    for j in range(2):
        d = np.zeros(2)
        d[j] = h
        J[:, :, j] = (camera.reduce_to_principal_point_mm(rec_mm + d)
                      - camera.reduce_to_principal_point_mm(rec_mm - d)) / (2 * h)
    return J
