"""The renderer against independent truth: geometry round trips, centres measured
on the rendered images by a simple independent method, contract form, determinism."""

import csv
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import tifffile

from pipeline.camera import load_camera
from pipeline.geometry import apply_homogeneous
from pipeline.scan import open_scan
from pipeline.synth import CASES, StripCase, load_truth, render_case

CHECKER = Path(__file__).resolve().parents[2] / "shared" / "tools" / "check_contract.py"
if not CHECKER.is_file():
    CHECKER = Path("/work/shared/tools/check_contract.py")

# A small, grain-free strip: geometry is exact, only quantisation remains.
CLEAN = dict(n_photos=2, scan_size_px=1000, grain_dn=0.0)
TINY = dict(n_photos=2, scan_size_px=400)


@pytest.fixture(scope="module")
def clean(render):
    return render("nominal", seed=3, **CLEAN)


def test_cases_and_unknown_override(tmp_path):
    assert {"nominal", "hard", "big"} <= set(CASES)
    assert all(isinstance(c, StripCase) for c in CASES.values())
    with pytest.raises(TypeError, match="no_such_field"):
        render_case("nominal", tmp_path, no_such_field=1)
    with pytest.raises(KeyError):
        render_case("no_such_case", tmp_path)


def _project_independently(truth, i, XYZ):
    """Collinearity written out from the contract, not through the renderer's code."""
    cam, ph = truth.camera, truth.photos[i]
    w, p, k = ph.omega_rad, ph.phi_rad, ph.kappa_rad
    Rx = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    R = Rx @ Ry @ Rz
    d = (XYZ - ph.center_m) @ R          # rows of R^T (P - C) = s (x - x0, y - y0, -f)
    s = -d[:, 2] / cam.focal_mm
    ideal = d[:, :2] / s[:, None] + cam.principal_point_mm
    film = cam.distort_mm(ideal)
    return apply_homogeneous(np.linalg.inv(truth.pixel_to_film[i]), film)


def test_round_trips(clean):
    truth = load_truth(clean)
    rng = np.random.default_rng(0)
    n = truth.case["scan_size_px"]
    for i in range(len(truth.images)):
        # pixel -> film -> pixel
        px = rng.uniform(0, n - 1, (500, 2))
        film = apply_homogeneous(truth.pixel_to_film[i], px)
        back = apply_homogeneous(np.linalg.inv(truth.pixel_to_film[i]), film)
        assert np.abs(back - px).max() < 1e-6
        # pixel -> ground (ray cast) lies on the terrain and projects back
        inner = truth.project(i, truth.pixel_to_ground(i, np.array([[n / 2, n / 2]])))
        assert np.isfinite(inner).all()
        fmt_px = apply_homogeneous(np.linalg.inv(truth.pixel_to_film[i]),
                                   rng.uniform(-110, 110, (500, 2)))
        g = truth.pixel_to_ground(i, fmt_px)
        assert np.abs(g[:, 2] - truth.height(g[:, 0], g[:, 1])).max() < 1e-6
        np.testing.assert_allclose(truth.project(i, g), fmt_px, atol=1e-6)
        # ground -> pixel -> ray -> ground, projection checked independently
        XY = g[:, :2] + rng.normal(0, 20.0, g[:, :2].shape)
        XYZ = np.column_stack([XY, truth.height(XY[:, 0], XY[:, 1])])
        p = truth.project(i, XYZ)
        ok = np.isfinite(p).all(axis=1)
        assert ok.sum() > 400
        np.testing.assert_allclose(p[ok], _project_independently(truth, i, XYZ[ok]), atol=1e-6)
        np.testing.assert_allclose(truth.pixel_to_ground(i, p[ok]), XYZ[ok], atol=1e-6)
    # a point outside the format is NaN
    far = np.array([[1e6, 1e6, 0.0]])
    assert np.isnan(truth.project(0, far)).all()


def _centroid(img, c, r, half_px, background):
    """Intensity centroid in a disc of ``half_px`` around (c, r) after removing ``background``."""
    r0, c0 = int(round(r)) - half_px, int(round(c)) - half_px
    win = img[r0:r0 + 2 * half_px + 1, c0:c0 + 2 * half_px + 1].astype(float)
    yy, xx = np.mgrid[r0:r0 + 2 * half_px + 1, c0:c0 + 2 * half_px + 1]
    v = np.clip(win - background(win), 0, None)
    v[np.hypot(xx - c, yy - r) > half_px] = 0
    return (v * xx).sum() / v.sum(), (v * yy).sum() / v.sum()


def test_fiducial_and_target_centres_measured_on_the_image(clean):
    truth = load_truth(clean)
    case = truth.case
    pix_mm = case["scan_film_mm"] / case["scan_size_px"]
    errs_f, errs_t = [], []
    for i, name in enumerate(truth.images):
        img = tifffile.imread(clean / "scans" / name)
        w = int(np.ceil(0.75 * case["mark_size_mm"] / pix_mm))
        assert set(truth.fiducials_px[i]) == set(truth.camera.fiducial_ids)
        for fid, (c, r) in truth.fiducials_px[i].items():
            cc, rr = _centroid(img, c, r, w, np.median)   # mark on its uniform dark pad
            errs_f.append(np.hypot(cc - c, rr - r))
        n_t = 0
        for (im, pid), (c, r) in truth.measurements_true_px.items():
            if im != name:
                continue
            # the white square (half-diagonal 0.71 side, blurred) inside its black surround
            cc, rr = _centroid(img, c, r, int(round(0.71 * case["target_size_px"] + 1.5)), np.min)
            errs_t.append(np.hypot(cc - c, rr - r))
            n_t += 1
        assert n_t >= 5
    assert max(errs_f) < 0.05, errs_f
    assert max(errs_t) < 0.05, errs_t


def test_measurements_and_control_match_truth(clean):
    truth = load_truth(clean)
    with open(clean / "scans" / "control.csv") as fh:
        ctrl = {row["id"]: row for row in csv.DictReader(fh)}
    assert {r["role"] for r in ctrl.values()} == {"control", "check"}
    for pid, p in truth.points.items():
        assert abs(float(ctrl[pid]["X"]) - p["X"]) < 1e-3
        assert abs(p["Z"] - truth.height(p["X"], p["Y"])) < 1e-9
    with open(clean / "scans" / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == len(truth.measurements_true_px) > 0
    d = []
    for row in rows:
        i = truth.images.index(row["image"])
        P = truth.points[row["id"]]
        px = truth.project(i, np.array([[P["X"], P["Y"], P["Z"]]]))[0]
        d.append([float(row["col"]) - px[0], float(row["row"]) - px[1]])
    d = np.array(d)
    assert np.abs(d).max() < 6 * truth.case["measurement_noise_px"]  # noise of 0.1 px
    assert np.abs(d).max() > 0  # noise really added


def test_contract_form(clean):
    if not CHECKER.is_file():
        pytest.skip("check_contract.py is absent")
    out = subprocess.run([sys.executable, str(CHECKER), "input", str(clean / "scans")],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    cam = load_camera(clean / "scans" / "camera.json")
    truth = load_truth(clean)
    np.testing.assert_allclose(cam.fiducials_mm, truth.camera.fiducials_mm)
    assert (clean / "preview.png").is_file()
    from pipeline.synth import make_case
    assert truth.strip_case == make_case("nominal", **CLEAN)


def test_deterministic_and_block_size_independent(tmp_path):
    a = render_case("nominal", tmp_path / "a", seed=5, **TINY)
    b = render_case("nominal", tmp_path / "b", seed=5, **TINY, block_rows=48)
    c = render_case("nominal", tmp_path / "c", seed=6, **TINY)
    for name in ("001.tif", "002.tif", "control.csv", "measurements.csv", "camera.json"):
        assert (a / "scans" / name).read_bytes() == (b / "scans" / name).read_bytes(), name
    assert (a / "scans" / "001.tif").read_bytes() != (c / "scans" / "001.tif").read_bytes()
    ta, tb = (json.loads((x / "truth.json").read_text()) for x in (a, b))
    assert ta.pop("case")["block_rows"] != tb.pop("case")["block_rows"]
    assert ta == tb


@pytest.mark.parametrize("kw", [
    dict(bit_depth=16, file_format="png"),
    dict(rgb=True, file_format="jpg"),
    dict(bit_depth=16, bigtiff=True, tiff_tile_px=128, tiff_compression="zlib", block_rows=100),
])
def test_formats_open_as_scans(tmp_path, kw):
    d = render_case("nominal", tmp_path, seed=1, **TINY, **kw)
    truth = load_truth(d)
    scan = open_scan(d / "scans" / truth.images[0])
    assert scan.shape == (400, 400)
    assert scan.dtype == (np.uint16 if kw.get("bit_depth") == 16 else np.uint8)
    assert scan.samples == (3 if kw.get("rgb") else 1)
    win = scan.read_window(0, 0, 400, 400)
    assert np.isfinite(win).all() and win.std() > 0.02 * scan.max_value
    if kw.get("bigtiff"):
        with tifffile.TiffFile(d / "scans" / truth.images[0]) as tf:
            assert tf.is_bigtiff and tf.pages[0].is_tiled


def test_nominal_positions_only_and_occluded_marks(tmp_path):
    d = render_case("nominal", tmp_path, seed=2, **TINY, camera_fiducial_error_mm=0.02,
                    occluded_marks=((1, "3"),), mark_layout="corner+side")
    truth = load_truth(d)
    cam = load_camera(d / "scans" / "camera.json")
    assert cam.fiducial_ids == truth.camera.fiducial_ids and len(cam.fiducial_ids) == 8
    assert np.abs(np.abs(cam.fiducials_mm) - np.round(np.abs(cam.fiducials_mm))).max() == 0
    dev = np.abs(cam.fiducials_mm - truth.camera.fiducials_mm)
    assert 0.002 < dev.max() < 0.1
    assert "3" not in truth.fiducials_px[1] and "3" in truth.fiducials_px[0]


def test_bundled_fixture_is_consistent():
    root = Path(__file__).resolve().parents[1] / "fixtures" / "nominal"
    if not (root / "truth.json").is_file():
        pytest.skip("fixtures/nominal is absent")
    truth = load_truth(root)
    assert len(truth.images) == 5
    for name in truth.images:
        assert open_scan(root / "scans" / name).shape == (1400, 1400)
    with open(root / "scans" / "measurements.csv") as fh:
        rows = list(csv.DictReader(fh))
    for row in rows:
        P = truth.points[row["id"]]
        px = truth.project(truth.images.index(row["image"]), np.array([[P["X"], P["Y"], P["Z"]]]))[0]
        assert np.hypot(float(row["col"]) - px[0], float(row["row"]) - px[1]) < 1.0


@pytest.mark.parametrize("shape", ["dot", "ring", "circle_cross", "notch"])
def test_other_mark_shapes_are_centred(render, shape):
    # the notch is not point-symmetric: its centroid survives blur but not a tone curve
    d = render("nominal", seed=4, n_photos=1, scan_size_px=700, grain_dn=0.0, mark_shape=shape,
               mark_layout="corner+side", mark_size_mm=4.0, scan_rotation_deg=4.0,
               gamma=1.0 if shape == "notch" else 0.9)
    truth = load_truth(d)
    case = truth.case
    pix_mm = case["scan_film_mm"] / case["scan_size_px"]
    img = tifffile.imread(d / "scans" / truth.images[0])
    F = np.linalg.inv(truth.pixel_to_film[0])
    assert len(truth.fiducials_px[0]) == 8
    for fid, (c, r) in truth.fiducials_px[0].items():
        xy = truth.camera.fiducial_mm(fid)
        want = np.array([c, r])
        if shape == "notch":  # a triangle opening outwards: its centroid is 2/3 of the way out
            out = xy / np.linalg.norm(xy)
            want = apply_homogeneous(F, (xy + out * 2 / 3 * case["mark_size_mm"])[None])[0]
        half = int(np.ceil((1.2 if shape == "notch" else 0.75) * case["mark_size_mm"] / pix_mm))
        cc, rr = _centroid(img, c, r, half, np.median)   # the window is mostly the dark pad
        assert np.hypot(cc - want[0], rr - want[1]) < 0.05, (fid, cc - want[0], rr - want[1])


def test_image_content_agrees_with_projection_between_photos(clean):
    """Patches around a ground point, cut from two scans where truth.project puts it,
    correlate: the rendered images and the truth describe the same geometry."""
    import cv2
    truth = load_truth(clean)
    a, b = (tifffile.imread(clean / "scans" / n).astype(np.float32) for n in truth.images[:2])
    rng = np.random.default_rng(1)
    px_a = rng.uniform(600, 950, (40, 2))  # right part of scan 1: the overlap
    g = truth.pixel_to_ground(0, px_a)
    px_b = truth.project(1, g)
    scores, shifted = [], []
    for pa, pb in zip(px_a, px_b):
        if not np.isfinite(pb).all() or not (30 < pb[0] < 970 and 30 < pb[1] < 970):
            continue
        pa_i, pb_i = np.round(pa).astype(int), np.round(pb).astype(int)
        tmpl = a[pa_i[1] - 10:pa_i[1] + 11, pa_i[0] - 10:pa_i[0] + 11]
        if tmpl.std() < 4:
            continue
        search = b[pb_i[1] - 14:pb_i[1] + 15, pb_i[0] - 14:pb_i[0] + 15]
        res = cv2.matchTemplate(search, tmpl, cv2.TM_CCOEFF_NORMED)
        _, best, _, loc = cv2.minMaxLoc(res)
        scores.append(res[4, 4])                   # correlation at the predicted position
        shifted.append(np.hypot(loc[0] - 4, loc[1] - 4))
    assert len(scores) >= 15
    assert np.median(scores) > 0.8
    assert np.median(shifted) <= 1.0


def test_hard_case_renders_small(render):
    d = render("hard", seed=1, n_photos=2, scan_size_px=500)
    truth = load_truth(d)
    scan = open_scan(d / "scans" / truth.images[0])
    assert scan.dtype == np.uint16
    assert len(truth.camera.fiducial_ids) == 8
    z = truth.heights.values
    assert np.ptp(z) == pytest.approx(380.0, abs=1.0)
    px = np.array([[250.0, 250.0], [60.0, 60.0], [440.0, 440.0]])
    g = truth.pixel_to_ground(1, px)
    np.testing.assert_allclose(truth.project(1, g), px, atol=1e-6)


def test_big_case_block_path_small(tmp_path):
    """The big case's path (tiled 16-bit BigTIFF written block by block) at a small size."""
    d = render_case("big", tmp_path, seed=0, n_photos=1, scan_size_px=600, scan_pixel_um=420.0,
                    target_size_px=5.0, grain_dn=0.0)
    truth = load_truth(d)
    path = d / "scans" / truth.images[0]
    with tifffile.TiffFile(path) as tf:
        page = tf.pages[0]
        assert tf.is_bigtiff and page.is_tiled and page.dtype == np.uint16
        img = page.asarray()
    assert len(truth.fiducials_px[0]) == 8
    for c, r in truth.fiducials_px[0].values():
        cc, rr = _centroid(img, c, r, int(np.ceil(0.75 * 3.0 / 0.42)), np.median)
        assert np.hypot(cc - c, rr - r) < 0.1  # a 7-px mark: a coarse check of the path


def test_script_renders(tmp_path):
    script = Path(__file__).resolve().parents[1] / "scripts" / "render_strip.py"
    out = subprocess.run([sys.executable, str(script), "nominal", str(tmp_path / "s"), "--size", "300",
                          "--photos", "2", "--set", "grain_dn=0", "--measure"],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    assert "peak RSS" in out.stdout
    assert load_truth(tmp_path / "s").case["grain_dn"] == 0
    bad = subprocess.run([sys.executable, str(script), "nominal", str(tmp_path / "t"), "--set", "nope=1"],
                         capture_output=True, text=True)
    assert bad.returncode != 0 and "nope" in bad.stderr


def test_rgb_luminance_is_the_grey_rendering(tmp_path):
    kw = dict(TINY, gamma=1.0, grain_dn=0.0)
    grey = tifffile.imread(render_case("nominal", tmp_path / "g", seed=7, **kw) / "scans" / "001.tif")
    rgb = tifffile.imread(render_case("nominal", tmp_path / "c", seed=7, rgb=True, **kw) / "scans" / "001.tif")
    assert rgb.shape == grey.shape + (3,)
    lum = rgb.astype(float) @ [0.299, 0.587, 0.114]
    assert np.abs(lum - grey).max() <= 1.0
    # and it is colour: vegetation and soil differ in hue
    chroma = rgb[..., 1].astype(float) - rgb[..., 0]
    assert np.percentile(chroma, 95) - np.percentile(chroma, 5) > 20
