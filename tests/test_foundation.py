"""The shared foundation: rotation conventions, plane transformations, the
certificate, and windowed scan access, each checked against independent truth."""

import json

import numpy as np
import pytest
import tifffile

from pipeline.camera import CameraError, camera_from_dict, load_camera
from pipeline.geometry import (apply_homogeneous, fit_plane_transform, rotation_angles,
                               rotation_matrix)
from pipeline.scan import ScanError, open_scan

CAMERA = {
    "name": "RC10 test",
    "focal_length_mm": 153.012,
    "principal_point_mm": [0.004, -0.011],
    "format_mm": [230.0, 230.0],
    "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0],
                     "3": [-106.0, 106.0], "4": [106.0, -106.0]},
    "fiducial_mark": {"shape": "cross", "size_mm": 3.0},
    "radial_distortion": {"r_mm": [0, 20, 40, 60, 80, 100, 120, 140, 150],
                          "dr_um": [0, 1.2, 2.0, 1.1, -0.8, -2.4, -1.9, 0.7, 2.5]},
}


def test_rotation_matches_contract_convention():
    # A small positive phi turns the camera's -z (viewing) axis towards +X... check by
    # the contract's explicit matrices, written out independently here.
    w, p, k = 0.03, -0.02, 0.4
    Rx = np.array([[1, 0, 0], [0, np.cos(w), -np.sin(w)], [0, np.sin(w), np.cos(w)]])
    Ry = np.array([[np.cos(p), 0, np.sin(p)], [0, 1, 0], [-np.sin(p), 0, np.cos(p)]])
    Rz = np.array([[np.cos(k), -np.sin(k), 0], [np.sin(k), np.cos(k), 0], [0, 0, 1]])
    R = rotation_matrix(w, p, k)
    np.testing.assert_allclose(R, Rx @ Ry @ Rz, atol=1e-15)
    np.testing.assert_allclose(rotation_angles(R), (w, p, k), atol=1e-14)
    # kappa = 0 keeps photo x along ground X for a vertical photo
    np.testing.assert_allclose(rotation_matrix(0, 0, 0) @ [1, 0, 0], [1, 0, 0])


@pytest.mark.parametrize("model", ["similarity", "affine", "projective"])
def test_plane_transform_recovers_exact_model(model):
    rng = np.random.default_rng(1)
    src = rng.uniform(-100, 100, (12, 2))
    if model == "similarity":
        a, b = 0.98 * np.cos(0.2), 0.98 * np.sin(0.2)
        H = np.array([[a, -b, 3.0], [b, a, -7.0], [0, 0, 1]])
    elif model == "affine":
        H = np.array([[1.01, 0.02, 3.0], [-0.01, 0.97, -7.0], [0, 0, 1]])
    else:
        H = np.array([[1.01, 0.02, 3.0], [-0.01, 0.97, -7.0], [1e-4, -2e-4, 1]])
    dst = apply_homogeneous(H, src)
    np.testing.assert_allclose(fit_plane_transform(src, dst, model), H, atol=1e-10)


def test_plane_transform_rejects_degenerate_points():
    line = np.column_stack([np.arange(5.0), 2 * np.arange(5.0)])
    with pytest.raises(ValueError, match="degenerate"):
        fit_plane_transform(line, line + 1, "affine")
    with pytest.raises(ValueError, match="at least 4"):
        fit_plane_transform(line[:3], line[:3], "projective")


def test_camera_distortion_table_is_honoured_and_inverted():
    cam = camera_from_dict(CAMERA)
    r = np.array(CAMERA["radial_distortion"]["r_mm"], float)
    np.testing.assert_allclose(cam.radial_distortion_mm(r) * 1e3,
                               CAMERA["radial_distortion"]["dr_um"], atol=1e-12)
    rng = np.random.default_rng(2)
    ideal = rng.uniform(-115, 115, (500, 2))
    rec = cam.distort_mm(ideal)
    r_ideal = np.hypot(*(ideal - cam.principal_point_mm).T)
    radial_shift = np.hypot(*(rec - cam.principal_point_mm).T) - r_ideal
    inside = r_ideal <= 150
    assert np.max(np.abs(radial_shift[inside])) < 3e-3  # the table's few micrometres
    np.testing.assert_allclose(cam.undistort_mm(rec), ideal, atol=1e-12)


def test_camera_errors_name_every_bad_field(tmp_path):
    bad = dict(CAMERA, focal_length_mm=-1, principal_point_mm=[0.0])
    bad.pop("format_mm")
    p = tmp_path / "camera.json"
    p.write_text(json.dumps(bad))
    with pytest.raises(CameraError) as exc:
        load_camera(p)
    msg = str(exc.value)
    assert str(p) in msg and "focal_length_mm" in msg and "principal_point_mm" in msg and "format_mm" in msg
    p.write_text("{not json")
    with pytest.raises(CameraError, match="line 1"):
        load_camera(p)


def test_camera_round_trips_through_dict():
    cam = camera_from_dict(CAMERA)
    again = camera_from_dict(cam.to_dict())
    np.testing.assert_array_equal(again.fiducials_mm, cam.fiducials_mm)
    assert again.fiducial_ids == cam.fiducial_ids and again.mark_shape == "cross"


@pytest.mark.parametrize("layout", ["tiled", "strips", "raw"])
def test_scan_windows_match_the_stored_pixels(tmp_path, layout):
    rng = np.random.default_rng(3)
    a = rng.integers(0, 65535, (333, 517)).astype(np.uint16)
    p = tmp_path / "s.tif"
    kw = {"tiled": dict(tile=(64, 64), compression="zlib"),
          "strips": dict(rowsperstrip=19, compression="zlib"),
          "raw": dict(bigtiff=True)}[layout]
    tifffile.imwrite(p, a, **kw)
    scan = open_scan(p)
    assert scan.shape == a.shape and scan.dtype == np.uint16
    w = scan.read_window(-3, 500, 40, 30)
    assert np.isnan(w[:3]).all() and np.isnan(w[:, 17:]).all()
    np.testing.assert_array_equal(w[3:, :17], a[:37, 500:517])
    ov = scan.overview(2)
    np.testing.assert_allclose(ov[5, 7], a[20:24, 28:32].mean(), rtol=1e-6)


@pytest.mark.parametrize("dtype, level, fmt", [(np.uint16, 2, "tif"), (np.uint16, 5, "tif"), (np.uint8, 3, "png"),
                                               (np.uint16, 9, "tif")])
def test_overview_is_the_exact_block_mean(tmp_path, dtype, level, fmt):
    """A grey overview is summed in integers (issue 18i): the exact block mean rounded once to
    float32 (k = 512 too: 2**18 samples of up to 65,535 each). The float32 mean of float32
    windows (before) is the same where its sums stay below 2**24 (16-bit blocks up to 16 x 16,
    8-bit up to 256 x 256), and within float32 rounding beyond."""
    import cv2
    rng = np.random.default_rng(5)
    k = 2 ** level
    a = rng.integers(0, np.iinfo(dtype).max, (3 * k + k // 2, 2 * k + k // 2 + 1), endpoint=True).astype(dtype)
    p = tmp_path / f"g.{fmt}"
    if fmt == "png":
        cv2.imwrite(str(p), a)
    else:
        tifffile.imwrite(p, a, tile=(64, 64) if level < 9 else None)
    ov = open_scan(p).overview(level, band_rows=max(k, 64))
    blocks = a[:3 * k, :2 * k].astype(np.float64).reshape(3, k, 2, k)
    np.testing.assert_array_equal(ov, blocks.mean(axis=(1, 3)).astype(np.float32))
    if level <= 5:   # the float32 mean before issue 18i: the same where its sums are exact, else within rounding
        old = a[:3 * k, :2 * k].astype(np.float32).reshape(3, k, 2, k).mean(axis=(1, 3))
        if k * k * int(np.iinfo(dtype).max) < 2 ** 24:
            np.testing.assert_array_equal(ov, old)
        else:
            np.testing.assert_allclose(ov, old, rtol=1e-6, atol=0)
            assert not np.array_equal(ov, old)     # this case is the inexact one: the test sees it


def test_scan_errors_name_the_file(tmp_path):
    p = tmp_path / "t.tif"
    tifffile.imwrite(p, np.zeros((200, 200), np.uint8))
    p.write_bytes(p.read_bytes()[:5000])
    with pytest.raises(ScanError, match="t.tif"):
        open_scan(p)
    q = tmp_path / "x.png"
    q.write_bytes(b"not a png")
    with pytest.raises(ScanError, match="x.png"):
        open_scan(q)
