"""The camera calibration certificate and the photo-coordinate conventions.

Photo coordinates are millimetres in the frame of the certificate: origin at the
fiducial centre, ``x`` to the right, ``y`` up, as the positive is viewed with the
emulsion away from the viewer. The principal point ``(x0, y0)`` is given in this
frame. Radial distortion ``dr(r)`` is the certificate's table, positive outwards:
an ideal (distortion-free) image point at radius ``r`` from the principal point is
recorded at radius ``r + dr(r)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy.interpolate import CubicSpline

__all__ = ["Camera", "CameraError", "load_camera", "camera_from_dict", "MARK_SHAPES"]

MARK_SHAPES = ("cross", "dot", "ring", "circle_cross", "notch")
"""Shape hints for fiducial marks that the detector can build a template for."""


class CameraError(ValueError):
    """A calibration certificate that cannot be used; the message names file and field."""


@dataclass(frozen=True)
class Camera:
    """A metric camera's calibration certificate.

    Attributes
    ----------
    name : str
        The camera's name as written on the certificate.
    focal_mm : float
        Calibrated focal length (principal distance), mm.
    principal_point_mm : ndarray, shape (2,)
        Principal point ``(x0, y0)`` in the fiducial frame, mm.
    format_mm : ndarray, shape (2,)
        Photo format (width, height), mm.
    fiducial_ids : tuple of str
        Ids of the fiducial marks, in the certificate's order.
    fiducials_mm : ndarray, shape (K, 2)
        Calibrated fiducial positions ``(x, y)``, mm, in the order of ``fiducial_ids``.
    mark_shape : str or None
        Shape hint (one of :data:`MARK_SHAPES`) or None when not given.
    mark_size_mm : float or None
        Overall size of one mark, mm.
    mark_template : Path or None
        A template image of one mark, when the certificate names one.
    distortion_r_mm, distortion_dr_um : ndarray or None
        The radial distortion table (radius, mm; distortion, micrometres).
    """

    name: str
    focal_mm: float
    principal_point_mm: np.ndarray
    format_mm: np.ndarray
    fiducial_ids: tuple[str, ...]
    fiducials_mm: np.ndarray
    mark_shape: str | None = None
    mark_size_mm: float | None = None
    mark_template: Path | None = None
    distortion_r_mm: np.ndarray | None = None
    distortion_dr_um: np.ndarray | None = None
    _spline: CubicSpline | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.distortion_r_mm is not None and self._spline is None:
            object.__setattr__(self, "_spline", _distortion_spline(
                self.distortion_r_mm, self.distortion_dr_um))

    # -- radial distortion -------------------------------------------------
    @property
    def has_distortion(self) -> bool:
        return self._spline is not None

    def radial_distortion_mm(self, r_mm: np.ndarray) -> np.ndarray:
        """Radial distortion ``dr`` (mm) at ideal radius ``r_mm`` (mm), positive outwards.

        A natural cubic spline through the table (smooth, exact at the table's
        radii); beyond the last radius it continues along the end tangent.
        Zero everywhere when the certificate has no table.
        """
        r = np.asarray(r_mm, dtype=float)
        if self._spline is None:
            return np.zeros_like(r)
        r_max = float(self.distortion_r_mm[-1])
        inside = self._spline(np.clip(r, 0.0, r_max))
        slope = self._spline(r_max, 1)
        return 1e-3 * np.where(r > r_max, inside + slope * (r - r_max), inside)

    def distort_mm(self, xy_ideal_mm: np.ndarray) -> np.ndarray:
        """Ideal photo coordinates to recorded (distorted) ones, both in the fiducial frame."""
        xy = np.asarray(xy_ideal_mm, dtype=float)
        d = xy - self.principal_point_mm
        r = np.hypot(d[..., 0], d[..., 1])
        scale = np.where(r > 0, 1.0 + self.radial_distortion_mm(r) / np.where(r > 0, r, 1.0), 1.0)
        return self.principal_point_mm + d * scale[..., None]

    def undistort_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """Recorded photo coordinates to ideal ones, both in the fiducial frame.

        Inverts :meth:`distort_mm` by fixed-point iteration on the radius (the
        distortion is micrometres on radii of centimetres, so three steps reach
        1e-12 mm).
        """
        xy = np.asarray(xy_mm, dtype=float)
        d = xy - self.principal_point_mm
        r_rec = np.hypot(d[..., 0], d[..., 1])
        r = r_rec.copy()
        for _ in range(6):
            r = r_rec - self.radial_distortion_mm(r)
        scale = np.where(r_rec > 0, r / np.where(r_rec > 0, r_rec, 1.0), 1.0)
        return self.principal_point_mm + d * scale[..., None]

    def reduce_to_principal_point_mm(self, xy_mm: np.ndarray) -> np.ndarray:
        """Recorded fiducial-frame coordinates to ideal coordinates about the principal point."""
        return self.undistort_mm(xy_mm) - self.principal_point_mm

    def fiducial_mm(self, fid: str) -> np.ndarray:
        """Calibrated position of fiducial ``fid`` (mm)."""
        return self.fiducials_mm[self.fiducial_ids.index(fid)]

    def to_dict(self) -> dict:
        """The certificate in the contract's ``camera.json`` form."""
        d = {
            "name": self.name,
            "focal_length_mm": float(self.focal_mm),
            "principal_point_mm": [float(v) for v in self.principal_point_mm],
            "format_mm": [float(v) for v in self.format_mm],
            "fiducials_mm": {k: [float(v) for v in xy]
                             for k, xy in zip(self.fiducial_ids, self.fiducials_mm)},
        }
        if self.mark_shape or self.mark_template:
            mark = {"shape": str(self.mark_template or self.mark_shape)}
            if self.mark_size_mm is not None:
                mark["size_mm"] = float(self.mark_size_mm)
            d["fiducial_mark"] = mark
        if self.distortion_r_mm is not None:
            d["radial_distortion"] = {"r_mm": [float(v) for v in self.distortion_r_mm],
                                      "dr_um": [float(v) for v in self.distortion_dr_um]}
        return d


def _distortion_spline(r_mm: np.ndarray, dr_um: np.ndarray) -> CubicSpline:
    return CubicSpline(np.asarray(r_mm, float), np.asarray(dr_um, float), bc_type="natural")


def load_camera(path: str | Path) -> Camera:
    """Read and validate ``camera.json``.

    Raises
    ------
    CameraError
        Naming the file and every field that is missing or wrong.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CameraError(f"{path}: missing (the calibration certificate camera.json is required)") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CameraError(f"{path}: cannot be read ({exc})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CameraError(f"{path}: not valid JSON (line {exc.lineno}, column {exc.colno}: {exc.msg})") from None
    return camera_from_dict(data, source=str(path), base_dir=path.parent)


def _is_num(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _pair(data: dict, key: str, problems: list[str]) -> np.ndarray | None:
    v = data.get(key)
    if v is None:
        problems.append(f"{key}: missing")
        return None
    if not (isinstance(v, list) and len(v) == 2 and all(map(_is_num, v))):
        problems.append(f"{key}: must be [number, number], got {v!r}")
        return None
    return np.array(v, dtype=float)


def camera_from_dict(data: dict, source: str = "camera.json", base_dir: Path | None = None) -> Camera:
    """Build a :class:`Camera` from the parsed ``camera.json``; see :func:`load_camera`."""
    problems: list[str] = []
    if not isinstance(data, dict):
        raise CameraError(f"{source}: must hold a JSON object")
    name = data.get("name", "")
    if not isinstance(name, str):
        problems.append("name: must be a string")
        name = str(name)
    focal = data.get("focal_length_mm")
    if focal is None:
        problems.append("focal_length_mm: missing")
    elif not _is_num(focal) or focal <= 0:
        problems.append(f"focal_length_mm: must be a positive number, got {focal!r}")
    pp = _pair(data, "principal_point_mm", problems)
    fmt = _pair(data, "format_mm", problems)
    if fmt is not None and np.any(fmt <= 0):
        problems.append(f"format_mm: must be positive, got {fmt.tolist()}")
    fids = data.get("fiducials_mm")
    ids: list[str] = []
    xy: list[list[float]] = []
    if fids is None:
        problems.append("fiducials_mm: missing")
    elif not isinstance(fids, dict) or len(fids) < 2:
        problems.append("fiducials_mm: must map at least two mark ids to [x, y]")
    else:
        for k, v in fids.items():
            if isinstance(v, list) and len(v) == 2 and all(map(_is_num, v)):
                ids.append(str(k))
                xy.append([float(v[0]), float(v[1])])
            else:
                problems.append(f"fiducials_mm.{k}: must be [number, number], got {v!r}")
        if len(xy) >= 2 and len({tuple(p) for p in xy}) < len(xy):
            problems.append("fiducials_mm: two marks share one position")
    shape, size, template = _mark_hint(data.get("fiducial_mark"), problems, base_dir)
    r_tab, dr_tab = _distortion_table(data.get("radial_distortion"), problems)
    if problems:
        raise CameraError(f"{source}: " + "; ".join(problems))
    return Camera(name=name, focal_mm=float(focal), principal_point_mm=pp, format_mm=fmt,
                  fiducial_ids=tuple(ids), fiducials_mm=np.array(xy, dtype=float),
                  mark_shape=shape, mark_size_mm=size, mark_template=template,
                  distortion_r_mm=r_tab, distortion_dr_um=dr_tab)


def _mark_hint(mark, problems: list[str], base_dir: Path | None):
    if mark is None:
        return None, None, None
    if not isinstance(mark, dict):
        problems.append("fiducial_mark: must be an object {shape, size_mm}")
        return None, None, None
    shape = mark.get("shape")
    size = mark.get("size_mm")
    template = None
    if size is not None and (not _is_num(size) or size <= 0):
        problems.append(f"fiducial_mark.size_mm: must be a positive number, got {size!r}")
        size = None
    if shape is None:
        return None, size, None
    if not isinstance(shape, str):
        problems.append("fiducial_mark.shape: must be a string")
        return None, size, None
    if shape in MARK_SHAPES:
        return shape, size, None
    # Otherwise a path to a template image, which must stay inside the scan folder.
    if base_dir is None:
        problems.append(f"fiducial_mark.shape: unknown shape {shape!r}")
        return None, size, None
    cand = (base_dir / shape).resolve()
    if base_dir.resolve() not in cand.parents:
        problems.append(f"fiducial_mark.shape: template {shape!r} lies outside the scan folder")
    elif not cand.is_file():
        problems.append(f"fiducial_mark.shape: {shape!r} is neither a known shape "
                        f"({', '.join(MARK_SHAPES)}) nor a template image in the scan folder")
    else:
        template = cand
    return None, size, template


def _distortion_table(tab, problems: list[str]):
    if tab is None:
        return None, None
    if not isinstance(tab, dict):
        problems.append("radial_distortion: must be an object {r_mm, dr_um}")
        return None, None
    r, dr = tab.get("r_mm"), tab.get("dr_um")
    ok = (isinstance(r, list) and isinstance(dr, list) and len(r) == len(dr) >= 3
          and all(map(_is_num, r)) and all(map(_is_num, dr)))
    if not ok:
        problems.append("radial_distortion: r_mm and dr_um must be number lists of equal length (3 or more)")
        return None, None
    r_arr, dr_arr = np.array(r, float), np.array(dr, float)
    if np.any(np.diff(r_arr) <= 0) or r_arr[0] < 0:
        problems.append("radial_distortion.r_mm: must increase strictly from a radius >= 0")
        return None, None
    if r_arr[0] > 0:  # the distortion at the principal point is zero by definition
        r_arr, dr_arr = np.r_[0.0, r_arr], np.r_[0.0, dr_arr]
    return r_arr, dr_arr
