"""Render a block: several strips side by side, every other one flown back.

A block is laid out as the contract's "Input: a block of several strips"::

    <case>/block/camera.json, control.csv, measurements.csv (image = STRIP/SCAN)
    <case>/block/s1/001.tif ...   one folder per strip, scans in flight order
    <case>/truth.json             the truth of every scan, images named STRIP/SCAN

The scans are drawn by the strip renderer's pieces (:mod:`pipeline.synth.render`:
the cameras, the scanner, :class:`_ScanRenderer`, the writer); this module only
places the photos of several strips over one terrain and the control over the
whole block. Strips flown back have their photos turned by about 180 degrees on
the ground (kappa near pi, flight towards -X): each scan still shows the camera
frame in its nominal orientation, as a real block's scans do.

A strip may be flown with a camera of its own (``BlockCase.strip_cameras``: the
strip case's camera fields it changes, e.g. another focal length and principal
point): its scans are drawn with it, its certificate is written to the strip
folder's ``camera.json`` and the truth holds it (``Truth.cameras``). It flies at
the height that keeps the block's photo scale (``H f_strip / f``), as a mission
with a longer lens does, so the side lap and the bases stay those of the block.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from pipeline.geometry import apply_homogeneous
from pipeline.synth import render as rd
from pipeline.synth.cases import StripCase, make_case
from pipeline.synth.model import Photo
from pipeline.synth.terrain import detail_tile, make_heights, make_texture
from pipeline.synth.truth import Truth

__all__ = ["BlockCase", "render_block", "render_block_case", "block_ground_model", "BLOCK_STRIP"]

BLOCK_STRIP = dict(scan_size_px=1400, n_photos=4, relief_m=120.0)
"""The strip parameters of the default block (small scans: quick to render)."""


@dataclass(frozen=True)
class BlockCase:
    """A block of ``n_strips`` strips of ``strip.n_photos`` photos each."""

    strip: StripCase
    n_strips: int = 3
    side_lap: float | tuple = 0.3          # of the photo's footprint across the flight (one per gap)
    flown_back: str = "alternate"          # 'alternate' (every other strip) or 'none'
    n_control: int = 20
    n_check: int = 12
    strip_cameras: tuple = ()              # per strip: StripCase camera fields of its own camera ({}: the block's)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


def _strip_case(case: BlockCase, j: int) -> StripCase:
    """Strip ``j``'s case: the block's with its own camera's fields
    (``case.strip_cameras[j]``), flown at the height that keeps the block's photo
    scale (unless the fields give ``flying_height_m``)."""
    own = dict(case.strip_cameras[j]) if j < len(case.strip_cameras) else {}
    if not own:
        return case.strip
    own.setdefault("flying_height_m", case.strip.flying_height_m * own.get("focal_mm", case.strip.focal_mm)
                   / case.strip.focal_mm)
    return dataclasses.replace(case.strip, **{k: tuple(v) if isinstance(v, list) else v for k, v in own.items()})


def _strip_cameras(case: BlockCase, seed: int, true_cam, written_cam) -> list[tuple]:
    """Per strip ``(case, true certificate, written certificate)``: the block's, or the
    strip's own camera drawn from a stream of its own (the block's draws stay as
    they are)."""
    out = []
    for j in range(case.n_strips):
        sc = _strip_case(case, j)
        out.append((sc, true_cam, written_cam) if sc is case.strip
                   else (sc, *rd._cameras(sc, rd._rng(seed, 1000 + j))))
    return out


def _strip_photos(case: BlockCase, rng) -> list[list[Photo]]:
    """The photos of every strip: strip ``j`` at ``Y = j * (1 - side_lap) * footprint``;
    a flown-back strip runs towards -X with kappa + pi."""
    sc = case.strip
    width_m = sc.format_mm / sc.focal_mm * sc.flying_height_m
    laps = case.side_lap if isinstance(case.side_lap, (tuple, list)) else (case.side_lap,) * case.n_strips
    y_strip = np.concatenate([[0.0], np.cumsum([(1.0 - laps[j]) * width_m for j in range(case.n_strips - 1)])])
    strips = []
    for j in range(case.n_strips):
        photos = rd._photos(_strip_case(case, j), rng)   # a strip along +X from 0
        back = case.flown_back == "alternate" and j % 2 == 1
        x_end = photos[-1].center_m[0]
        out = []
        for p in photos:
            C = np.array(p.center_m, float)
            if back:
                C[0] = x_end - C[0]
            C[1] += y_strip[j]
            out.append(Photo(p.omega_rad, p.phi_rad, p.kappa_rad + (np.pi if back else 0.0), C))
        strips.append(out)
    return strips


def _block_points(case: BlockCase, extent, heights, rng, strip_y=(), width_m: float = 0.0) -> dict:
    """Control on a coarse grid over the block's core; check points between them, half
    in the side laps (seen from two strips) and half beside the flight lines (off the
    base lines, where a radial intersection is degenerate: 0.2 of a footprint aside)."""
    x0, x1, y0, y1 = extent
    pts = {}
    nx = max(2, int(round(np.sqrt(case.n_control * (x1 - x0) / (y1 - y0)))))
    ny = max(2, -(-case.n_control // nx))
    cx = np.linspace(x0, x1, nx)
    cy = np.linspace(y0, y1, ny)
    grid = [(x, y) for y in cy for x in cx][: case.n_control]
    for k, (x, y) in enumerate(grid):
        pts[f"G{k + 1}"] = (x + rng.uniform(-30, 30), y + rng.uniform(-30, 30), "control")
    mx = np.linspace(x0, x1, 2 * nx + 1)[1::2]
    lap = [(x, 0.5 * (a + b)) for a, b in zip(strip_y[:-1], strip_y[1:]) for x in mx]
    beside = [(x, y + (-1) ** (i + j) * 0.2 * width_m) for j, y in enumerate(strip_y) for i, x in enumerate(mx)]
    check = [p for pair in zip(lap, beside) for p in pair] + lap[len(beside):] + beside[len(lap):]
    for k, (x, y) in enumerate(check[: case.n_check]):
        pts[f"C{k + 1}"] = (x + rng.uniform(-30, 30), y + rng.uniform(-30, 30), "check")
    return {pid: {"X": float(x), "Y": float(y), "Z": float(heights.height(x, y)), "role": role}
            for pid, (x, y, role) in pts.items()}


def _visible(truth: Truth, i: int, H_f2p, XYZ, pids, sc: StripCase):
    """Points inside the format (away from the marks) of scan ``i``: id -> (col, row, X, Y)."""
    film = truth.project_film(i, XYZ)
    px = apply_homogeneous(H_f2p, film)
    inner = sc.format_mm / 2 - 3.0
    out = {}
    for pid, f, p, xyz in zip(pids, film, px, XYZ):
        if not np.all(np.isfinite(f)) or np.max(np.abs(f)) >= inner:
            continue
        if any(np.hypot(*(f - m)) < 2 * sc.mark_size_mm for m in truth.camera_of(i).fiducials_mm):
            continue
        out[pid] = (float(p[0]), float(p[1]), xyz[0], xyz[1])
    return out


def block_ground_model(case: BlockCase, seed: int = 0, texture: bool = True) -> rd.GroundModel:
    """The cameras, photos, height field and ground texture that :func:`render_block`
    renders for ``case`` and ``seed`` (the same random draws): the block's
    counterpart of :func:`pipeline.synth.render.ground_model` (a modern reference of
    the block's ground, :mod:`pipeline.synth.reference`, starts from it)."""
    return _block_ground(case, seed, texture)[0]


def _block_ground(case: BlockCase, seed: int, texture: bool = True):
    sc = case.strip
    rng = rd._rng(seed, 0)
    true_cam, written_cam = rd._cameras(sc, rng)
    strips = _strip_photos(case, rng)
    cams = _strip_cameras(case, seed, true_cam, written_cam)
    photos = [p for s in strips for p in s]
    photo_cams = [cams[j][1] for j, s in enumerate(strips) for _ in s]
    zmin = sc.terrain_base_m - sc.relief_m / 2 - 1.0
    feet = [rd._footprint(c, p, zmin, sc.format_mm / 2 * 1.08) for c, p in zip(photo_cams, photos)]
    allf = np.concatenate(feet)
    extent = (allf[:, 0].min(), allf[:, 0].max(), allf[:, 1].min(), allf[:, 1].max())
    foot_w = float(np.ptp(feet[0][:, 1]))
    heights = make_heights(rd._rng(seed, 1), extent, sc.relief_m, sc.terrain_base_m, foot_w)
    gsd = float(np.mean([sc.pixel_mm * (p.center_m[2] - sc.terrain_base_m) / sc.focal_mm for p in photos]))
    tex = None
    if texture:
        area = (extent[1] - extent[0]) * (extent[3] - extent[2])
        res = max(sc.texture_res_gsd * gsd, np.sqrt(area / sc.texture_max_px),
                  max(extent[1] - extent[0], extent[3] - extent[2]) / 30000.0)
        tex = make_texture(rd._rng(seed, 2), extent, res, sc.texture_contrast, heights, sc.hillshade,
                           classes=sc.rgb)
    return rd.GroundModel(true_cam, written_cam, photos, feet, extent, heights, gsd, tex), strips, cams


def render_block(case: BlockCase, out_dir: Path, seed: int = 0) -> Truth:
    """Render every scan of the block into ``out_dir/block`` (see the module notes)."""
    out_dir = Path(out_dir)
    block = out_dir / "block"
    block.mkdir(parents=True, exist_ok=True)
    sc = case.strip
    cv2.setRNGSeed(int(seed))
    g, strips, cams = _block_ground(case, seed)
    true_cam, written_cam, photos, heights, gsd, texture = (
        g.true_camera, g.written_camera, g.photos, g.heights, g.gsd_m, g.texture)
    tile = detail_tile(rd._rng(seed, 3))
    centres = np.array([p.center_m for p in photos])
    core = (centres[:, 0].min(), centres[:, 0].max(), centres[:, 1].min(), centres[:, 1].max())
    ys = [float(np.mean([p.center_m[1] for p in s])) for s in strips]
    points = _block_points(case, core, heights, rd._rng(seed, 4), ys,
                           sc.format_mm / sc.focal_mm * sc.flying_height_m)
    names = [f"s{j + 1}/{k + 1:03d}.{sc.file_format}" for j, s in enumerate(strips) for k in range(len(s))]
    strip_of = [j for j, s in enumerate(strips) for _ in s]
    truth = Truth(images=tuple(names), camera=true_cam, photos=photos, pixel_to_film=[], fiducials_px=[],
                  points=points, gsd_m=gsd, case=sc.to_dict(), heights=heights,
                  cameras={n: cams[j][1] for n, j in zip(names, strip_of) if cams[j][1] is not true_cam})
    XYZ = np.array([[p["X"], p["Y"], p["Z"]] for p in points.values()]).reshape(-1, 3)
    pids = list(points)
    noise_rng = rd._rng(seed, 5)
    meas, meas_true = [], {}
    for i, (name, photo) in enumerate(zip(names, photos)):
        sc_i, cam_i = cams[strip_of[i]][:2]
        H_f2p = rd._scanner(sc_i, rd._rng(seed, 10 + i))
        truth.pixel_to_film.append(np.linalg.inv(H_f2p))
        marks_px = {}
        for k, xy in zip(cam_i.fiducial_ids, cam_i.fiducials_mm):
            c, r = apply_homogeneous(H_f2p, xy[None])[0]
            marks_px[k] = (c, r, xy[0], xy[1])
        truth.fiducials_px.append({k: (float(v[0]), float(v[1])) for k, v in marks_px.items()})
        vis = _visible(truth, i, H_f2p, XYZ, pids, sc)
        for pid, (c, r, _, _) in vis.items():
            meas_true[(name, pid)] = (c, r)
            noisy = np.array([c, r]) + noise_rng.normal(0, sc.measurement_noise_px, 2)
            meas.append((name, pid, float(noisy[0]), float(noisy[1])))
        sr = rd._ScanRenderer(sc_i, seed, i, cam_i, photo, H_f2p, heights, texture, tile, gsd,
                              marks_px, vis, sc.target_size_px * gsd)
        n, step = sc.scan_size_px, sc.block_rows
        (block / name).parent.mkdir(exist_ok=True)
        rd._write_scan(block / name, ((r0, min(r0 + step, n), rd._to_samples(sr.block(r0, min(r0 + step, n)), sc))
                                      for r0 in range(0, n, step)), sc)
    truth.measurements_true_px = meas_true
    rd.write_inputs(block, written_cam, points, meas, sc)
    for j, (_, cam_j, written_j) in enumerate(cams):
        if cam_j is not true_cam:     # the strip's own certificate, in its folder
            (block / f"s{j + 1}" / "camera.json").write_text(json.dumps(written_j.to_dict(), indent=1))
    truth.save(out_dir)
    (out_dir / "block_case.json").write_text(json.dumps(case.to_dict(), indent=1, default=list))
    return truth


def render_block_case(out_dir, seed: int = 0, n_strips: int = 3, side_lap: float | tuple = 0.3,
                      flown_back: str = "alternate", n_control: int = 20, n_check: int = 12,
                      strip_cameras: tuple = (), **strip_overrides) -> Path:
    """Render the default block (3 strips of 4 photos, 1,400 px scans, 30 % side lap,
    every other strip flown back) with some fields replaced; returns ``out_dir``
    (the block is ``out_dir/block``, its truth ``out_dir/truth.json``).
    ``strip_cameras``: per strip the camera fields of its own camera ({}: the
    block's), see :class:`BlockCase`."""
    strip = make_case("nominal", **{**BLOCK_STRIP, **strip_overrides})
    case = BlockCase(strip, n_strips, tuple(side_lap) if isinstance(side_lap, list) else side_lap,
                     flown_back, n_control, n_check, tuple(dict(c) for c in strip_cameras))
    render_block(case, Path(out_dir), seed)
    return Path(out_dir)
