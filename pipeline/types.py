"""The small typed data that passes between the stages.

Each stage takes some of these and returns others; only ``project.py`` turns them
into files and back. Arrays inside are numpy; units are in the field names
(``_px`` scan pixels, ``_mm`` photo millimetres, ``_um`` micrometres, ``_rad``
radians, ``_m`` ground metres). Covariances are full 2 x 2 (or n x n) matrices in
the squared unit of the quantity.

Point ids are strings. Besides tie points and control/check ids from the input,
two families of synthetic ids are reserved:

* ``pp:<image>``: the principal point of ``<image>``, observed in that image at the
  principal point and transferred into its neighbours by the tie-point stage;
* ``nadir:<image>``: the nadir point of ``<image>`` (after the tilts are known),
  observed in that image at the origin of its vertical-photo coordinates and in its
  neighbours where the tilt stage places it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from pipeline.geometry import apply_homogeneous, homography_jacobian, rotation_matrix

__all__ = [
    "NADIR_PREFIX",
    "FiducialMark",
    "InteriorOrientation",
    "Observations",
    "PairTiePointStats",
    "TiePoints",
    "RelativeOrientation",
    "PhotoOrientation",
    "PhotoCoordinates",
    "VerticalPhotoCoordinates",
    "StripOrientation",
    "ControlPoint",
    "control_sigma",
    "GeoRaster",
    "DEFAULT_CONTROL_SIGMA_M",
    "Adjustment",
]

NADIR_PREFIX = "nadir:"
"""Prefix of the reserved ids of the nadir points (see the module docstring)."""


# ---------------------------------------------------------------- stage 1
@dataclass(frozen=True)
class FiducialMark:
    """One fiducial mark as found (or not found) in one scan.

    ``status`` is ``'ok'`` (used in the fit), ``'rejected'`` (found but excluded,
    see ``reason``) or ``'missing'`` (not found; ``col``/``row`` are NaN).
    """

    id: str
    col_px: float
    row_px: float
    status: str
    score: float = float("nan")          # template correlation, -1..1
    contrast: float = float("nan")       # mark minus background, in DN
    sigma_px: float = float("nan")       # precision of the centre, px
    residual_um: tuple[float, float] = (float("nan"), float("nan"))  # fit residual (x, y)
    reason: str = ""


@dataclass(frozen=True)
class InteriorOrientation:
    """Scan pixels to photo millimetres (the certificate's fiducial frame).

    ``pixel_to_mm`` is a 3 x 3 homogeneous matrix on ``(col, row, 1)``; for the
    similarity and affine models its last row is ``(0, 0, 1)``.
    """

    image: str
    model: str                       # 'similarity' | 'affine' | 'projective'
    pixel_to_mm: np.ndarray          # (3, 3)
    marks: tuple[FiducialMark, ...]
    rms_um: float                    # RMS of the residuals at the marks used
    sigma0_um: float                 # a-posteriori standard error of unit weight
    pixel_size_um: tuple[float, float]  # along col and along row
    rotation_deg: float = 0.0        # scan's rotation against the nominal frame
    warnings: tuple[str, ...] = ()
    redundancy: int = 0              # 2 * marks used - parameters of the model
    doubts: tuple[str, ...] = ()     # why the orientation cannot be verified (status 'unverified')
    turn_deg: int = 0                # the film turned on the scanner, counter-clockwise on the screen
                                     # (0, 90, 180, 270; pixel_to_mm includes it: stage 1's turn.py)
    data_strip_side: str | None = None   # the photo frame's side (as read) beside which the scan shows
                                         # a clear data strip; None where none is clear

    @property
    def status(self) -> str:
        """The traffic-light verdict of the contract: ``'ok'`` (verified) or ``'unverified'``
        (computed, but ``doubts`` say why it cannot be checked); a refused scan has no
        InteriorOrientation (``FiducialError``), its status is ``'failed'``."""
        return "unverified" if self.doubts else "ok"

    def px_to_mm(self, px: np.ndarray) -> np.ndarray:
        """Scan pixels ``(N, 2)`` as ``(col, row)`` to photo mm ``(N, 2)`` as ``(x, y)``."""
        return apply_homogeneous(self.pixel_to_mm, px)

    def mm_to_px(self, xy_mm: np.ndarray) -> np.ndarray:
        """Photo mm ``(N, 2)`` to scan pixels ``(N, 2)``."""
        return apply_homogeneous(np.linalg.inv(self.pixel_to_mm), xy_mm)

    def jacobian_mm_per_px(self, px: np.ndarray) -> np.ndarray:
        """d(x, y)/d(col, row) at each pixel, shape ``(N, 2, 2)`` (to propagate covariances)."""
        return homography_jacobian(self.pixel_to_mm, px)


# ---------------------------------------------------------------- stage 2
@dataclass(frozen=True)
class Observations:
    """Image measurements of points: one row per (point, image).

    The common currency of the stages after the interior orientation: the tie-point
    matcher returns its measurements in this form, ``measurements.csv`` is read
    into it, and the tilt stage returns photo coordinates in the same layout
    (see :class:`VerticalPhotoCoordinates`).
    """

    images: tuple[str, ...]          # strip order; ``image_index`` refers to it
    point_id: np.ndarray             # (M,) str
    image_index: np.ndarray          # (M,) int
    px: np.ndarray                   # (M, 2) col, row as measured (before any correction)
    cov_px: np.ndarray               # (M, 2, 2) px^2

    def __len__(self) -> int:
        return len(self.point_id)

    def select(self, mask: np.ndarray) -> "Observations":
        """The rows where ``mask`` is true."""
        return Observations(self.images, self.point_id[mask], self.image_index[mask],
                            self.px[mask], self.cov_px[mask])

    def in_image(self, index: int) -> "Observations":
        return self.select(self.image_index == index)

    @staticmethod
    def concatenate(parts: list["Observations"]) -> "Observations":
        images = parts[0].images
        if any(p.images != images for p in parts):
            raise ValueError("observations of different strips cannot be joined")
        return Observations(images,
                            np.concatenate([p.point_id for p in parts]),
                            np.concatenate([p.image_index for p in parts]),
                            np.concatenate([p.px for p in parts]),
                            np.concatenate([p.cov_px for p in parts]))


@dataclass(frozen=True)
class PairTiePointStats:
    """Figures of the matching of one overlapping pair."""

    left: str
    right: str
    n_candidates: int
    n_tiepoints: int
    median_sigma_px: float
    cells_covered: int               # of the 3 x 3 division of the overlap
    n_rejected: dict = field(default_factory=dict)  # reason -> count
    principal_point_transfer_px: dict = field(default_factory=dict)  # "pp:<img> -> <img>": [col,row]


@dataclass(frozen=True)
class TiePoints:
    """Output of the tie-point stage."""

    observations: Observations
    pairs: tuple[PairTiePointStats, ...]
    correlation: np.ndarray          # (M,) per observation row (1 for the reference row)


# ---------------------------------------------------------------- stages 3 and 4 input
@dataclass(frozen=True)
class PhotoCoordinates:
    """Ideal photo coordinates of every observation row.

    The output of :func:`pipeline.stages.photo.photo_coordinates`, the input of the
    relative orientation (stage 3) and of the tilt correction (stage 4). Rows are
    those of the :class:`Observations` they came from, in the same order. ``xy_mm``
    is reduced to the principal point and free of the certificate's radial
    distortion (each image's own camera's); ``cov_mm2`` is its 2 x 2 covariance.
    ``focal_mm`` is the first image's focal length; ``image_focal_mm`` holds every
    image's where the images were taken with different cameras (a block whose
    strips have cameras of their own), else it is None and ``focal_mm`` is every
    image's: use :meth:`focal_of` and :meth:`row_focal_mm`.
    """

    images: tuple[str, ...]
    point_id: np.ndarray             # (M,) str
    image_index: np.ndarray          # (M,) int
    xy_mm: np.ndarray                # (M, 2) ideal, about the principal point
    cov_mm2: np.ndarray              # (M, 2, 2)
    px: np.ndarray                   # (M, 2) the scan pixels they came from
    focal_mm: float
    format_mm: np.ndarray            # (2,) the photo format, for drawing and standard positions
    ios: tuple[InteriorOrientation, ...]  # per image, in strip order
    image_focal_mm: np.ndarray | None = None   # (n_images,) where the images' focal lengths differ

    def __len__(self) -> int:
        return len(self.point_id)

    def focal_of(self, index: int) -> float:
        """The focal length (mm) of image ``index``."""
        return self.focal_mm if self.image_focal_mm is None else float(self.image_focal_mm[index])

    def row_focal_mm(self, rows=None) -> np.ndarray:
        """The focal length (mm) of the image of each row (``rows``: indices or a mask; all)."""
        idx = self.image_index if rows is None else self.image_index[rows]
        if self.image_focal_mm is None:
            return np.full(len(idx), float(self.focal_mm))
        return np.asarray(self.image_focal_mm, float)[idx]

    def in_image(self, index: int) -> "PhotoCoordinates":
        """The rows observed in image ``index``."""
        m = self.image_index == index
        return PhotoCoordinates(self.images, self.point_id[m], self.image_index[m],
                                self.xy_mm[m], self.cov_mm2[m], self.px[m], self.focal_mm,
                                self.format_mm, self.ios, self.image_focal_mm)


# ---------------------------------------------------------------- stage 3
@dataclass(frozen=True)
class RelativeOrientation:
    """Dependent relative orientation of ``right`` to ``left`` from y-parallaxes.

    ``rotation`` takes the right photo's camera-frame vectors into the left
    photo's camera frame; ``base_unit`` is the direction from the left to the
    right projection centre in the left camera frame.
    """

    left: str
    right: str
    rotation: np.ndarray             # (3, 3)
    base_unit: np.ndarray            # (3,)
    parameters: tuple[str, ...]      # names of the estimated parameters
    values: np.ndarray               # (P,)
    covariance: np.ndarray           # (P, P)
    sigma0: float
    point_id: np.ndarray             # (N,) str, the tie points used or rejected
    y_parallax_before_um: np.ndarray  # (N,) before orientation (photos as vertical)
    y_parallax_after_um: np.ndarray  # (N,) residual after orientation
    inlier: np.ndarray               # (N,) bool
    y_parallax_rms_um: float         # RMS after, inliers only
    iterations: int = 0
    von_gruber: dict = field(default_factory=dict)  # the six-point cross-check


@dataclass(frozen=True)
class PhotoOrientation:
    """Absolute tilts of one photo in the contract's convention, with standard errors."""

    image: str
    omega_rad: float
    phi_rad: float
    kappa_rad: float
    sigma_omega_rad: float
    sigma_phi_rad: float
    sigma_kappa_rad: float
    levelling: str                   # 'control' (3D similarity to height control) | 'terrain-plane'

    def rotation(self) -> np.ndarray:
        return rotation_matrix(self.omega_rad, self.phi_rad, self.kappa_rad)


@dataclass(frozen=True)
class StripOrientation:
    """Absolute orientation of every photo of a strip (stage 3 output,
    :func:`pipeline.stages.parallax.orient_strip`).

    ``centers`` and ``points_XYZ`` are in the levelled frame: ground metres when
    ``levelling == 'control'``; otherwise a frame whose Z is the normal of the
    terrain's best-fitting plane, X along the first photo's x axis, and unit the
    first base. ``vertical_cov_rad2`` is the covariance of the error of that frame's
    vertical common to all photos (about X, about Y; zero when levelled by
    control): it is not in ``rotation_covariance`` nor in the photos' sigmas, which
    are relative to the levelling.
    """

    photos: tuple[PhotoOrientation, ...]
    levelling: str                   # 'control' | 'terrain-plane'
    notes: tuple[str, ...]
    centers: np.ndarray              # (n_images, 3) projection centres
    rotation_covariance: np.ndarray  # (n_images, 3, 3) of (omega, phi, kappa), rad^2
    point_id: np.ndarray             # (P,) str, the points of the strip model
    points_XYZ: np.ndarray           # (P, 3)
    sigma0: float                    # of the final joint adjustment
    scales: np.ndarray               # (n_images - 1,) the base lengths carried through the strip
    extra: dict = field(default_factory=dict)
    vertical_cov_rad2: np.ndarray = field(default_factory=lambda: np.zeros((2, 2)))


# ---------------------------------------------------------------- stage 4
@dataclass(frozen=True)
class VerticalPhotoCoordinates:
    """Image coordinates on the equivalent vertical photos (stage 4 output).

    For each observation row: ``xy_mm`` in the equivalent truly vertical photo of
    the same projection centre and focal length, with the nadir point as origin,
    axes ``x``, ``y`` those of the photo turned about the vertical only (so they
    keep the photo's kappa), and their 2 x 2 covariance in mm^2. Rows with ids
    ``nadir:<image>`` carry the nadir points (see the module docstring).
    """

    images: tuple[str, ...]
    point_id: np.ndarray             # (M,) str
    image_index: np.ndarray          # (M,) int
    xy_mm: np.ndarray                # (M, 2)
    cov_mm2: np.ndarray              # (M, 2, 2)
    focal_mm: float
    nadir_px: np.ndarray             # (n_images, 2) the nadir point in each scan, px

    def in_image(self, index: int) -> "VerticalPhotoCoordinates":
        m = self.image_index == index
        return VerticalPhotoCoordinates(self.images, self.point_id[m], self.image_index[m],
                                        self.xy_mm[m], self.cov_mm2[m], self.focal_mm,
                                        self.nadir_px)


# ---------------------------------------------------------------- stage 5 input
@dataclass(frozen=True)
class ControlPoint:
    """A ground control or check point from ``control.csv``."""

    id: str
    X_m: float
    Y_m: float
    Z_m: float | None
    role: str                        # 'control' | 'check'
    # Where the point has a precision of its own (automatic control from a modern
    # reference): the standard error of X and Y, and of Z, metres; None: the
    # adjustment's ``control_sigma_m``.
    sigma_m: float | None = None
    sigma_z_m: float | None = None
    source: str = ""                 # '' for control.csv; else e.g. 'reference ortho.tif'


def control_sigma(c: ControlPoint, default_m: float, z: bool = False) -> float:
    """The standard error of ``c``'s X, Y (or, with ``z``, its Z) in metres: its own
    where it has one, else ``default_m``."""
    own = c.sigma_z_m if z else c.sigma_m
    return float(default_m if own is None else own)


@dataclass(frozen=True)
class GeoRaster:
    """A georeferenced raster (a GeoTIFF's band(s)), row 0 north.

    The centre of pixel ``(col, row)`` is at ``X = x0_m + col * cell_m``,
    ``Y = y0_m - row * cell_m`` in the projected CRS ``crs`` (an authority string
    pyproj knows, e.g. ``'EPSG:32633'``). ``values`` is ``(rows, cols)`` or
    ``(rows, cols, bands)``; ``nodata`` marks cells without data (NaN: none given).
    ``accuracy_m`` is the stated standard error of the values (a DEM's height
    accuracy), NaN where the file states none.
    """

    path: str
    values: np.ndarray
    x0_m: float
    y0_m: float
    cell_m: float
    crs: str
    nodata: float = float("nan")
    accuracy_m: float = float("nan")

    @property
    def shape(self) -> tuple[int, int]:
        return self.values.shape[:2]

    def bounds(self) -> tuple[float, float, float, float]:
        """``(xmin, xmax, ymin, ymax)`` of the cells' outer edges, metres."""
        r, c = self.shape
        h = 0.5 * self.cell_m
        return (self.x0_m - h, self.x0_m + (c - 1) * self.cell_m + h,
                self.y0_m - (r - 1) * self.cell_m - h, self.y0_m + h)

    def to_pixel(self, X, Y):
        """Ground ``X, Y`` to fractional ``(col, row)``."""
        return (np.asarray(X, float) - self.x0_m) / self.cell_m, (self.y0_m - np.asarray(Y, float)) / self.cell_m

    def to_ground(self, col, row):
        """Fractional ``(col, row)`` to ground ``X, Y``."""
        return self.x0_m + np.asarray(col, float) * self.cell_m, self.y0_m - np.asarray(row, float) * self.cell_m


DEFAULT_CONTROL_SIGMA_M = 0.05
"""Default standard error of one ground control coordinate (X, Y in stage 5, also Z
in the levelling of stage 3), metres: the level of a good historical geodetic or
map-derived control point, for every ``ControlPoint`` without a precision of its
own (``sigma_m``); pass ``control_sigma_m`` to change it."""


# ---------------------------------------------------------------- stage 5 output
@dataclass(frozen=True)
class Adjustment:
    """Ground coordinates of every triangulated point with their covariances.

    Residual conventions: a control residual is ``adjusted minus given``; a check
    point difference is ``triangulated minus given``, both ground metres.
    ``datum`` names the datum (:mod:`pipeline.stages.datum`); ``relative`` is true
    for a local datum (fewer than two control points): coordinates and standard
    errors are then relative to it and check points are not compared.
    """

    method: str                      # 'network' (simultaneous) | 'sequential' (pairs, strip, transform)
    point_id: np.ndarray             # (P,) str
    kind: np.ndarray                 # (P,) 'tie' | 'control' | 'check'
    XY_m: np.ndarray                 # (P, 2)
    cov_XY_m2: np.ndarray            # (P, 2, 2)
    n_photos: np.ndarray             # (P,) int
    sigma0: float
    redundancy: int
    control_id: np.ndarray           # (C,) str
    control_residual_m: np.ndarray   # (C, 2)
    check_id: np.ndarray             # (K,) str
    check_difference_m: np.ndarray   # (K, 2)
    stations_XY_m: np.ndarray        # (n_images, 2) the nadir points on the ground
    notes: tuple[str, ...] = ()
    extra: dict = field(default_factory=dict)   # method-specific figures for the report
    datum: str = ""
    relative: bool = False
