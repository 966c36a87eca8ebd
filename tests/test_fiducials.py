"""Fiducial detection and interior orientation, against known truth.

Two kinds of tests: window-level and fit-level ones on marks drawn here (an
analytic, Gaussian-blurred model independent of the detector's templates), and
scan-level ones on strips rendered by ``pipeline.synth`` with the true mark
centres and the true pixel -> film transformation.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import cv2
import numpy as np
import pytest
import tifffile
from scipy.special import ndtr

from pipeline.camera import camera_from_dict, load_camera
from pipeline.geometry import apply_homogeneous
from pipeline.scan import open_scan
from pipeline.stages.fiducials import (FiducialError, detect_fiducials, fit_interior_orientation,
                                       interior_orientation)
from pipeline.stages.marks import locate_mark, refine_point_symmetry
from pipeline.synth import load_truth
from pipeline.types import FiducialMark

RNG_SEED = 7


# ------------------------------------------------------------------ drawn marks
def _box(u, half, sigma):
    return ndtr((half - u) / sigma) - ndtr((-half - u) / sigma)


def _draw(shape: str, centre, size=24.0, line=2.0, n=81, sigma=0.6, dark=True,
          gradient=(0.0, 0.0), noise_dn=0.0, rng=None) -> np.ndarray:
    """A mark centred at ``centre`` (col, row): blurred indicator sampled at pixel centres."""
    rr, cc = np.mgrid[0:n, 0:n].astype(float)
    u, v = cc - centre[0], rr - centre[1]
    r = np.hypot(u, v)
    R = size / 2
    if shape == "cross":
        a, b = _box(u, R, sigma) * _box(v, line / 2, sigma), _box(v, R, sigma) * _box(u, line / 2, sigma)
        cov = a + b - _box(u, line / 2, sigma) * _box(v, line / 2, sigma)
    elif shape == "dot":
        cov = ndtr((R - r) / sigma)
    elif shape == "ring":
        cov = ndtr((R - r) / sigma) - ndtr((R - line - r) / sigma)
    elif shape == "circle_cross":
        ring = ndtr((R - r) / sigma) - ndtr((R - line - r) / sigma)
        k = R - 2 * line
        cr = _box(u, k, sigma) * _box(v, line / 2, sigma) + _box(v, k, sigma) * _box(u, line / 2, sigma)
        cov = np.clip(ring + cr, 0, 1)
    else:
        raise ValueError(shape)
    img = 40.0 + 150.0 * (1 - cov if dark else cov) + gradient[0] * cc + gradient[1] * rr
    if noise_dn:
        img = img + rng.normal(0, noise_dn, img.shape)
    return img.astype(np.float32)


@pytest.mark.parametrize("shape", ["cross", "dot", "ring", "circle_cross"])
def test_locate_mark_subpixel_on_drawn_marks(shape):
    """Sub-pixel centre within 0.03 px on marks of either polarity, with a gradient and 3 DN noise."""
    rng = np.random.default_rng(RNG_SEED)
    errs = []
    for k in range(8):
        c = (40 + rng.uniform(-2, 2), 40 + rng.uniform(-2, 2))
        img = _draw(shape, c, dark=bool(k % 2), gradient=(0.3, -0.2), noise_dn=3.0, rng=rng)
        loc = locate_mark(img, shape, size_px=22.0)   # a size hint 10 % off
        errs.append(math.hypot(loc.col_px - c[0], loc.row_px - c[1]))
        assert loc.score > 0.9
        assert 0 < loc.sigma_px < 0.05
    assert np.sqrt(np.mean(np.square(errs))) < 0.03
    assert max(errs) < 0.06


def test_point_symmetry_ignores_background_gradient():
    c = (39.37, 41.81)
    flat = refine_point_symmetry(_draw("ring", c), (40, 41), 16.0)
    steep = refine_point_symmetry(_draw("ring", c, gradient=(2.0, 1.5)), (40, 41), 16.0)
    assert math.hypot(flat.col_px - c[0], flat.row_px - c[1]) < 0.02
    assert math.hypot(steep.col_px - c[0], steep.row_px - c[1]) < 0.02


# ------------------------------------------------------------------ the fit
CAM = {"name": "test camera", "focal_length_mm": 153.0, "principal_point_mm": [0.0, 0.0],
       "format_mm": [230.0, 230.0],
       "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0], "3": [-106.0, 106.0],
                        "4": [106.0, -106.0], "5": [-110.0, 0.0], "6": [110.0, 0.0],
                        "7": [0.0, 110.0], "8": [0.0, -110.0]},
       "fiducial_mark": {"shape": "cross", "size_mm": 3.0}}


def _marks_for(H_mm_to_px: np.ndarray, camera, noise_px=0.0, rng=None) -> list[FiducialMark]:
    px = apply_homogeneous(H_mm_to_px, camera.fiducials_mm)
    if noise_px:
        px = px + rng.normal(0, noise_px, px.shape)
    return [FiducialMark(fid, float(p[0]), float(p[1]), "ok") for fid, p in zip(camera.fiducial_ids, px)]


def _mm_to_px(pixel_um=20.0, rot_deg=3.0, shrink=(-1e-3, -4e-4), shear=3e-4):
    c, s = math.cos(math.radians(rot_deg)), math.sin(math.radians(rot_deg))
    D = np.array([[1 + shrink[0], shear], [0, 1 + shrink[1]]])
    H = np.eye(3)
    H[:2, :2] = np.diag([1.0, -1.0]) @ np.array([[c, -s], [s, c]]) @ D / (pixel_um * 1e-3)
    H[:2, 2] = (5800.0, 5700.0)
    return H


def test_fit_recovers_affine_pixel_size_and_rotation():
    camera = camera_from_dict(CAM)
    H = _mm_to_px()
    io = fit_interior_orientation("a.tif", _marks_for(H, camera), camera)
    assert io.model == "affine" and io.redundancy == 16 - 6
    assert np.allclose(io.pixel_to_mm, np.linalg.inv(H) / np.linalg.inv(H)[2, 2], atol=1e-9)
    assert io.rms_um < 1e-6
    assert io.rotation_deg == pytest.approx(3.0, abs=1e-9)
    # Along col: pixel * |first column of (R D)^-1|, the film stretched by shrinkage.
    J = np.linalg.inv(H[:2, :2])
    assert io.pixel_size_um[0] == pytest.approx(1e3 * np.hypot(*J[:, 0]), rel=1e-9)
    assert io.pixel_size_um[1] == pytest.approx(1e3 * np.hypot(*J[:, 1]), rel=1e-9)


def test_fit_models_and_sigma0():
    """sigma0 of the affine fit agrees with the noise put on the marks (chi-square, 95 %)."""
    camera = camera_from_dict(CAM)
    rng = np.random.default_rng(RNG_SEED)
    H = _mm_to_px(pixel_um=20.0)
    s0 = []
    for _ in range(200):
        io = fit_interior_orientation("a.tif", _marks_for(H, camera, noise_px=0.05, rng=rng), camera)
        s0.append(io.sigma0_um)
    # 0.05 px of 20 um = 1 um per coordinate; the mean of s0^2 over 200 fits is 1 +- 0.1.
    assert np.mean(np.square(s0)) == pytest.approx(1.0, abs=0.12)
    marks = _marks_for(H, camera)
    sim = fit_interior_orientation("a.tif", marks[:2], camera_from_dict(
        {**CAM, "fiducials_mm": {k: CAM["fiducials_mm"][k] for k in ("1", "2")}}), model="similarity")
    assert sim.model == "similarity"
    proj = fit_interior_orientation("a.tif", marks, camera, model="projective")
    assert proj.model == "projective" and proj.rms_um < 1e-4
    three = [m if m.id in ("1", "2", "3") else dataclasses.replace(m, status="missing") for m in marks[:4]]
    cam4 = camera_from_dict({**CAM, "fiducials_mm": {k: CAM["fiducials_mm"][k] for k in "1234"}})
    fell_back = fit_interior_orientation("a.tif", three, cam4, model="projective")
    assert fell_back.model == "affine" and any("projective needs 4" in w for w in fell_back.warnings)
    assert math.isnan(fell_back.sigma0_um) and any("no redundancy" in w for w in fell_back.warnings)


def test_fit_rejects_and_names_a_bad_mark():
    camera = camera_from_dict(CAM)
    marks = _marks_for(_mm_to_px(), camera)
    marks[5] = dataclasses.replace(marks[5], col_px=marks[5].col_px + 9.0)
    io = fit_interior_orientation("a.tif", marks, camera)
    status = {m.id: m.status for m in io.marks}
    assert status["6"] == "rejected" and sum(s == "ok" for s in status.values()) == 7
    assert io.rms_um < 1e-3
    assert abs(dict((m.id, m) for m in io.marks)["6"].residual_um[0]) == pytest.approx(9 * 20.0, rel=0.01)
    assert any("mark 6 rejected" in w for w in io.warnings)


def test_fit_refuses_what_is_not_credible():
    camera = camera_from_dict(CAM)
    H = _mm_to_px()
    mirrored = H.copy()
    mirrored[:2, :2] = np.diag([-1.0, 1.0]) @ H[:2, :2]
    with pytest.raises(FiducialError, match="a.tif.*mirrored"):
        fit_interior_orientation("a.tif", _marks_for(mirrored, camera), camera)
    stretched = H.copy()
    stretched[:2, :2] = np.diag([1.1, 1.0]) @ H[:2, :2]
    with pytest.raises(FiducialError, match="a.tif: pixel sizes"):
        fit_interior_orientation("a.tif", _marks_for(stretched, camera), camera)
    rng = np.random.default_rng(RNG_SEED)
    with pytest.raises(FiducialError, match="a.tif: interior orientation not credible"):
        fit_interior_orientation("a.tif", _marks_for(H, camera, noise_px=300.0, rng=rng), camera)
    few = [m if m.id in ("1", "2", "3") else dataclasses.replace(m, status="missing")
           for m in _marks_for(H, camera)]
    with pytest.raises(FiducialError, match="only 3 of 8 fiducial marks"):
        fit_interior_orientation("a.tif", few, camera)


# ------------------------------------------------------------------ rendered scans
def _errors_px(io, truth_px: dict) -> np.ndarray:
    return np.array([math.hypot(m.col_px - truth_px[m.id][0], m.row_px - truth_px[m.id][1])
                     for m in io.marks if m.status == "ok"])


def _true_rotation_deg(pixel_to_film: np.ndarray) -> float:
    M = np.diag([1.0, -1.0]) @ np.linalg.inv(pixel_to_film)[:2, :2]
    return math.degrees(math.atan2(M[1, 0], M[0, 0]))


def _run_case(case: Path, model="affine", debug_dir=None):
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    ios = [interior_orientation(open_scan(case / "scans" / name), camera, model=model, debug_dir=debug_dir)
           for name in truth.images]
    return truth, camera, ios


# Four rendered strips of two 2,000 px scans each (rendering is the slow part; cached).
CASE_A = dict(seed=1, n_photos=2, mark_shape="cross", mark_layout="corner", grain_dn=3.0)
CASE_B = dict(seed=2, n_photos=2, mark_shape="dot", mark_layout="corner+side", grain_dn=3.0,
              film_shrink=(-1.2e-3, -4e-4), film_shear=4e-4, scan_offset_px=40.0, dust=60, scratches=6,
              bit_depth=16, rgb=True, occluded_marks=((0, "2"),))
CASE_C = dict(seed=3, n_photos=2, mark_shape="ring", mark_layout="corner+side", grain_dn=3.0,
              camera_fiducial_error_mm=0.5)
CASE_D = dict(seed=4, n_photos=2, mark_shape="circle_cross", mark_layout="corner", grain_dn=3.0)


def _check_transformation(io, truth, i):
    """The fitted transformation against the true one over the whole format."""
    grid = np.mgrid[-110:111:20, -110:111:20].reshape(2, -1).T.astype(float)
    px = apply_homogeneous(np.linalg.inv(truth.pixel_to_film[i]), grid)
    dev_px = 1e3 * np.hypot(*(io.px_to_mm(px) - grid).T) / np.mean(io.pixel_size_um)
    assert dev_px.max() < 0.1
    assert io.rotation_deg == pytest.approx(_true_rotation_deg(truth.pixel_to_film[i]), abs=0.01)


@pytest.mark.parametrize("overrides", [CASE_A, CASE_D], ids=["cross-corner", "circle_cross-corner"])
def test_centres_against_truth(render, overrides, tmp_path):
    """<= 0.05 px RMS and <= 0.15 px max over all marks (grain 3 DN), and the true transformation."""
    case = render("nominal", **overrides)
    truth, camera, ios = _run_case(case, debug_dir=tmp_path)
    errs = np.concatenate([_errors_px(io, truth.fiducials_px[i]) for i, io in enumerate(ios)])
    assert len(errs) == sum(len(f) for f in truth.fiducials_px)
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05
    assert errs.max() <= 0.15
    for i, io in enumerate(ios):
        assert [m.id for m in io.marks] == list(camera.fiducial_ids)
        assert io.rms_um < 0.05 * np.mean(io.pixel_size_um)
        _check_transformation(io, truth, i)
        assert (tmp_path / f"{Path(io.image).stem}_fiducials.png").is_file()


def test_occluded_mark_16bit_rgb_deformed_film(render):
    """Dots corner+side on 16-bit RGB with dust, scratches and the hard case's film deformation;
    a mark not rendered is reported missing and named, the others fit as accurately."""
    case = render("nominal", **CASE_B)
    truth, camera, ios = _run_case(case)
    scan = open_scan(case / "scans" / truth.images[0])
    assert scan.dtype == np.uint16 and scan.samples == 3
    marks0 = {m.id: m for m in ios[0].marks}
    assert marks0["2"].status == "missing" and marks0["2"].reason
    assert [m.status for m in ios[0].marks].count("ok") == 7
    assert any("mark 2 missing" in w for w in ios[0].warnings)
    assert all(m.status == "ok" for m in ios[1].marks)
    errs = np.concatenate([_errors_px(io, truth.fiducials_px[i]) for i, io in enumerate(ios)])
    assert len(errs) == 15
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05 and errs.max() <= 0.15
    for i, io in enumerate(ios):
        _check_transformation(io, truth, i)


def test_notches_inside_the_format(render):
    """The renderer's notches (side layout): every mark identified, centres to a fraction of a pixel."""
    case = render("nominal", seed=5, n_photos=2, mark_shape="notch", mark_layout="side", grain_dn=3.0)
    truth, camera, ios = _run_case(case)
    errs = np.concatenate([_errors_px(io, truth.fiducials_px[i]) for i, io in enumerate(ios)])
    assert len(errs) == 8
    assert np.sqrt(np.mean(errs ** 2)) <= 0.15 and errs.max() <= 0.3


def _rotate_scan(src: Path, dst: Path, angle_deg: float, pad_px: int, fill: float):
    """The scan turned by ``angle_deg`` (counter-clockwise on screen) into a larger canvas of ``fill``."""
    img = tifffile.imread(src)
    h, w = img.shape[:2]
    H2, W2 = h + 2 * pad_px, w + 2 * pad_px
    A = cv2.getRotationMatrix2D(((w - 1) / 2, (h - 1) / 2), angle_deg, 1.0)
    A[:, 2] += pad_px
    out = cv2.warpAffine(img, A, (W2, H2), flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_CONSTANT,
                         borderValue=(fill, fill, fill))
    tifffile.imwrite(dst, out)
    return A


@pytest.mark.parametrize("angle_deg", [10.0, -10.0])
def test_ids_at_ten_degrees_with_shrink_and_offsets(render, tmp_path, angle_deg):
    """Turned by +-10 degrees on a white scanner bed, with the hard case's film deformation."""
    case = render("nominal", **CASE_B)
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    name = truth.images[1]
    A = _rotate_scan(case / "scans" / name, tmp_path / name, angle_deg, pad_px=250, fill=65000)
    io = interior_orientation(open_scan(tmp_path / name), camera)
    true_px = {k: A[:, :2] @ np.array(v) + A[:, 2] for k, v in truth.fiducials_px[1].items()}
    assert all(m.status == "ok" for m in io.marks)
    errs = _errors_px(io, true_px)
    assert errs.max() < 0.3          # the right mark under every id (the resampling blurs a little)
    # cv2 turns counter-clockwise on the screen, as a positive rotation_deg does.
    assert io.rotation_deg == pytest.approx(_true_rotation_deg(truth.pixel_to_film[1]) + angle_deg, abs=0.02)


def test_nominal_certificate_positions(render):
    """camera.json with nominal positions only: every mark identified, the larger residuals reported."""
    case = render("nominal", **CASE_C)
    truth, camera, ios = _run_case(case)
    for i, io in enumerate(ios):
        assert all(m.status == "ok" for m in io.marks)
        errs = _errors_px(io, truth.fiducials_px[i])
        assert np.sqrt(np.mean(errs ** 2)) <= 0.05 and errs.max() <= 0.15
        # The certificate is off by hundreds of micrometres; the residuals show it.
        true_mm = apply_homogeneous(truth.pixel_to_film[i], np.array(
            [truth.fiducials_px[i][m.id] for m in io.marks]))
        cert_err_um = 1e3 * (true_mm - camera.fiducials_mm)
        assert np.sqrt((cert_err_um ** 2).sum(1).mean()) > 100
        assert io.rms_um > 50
        assert any("nominal" in w for w in io.warnings)


def _paint_out_marks(src: Path, dst: Path, truth_px: dict, radius_px: float):
    img = tifffile.imread(src)
    for c, r in truth_px.values():
        ring = np.zeros(img.shape[:2], np.uint8)
        cv2.circle(ring, (int(round(c)), int(round(r))), int(radius_px * 1.4), 1, -1)
        disc = np.zeros_like(ring)
        cv2.circle(disc, (int(round(c)), int(round(r))), int(radius_px), 1, -1)
        img[disc > 0] = np.median(img[(ring > 0) & (disc == 0)], axis=0)
    tifffile.imwrite(dst, img)


def test_no_marks_and_wrong_camera_give_a_clear_error(render, tmp_path):
    case = render("nominal", **CASE_A)
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    name = truth.images[0]
    _paint_out_marks(case / "scans" / name, tmp_path / name, truth.fiducials_px[0], radius_px=20)
    with pytest.raises(FiducialError, match=name):
        interior_orientation(open_scan(tmp_path / name), camera)
    scan = open_scan(case / "scans" / name)
    # A camera with side marks as well: four of its marks are not in this scan.
    eight = camera_from_dict({**CAM, "fiducial_mark": {"shape": "cross", "size_mm": 3.0}})
    with pytest.raises(FiducialError, match=f"{name}: only 4 of 8"):
        interior_orientation(scan, eight)
    # A camera whose marks form another pattern (a 9 x 5 inch format).
    oblong = camera_from_dict({**CAM, "format_mm": [230.0, 127.0], "fiducials_mm": {
        "1": [-110.0, -58.0], "2": [110.0, 58.0], "3": [-110.0, 58.0], "4": [110.0, -58.0]}})
    with pytest.raises(FiducialError, match=name):
        interior_orientation(scan, oblong)


def test_detect_reads_only_windows_at_full_resolution(render, monkeypatch):
    """Beyond the overview (built band by band), only small windows are read at full resolution."""
    case = render("nominal", **CASE_A)
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    scan = open_scan(case / "scans" / truth.images[0])
    reads, levels = [], []
    real_read, real_overview = type(scan).read_window, type(scan).overview

    def spy_read(self, row0, col0, rows, cols, fill=None):
        reads.append(rows * cols)
        return real_read(self, row0, col0, rows, cols, fill)

    def spy_overview(self, level, band_rows=2048):
        levels.append(level)
        monkeypatch.setattr(type(scan), "read_window", real_read)
        try:
            return real_overview(self, level, band_rows)
        finally:
            monkeypatch.setattr(type(scan), "read_window", spy_read)

    monkeypatch.setattr(type(scan), "read_window", spy_read)
    monkeypatch.setattr(type(scan), "overview", spy_overview)
    marks = detect_fiducials(scan, camera)
    assert all(m.status == "ok" for m in marks)
    assert levels and min(levels) >= 1
    assert max(reads) < 0.01 * scan.shape[0] * scan.shape[1]


@pytest.mark.parametrize("how,expected", [
    ("rot90", "turned 90 degrees counter-clockwise"),
    ("rot270", "turned 90 degrees clockwise"),
    ("fliplr", "turned 180 degrees"),
])
def test_turned_or_mirrored_scan_is_named(render, tmp_path, how, expected):
    """With a pattern that is not symmetric (the corners and the left side mark only), a scan
    turned by 90 degrees is read turned and the warnings say which way (issue 18h: turn.py);
    mirrored left-right its marks lie where a half turn puts them: read turned 180 degrees,
    unverified, the mirroring named (tests/test_turned.py has the rest)."""
    case = render("nominal", **CASE_B)
    truth = load_truth(case)
    cam = load_camera(case / "scans" / "camera.json").to_dict()
    cam["fiducials_mm"] = {k: v for k, v in cam["fiducials_mm"].items() if k in ("1", "2", "3", "4", "5")}
    camera = camera_from_dict(cam)
    name = truth.images[1]
    # The scan shows only those marks too: the other side marks are painted out.
    others = {k: v for k, v in truth.fiducials_px[1].items() if k in ("6", "7", "8")}
    (tmp_path / "as_is").mkdir()
    _paint_out_marks(case / "scans" / name, tmp_path / "as_is" / name, others, radius_px=20)
    img = tifffile.imread(tmp_path / "as_is" / name)
    img = {"rot90": np.rot90(img), "rot270": np.rot90(img, 3), "fliplr": img[:, ::-1]}[how]
    tifffile.imwrite(tmp_path / name, np.ascontiguousarray(img))
    io = interior_orientation(open_scan(tmp_path / name), camera)
    assert any(f"the scan is {expected}" in w for w in io.warnings), io.warnings
    assert io.turn_deg == {"rot90": 90, "rot270": 270, "fliplr": 180}[how]
    assert io.status == "unverified" and any("mirrored" in d for d in io.doubts), io.doubts
    # The same certificate on the scan as it is: every mark found.
    io = interior_orientation(open_scan(tmp_path / "as_is" / name), camera)
    assert all(m.status == "ok" for m in io.marks)


# ------------------------------------------------------------------ drawn notches
def _draw_notch(design: str, apex, theta_deg: float, n=91, depth=26.0, round_px=6.0, half_angle_deg=26.57,
                sigma=0.8, bright=True, noise_dn=0.0, rng=None, supersample=8) -> np.ndarray:
    """A V or U notch opening towards ``theta_deg``, its reference point (the V's apex, the U's
    innermost point) at ``apex``: the exact indicator area-sampled (8 x 8 per pixel), then a
    Gaussian blur. Independent of the detector's analytic edge model."""
    k = supersample
    s = (np.arange(n * k) + 0.5) / k - 0.5
    x, y = np.meshgrid(s - apex[0], s - apex[1])
    t = math.radians(theta_deg)
    a = x * math.cos(t) + y * math.sin(t)
    b = -x * math.sin(t) + y * math.cos(t)
    if design == "V":
        inside = (a >= 0) & (np.abs(b) <= a * math.tan(math.radians(half_angle_deg))) & (a <= depth)
    else:
        inside = np.where(a >= round_px, np.abs(b) <= round_px, np.hypot(a - round_px, b) <= round_px) & (a <= depth)
    cov = inside.reshape(n, k, n, k).mean(axis=(1, 3)).astype(np.float32)
    cov = cv2.GaussianBlur(cov, (0, 0), sigma)
    img = 30.0 + 180.0 * (cov if bright else 1 - cov)
    if noise_dn:
        img = img + rng.normal(0, noise_dn, img.shape)
    return img.astype(np.float32)


@pytest.mark.parametrize("design", ["V", "U"])
def test_refine_notch_apex_and_design_on_drawn_notches(design):
    """V and U notches, either polarity, turned by up to 12 degrees, 3 DN noise, the start a
    third of the notch off along its axis: the reference point within 0.04 px RMS, the design
    told. (Noise-free the bias is below 0.025 px; 3 DN on 180 give the V's apex a standard error
    of 0.015 px per coordinate.) The V template's fit centred a U about a pixel off."""
    from pipeline.stages.marks import refine_notch
    rng = np.random.default_rng(RNG_SEED)
    errs = []
    for k in range(6):
        apex = (45 + rng.uniform(-1, 1), 45 + rng.uniform(-1, 1))
        theta = -90.0 + rng.uniform(-12, 12) + 90.0 * (k % 4)
        img = _draw_notch(design, apex, theta, bright=bool(k % 2), noise_dn=3.0, rng=rng)
        o = (math.cos(math.radians(theta)), math.sin(math.radians(theta)))
        off = 0.3 * 26.0 * (1 if k % 3 else -1)
        start = (apex[0] + off * o[0], apex[1] + off * o[1])
        nominal_out = (round(o[0]), round(o[1]))     # the side's direction, not the notch's exact axis
        loc, found = refine_notch(img, start, nominal_out, 26.0)
        assert found.design == design and loc.method == f"notch-{design}"
        truth_shape = math.radians(26.57) if design == "V" else 6.0
        assert abs(found.shape / truth_shape - 1) < 0.03
        assert abs(math.degrees(math.remainder(found.theta_rad - math.radians(theta), 2 * math.pi))) < 0.5
        assert loc.score > 0.99 and 0 < loc.sigma_px < 0.05
        errs.append(math.hypot(loc.col_px - apex[0], loc.row_px - apex[1]))
    assert np.sqrt(np.mean(np.square(errs))) < 0.04, errs
    assert max(errs) < 0.08


@pytest.mark.parametrize("design,shape", [("V", 0.46), ("U", 6.0), ("U", 0.04)])
def test_refine_notch_jacobian_is_the_residuals_derivative(design, shape):
    """The notch fit's analytic Jacobian (variable projection, :func:`marks._notch_residual`)
    against central differences of its residual, on a drawn notch with noise, at a point off
    the fit's minimum (the projection's second term matters there): within 1e-6 of the largest
    derivative. A U radius under 0.05 px is clamped by the model: its derivative is zero."""
    from pipeline.stages.marks import _disc_samples, _notch_residual
    rng = np.random.default_rng(RNG_SEED)
    img = _draw_notch(design, (45.3, 44.8), -80.0, noise_dn=3.0, rng=rng).astype(np.float64)
    pts, vals, w = _disc_samples(img, np.array([45.0, 45.0]), 0.8 * 26.0)
    residual, jacobian = _notch_residual(design, pts, vals, w)
    q = np.array([45.6, 44.1, math.radians(-84.0), math.log(shape), math.log(1.1)])
    J = jacobian(q)
    h = 1e-6
    numeric = np.column_stack([(residual(q + e) - residual(q - e)) / (2 * h) for e in np.eye(5) * h])
    assert np.abs(J - numeric).max() <= 1e-6 * np.abs(numeric).max()
    if shape < 0.05:
        assert np.all(J[:, 3] == 0.0)


def test_edge_notch_half_height_crossings_are_scipy_peak_widths():
    """notches._half_height_crossings (which spares a process scipy.signal's import) gives
    scipy.signal.peak_widths' numbers exactly on random profiles with flat tops, plateaus and
    peaks at both ends."""
    from scipy.signal import peak_widths

    from pipeline.stages.fiducials.notches import _half_height_crossings
    rng = np.random.default_rng(RNG_SEED)
    for trial in range(40):
        n = int(rng.integers(5, 300))
        x = np.round(rng.gamma(1.5, 4.0, n) * (rng.random(n) < 0.6), 0 if trial % 2 else 3)
        x[:: max(1, n // 7)] = x.max() if trial % 3 == 0 else x[:: max(1, n // 7)]
        peaks = np.nonzero(x > 0)[0]
        if not len(peaks):
            continue
        _, half, left, right = peak_widths(x, peaks, rel_height=0.5, prominence_data=(
            x[peaks].astype(np.float64), np.zeros(len(peaks), np.intp), np.full(len(peaks), n - 1, np.intp)))
        ours = _half_height_crossings(x, peaks)
        for a, b in zip((half, left, right), ours):
            assert np.array_equal(a, b)


def test_template_autoconvolution_is_scipy_fftconvolve():
    """designs._autoconvolution (the template-symmetry test without importing scipy.signal)
    gives scipy.signal.fftconvolve(a, a, 'full')'s numbers exactly, square and oblong."""
    from scipy.signal import fftconvolve

    from pipeline.stages.fiducials.designs import _autoconvolution
    rng = np.random.default_rng(RNG_SEED)
    for shape in ((7, 7), (31, 31), (40, 23), (57, 57)):
        a = rng.normal(size=shape)
        assert np.array_equal(_autoconvolution(a), fftconvolve(a, a, mode="full"))


def _patch_symmetry(ov: np.ndarray, col: float, row: float, radius: float) -> float:
    """Correlation of a patch with itself turned by 180 degrees (1 for a cross, -1 for an edge).

    The best of the centres within half a pixel of ``(col, row)`` (a turn about a pixel
    or about a pixel corner): a candidate's integer position may be half a pixel off,
    which is a whole line width for the thin lines of a small mark.
    """
    h = max(2, int(round(radius)))
    c, r = int(round(col)), int(round(row))
    if r - h - 1 < 0 or c - h - 1 < 0 or r + h + 1 >= ov.shape[0] or c + h + 1 >= ov.shape[1]:
        return 0.0
    big = ov[r - h - 1:r + h + 2, c - h - 1:c + h + 2].astype(np.float64)
    if not np.isfinite(big).all():
        return 0.0
    best = -1.0
    n = 2 * h + 1
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            # centre at (h + 1 + dc / 2, h + 1 + dr / 2) of ``big``: a patch of n or n + 1 pixels
            r0, c0 = 1 + min(dr, 0), 1 + min(dc, 0)
            p = big[r0:r0 + n + abs(dr), c0:c0 + n + abs(dc)]
            a = p - p.mean()
            b = a[::-1, ::-1]
            den = math.sqrt(float((a * a).sum() * (b * b).sum()))
            if den > 0:
                best = max(best, float((a * b).sum() / den))
    return best if best > -1.0 else 0.0


def test_patch_symmetry_batch_is_the_same_numbers():
    """The coarse search scores thousands of candidates at once; the batch gives exactly the
    one-by-one numbers, at the scan's border and beside NaN (off the scan) too."""
    from pipeline.stages.fiducials.coarse import _patch_symmetries
    rng = np.random.default_rng(RNG_SEED)
    ov = rng.normal(100, 20, (300, 340)).astype(np.float32)
    ov[100:120, 200:220] = np.nan
    cols, rows = rng.uniform(-5, 345, 500), rng.uniform(-5, 305, 500)
    for radius in (2.0, 6.7, 12.1):
        one = np.array([_patch_symmetry(ov, c, r, radius) for c, r in zip(cols, rows)])
        assert np.array_equal(_patch_symmetries(ov, cols, rows, radius), one)


# ------------------------------------------------------------------ the search's library parts
def test_nms_keeps_the_best_within_the_radius():
    """The k-d tree NMS keeps exactly what the greedy rule keeps: a candidate goes when a
    better one that was kept lies within the radius (of its orientation only)."""
    from pipeline.stages.fiducials import coarse as fid
    rng = np.random.default_rng(7)
    for _ in range(10):
        n = int(rng.integers(2, 400))
        c = np.column_stack([rng.integers(0, 200, n), rng.integers(0, 200, n), rng.random(n),
                             np.ones(n), rng.choice([np.nan, 0.0, 1.5], n), np.zeros(n)]).astype(float)
        radius = float(rng.uniform(2, 25))
        ref = c[np.argsort(-c[:, 2], kind="stable")]
        angle = np.nan_to_num(ref[:, 4], nan=99.0)
        kept: list[int] = []
        for i in range(len(ref)):
            near = [k for k in kept if angle[k] == angle[i] and
                    math.hypot(ref[k, 0] - ref[i, 0], ref[k, 1] - ref[i, 1]) <= radius]
            if not near:
                kept.append(i)
        got = fid._nms(fid.Candidates.of(*c[:, :5].T), radius)
        got = np.column_stack([got.col, got.row, got.score, got.scale, got.angle])
        assert np.array_equal(np.nan_to_num(got, nan=-1), np.nan_to_num(ref[kept][:, :5], nan=-1))


def test_symmetry_maps_of_several_radii_are_each_disc_s_point_symmetry():
    """One pass over nested discs gives, at every pixel, the correlation of that disc with
    its point reflection (checked against the direct sum at single pixels)."""
    from pipeline.stages.fiducials import frame
    rng = np.random.default_rng(3)
    img = ndtr(rng.normal(size=(60, 70)).cumsum(axis=0) / 5).astype(np.float32)
    radii = [3.5, 5.0, 6.2]
    maps = frame.symmetry_maps(img, radii)
    for (corr, energy), radius in zip(maps, radii):
        assert np.isnan(corr[:6]).all() and np.isfinite(corr[6:-6, 6:-6]).all()
        for r, c in rng.integers(6, 54, size=(12, 2)):
            assert corr[r, c] == pytest.approx(frame._point_symmetry(img, int(r), int(c), radius), abs=1e-9)


def test_look_alike_windows_on_a_pyramid_level_stay_centred():
    """A big mark's look-alike window, taken on a reduced level, is centred on the mark's
    sub-pixel centre: a point-symmetric mark stays point-symmetric in it."""
    from pipeline.stages.fiducials import lookalike as fid
    from pipeline.stages.marks import render_mark

    class Windows:   # a scan of one big cross, off the pixel grid
        shape = (900, 900)

        def __init__(self, col, row):
            tpl = render_mark("cross", 150.0, line_px=12.0)
            self.img = np.full(self.shape, 40.0, np.float32)
            shift = np.float32([[1, 0, col - (tpl.shape[1] - 1) / 2], [0, 1, row - (tpl.shape[0] - 1) / 2]])
            self.img += 150 * cv2.warpAffine(tpl.astype(np.float32), shift, self.shape[::-1], flags=cv2.INTER_CUBIC)

        def read_window(self, row0, col0, rows, cols, fill=None):
            out = np.full((rows, cols), np.nan, np.float32)
            r0, c0 = max(row0, 0), max(col0, 0)
            r1, c1 = min(row0 + rows, self.shape[0]), min(col0 + cols, self.shape[1])
            out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = self.img[r0:r1, c0:c1]
            return out

    factor = fid._look_alike_factor(150.0)
    assert factor == 4
    for col, row in ((450.3, 449.6), (451.0, 452.5)):
        scan = Windows(col, row)
        sym = []
        for dc in (0.0, 3.0):   # centred, then 3 full-resolution pixels off
            mark = FiducialMark(id="1", col_px=col + dc, row_px=row, status="ok")
            w = fid._mark_windows(scan, [mark], 20, factor)[0]
            a = w - w.mean()
            sym.append(float((a * a[::-1, ::-1]).sum() / (a * a).sum()))
        assert sym[0] > 0.99 and sym[1] < sym[0] - 0.02


def test_edge_notch_widths_are_the_columns_above_half_the_peak():
    """notches._bumps (scipy.signal.peak_widths) gives each peak the run of columns above half its
    height that the old column-by-column walk gave, on random and on quantised (flat-run) profiles."""
    from pipeline.stages.fiducials.notches import _bumps
    rng = np.random.default_rng(11)
    for k in range(200):
        bump = rng.normal(0, 3, int(rng.integers(5, 400))).cumsum() % 17
        if k % 2:
            bump = np.round(bump)          # flat runs and exact ties, as an 8-bit edge gives
        got = _bumps(bump, 2.0, 15.0, int(rng.integers(1, 6)) * 2 + 1)
        for t, lo, hi in got:
            above = bump > 0.5 * bump[t]
            a, b = t, t
            while a > 0 and above[a - 1]:
                a -= 1
            while b < len(bump) - 1 and above[b + 1]:
                b += 1
            assert (lo, hi) == (a, b), (k, t)
        assert all(2.0 <= bump[t] <= 15.0 for t, _, _ in got)


def test_the_designs_table_agrees_with_the_mark_shapes():
    """Each row of designs.DESIGNS: a point-symmetric row renders a point-symmetric mark (its
    centre is then found by symmetry), an oriented one does not; every camera-file hint names a
    row, and a no-hint search has every hint's design."""
    from pipeline.camera import MARK_SHAPES
    from pipeline.stages.fiducials.designs import DESIGN, DESIGNS, hinted_designs, no_hint_designs
    from pipeline.stages.marks import render_mark
    for d in DESIGNS:
        if d.mark == "template":
            continue
        tpl = render_mark(d.mark, 23.0, angle_deg=d.arms_deg)
        a = tpl - tpl.mean()
        half_turn = float((a * a[::-1, ::-1]).sum() / (a * a).sum())
        assert (half_turn > 0.99) == d.symmetric, (d.name, half_turn)
        assert d.oriented == (not d.symmetric), d.name
    for shape in MARK_SHAPES:
        assert hinted_designs(shape)[0] is DESIGN[shape]
        assert any(x.hint == shape for x in no_hint_designs("first") + no_hint_designs("fallback"))
