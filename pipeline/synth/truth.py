"""The ground truth of a rendered strip: ``truth.json`` + ``truth_heights.npz``.

The pipeline never reads these; tests do, through :func:`load_truth`.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.camera import Camera, camera_from_dict
from pipeline.geometry import apply_homogeneous
from pipeline.synth.terrain import heights_from_mm
from pipeline.synth.model import HeightGrid, Photo, cast_rays, photo_rays, project_to_film

__all__ = ["Truth", "load_truth", "TRUTH_FILE", "HEIGHTS_FILE"]

TRUTH_FILE = "truth.json"
HEIGHTS_FILE = "truth_heights.npz"


@dataclass
class Truth:
    """Exact geometry of a rendered strip (see docs/renderer.md).

    Attributes
    ----------
    images : tuple of str
        Scan file names in strip order.
    camera : Camera
        The true certificate (``camera.json`` may hold nominal positions only).
    photos : list of Photo
        ``omega_rad, phi_rad, kappa_rad, center_m`` per photo.
    pixel_to_film : list of ndarray (3, 3)
        True scan pixel ``(col, row, 1)`` to certificate mm ``(x, y, 1)``.
    fiducials_px : list of dict
        Mark id to true ``(col, row)`` centre, per scan (rendered marks only).
    points : dict
        Point id to ``dict(X=, Y=, Z=, role=)``.
    gsd_m : float
        Mean ground sampling distance of a scan pixel.
    case : dict
        The StripCase fields used.
    cameras : dict
        Image name to its true certificate where it is not ``camera`` (a block
        whose strips were flown with other cameras); empty otherwise.
    """

    images: tuple
    camera: Camera
    photos: list
    pixel_to_film: list
    fiducials_px: list
    points: dict
    gsd_m: float
    case: dict
    heights: HeightGrid
    measurements_true_px: dict = field(default_factory=dict)  # (image, id) -> (col, row)
    cameras: dict = field(default_factory=dict)               # image -> Camera, where not ``camera``

    def camera_of(self, i: int) -> Camera:
        """The true certificate of photo ``i``."""
        return self.cameras.get(self.images[i], self.camera) if self.cameras else self.camera

    @property
    def strip_case(self):
        """The :class:`StripCase` used (``case`` holds it as a dict)."""
        from pipeline.synth.cases import StripCase
        fields = {k: (tuple(tuple(x) if isinstance(x, list) else x for x in v) if isinstance(v, list) else v)
                  for k, v in self.case.items()}
        return StripCase(**fields)

    @property
    def film_to_pixel(self) -> list:
        return [np.linalg.inv(H) for H in self.pixel_to_film]

    def height(self, X, Y) -> np.ndarray:
        """Terrain height ``Z`` (m) at ground ``X, Y`` (vectorised)."""
        return self.heights.height(X, Y)

    def project_film(self, i: int, XYZ) -> np.ndarray:
        """Ground points (N, 3) to recorded film mm (N, 2) of photo ``i``; NaN outside the format."""
        camera = self.camera_of(i)
        xy = project_to_film(camera, self.photos[i], np.asarray(XYZ, float).reshape(-1, 3))
        half = 0.5 * camera.format_mm
        out = (np.abs(xy[:, 0]) > half[0]) | (np.abs(xy[:, 1]) > half[1]) | ~np.isfinite(xy).all(1)
        xy[out] = np.nan
        return xy

    def project(self, i: int, XYZ) -> np.ndarray:
        """Ground points (N, 3) to scan pixels (N, 2) ``(col, row)`` of scan ``i``.

        Includes radial distortion and the film/scanner deformation; NaN where the
        point falls outside the photo format.
        """
        return apply_homogeneous(self.film_to_pixel[i], self.project_film(i, XYZ))

    def pixel_to_ground(self, i: int, px) -> np.ndarray:
        """Ground points (N, 3) seen at scan pixels (N, 2) of scan ``i`` (ray cast on the terrain)."""
        film = apply_homogeneous(self.pixel_to_film[i], np.asarray(px, float).reshape(-1, 2))
        dirs = photo_rays(self.camera_of(i), self.photos[i], film)
        return cast_rays(self.heights, self.photos[i].center_m, dirs, tol_m=1e-10)

    def to_json(self) -> dict:
        more = {"cameras": {im: c.to_dict() for im, c in self.cameras.items()}} if self.cameras else {}
        return {
            "images": list(self.images),
            "camera": self.camera.to_dict(),
            "photos": [p.to_dict() for p in self.photos],
            "pixel_to_film": [H.tolist() for H in self.pixel_to_film],
            "fiducials_px": [{k: [float(c), float(r)] for k, (c, r) in d.items()} for d in self.fiducials_px],
            "points": self.points,
            "gsd_m": self.gsd_m,
            "case": self.case,
            "measurements_true_px": [{"image": im, "id": pid, "col": c, "row": r}
                                     for (im, pid), (c, r) in self.measurements_true_px.items()],
            "heights_file": HEIGHTS_FILE,
            **more,
        }

    def save(self, case_dir: Path) -> None:
        case_dir = Path(case_dir)
        g = self.heights
        z_mm = np.round(g.values * 1000.0).astype(np.int64)
        if not np.array_equal(heights_from_mm(z_mm), g.values):
            raise ValueError("height grid is not in whole millimetres; cannot be stored exactly")
        np.savez_compressed(case_dir / HEIGHTS_FILE, z_mm=z_mm.astype(np.int32),
                            origin=np.array([g.x0_m, g.y0_m, g.cell_m]))
        (case_dir / TRUTH_FILE).write_text(json.dumps(self.to_json(), indent=1))


def load_truth(case_dir) -> Truth:
    """Read ``truth.json`` (and its height field) from a rendered case folder."""
    case_dir = Path(case_dir)
    path = case_dir / TRUTH_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no truth.json (not a rendered case folder)")
    d = json.loads(path.read_text())
    npz = np.load(case_dir / d.get("heights_file", HEIGHTS_FILE))
    x0, y0, cell = npz["origin"]
    heights = HeightGrid(x0, y0, cell, heights_from_mm(npz["z_mm"]))
    photos = [Photo(p["omega_rad"], p["phi_rad"], p["kappa_rad"], np.array(p["center_m"], float))
              for p in d["photos"]]
    return Truth(
        images=tuple(d["images"]),
        camera=camera_from_dict(d["camera"], source=str(path)),
        photos=photos,
        pixel_to_film=[np.array(H, float) for H in d["pixel_to_film"]],
        fiducials_px=[{k: (float(v[0]), float(v[1])) for k, v in f.items()} for f in d["fiducials_px"]],
        points=d["points"],
        gsd_m=float(d["gsd_m"]),
        case=d["case"],
        heights=heights,
        measurements_true_px={(m["image"], m["id"]): (m["col"], m["row"])
                              for m in d.get("measurements_true_px", [])},
        cameras={im: camera_from_dict(c, source=str(path)) for im, c in d.get("cameras", {}).items()},
    )
