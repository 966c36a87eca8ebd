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
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:                      # imported where a spline is built: scipy.interpolate
    from scipy.interpolate import CubicSpline   # costs 0.7 s at start-up otherwise

__all__ = ["Camera", "CameraError", "load_camera", "camera_from_dict", "MARK_SHAPES", "LAYOUTS",
           "camera_library", "library_entry", "library_layout", "layout_from_distances"]

MARK_SHAPES = ("cross", "dot", "ring", "circle_cross", "notch")
"""Shape hints for fiducial marks that the detector can build a template for."""

LAYOUTS = ("certificate", "nominal", "estimated", "distances")
# The sides of the photo frame (x right, y up) a camera's data strip can lie beside.
DATA_STRIP_SIDES = ("left", "right", "top", "bottom")
"""Where ``fiducials_mm`` come from: a calibration certificate, a nominal layout (the
camera library's, or one written by hand), estimated from the scans of a roll
(``radtri camera``), or solved from a certificate's distances between the marks."""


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
    model : str or None
        The camera model of the library (:func:`camera_library`) the file names.
    layout : str
        Where ``fiducials_mm`` come from, one of :data:`LAYOUTS`.
    layout_source : str
        The layout's source in words (empty for a certificate).
    fiducial_sigma_mm : ndarray, shape (K, 2), or None
        Standard errors of ``fiducials_mm`` (x, y), mm, where known.
    data_strip : str or None
        The side of the photo frame (``fiducials_mm``'s: x right, y up) beside which the
        camera prints its data strip, one of :data:`DATA_STRIP_SIDES`; None where the file
        does not say (camera.json's ``"data_strip"``; a library layout's own). Stage 1 tells
        a turned scan of a symmetric layout by it (:mod:`pipeline.stages.fiducials.turn`).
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
    model: str | None = None
    layout: str = "certificate"
    layout_source: str = ""
    fiducial_sigma_mm: np.ndarray | None = None
    data_strip: str | None = None
    _spline: CubicSpline | None = field(default=None, repr=False, compare=False)

    def _distortion(self) -> CubicSpline | None:
        """The spline through the distortion table, built at its first use, not when the
        camera is read: ``scipy.interpolate`` costs 0.5-0.8 s of CPU to import, and a run
        served from its cache never evaluates the distortion (issue 21f)."""
        if self._spline is None and self.distortion_r_mm is not None:
            object.__setattr__(self, "_spline", _distortion_spline(
                self.distortion_r_mm, self.distortion_dr_um))
        return self._spline

    @property
    def layout_nominal(self) -> bool:
        """True when the marks' positions are nominal, not calibrated or estimated."""
        return self.layout == "nominal"

    def layout_note(self) -> str:
        """The sentence the verdicts carry about a layout that is not a certificate's."""
        if self.layout == "certificate":
            return ""
        what = {"nominal": "nominal (not calibrated: expect 0.1-0.5 mm off on an old camera)",
                "estimated": "estimated from the scans of a roll",
                "distances": "solved from the certificate's distances between the marks"}[self.layout]
        src = f" ({self.layout_source})" if self.layout_source else ""
        return f"fiducial layout {what}{src}"

    # -- radial distortion -------------------------------------------------
    @property
    def has_distortion(self) -> bool:
        return self.distortion_r_mm is not None

    def radial_distortion_mm(self, r_mm: np.ndarray) -> np.ndarray:
        """Radial distortion ``dr`` (mm) at ideal radius ``r_mm`` (mm), positive outwards.

        A natural cubic spline through the table (smooth, exact at the table's
        radii); beyond the last radius it continues along the end tangent.
        Zero everywhere when the certificate has no table.
        """
        r = np.asarray(r_mm, dtype=float)
        spline = self._distortion()
        if spline is None:
            return np.zeros_like(r)
        r_max = float(self.distortion_r_mm[-1])
        inside = spline(np.clip(r, 0.0, r_max))
        slope = spline(r_max, 1)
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
        if self.model:
            d["model"] = self.model
        if self.layout != "certificate":
            d["fiducial_layout"] = self.layout
        if self.layout_source:
            d["fiducial_layout_source"] = self.layout_source
        if self.fiducial_sigma_mm is not None:
            d["fiducial_sigma_mm"] = {k: [float(v) for v in s]
                                      for k, s in zip(self.fiducial_ids, self.fiducial_sigma_mm)}
        if self.data_strip:
            d["data_strip"] = self.data_strip
        return d


def _distortion_spline(r_mm: np.ndarray, dr_um: np.ndarray) -> CubicSpline:
    from scipy.interpolate import CubicSpline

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
    entry = _model_entry(data.get("model"), problems)
    if fmt is None and entry is not None and entry.get("format_mm") and "format_mm" not in data:
        problems[:] = [p for p in problems if not p.startswith("format_mm")]
        fmt = np.array(entry["format_mm"], dtype=float)
    if pp is None and entry is not None and "principal_point_mm" not in data:
        # a model without a certificate: the principal point at the fiducial centre, said so
        problems[:] = [p for p in problems if not p.startswith("principal_point_mm")]
        pp = np.zeros(2)
    ids, xy, sigma, layout, layout_source = _fiducials(data, entry, problems)
    mark = data.get("fiducial_mark")
    if mark is None and entry is not None:
        mark = entry.get("fiducial_mark")
    shape, size, template = _mark_hint(mark, problems, base_dir)
    r_tab, dr_tab = _distortion_table(data.get("radial_distortion"), problems)
    strip = _data_strip(data, entry if layout == "nominal" and "fiducials_mm" not in data else None, problems)
    if problems:
        raise CameraError(f"{source}: " + "; ".join(problems))
    if not name and entry is not None:
        name = f"{entry['model']} (nominal layout)" if layout == "nominal" else entry["model"]
    return Camera(name=name, focal_mm=float(focal), principal_point_mm=pp, format_mm=fmt,
                  fiducial_ids=tuple(ids), fiducials_mm=np.array(xy, dtype=float),
                  mark_shape=shape, mark_size_mm=size, mark_template=template,
                  distortion_r_mm=r_tab, distortion_dr_um=dr_tab,
                  model=entry["model"] if entry is not None else None, layout=layout,
                  layout_source=layout_source, fiducial_sigma_mm=sigma, data_strip=strip)


def _data_strip(data: dict, entry: dict | None, problems: list[str]) -> str | None:
    """camera.json's ``"data_strip"`` (a side of the photo frame), else the library layout's
    (``entry``: only where the layout is the library's, whose frame it names)."""
    side = data.get("data_strip", entry.get("data_strip") if entry is not None else None)
    if side is not None and side not in DATA_STRIP_SIDES:
        problems.append(f"data_strip: must be one of {', '.join(DATA_STRIP_SIDES)}, got {side!r}")
        return None
    return side


def _fiducials(data: dict, entry: dict | None, problems: list[str]):
    """(ids, xy, sigma, layout, layout_source) from ``fiducials_mm``, the distances or the model."""
    fids, dists = data.get("fiducials_mm"), data.get("fiducial_distances_mm")
    layout = data.get("fiducial_layout", "certificate")
    source = data.get("fiducial_layout_source", "")
    if layout not in LAYOUTS:
        problems.append(f"fiducial_layout: must be one of {', '.join(LAYOUTS)}, got {layout!r}")
        layout = "certificate"
    if not isinstance(source, str):
        problems.append("fiducial_layout_source: must be a string")
        source = str(source)
    if fids is None and dists is not None:
        approx = library_layout(entry)[:2] if entry is not None and entry.get("fiducials_source_mm") else None
        try:
            ids, xy, sigma = layout_from_distances(dists, approx, data.get("fiducial_distance_sigma_mm"))
        except CameraError as exc:
            problems.append(f"fiducial_distances_mm: {exc}")
            return [], [], None, layout, source
        return list(ids), xy.tolist(), sigma, "distances", source or "least squares on the distances"
    if fids is None and entry is not None:
        if not entry.get("fiducials_source_mm"):
            problems.append(f"fiducials_mm: missing, and the camera library has no sourced layout for "
                            f"{entry['model']!r} ({entry.get('fiducials_source', 'unknown')})")
            return [], [], None, layout, source
        ids, xy, sigma = library_layout(entry)
        return list(ids), xy.tolist(), sigma, "nominal", f"camera library {entry['model']!r}: " \
            f"{entry.get('fiducials_source', '')}"
    ids: list[str] = []
    xy: list[list[float]] = []
    if fids is None:
        problems.append("fiducials_mm: missing (or name a camera of the library as \"model\": see "
                        "'radtri cameras'; or give fiducial_distances_mm)")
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
    sigma = _sigmas(data.get("fiducial_sigma_mm"), ids, problems)
    return ids, xy, sigma, layout, source


def _sigmas(value, ids: list[str], problems: list[str]) -> np.ndarray | None:
    if value is None:
        return None
    ok = isinstance(value, dict) and set(map(str, value)) == set(ids) and all(
        isinstance(v, list) and len(v) == 2 and all(map(_is_num, v)) and min(v) >= 0 for v in value.values())
    if not ok:
        problems.append("fiducial_sigma_mm: must map every mark id of fiducials_mm to [sx, sy] >= 0")
        return None
    value = {str(k): v for k, v in value.items()}
    return np.array([value[k] for k in ids], dtype=float)


def _model_entry(model, problems: list[str]) -> dict | None:
    if model is None:
        return None
    if not isinstance(model, str):
        problems.append("model: must be a string")
        return None
    entry = library_entry(model)
    if entry is None:
        problems.append(f"model: {model!r} is not in the camera library (known: "
                        f"{', '.join(sorted(camera_library()))}; see 'radtri cameras')")
    return entry


# ------------------------------------------------------------------ the camera library
def _norm(name: str) -> str:
    return "".join(ch for ch in name.lower() if ch.isalnum())


def camera_library() -> dict[str, dict]:
    """The survey cameras of the package data ``pipeline/cameras/*.json``, by model name.

    Each entry holds the model, aliases, format, usual focal lengths, mark design and
    the nominal fiducial layout as its source gives it (``fiducials_source_mm`` in the
    source's frame, ``fiducials_source_frame``), each figure with its source; a figure
    no source gives is None and says "unknown".
    """
    from importlib import resources

    out = {}
    for f in sorted(resources.files("pipeline.cameras").iterdir(), key=lambda p: p.name):
        if f.name.endswith(".json"):
            entry = json.loads(f.read_text(encoding="utf-8"))
            out[entry["model"]] = _with_report_layout(entry)
    return out


def _with_report_layout(entry: dict) -> dict:
    """An entry whose layout comes from calibration reports (``fiducials_reports``: each
    report's marks in its own principal-point frame, x right, y up) gets the layout of
    their mean: every report turned and shifted (rigidly, its scale kept) onto the mean,
    iterated; the reports' scatter about it (ddof 1) is the standard error. One report
    gives its own figures and no scatter."""
    reports = entry.get("fiducials_reports")
    if not reports or entry.get("fiducials_source_mm"):
        return entry
    ids = [k for k in reports[0]["fiducials_mm"] if all(k in r["fiducials_mm"] for r in reports)]
    xy = np.array([[r["fiducials_mm"][k] for k in ids] for r in reports], dtype=float)
    mean = xy[0]
    for _ in range(10):
        xy = np.array([_rigid_onto(p, mean) for p in xy])
        mean = xy.mean(0)
    out = dict(entry, fiducials_source_y_up=True,
               fiducials_source_mm={k: [round(float(v), 4) for v in p] for k, p in zip(ids, mean)})
    if len(reports) > 1:
        sd = xy.std(0, ddof=1)
        out["fiducials_source_sigma_mm"] = {k: [round(float(v), 4) for v in s] for k, s in zip(ids, sd)}
    return out


def _rigid_onto(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``src`` turned and shifted onto ``dst`` by least squares (no scale: a camera's
    scale against another's is part of the scatter between cameras)."""
    from skimage.transform import EuclideanTransform

    t = EuclideanTransform.from_estimate(src, dst)
    if not t:
        raise CameraError(f"camera library: a report's layout is degenerate ({t})")
    return t(src)


def library_entry(name: str) -> dict | None:
    """The library entry whose model name or alias is ``name`` (case, spaces, dashes ignored)."""
    key = _norm(name)
    for entry in camera_library().values():
        if key in {_norm(n) for n in [entry["model"], *entry.get("aliases", [])]}:
            return entry
    return None


OPPOSITE_PAIRS = (("1", "2"), ("3", "4"), ("5", "6"), ("7", "8"))
"""Marks facing each other across the centre (the project's and spymicmac's ids: 1 bottom
left, 2 top right, 3 top left, 4 bottom right, 5 left, 6 right, 7 top, 8 bottom)."""


def library_layout(entry: dict) -> tuple[tuple[str, ...], np.ndarray, np.ndarray | None]:
    """(ids, xy_mm, sigma_mm) of a library entry in the photo frame of this module.

    The source's coordinates (x right, y down; or y up where ``fiducials_source_y_up``,
    as in calibration reports) are moved to the fiducial centre, the point nearest
    (least squares) to the lines joining opposite marks, and y is turned up. The source's standard deviations between cameras become the standard errors.
    """
    src = entry["fiducials_source_mm"]
    ids = tuple(src)
    xy = np.array([src[k] for k in ids], dtype=float)
    centre = _fiducial_centre(dict(zip(ids, xy)))
    out = (xy - centre) * [1.0, 1.0 if entry.get("fiducials_source_y_up") else -1.0]
    sd = entry.get("fiducials_source_sigma_mm")
    sigma = np.array([sd[k] for k in ids], dtype=float) if sd else None
    return ids, out, sigma


def _fiducial_centre(xy: dict) -> np.ndarray:
    lines = [(xy[a], xy[b]) for a, b in OPPOSITE_PAIRS if a in xy and b in xy]
    if len(lines) < 2:
        return np.mean(list(xy.values()), axis=0)
    M, v = np.zeros((2, 2)), np.zeros(2)
    for a, b in lines:
        d = (b - a) / np.linalg.norm(b - a)
        P = np.eye(2) - np.outer(d, d)          # projector across the line
        M += P
        v += P @ a
    return np.linalg.solve(M, v)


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


# ------------------------------------------------------------------ distances-only certificates
CONVENTION_DIRECTIONS = {"1": (-1.0, -1.0), "2": (1.0, 1.0), "3": (-1.0, 1.0), "4": (1.0, -1.0),
                         "5": (-1.0, 0.0), "6": (1.0, 0.0), "7": (0.0, 1.0), "8": (0.0, -1.0)}
"""Where the marks of the id convention lie (see :data:`OPPOSITE_PAIRS`), up to scale: the
start of the distances' solution when no camera model gives a nominal layout."""

DEFAULT_DISTANCE_SIGMA_MM = 0.001
"""A priori standard error of a certificate distance given without one (the last of three
decimals)."""


def layout_from_distances(rows, approx=None, sigma_mm=None, iterations: int = 20):
    """Mark coordinates solved by least squares from the distances between them.

    Parameters
    ----------
    rows : list of [id, id, distance_mm] or [id, id, distance_mm, sigma_mm]
        ``fiducial_distances_mm`` of camera.json.
    approx : (ids, xy_mm), optional
        A nominal layout to start from and to take the datum from; by default the
        directions of the id convention (:data:`CONVENTION_DIRECTIONS`) at the
        distances' scale.
    sigma_mm : float, optional
        A priori standard error of a distance without its own (default
        :data:`DEFAULT_DISTANCE_SIGMA_MM`).

    Returns
    -------
    ids : tuple of str
    xy_mm : ndarray (K, 2)
    sigma_mm : ndarray (K, 2)
        Standard errors; the a posteriori sigma0 scales them where the redundancy is 5
        or more.

    Notes
    -----
    Distances fix shape and scale; the datum (the photo frame's convention) is the
    centroid of the marks at the origin and the rotation that best aligns the marks
    with the start layout (least squares): the 3 unknowns the distances leave free are
    first held at one mark's x, y and a second mark's y, then the solution and its
    covariance are carried into that datum by a similarity-free (rigid) S-transformation.

    Raises
    ------
    CameraError
        Malformed rows, or distances that do not fix every mark.
    """
    import scipy.sparse as sp

    from pipeline.lsq import SingularSystem, normal_equations, solve_reduced

    pairs, d_obs, sd = _distance_rows(rows, sigma_mm)
    ids = tuple(dict.fromkeys(i for p in pairs for i in p))
    K = len(ids)
    if len(d_obs) < 2 * K - 3:
        raise CameraError(f"{len(d_obs)} distances cannot fix {K} marks (at least {2 * K - 3} needed)")
    start = _distance_start(ids, pairs, d_obs, approx)
    idx = np.array([[ids.index(a), ids.index(b)] for a, b in pairs])
    xy = start.copy()
    w = 1.0 / sd ** 2
    far = int(np.argmax(np.linalg.norm(start - start[0], axis=1)))
    held = (0, 1, 2 * far + 1)
    for _ in range(iterations):
        diff = xy[idx[:, 1]] - xy[idx[:, 0]]
        d = np.linalg.norm(diff, axis=1)
        u = diff / d[:, None]
        rows_i = np.repeat(np.arange(len(d)), 4)
        cols = np.stack([2 * idx[:, 0], 2 * idx[:, 0] + 1, 2 * idx[:, 1], 2 * idx[:, 1] + 1], 1).ravel()
        vals = np.concatenate([-u, u], axis=1).ravel()
        A = sp.csr_matrix((vals, (rows_i, cols)), shape=(len(d), 2 * K))
        N, b = normal_equations(A, w, d_obs - d)
        try:
            sol = solve_reduced(N, b, 2 * K, 2, held=held, want_q=True)
        except SingularSystem:
            raise CameraError("the distances do not fix every mark (a mark with fewer than two "
                              "distances, or all on one line)") from None
        xy = xy + sol.dx_groups.reshape(K, 2)
        if np.max(np.abs(sol.dx_groups)) < 1e-9:
            break
    v = d_obs - np.linalg.norm(xy[idx[:, 1]] - xy[idx[:, 0]], axis=1)
    redundancy = len(d_obs) - (2 * K - 3)
    s0 = float(np.sqrt((w * v ** 2).sum() / redundancy)) if redundancy >= 5 else 1.0
    xy, C = _rigid_datum(xy, s0 ** 2 * sol.Qss, start)
    sigma = np.sqrt(np.maximum(np.diag(C), 0.0)).reshape(K, 2)
    return ids, xy, sigma


def _distance_rows(rows, sigma_mm):
    if not isinstance(rows, list) or len(rows) < 3:
        raise CameraError("must list at least three [id, id, distance_mm] rows")
    pairs, d, sd = [], [], []
    default = DEFAULT_DISTANCE_SIGMA_MM if sigma_mm is None else float(sigma_mm)
    for n, r in enumerate(rows):
        ok = (isinstance(r, list) and len(r) in (3, 4) and all(map(_is_num, r[2:]))
              and r[2] > 0 and (len(r) == 3 or r[3] > 0) and str(r[0]) != str(r[1]))
        if not ok:
            raise CameraError(f"row {n + 1} {r!r}: must be [id, id, distance_mm] or [id, id, distance_mm, sigma_mm]")
        pairs.append((str(r[0]), str(r[1])))
        d.append(float(r[2]))
        sd.append(float(r[3]) if len(r) == 4 else default)
    return pairs, np.array(d), np.array(sd)


def _distance_start(ids, pairs, d_obs, approx) -> np.ndarray:
    if approx is not None:
        a_ids, a_xy = approx
        pos = dict(zip(a_ids, np.asarray(a_xy, float)))
        missing = [i for i in ids if i not in pos]
        if missing:
            raise CameraError(f"marks {missing} are not in the model's layout")
        return np.array([pos[i] for i in ids])
    missing = [i for i in ids if i not in CONVENTION_DIRECTIONS]
    if missing:
        raise CameraError(f"marks {missing} are not ids 1-8 of the convention: name the camera's "
                          "\"model\" for a start layout")
    unit = np.array([CONVENTION_DIRECTIONS[i] for i in ids])
    # corner directions are sqrt(2) long: a Wild layout's corners (106 mm) and sides (110 mm)
    # differ by 4 %, which the iterations take up
    unit = unit / np.linalg.norm(unit, axis=1, keepdims=True)
    du = np.array([np.linalg.norm(unit[ids.index(b)] - unit[ids.index(a)]) for a, b in pairs])
    return unit * float(np.median(d_obs / du))


def _rigid_datum(xy: np.ndarray, C: np.ndarray, ref: np.ndarray):
    """``xy`` (and its covariance) turned and shifted onto ``ref`` (least squares, no scale)."""
    a, b = xy - xy.mean(0), ref - ref.mean(0)
    U, _, Vt = np.linalg.svd(a.T @ b)
    R = (U @ Vt).T
    if np.linalg.det(R) < 0:     # keep the handedness of the solution
        R = np.eye(2)
    out = a @ R.T
    K = len(xy)
    L = np.kron(np.eye(K), R)
    G = np.zeros((2 * K, 3))
    G[0::2, 0], G[1::2, 1] = 1.0, 1.0
    G[0::2, 2], G[1::2, 2] = -out[:, 1], out[:, 0]
    P = np.eye(2 * K) - G @ np.linalg.solve(G.T @ G, G.T)
    return out, P @ L @ C @ L.T @ P.T
