"""The exact geometry of a rendered strip: camera, photos, film and scanner, terrain.

Everything here is the truth the renderer draws and the tests compare with; the
pipeline never sees it. Conventions are the contract's (pipeline/geometry.py):
``P - C = s R (x - x0, y - y0, -f)``, ``R = Rx(omega) Ry(phi) Rz(kappa)``; scan
pixels ``(col, row)`` with the top-left pixel centre at ``(0, 0)``; photo mm
``x`` right, ``y`` up in the certificate's fiducial frame.

The film and the scanner together are one affine map per scan: a point at
certificate position ``p`` (mm) lies on the shrunken film at ``D p`` and the
scanner, with the film rotated by ``theta`` and shifted, samples it at
``(col, row) = c + S R(theta) D p`` with ``S = diag(1, -1) / pixel``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.geometry import apply_homogeneous, rotation_matrix

__all__ = ["Photo", "HeightGrid", "film_to_pixel_matrix", "project_to_film",
           "cast_rays", "cast_ray_components", "photo_rays", "MARK_IDS"]

# Mark ids: corners as in the contract's example, sides 5..8 (left, right, top, bottom).
MARK_IDS = {
    "corner": ("1", "2", "3", "4"),
    "side": ("5", "6", "7", "8"),
}


def nominal_mark_positions(layout: str, corner_mm: float, side_mm: float) -> dict[str, tuple[float, float]]:
    """Nominal fiducial positions (mm) for a mark layout."""
    c, s = corner_mm, side_mm
    corner = {"1": (-c, -c), "2": (c, c), "3": (-c, c), "4": (c, -c)}
    side = {"5": (-s, 0.0), "6": (s, 0.0), "7": (0.0, s), "8": (0.0, -s)}
    out: dict[str, tuple[float, float]] = {}
    if "corner" in layout:
        out.update(corner)
    if "side" in layout:
        out.update(side)
    return out


@dataclass(frozen=True)
class Photo:
    """Exterior orientation of one photo (contract convention)."""

    omega_rad: float
    phi_rad: float
    kappa_rad: float
    center_m: np.ndarray  # (3,)

    @property
    def R(self) -> np.ndarray:
        return rotation_matrix(self.omega_rad, self.phi_rad, self.kappa_rad)

    def to_dict(self) -> dict:
        return {"omega_rad": self.omega_rad, "phi_rad": self.phi_rad,
                "kappa_rad": self.kappa_rad, "center_m": [float(v) for v in self.center_m]}


def film_to_pixel_matrix(pixel_mm: float, rotation_rad: float, centre_px: tuple[float, float],
                         shrink: tuple[float, float], shear: float) -> np.ndarray:
    """Certificate mm ``(x, y, 1)`` to scan pixels ``(col, row, 1)`` (3 x 3)."""
    D = np.array([[1.0 + shrink[0], shear], [0.0, 1.0 + shrink[1]]])
    c, s = np.cos(rotation_rad), np.sin(rotation_rad)
    Rt = np.array([[c, -s], [s, c]])
    S = np.diag([1.0, -1.0]) / pixel_mm
    H = np.eye(3)
    H[:2, :2] = S @ Rt @ D
    H[:2, 2] = centre_px
    return H


class HeightGrid:
    """Terrain heights on a regular grid, interpolated bilinearly (exactly, in float64).

    ``Z(X, Y)`` is the bilinear interpolant of ``values[iy, ix]`` at
    ``X = x0_m + ix * cell_m``, ``Y = y0_m + iy * cell_m``; outside the grid the
    border values continue.
    """

    def __init__(self, x0_m: float, y0_m: float, cell_m: float, values: np.ndarray):
        self.x0_m, self.y0_m, self.cell_m = float(x0_m), float(y0_m), float(cell_m)
        self.values = np.ascontiguousarray(values, dtype=np.float64)
        ny, nx = self.values.shape
        self._flat = self.values.ravel()
        self._flat32 = self._flat.astype(np.float32)
        self._nx, self._ny = nx, ny

    def _cells(self, X, Y):
        # float32 input is evaluated in float32 (the renderer's working precision,
        # ~1e-4 m here); anything else in float64 (the truth)
        X, Y = np.asarray(X), np.asarray(Y)
        f32 = X.dtype == np.float32 and Y.dtype == np.float32
        if not f32:
            X, Y = X.astype(float, copy=False), Y.astype(float, copy=False)
        fx = np.clip((X - self.x0_m) / self.cell_m, 0.0, self._nx - 1.0)
        fy = np.clip((Y - self.y0_m) / self.cell_m, 0.0, self._ny - 1.0)
        ix = np.minimum(fx.astype(np.int64), self._nx - 2)
        iy = np.minimum(fy.astype(np.int64), self._ny - 2)
        tx, ty = fx - ix.astype(fx.dtype), fy - iy.astype(fy.dtype)
        i00 = iy * self._nx + ix
        v = self._flat32 if f32 else self._flat
        return tx, ty, v[i00], v[i00 + 1], v[i00 + self._nx], v[i00 + self._nx + 1]

    def height(self, X, Y) -> np.ndarray:
        """Terrain height ``Z`` (m) at ground ``X, Y`` (m), vectorised."""
        tx, ty, a, b, c, d = self._cells(X, Y)
        return (a * (1 - tx) + b * tx) * (1 - ty) + (c * (1 - tx) + d * tx) * ty

    def height_and_gradient(self, X, Y):
        """``Z``, ``dZ/dX``, ``dZ/dY`` of the bilinear interpolant (inside a cell)."""
        tx, ty, a, b, c, d = self._cells(X, Y)
        z = (a * (1 - tx) + b * tx) * (1 - ty) + (c * (1 - tx) + d * tx) * ty
        gx = ((b - a) * (1 - ty) + (d - c) * ty) / self.cell_m
        gy = ((c - a) * (1 - tx) + (d - b) * tx) / self.cell_m
        return z, gx, gy

    @property
    def z_range(self) -> tuple[float, float]:
        return float(self.values.min()), float(self.values.max())

    def max_slope(self) -> float:
        gy, gx = np.gradient(self.values, self.cell_m)
        return float(np.hypot(gx, gy).max())


def photo_rays(camera, photo: Photo, film_mm: np.ndarray) -> np.ndarray:
    """Ground-frame ray directions (N, 3) for recorded film positions (N, 2) mm."""
    ideal = camera.undistort_mm(film_mm) - camera.principal_point_mm
    cam = np.concatenate([ideal, np.full(ideal.shape[:-1] + (1,), -camera.focal_mm)], axis=-1)
    return cam @ photo.R.T


def cast_rays(heights: HeightGrid, centre_m: np.ndarray, dirs: np.ndarray, z_start=None,
              tol_m: float = 1e-9, max_iter: int = 60) -> np.ndarray:
    """First intersection of rays ``C + t d`` (t > 0, d pointing down) with the terrain.

    Parameters
    ----------
    dirs : ndarray, shape (N, 3)
        Ray directions in the ground frame.

    Returns
    -------
    XYZ : ndarray, shape (N, 3)

    See :func:`cast_ray_components`.
    """
    d = np.asarray(dirs, float).reshape(-1, 3)
    X, Y, Z = cast_ray_components(heights, centre_m, d[:, 0], d[:, 1], d[:, 2], z_start,
                                  tol_m, max_iter)
    return np.column_stack([X, Y, Z])


def cast_ray_components(heights: HeightGrid, centre_m, dx, dy, dz, z_start=None,
                        tol_m: float = 1e-9, max_iter: int = 60):
    """Ray casting on arrays of any shape: returns ``X, Y, Z`` of the intersections.

    Newton's method on ``g(Z) = h(X(Z), Y(Z)) - Z`` along each ray. ``g`` falls
    monotonically when the terrain slope times the ray's tangent stays below 1
    (the renderer's terrains are built so), so the root is unique and Newton
    converges from any start; the derivative is bounded away from 0 as a safeguard.
    Each ray stops as soon as its own misclosure is below ``tol_m``, so a ray's
    result never depends on the other rays it is cast with (the renderer's bytes do
    not depend on its block size). The working precision is that of ``dz``
    (float32 in the renderer, float64 for the truth).

    Raises
    ------
    RuntimeError
        When some ray has not converged (terrain too steep for the view angle).
    """
    C = [float(v) for v in centre_m]   # Python floats keep the rays' precision
    dt = np.result_type(dz, np.float32)
    shape = np.shape(dz)
    kx = (np.asarray(dx, dt) / dz).reshape(-1)
    ky = (np.asarray(dy, dt) / dz).reshape(-1)
    if np.any(np.asarray(dz) >= 0):
        raise ValueError("a ray does not point downwards")
    z0, z1 = heights.z_range
    if z_start is None:
        Z = np.full(kx.shape, 0.5 * (z0 + z1), dtype=dt)
    else:
        Z = np.array(z_start, dtype=dt).reshape(-1)
    X = C[0] + (Z - C[2]) * kx
    Y = C[1] + (Z - C[2]) * ky
    idx = None                      # rays still iterating (None: all)
    for _ in range(max_iter):
        if idx is None:
            h, gx, gy = heights.height_and_gradient(X, Y)
            g = h - Z
            bad = np.abs(g) >= tol_m
            if not bad.any():
                break
            idx = np.nonzero(bad)[0]
            g, gx, gy = g[idx], gx[idx], gy[idx]
        else:
            h, gx, gy = heights.height_and_gradient(X[idx], Y[idx])
            g = h - Z[idx]
            keep = np.abs(g) >= tol_m
            if not keep.any():
                break
            idx, g, gx, gy = idx[keep], g[keep], gx[keep], gy[keep]
        k_x, k_y = kx[idx], ky[idx]
        Zi = Z[idx] - g / np.minimum(gx * k_x + gy * k_y - 1.0, -0.1)
        Z[idx] = Zi
        X[idx] = C[0] + (Zi - C[2]) * k_x
        Y[idx] = C[1] + (Zi - C[2]) * k_y
    else:
        worst = float(np.max(np.abs(g)))
        if worst > 1e3 * tol_m:
            raise RuntimeError(f"ray casting did not converge for {len(idx)} rays "
                               f"(max misclosure {worst:.3g} m)")
    return X.reshape(shape), Y.reshape(shape), Z.reshape(shape)


def project_to_film(camera, photo: Photo, XYZ: np.ndarray) -> np.ndarray:
    """Ground points (N, 3) to recorded (distorted) film positions (N, 2) mm.

    Points behind the camera give NaN.
    """
    P = np.asarray(XYZ, float).reshape(-1, 3)
    dcam = (P - photo.center_m) @ photo.R  # R^T (P - C), row-wise
    with np.errstate(divide="ignore", invalid="ignore"):
        ideal = -camera.focal_mm * dcam[:, :2] / dcam[:, 2:3]
    ideal[dcam[:, 2] >= 0] = np.nan
    return camera.distort_mm(ideal + camera.principal_point_mm)


def film_to_pixel(H: np.ndarray, film_mm: np.ndarray) -> np.ndarray:
    return apply_homogeneous(H, film_mm)
