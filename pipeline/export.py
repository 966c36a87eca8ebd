"""Results in the forms the users' next tools read (``radtri run ... --export``).

* ``frames``: every scan resampled into its camera frame (the principal point at
  the image centre, square pixels of one size, the film and scanner deformation
  removed by the interior orientation, optionally the radial distortion too,
  cropped to the format; 8 or 16 bit as the scan), written tile by tile, with a
  sidecar JSON of the ideal camera. What hipp makes from hand-clicked templates,
  from the pipeline's own interior orientation.
* ``colmap``: the oriented strip as a COLMAP text model (cameras.txt, images.txt,
  points3D.txt) in the resampled frames' pixels, for COLMAP, pycolmap, OpenMVS or
  Metashape.
* ``gis``: the triangulated points, the photo nadir points and the photo
  footprints as a GeoPackage (QGIS opens it directly), and GeoJSON in WGS 84 when
  the control's coordinate system is given (``--crs EPSG:NNNN``, through pyproj).

Frame pixels follow the contract: ``col`` to the right, ``row`` down, the centre of
the top-left pixel at ``(0, 0)``; the principal point is at
``((cols - 1) / 2, (rows - 1) / 2)``. A frame pixel ``(c, r)`` is the ideal photo
point ``x = (c - c0) p``, ``y = (r0 - r) p`` (mm about the principal point, ``p``
the frame pixel size). COLMAP counts from the pixel's corner (the centre of the
top-left pixel at ``(0.5, 0.5)``), so its principal point is ``(cols / 2, rows / 2)``.
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import traceback
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from pipeline.camera import Camera
from pipeline.project import Problem, atomic_write_json, atomic_write_text, jsonable, scan_fingerprint
from pipeline.types import InteriorOrientation

__all__ = ["EXPORTS", "ExportOptions", "FrameSpec", "frame_spec", "frame_to_scan_px", "scan_to_frame_px",
           "resample_frame", "write_frames", "write_colmap", "write_gis", "run_exports"]

log = logging.getLogger("radtri")

EXPORTS = ("frames", "colmap", "gis")
FRAME_TILE_PX = 512          # frames are resampled and written in tiles of this side
MAP_NODE_PX = 16             # the frame-to-scan mapping is exact at nodes this far apart


@dataclass(frozen=True)
class ExportOptions:
    """What ``--export`` asks for (see ``radtri run --help``)."""

    kinds: tuple[str, ...] = ()
    crs: str | None = None            # the control's coordinate system, e.g. 'EPSG:25832'
    frame_pixel_um: float | None = None   # default: the scans' median pixel size
    frame_undistort: bool = False     # remove the certificate's radial distortion too


# ------------------------------------------------------------------ the ideal camera frame
@dataclass(frozen=True)
class FrameSpec:
    """The ideal camera frame every scan is resampled into."""

    pixel_mm: float
    cols: int
    rows: int
    undistort: bool

    @property
    def centre_px(self) -> np.ndarray:
        """The principal point, frame pixels (the image centre)."""
        return np.array([(self.cols - 1) / 2.0, (self.rows - 1) / 2.0])

    def ideal_mm_to_px(self, xy_mm: np.ndarray) -> np.ndarray:
        """Ideal photo mm about the principal point ``(N, 2)`` to frame pixels."""
        xy = np.asarray(xy_mm, float).reshape(-1, 2)
        c0, r0 = self.centre_px
        return np.column_stack([c0 + xy[:, 0] / self.pixel_mm, r0 - xy[:, 1] / self.pixel_mm])

    def px_to_ideal_mm(self, px: np.ndarray) -> np.ndarray:
        px = np.asarray(px, float).reshape(-1, 2)
        c0, r0 = self.centre_px
        return np.column_stack([(px[:, 0] - c0) * self.pixel_mm, (r0 - px[:, 1]) * self.pixel_mm])


def frame_spec(camera: Camera | list[Camera], ios: list[InteriorOrientation], pixel_um: float | None = None,
               undistort: bool = False) -> FrameSpec:
    """The frame of ``camera``'s format at ``pixel_um`` (default: the median pixel
    size of the scans, so the frames keep their resolution). ``camera`` may be a
    list (a block whose strips have cameras of their own): the frame holds the
    largest format, and distortion is removed where any camera has a table."""
    cams = [camera] if isinstance(camera, Camera) else list(camera)
    if pixel_um is None:
        sizes = [float(np.mean(io.pixel_size_um)) for io in ios]
        if not sizes:
            raise ValueError("frame pixel size: no scan with an interior orientation")
        pixel_um = round(float(np.median(sizes)), 2)
    if not (pixel_um > 0 and math.isfinite(pixel_um)):
        raise ValueError(f"frame pixel size must be positive, got {pixel_um}")
    p = pixel_um * 1e-3
    fmt = np.max([np.asarray(c.format_mm, float) for c in cams], axis=0)
    cols, rows = (int(math.ceil(float(s) / p)) for s in fmt)
    return FrameSpec(pixel_mm=p, cols=cols, rows=rows,
                     undistort=bool(undistort and any(c.has_distortion for c in cams)))


def frame_to_scan_px(frame_px: np.ndarray, io: InteriorOrientation, camera: Camera,
                     spec: FrameSpec) -> np.ndarray:
    """Frame pixels ``(N, 2)`` to the scan pixels they are resampled from."""
    xy = spec.px_to_ideal_mm(frame_px) + camera.principal_point_mm
    if spec.undistort:
        xy = camera.distort_mm(xy)          # the ideal point was recorded there
    return io.mm_to_px(xy)


def scan_to_frame_px(scan_px: np.ndarray, io: InteriorOrientation, camera: Camera,
                     spec: FrameSpec) -> np.ndarray:
    """Scan pixels ``(N, 2)`` to where they lie in the frame (the inverse)."""
    xy = io.px_to_mm(np.asarray(scan_px, float).reshape(-1, 2))
    if spec.undistort:
        xy = camera.undistort_mm(xy)
    return spec.ideal_mm_to_px(xy - camera.principal_point_mm)


def fiducials_frame_px(camera: Camera, spec: FrameSpec) -> dict[str, list[float]]:
    """Where the certificate's fiducial marks lie in the frame. The marks are on the
    film, not imaged by the lens: removing the distortion moves them too."""
    xy = camera.fiducials_mm
    if spec.undistort:
        xy = camera.undistort_mm(xy)
    px = spec.ideal_mm_to_px(xy - camera.principal_point_mm)
    return {k: [float(v) for v in p] for k, p in zip(camera.fiducial_ids, px)}


def _frame_tiles(scan, io: InteriorOrientation, camera: Camera, spec: FrameSpec, tile: int):
    """The frame's tiles in row-major order, each ``tile x tile`` of the scan's type
    (edge tiles padded); memory is one tile and the scan window it needs."""
    import cv2

    dtype = np.dtype(scan.dtype)
    top = float(np.iinfo(dtype).max) if np.issubdtype(dtype, np.integer) else 1.0
    # The mapping is smooth (a plane transformation and the radial distortion): it is
    # computed exactly on nodes every MAP_NODE_PX and interpolated bilinearly between
    # them (float64; off by far less than 1e-4 px), which makes it 200 times cheaper.
    nodes = np.arange(0, tile + MAP_NODE_PX, MAP_NODE_PX, dtype=float)
    weights = _linear_weights(np.arange(tile, dtype=float), nodes)          # (tile, n)
    nc, nr = np.meshgrid(nodes, nodes)
    for r0 in range(0, spec.rows, tile):
        for c0 in range(0, spec.cols, tile):
            at_nodes = frame_to_scan_px(np.column_stack([(nc + c0).ravel(), (nr + r0).ravel()]),
                                        io, camera, spec).reshape(len(nodes), len(nodes), 2)
            src = np.stack([weights @ at_nodes[:, :, k] @ weights.T for k in (0, 1)], axis=-1)
            lo = np.floor(src.reshape(-1, 2).min(0)).astype(int) - 3
            hi = np.ceil(src.reshape(-1, 2).max(0)).astype(int) + 4
            win = scan.read_window(int(lo[1]), int(lo[0]), int(hi[1] - lo[1]), int(hi[0] - lo[0]), fill=0.0)
            # coordinates relative to the window are small, so float32 keeps 1e-4 px
            mx = (src[:, :, 0] - lo[0]).astype(np.float32)
            my = (src[:, :, 1] - lo[1]).astype(np.float32)
            out = cv2.remap(win, mx, my, interpolation=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT,
                            borderValue=0.0)
            yield np.clip(np.rint(out), 0, top).astype(dtype)


def _linear_weights(x: np.ndarray, nodes: np.ndarray) -> np.ndarray:
    """The matrix of linear interpolation from values at ``nodes`` to ``x``."""
    j = np.clip(np.searchsorted(nodes, x, side="right") - 1, 0, len(nodes) - 2)
    t = (x - nodes[j]) / (nodes[j + 1] - nodes[j])
    w = np.zeros((len(x), len(nodes)))
    w[np.arange(len(x)), j] = 1.0 - t
    w[np.arange(len(x)), j + 1] = t
    return w


def resample_frame(scan, io: InteriorOrientation, camera: Camera, spec: FrameSpec, path: Path,
                   tile: int = FRAME_TILE_PX) -> Path:
    """Resample ``scan`` into the frame ``spec`` and write it as a tiled TIFF, tile by
    tile (bicubic; grey; the scan's sample type). Written atomically."""
    import tifffile

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tifffile.imwrite(tmp, _frame_tiles(scan, io, camera, spec, tile), shape=(spec.rows, spec.cols),
                         dtype=np.dtype(scan.dtype), tile=(tile, tile), photometric="minisblack",
                         resolution=(10.0 / spec.pixel_mm, 10.0 / spec.pixel_mm), resolutionunit="CENTIMETER",
                         bigtiff=spec.rows * spec.cols * np.dtype(scan.dtype).itemsize > 2 ** 31)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path


def ideal_camera(camera: Camera, spec: FrameSpec) -> dict:
    """The sidecar's camera: what a bundle adjuster needs of the resampled frames."""
    c0, r0 = spec.centre_px
    d = {"model": "pinhole", "width_px": spec.cols, "height_px": spec.rows,
         "pixel_size_mm": spec.pixel_mm, "focal_length_mm": float(camera.focal_mm),
         "focal_length_px": float(camera.focal_mm / spec.pixel_mm),
         "principal_point_px": [c0, r0],
         "pixel_convention": "col right, row down, centre of the top-left pixel at (0, 0)",
         "photo_coordinates": "x = (col - cx) * pixel_size_mm, y = (cy - row) * pixel_size_mm, mm about "
                              "the principal point",
         "radial_distortion_removed": spec.undistort,
         "fiducials_px": fiducials_frame_px(camera, spec), "certificate": camera.to_dict()}
    if camera.has_distortion and not spec.undistort:
        d["radial_distortion"] = {"r_mm": [float(v) for v in camera.distortion_r_mm],
                                  "dr_um": [float(v) for v in camera.distortion_dr_um],
                                  "note": "still in the frame: dr(r) positive outwards, r about the "
                                          "principal point (the frame's centre)"}
    return d


def frame_stem(name: str) -> str:
    """The file stem of an image's frame: the scan's stem; in a block ``STRIP_SCAN``
    (``s2/003.tif`` -> ``s2_003``), since the strips' scans share their names."""
    return Path(name.replace("/", "_")).stem


def write_frames(state, spec: FrameSpec, out_dir: Path) -> dict:
    """Every scan of the strip with an interior orientation, resampled into ``spec``."""
    from pipeline.scan import open_scan

    project = state.project
    names = _frame_images(state)
    frames = {}
    reused = 0
    for name in names:
        io = state.ios[name]
        src = project.scan_path(name)
        stem = frame_stem(name)
        path, side_path = out_dir / f"{stem}.tif", out_dir / f"{stem}.json"
        scan = open_scan(src)
        side = jsonable({"image": name, "frame": path.name, "source_scan": str(src),
                         "source_fingerprint": scan_fingerprint(src), "sample_type": str(np.dtype(scan.dtype)),
                         "interior_orientation": {"model": io.model, "rms_um": float(io.rms_um),
                                                  "pixel_to_mm": np.asarray(io.pixel_to_mm).tolist()},
                         "camera": ideal_camera(project.camera_of(name), spec)})
        frames[name] = path.name
        # a rerun with the same scan, orientation and frame keeps the frame written before
        if path.is_file() and side_path.is_file() and json.loads(side_path.read_text()) == side:
            reused += 1
            continue
        resample_frame(scan, io, project.camera_of(name), spec, path)
        atomic_write_json(side_path, side)
        log.info("export frames: %s -> %s (%d x %d px of %.2f um)", name, path.name, spec.cols, spec.rows,
                 spec.pixel_mm * 1e3)
    return {"path": out_dir.name, "n": len(frames), "frames": frames, "n_reused": reused,
            "summary": f"{len(frames)} frames of {spec.cols} x {spec.rows} px at {spec.pixel_mm * 1e3:.2f} um"
                       + (", radial distortion removed" if spec.undistort else "")
                       + (f" ({reused} unchanged since the last run)" if reused else "")}


# ------------------------------------------------------------------ COLMAP
_TO_COLMAP = np.diag([1.0, -1.0, -1.0])   # our camera frame (y up, z back) to COLMAP's (y down, z ahead)


def _r(v) -> str:
    """A number as text, exactly (repr of a Python float)."""
    return repr(float(v))


def _quaternion_wxyz(R: np.ndarray) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(R).as_quat()
    q = np.array([w, x, y, z])
    return q if w >= 0 else -q


def colmap_model(state, spec: FrameSpec, max_error_px: float = 4.0) -> dict:
    """The strip's orientation and points as COLMAP's cameras, images and points.

    Every photo's pose is the strip's (relative orientations chained, levelled,
    refined jointly); every 3D point is a point of the strip model with its track
    of image measurements, in frame pixels. Measurements whose reprojection error
    exceeds ``max_error_px`` (COLMAP's own default filter) are left out and counted.
    """
    strip, coords = state.strip, state.coords
    if strip is None or coords is None:
        raise ValueError("no oriented strip (the parallax stage did not run)")
    images = list(coords.images)
    # each image's camera (a block's strips may have their own): its focal length in frame pixels
    cams, camera_id = _colmap_cameras(state.project, images)
    f_img = np.array([float(cams[camera_id[k]].focal_mm / spec.pixel_mm) for k in range(len(images))])
    cx, cy = spec.centre_px + 0.5                 # COLMAP counts from the pixel's corner
    poses = []
    for k, photo in enumerate(strip.photos):
        R_cw = _TO_COLMAP @ photo.rotation().T
        poses.append((R_cw, -R_cw @ np.asarray(strip.centers[k], float)))
    index = {pid: j for j, pid in enumerate(np.asarray(strip.point_id).astype(str))}
    XYZ = np.asarray(strip.points_XYZ, float)
    ids = np.asarray(coords.point_id).astype(str)
    rows = np.flatnonzero(np.isin(ids, list(index)))
    px = np.asarray(spec.ideal_mm_to_px(coords.xy_mm[rows]), float) + 0.5
    img = np.asarray(coords.image_index)[rows]
    pj = np.array([index[p] for p in ids[rows]], int)
    err = np.full(len(rows), np.inf)
    for k, (R, t) in enumerate(poses):
        m = img == k
        q = XYZ[pj[m]] @ R.T + t
        f_px = f_img[k]
        proj = np.column_stack([f_px * q[:, 0] / q[:, 2] + cx, f_px * q[:, 1] / q[:, 2] + cy])
        err[m] = np.where(q[:, 2] > 0, np.hypot(*(proj - px[m]).T), np.inf)
    keep = err <= max_error_px
    n_obs = np.bincount(pj[keep], minlength=len(XYZ))
    keep &= n_obs[pj] >= 2
    return {"images": images, "poses": poses, "f_px": float(cams[0].focal_mm / spec.pixel_mm), "c_px": (cx, cy),
            "camera_f_px": [float(c.focal_mm / spec.pixel_mm) for c in cams], "camera_id": camera_id,
            "camera_names": [c.name for c in cams], "XYZ": XYZ,
            "point_id": np.asarray(strip.point_id).astype(str), "obs_image": img[keep], "obs_point": pj[keep],
            "obs_px": px[keep], "obs_error": err[keep], "n_dropped": int((~keep).sum()),
            "levelling": strip.levelling}


def _colmap_cameras(project, images: list[str]) -> tuple[list[Camera], list[int]]:
    """The distinct cameras of ``images`` (in order of first use) and each image's
    index among them (one camera for a strip)."""
    cams: list[Camera] = []
    ids = []
    for name in images:
        cam = project.camera_of(name)
        if not any(c is cam for c in cams):
            cams.append(cam)
        ids.append(next(k for k, c in enumerate(cams) if c is cam))
    return cams or [project.camera], ids


def write_colmap(state, spec: FrameSpec, out_dir: Path, frames: dict | None = None) -> dict:
    """``cameras.txt``, ``images.txt`` and ``points3D.txt`` of the strip (COLMAP's text
    model), one camera shared by all frames (PINHOLE: the frames are ideal); a block
    whose strips have cameras of their own gets one camera each, in order of first
    use, and each image names its own."""
    m = colmap_model(state, spec)
    out_dir.mkdir(parents=True, exist_ok=True)
    frames = frames or {}
    atomic_write_text(out_dir / "cameras.txt",
                      "# Camera list with one line of data per camera:\n"
                      f"#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: {len(m['camera_f_px'])}\n"
                      + "".join(f"{j + 1} PINHOLE {spec.cols} {spec.rows} {_r(f)} {_r(f)} "
                                f"{_r(m['c_px'][0])} {_r(m['c_px'][1])}\n" for j, f in enumerate(m["camera_f_px"])))
    # each measurement's index among its image's POINTS2D, for the tracks
    point2d_idx = np.zeros(len(m["obs_image"]), int)
    lines = ["# Image list with two lines of data per image:",
             "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
             "#   POINTS2D[] as (X, Y, POINT3D_ID)",
             f"# Number of images: {len(m['images'])}, frames of radtri (see the sidecar JSON of each)"]
    for k, name in enumerate(m["images"]):
        R, t = m["poses"][k]
        q = _quaternion_wxyz(R)
        sel = np.flatnonzero(m["obs_image"] == k)
        point2d_idx[sel] = np.arange(len(sel))
        lines.append(" ".join([str(k + 1)] + [_r(v) for v in (*q, *t)]
                              + [str(m["camera_id"][k] + 1), frames.get(name, f"{frame_stem(name)}.tif")]))
        lines.append(" ".join(f"{_r(m['obs_px'][i, 0])} {_r(m['obs_px'][i, 1])} {m['obs_point'][i] + 1}"
                              for i in sel))
    atomic_write_text(out_dir / "images.txt", "\n".join(lines) + "\n")
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           "# coordinates: " + ("ground metres (levelled on control)" if m["levelling"] == "control" else
                                "the strip model (Z the normal of the terrain plane, unit the first base)")]
    order = np.argsort(m["obs_point"], kind="stable")
    starts = np.searchsorted(m["obs_point"][order], np.arange(len(m["XYZ"]) + 1))
    n_points = 0
    for j, xyz in enumerate(m["XYZ"]):
        obs = order[starts[j]:starts[j + 1]]
        if len(obs) < 2:
            continue
        n_points += 1
        track = " ".join(f"{m['obs_image'][i] + 1} {point2d_idx[i]}" for i in obs)
        pts.append(f"{j + 1} {_r(xyz[0])} {_r(xyz[1])} {_r(xyz[2])} 128 128 128 "
                   f"{_r(float(np.mean(m['obs_error'][obs])))} {track}")
    atomic_write_text(out_dir / "points3D.txt", "\n".join(pts) + "\n")
    mean_err = float(np.mean(m["obs_error"])) if len(m["obs_error"]) else float("nan")
    return {"path": out_dir.name, "n_images": len(m["images"]), "n_points": n_points,
            "n_observations": int(len(m["obs_image"])), "n_dropped_observations": m["n_dropped"],
            "mean_reprojection_error_px": mean_err,
            "summary": f"COLMAP text model: {len(m['images'])} images, {n_points} points, mean reprojection "
                       f"error {mean_err:.3f} px ({m['n_dropped']} measurements over 4 px left out)"}


# ------------------------------------------------------------------ GIS
def _wkb_points(xy: np.ndarray) -> np.ndarray:
    return np.array([struct.pack("<BIdd", 1, 1, float(x), float(y)) for x, y in xy], dtype=object)


def _wkb_polygon(ring: np.ndarray) -> bytes:
    ring = np.vstack([ring, ring[:1]])
    return struct.pack("<BIII", 1, 3, 1, len(ring)) + b"".join(struct.pack("<dd", *p) for p in ring)


def footprints(state) -> dict[str, np.ndarray]:
    """Each photo's format corners on the ground (a ring of 4 ground points).

    A homography from the photo's ideal coordinates to the ground positions of its
    triangulated points, fitted robustly (scikit-image's RANSAC), carries the
    format's corners to the ground: exact for flat ground, an outline for any.
    """
    from skimage.measure import ransac
    from skimage.transform import ProjectiveTransform

    adj, coords = state.adjustment, state.coords
    if coords is None:
        return {}
    ground = {p: xy for p, xy in zip(np.asarray(adj.point_id).astype(str), np.asarray(adj.XY_m, float))}
    out = {}
    ids = np.asarray(coords.point_id).astype(str)
    for k, name in enumerate(coords.images):
        cam = state.project.camera_of(name)       # a block's strips may have cameras of their own
        half = 0.5 * np.asarray(cam.format_mm, float)
        corners = np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]) * half - cam.principal_point_mm
        rows = [i for i in np.flatnonzero(np.asarray(coords.image_index) == k) if ids[i] in ground]
        if len(rows) < 8:
            continue
        # an outline needs a few hundred points, not thousands (scikit-image's
        # estimator takes the SVD of the full design matrix): every k-th, deterministic
        rows = rows[::max(1, len(rows) // 300)]
        src = np.asarray(coords.xy_mm, float)[rows]
        dst = np.array([ground[ids[i]] for i in rows])
        first = ProjectiveTransform.from_estimate(src, dst)
        if not first:
            continue
        r = np.hypot(*(first(src) - dst).T)
        model, inliers = ransac((src, dst), ProjectiveTransform, min_samples=4,
                                residual_threshold=max(3.0 * float(np.median(r)), 1e-6), max_trials=200,
                                rng=np.random.default_rng(0))
        if model is not None:
            out[name] = np.asarray(model(corners), float)
    return out


def _gis_layers(state) -> list[tuple[str, str, np.ndarray, list, list[str], str]]:
    """(layer, geometry type, WKB geometries, field arrays, field names, description)."""
    adj = state.adjustment
    ids = np.asarray(adj.point_id).astype(str)
    kind = np.asarray(adj.kind).astype(str)
    xy = np.asarray(adj.XY_m, float)
    cov = np.asarray(adj.cov_XY_m2, float)
    res = np.full((len(ids), 2), np.nan)
    row = {p: i for i, p in enumerate(ids)}
    for vid, v in zip(np.asarray(adj.control_id).astype(str), np.asarray(adj.control_residual_m, float)):
        if vid in row:
            res[row[vid]] = v                      # adjusted minus given
    for vid, v in zip(np.asarray(adj.check_id).astype(str), np.asarray(adj.check_difference_m, float)):
        if vid in row:
            res[row[vid]] = v                      # triangulated minus given
    points = ("points", "Point", _wkb_points(xy),
              [ids.astype(object), kind.astype(object), xy[:, 0], xy[:, 1], np.sqrt(cov[:, 0, 0]),
               np.sqrt(cov[:, 1, 1]), cov[:, 0, 1], np.asarray(adj.n_photos, np.int32), res[:, 0], res[:, 1]],
              ["id", "kind", "X", "Y", "sX", "sY", "cXY", "n_photos", "vX", "vY"],
              "radtri triangulated points (points.csv); vX, vY: control residual (adjusted - given) or "
              "check error (triangulated - given), m")
    seg = list(state.segment or ())
    st = np.asarray(adj.stations_XY_m, float).reshape(-1, 2)
    nadirs = ("nadirs", "Point", _wkb_points(st),
              [np.array([seg[i] if i < len(seg) else str(i) for i in range(len(st))], dtype=object),
               st[:, 0], st[:, 1]], ["image", "X", "Y"], "radtri photo nadir points on the ground")
    fp = footprints(state)
    names = list(fp)
    feet = ("footprints", "Polygon", np.array([_wkb_polygon(fp[n]) for n in names], dtype=object),
            [np.array(names, dtype=object)], ["image"],
            "radtri photo footprints: the format's corners carried to the ground by a robust homography "
            "of each photo's points (an outline where the ground is not flat)")
    return [points, nadirs, feet]


def _to_wgs84(layers, crs: str):
    """The layers' geometries in WGS 84 (longitude, latitude), through pyproj."""
    from pyproj import Transformer

    tr = Transformer.from_crs(crs, "EPSG:4326", always_xy=True)
    out = []
    for name, gtype, geoms, fields, names, desc in layers:
        new = []
        for g in geoms:
            if gtype == "Point":
                x, y = struct.unpack_from("<dd", g, 5)
                new.append(struct.pack("<BIdd", 1, 1, *tr.transform(x, y)))
            else:
                n = struct.unpack_from("<I", g, 9)[0]
                ring = np.array(struct.unpack_from(f"<{2 * n}d", g, 13)).reshape(n, 2)
                lon, lat = tr.transform(ring[:-1, 0], ring[:-1, 1])
                new.append(_wkb_polygon(np.column_stack([lon, lat])))
        out.append((name, gtype, np.array(new, dtype=object), fields, names, desc))
    return out


def write_gis(state, out_dir: Path, crs: str | None = None) -> dict:
    """``radtri.gpkg`` (layers points, nadirs, footprints) in the control's system;
    with ``crs`` also ``<layer>.geojson`` in WGS 84. Without a CRS the GeoPackage's
    layers have none, and their description and a ``crs`` field say the coordinates
    are local."""
    import pyogrio.raw

    if state.adjustment is None:
        raise ValueError("no adjustment (the strip stage did not run)")
    if crs is not None:
        from pyproj import CRS
        crs = CRS.from_user_input(crs).to_string()          # a clear error for a wrong code
    out_dir.mkdir(parents=True, exist_ok=True)
    layers = _gis_layers(state)
    local = "local: X east, Y north, metres, the system of control.csv (no --crs given)"
    gpkg = out_dir / "radtri.gpkg"
    tmp = out_dir / ".radtri.tmp.gpkg"
    if tmp.exists():
        tmp.unlink()
    counts = {}
    layers = [layer for layer in layers if len(layer[2])]
    for i, (name, gtype, geoms, fields, names, desc) in enumerate(layers):
        n = len(geoms)
        counts[name] = n
        fields = list(fields) + [np.array([crs or local] * n, dtype=object)]
        with warnings.catch_warnings():   # no CRS is what a local system is: said in the layer
            warnings.filterwarnings("ignore", message=".*crs.* was not provided")
            pyogrio.raw.write(tmp, geoms, fields, names + ["crs"], layer=name, driver="GPKG",
                              geometry_type=gtype, crs=crs, append=i > 0,
                              layer_options={"DESCRIPTION": desc + (f"; coordinates in {crs}" if crs
                                                                    else f"; {local}")})
    os.replace(tmp, gpkg)
    files = [gpkg.name]
    if crs is not None:
        for name, gtype, geoms, fields, names, desc in _to_wgs84(layers, crs):
            path = out_dir / f"{name}.geojson"
            tmpj = out_dir / f".{name}.tmp.geojson"
            if tmpj.exists():
                tmpj.unlink()
            pyogrio.raw.write(tmpj, geoms, fields, names, driver="GeoJSON", geometry_type=gtype,
                              crs="EPSG:4326", layer=name)
            os.replace(tmpj, path)
            files.append(path.name)
    return {"path": out_dir.name, "files": files, "crs": crs, "layers": counts,
            "summary": f"{', '.join(files)}: " + ", ".join(f"{v} {k}" for k, v in counts.items())
                       + (f"; GeoPackage in {crs}, GeoJSON in WGS 84" if crs else "; local coordinates (no --crs)")}


# ------------------------------------------------------------------ from the run
# what each export is made from: frames need only the interior orientations (so
# ``--only fiducials --export frames`` resamples a folder of scans), COLMAP the
# oriented strip, the GIS layers the triangulated points
_NEEDS = {"frames": ("ios", "no scan has an interior orientation"),
          "colmap": ("strip", "the strip is not oriented"),
          "gis": ("adjustment", "the strip is not triangulated")}


def _frame_images(state) -> list[str]:
    """The scans to resample: the triangulated strip's, or every oriented scan."""
    return [n for n in (state.segment or state.project.images) if n in state.ios]


def run_exports(state) -> None:
    """The exports the options ask for, into ``OUT/export/<kind>/``; each failure is
    recorded for the report (the results files are written all the same)."""
    opts: ExportOptions | None = getattr(state.options, "export", None)
    if not opts or not opts.kinds:
        return
    state.exports = {}
    root = Path(state.out_dir) / "export"
    kinds = [k for k in EXPORTS if k in opts.kinds]
    project = state.project
    spec = None
    for kind in kinds:
        attr, what = _NEEDS[kind]
        if not getattr(state, attr, None):
            state.failures.append(Problem("export", kind, f"not written: {what} (the run stopped before)"))
            continue
        try:
            if kind in ("frames", "colmap") and spec is None:
                # COLMAP's camera models cannot hold a certificate's distortion table:
                # with a COLMAP export the frames are made free of distortion.
                spec = frame_spec([c for c, _ in project.cameras()], [state.ios[n] for n in _frame_images(state)],
                                  opts.frame_pixel_um, undistort=opts.frame_undistort or "colmap" in kinds)
            if kind == "frames":
                state.exports[kind] = write_frames(state, spec, root / "frames")
            elif kind == "colmap":
                frames = (state.exports.get("frames") or {}).get("frames")
                state.exports[kind] = write_colmap(state, spec, root / "colmap", frames)
            else:
                # the reference's CRS where the run was adjusted on a modern reference
                ref = getattr(state, "reference", None) or {}
                crs = opts.crs or (ref.get("crs") if ref.get("status") == "used" else None)
                state.exports[kind] = write_gis(state, root / "gis", crs)
            state.exports[kind]["path"] = f"export/{state.exports[kind]['path']}"
            log.info("export %s: %s", kind, state.exports[kind]["summary"])
        except Exception as exc:  # an export must never cost the results
            reason = f"{type(exc).__name__}: {exc}"
            state.failures.append(Problem("export", kind, reason))
            log.error("export %s: %s", kind, reason)
            log.debug("%s", traceback.format_exc())
