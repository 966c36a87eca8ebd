"""Ideal photo coordinates: scan pixels to photo millimetres (input of stages 3 and 4).

:func:`photo_coordinates` takes every observation row through its scan's interior
orientation (stage 1), reduces it to the principal point and corrects the
certificate's radial distortion; covariances are propagated from pixels. Each
image goes through its own camera where the images were taken with different
cameras (a block whose strip folders hold cameras of their own).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from pipeline.camera import Camera
from pipeline.types import InteriorOrientation, Observations, PhotoCoordinates

__all__ = ["photo_coordinates", "cameras_per_image"]


def cameras_per_image(camera: Camera | Sequence[Camera], n_images: int) -> tuple[Camera, ...]:
    """One camera per image: ``camera`` for all, or the sequence given (one per image)."""
    if isinstance(camera, Camera):
        return (camera,) * n_images
    cams = tuple(camera)
    if len(cams) != n_images:
        raise ValueError(f"{len(cams)} cameras given for {n_images} images")
    return cams


def photo_coordinates(obs: Observations, ios: list[InteriorOrientation],
                      camera: Camera | Sequence[Camera]) -> PhotoCoordinates:
    """Scan pixels to ideal photo millimetres about the principal point.

    Parameters
    ----------
    obs : Observations
        Image measurements (tie points, ``pp:`` transfers, control/check points).
    ios : list of InteriorOrientation
        One per image, in the order of ``obs.images`` (matched by ``io.image``).
    camera : Camera or sequence of Camera
        The calibration certificate (principal point, distortion table, focal
        length), or one per image in the order of ``obs.images`` (images taken with
        different cameras).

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
    cams = cameras_per_image(camera, len(obs.images))
    xy = np.empty_like(px)
    cov = np.empty_like(cov_px)
    for k, (io, cam) in enumerate(zip(ordered, cams)):
        m = obs.image_index == k
        if not np.any(m):
            continue
        rec_mm = io.px_to_mm(px[m])
        xy[m] = cam.reduce_to_principal_point_mm(rec_mm)
        J = _distortion_jacobian(cam, rec_mm) @ io.jacobian_mm_per_px(px[m])
        cov[m] = J @ cov_px[m] @ np.swapaxes(J, 1, 2)
    first = cams[0] if cams else camera
    focals = np.array([float(c.focal_mm) for c in cams])
    return PhotoCoordinates(tuple(obs.images), np.asarray(obs.point_id).astype(str),
                            np.asarray(obs.image_index, dtype=int), xy, cov, px,
                            float(first.focal_mm), np.asarray(first.format_mm, float), ordered,
                            focals if len(set(focals.tolist())) > 1 else None)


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
