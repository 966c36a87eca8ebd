"""``--export frames,colmap,gis`` against the truth of the rendered nominal strip.

The session's nominal run (``nominal_run``) is copied and run again with the
exports: every stage comes from its cache, so only the exports are computed. The
frames are checked in their pixels (the fiducial marks found in them, the terrain
around ground points compared with the truth's own resampling of the scan), the
COLMAP model is read back with pycolmap and the GIS layers with pyogrio.
"""

from __future__ import annotations

import csv
import json
import shutil
import struct
from pathlib import Path

import cv2
import numpy as np
import pyogrio
import pyogrio.raw
import pytest

from e2e_runs import radtri

CRS = "EPSG:25832"


@pytest.fixture(scope="module")
def exported(nominal_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("exported") / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, sec = radtri("run", nominal_run.scans, "--out", out, "--export", "frames,colmap",
                             "--export", "gis", "--crs", CRS)
    assert rc == 0, se[-4000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["cache"]["fiducials"]["computed"] == 0     # only the exports were computed
    return nominal_run, out, rep


def _truth(run):
    from pipeline.synth import load_truth
    return load_truth(run.case_dir)


def _sidecar(out: Path, name: str) -> dict:
    return json.loads((out / "export" / "frames" / f"{Path(name).stem}.json").read_text())


def _frame_px_of_film(truth, cam: dict, film_mm: np.ndarray) -> np.ndarray:
    """Where the truth puts recorded film mm in an ideal frame of the sidecar's camera."""
    ideal = truth.camera.undistort_mm(film_mm) if cam["radial_distortion_removed"] else film_mm
    xy = ideal - truth.camera.principal_point_mm
    c0, r0 = cam["principal_point_px"]
    return np.column_stack([c0 + xy[:, 0] / cam["pixel_size_mm"], r0 - xy[:, 1] / cam["pixel_size_mm"]])


@pytest.mark.slow
def test_frames_fiducials_at_certificate_positions(exported):
    from pipeline.camera import load_camera
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import interior_orientation

    run, out, rep = exported
    truth = _truth(run)
    camera = load_camera(run.scans / "camera.json")
    err = []
    for name in truth.images:
        side = _sidecar(out, name)
        cam = side["camera"]
        frame = open_scan(out / "export" / "frames" / side["frame"])
        assert frame.shape == (cam["height_px"], cam["width_px"])
        assert frame.dtype == open_scan(run.scans / name).dtype          # 8 or 16 bit as the scan
        assert cam["principal_point_px"] == [(cam["width_px"] - 1) / 2, (cam["height_px"] - 1) / 2]
        # the certificate's marks where an ideal frame has them (the marks are on the
        # film: with the distortion removed they move with the film around them)
        want = _frame_px_of_film(truth, cam, camera.fiducials_mm)
        io = interior_orientation(frame, camera)
        for m in io.marks:
            assert m.status == "ok", (name, m)
            err.append(np.subtract([m.col_px, m.row_px], want[camera.fiducial_ids.index(m.id)]))
    err = np.hypot(*np.array(err).T)
    print(f"\nframe fiducials vs certificate: {len(err)} marks, RMS {np.sqrt(np.mean(err ** 2)):.4f} px, "
          f"max {err.max():.4f} px")
    assert len(err) == 4 * len(truth.images)
    assert err.max() <= 0.05, err


@pytest.mark.slow
def test_frame_with_the_distortion_kept(exported, tmp_path):
    """Without --frame-undistort the marks lie exactly at the certificate's positions."""
    from pipeline.camera import load_camera
    from pipeline.export import frame_spec, resample_frame
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import interior_orientation

    run, out, rep = exported
    camera = load_camera(run.scans / "camera.json")
    name = "002.tif"
    scan = open_scan(run.scans / name)
    io = interior_orientation(scan, camera)
    spec = frame_spec(camera, [io], pixel_um=150.0)
    assert not spec.undistort and (spec.cols, spec.rows) == (1534, 1534)     # 230 mm / 0.15 mm
    frame = open_scan(resample_frame(scan, io, camera, spec, tmp_path / "f.tif"))
    c0 = (spec.cols - 1) / 2
    want = {k: (c0 + (x - camera.principal_point_mm[0]) / 0.15, c0 - (y - camera.principal_point_mm[1]) / 0.15)
            for k, (x, y) in zip(camera.fiducial_ids, camera.fiducials_mm)}
    found = interior_orientation(frame, camera)
    err = [np.hypot(m.col_px - want[m.id][0], m.row_px - want[m.id][1]) for m in found.marks if m.status == "ok"]
    print(f"\nframe (distortion kept) fiducials vs certificate: max {max(err):.4f} px")
    assert len(err) == 4 and max(err) <= 0.05, err


def _sample(image: np.ndarray, px: np.ndarray) -> np.ndarray:
    """Bicubic samples of ``image`` at float pixels ``(..., 2)``."""
    shape = px.shape[:-1]
    m = px.reshape(-1, 1, 2).astype(np.float32)
    return cv2.remap(image.astype(np.float32), m[..., 0], m[..., 1], cv2.INTER_CUBIC).reshape(shape)


def _shift_px(want_at, got: np.ndarray, steps: int = 5) -> np.ndarray:
    """The shift ``d`` with ``got(x) = want(x + d)``, by Gauss-Newton on the grey
    values (Lucas-Kanade); ``want_at(d)`` resamples the reference at ``x + d``."""
    d = np.zeros(2)
    for _ in range(steps):
        w = want_at(d)
        gy, gx = np.gradient(w)
        d = d + np.linalg.lstsq(np.column_stack([gx.ravel(), gy.ravel()]), (got - w).ravel(), rcond=None)[0]
    return d


@pytest.mark.slow
def test_ground_points_project_into_the_frames_where_the_truth_says(exported):
    """For ground points across each photo: the frame's picture around the point's
    true frame position is the truth's own resampling of the scan there; the shift
    between the two pictures is the frame's error at that point."""
    from pipeline.scan import open_scan

    run, out, rep = exported
    truth = _truth(run)
    rng = np.random.default_rng(5)
    half = 32
    grid = np.stack(np.meshgrid(np.arange(-half, half, dtype=float), np.arange(-half, half, dtype=float)), -1)
    shifts = []
    for i, name in enumerate(truth.images[:3]):
        side = _sidecar(out, name)
        cam = side["camera"]
        frame = cv2.imread(str(out / "export" / "frames" / side["frame"]), cv2.IMREAD_UNCHANGED)
        sc = open_scan(run.scans / name)
        scan = sc.read_window(0, 0, *sc.shape)
        # ground points seen inside the format: their true film position, their true frame pixel
        film = rng.uniform(-80, 80, (12, 2))
        XYZ = truth.pixel_to_ground(i, cv2.perspectiveTransform(film.reshape(-1, 1, 2),
                                                                truth.film_to_pixel[i]).reshape(-1, 2))
        for p in _frame_px_of_film(truth, cam, truth.project_film(i, XYZ)):
            def want_at(d, p=p):
                # the truth's resampling: frame pixel -> ideal mm -> recorded film mm -> scan px
                fpx = (p + grid + d).reshape(-1, 2)
                xy = np.column_stack([fpx[:, 0] - cam["principal_point_px"][0],
                                      cam["principal_point_px"][1] - fpx[:, 1]]) * cam["pixel_size_mm"]
                xy = xy + truth.camera.principal_point_mm
                film_g = truth.camera.distort_mm(xy) if cam["radial_distortion_removed"] else xy
                spx = cv2.perspectiveTransform(film_g.reshape(-1, 1, 2), truth.film_to_pixel[i])
                return _sample(scan, spx.reshape(grid.shape)).astype(float)

            got = _sample(frame, p + grid).astype(float)
            assert np.abs(got - want_at(np.zeros(2))).mean() < 0.1 * want_at(np.zeros(2)).std()
            shifts.append(np.hypot(*_shift_px(want_at, got)))
    shifts = np.array(shifts)
    print(f"\nground points, frame picture vs truth: {len(shifts)} points, RMS {np.sqrt(np.mean(shifts ** 2)):.4f} px, "
          f"max {shifts.max():.4f} px")
    assert len(shifts) == 36
    assert np.sqrt(np.mean(shifts ** 2)) <= 0.05 and shifts.max() <= 0.1, shifts


@pytest.mark.slow
def test_frame_mapping_against_truth(exported):
    """The export's scan-to-frame mapping (the inverse of its resampling) carries
    each true image of a ground point to the truth's frame position."""
    from pipeline.camera import load_camera
    from pipeline.export import FrameSpec, scan_to_frame_px
    from pipeline.types import InteriorOrientation

    run, out, rep = exported
    truth = _truth(run)
    camera = load_camera(run.scans / "camera.json")
    err = []
    for i, name in enumerate(truth.images):
        cam = _sidecar(out, name)["camera"]
        spec = FrameSpec(cam["pixel_size_mm"], cam["width_px"], cam["height_px"], cam["radial_distortion_removed"])
        im = next(e for e in rep["images"] if e["name"] == name)
        io = InteriorOrientation(name, im["interior"]["model"], np.array(im["interior"]["pixel_to_mm"]), (), 0, 0,
                                 (0, 0))
        XYZ = np.array([[p["X"], p["Y"], p["Z"]] for p in truth.points.values() if p.get("Z") is not None])
        px = truth.project(i, XYZ)
        ok = np.all(np.isfinite(px), axis=1)
        got = scan_to_frame_px(px[ok], io, camera, spec)
        want = _frame_px_of_film(truth, cam, truth.project_film(i, XYZ[ok]))
        err += list(np.hypot(*(got - want).T))
    print(f"\nground points, export mapping vs truth: {len(err)} points, max {max(err):.4f} px")
    assert len(err) >= 20
    assert max(err) <= 0.1, max(err)


@pytest.mark.slow
def test_colmap_model_reads_back_with_pycolmap(exported):
    pycolmap = pytest.importorskip("pycolmap")
    run, out, rep = exported
    truth = _truth(run)
    rec = pycolmap.Reconstruction()
    rec.read_text(str(out / "export" / "colmap"))
    assert len(rec.images) == len(truth.images) == 5
    n_points = sum(1 for ln in open(out / "export" / "colmap" / "points3D.txt") if ln[0] != "#")
    assert len(rec.points3D) == n_points == rep["exports"]["colmap"]["n_points"] > 5000
    frames = {_sidecar(out, n)["frame"] for n in truth.images}
    assert {im.name for im in rec.images.values()} == frames
    errors, centres = [], {}
    for im in rec.images.values():
        cam = rec.cameras[im.camera_id]
        pose = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world
        centres[im.name] = np.asarray(pose.inverse().translation)
        for p in im.points2D:
            if p.has_point3D():
                uv = np.asarray(cam.img_from_cam(pose * rec.points3D[p.point3D_id].xyz)).ravel()[:2]
                errors.append(np.linalg.norm(uv - p.xy))
    print(f"\ncolmap: {len(rec.images)} images, {n_points} points, {len(errors)} observations, mean "
          f"reprojection error {np.mean(errors):.4f} px, max {np.max(errors):.3f} px")
    assert len(errors) > 2 * n_points
    assert np.mean(errors) < 0.5, np.mean(errors)
    # the model is in ground metres (levelled on control): the projection centres
    # against the truth, to about the tilts' accuracy times the flying height
    for k, name in enumerate(truth.images):
        d = centres[Path(name).stem + ".tif"] - truth.photos[k].center_m
        print(f"colmap centre {name} vs truth: {np.linalg.norm(d):.3f} m")
        assert np.linalg.norm(d) < 5.0, (name, d)


def _wkb_xy(g: bytes) -> tuple[float, float]:
    return struct.unpack_from("<dd", g, 5)


@pytest.mark.slow
def test_gis_layers_read_back_with_pyogrio(exported):
    from pyproj import Transformer

    run, out, rep = exported
    gpkg = out / "export" / "gis" / "radtri.gpkg"
    layers = {n: t for n, t in pyogrio.list_layers(gpkg)}
    assert layers == {"points": "Point", "nadirs": "Point", "footprints": "Polygon"}
    rows = list(csv.DictReader(open(out / "points.csv", newline="")))
    meta, _, geom, fields = pyogrio.raw.read(gpkg, layer="points")
    assert CRS.split(":")[1] in meta["crs"]
    f = dict(zip(meta["fields"], fields))
    assert len(geom) == len(rows) > 5000
    assert list(f["id"]) == [r["id"] for r in rows] and list(f["kind"]) == [r["kind"] for r in rows]
    xy = np.array([_wkb_xy(g) for g in geom])
    want = np.array([[float(r["X"]), float(r["Y"])] for r in rows])
    assert np.array_equal(xy, want) and np.array_equal(f["X"], want[:, 0])
    assert np.array_equal(f["sX"], [float(r["sX"]) for r in rows])
    assert np.array_equal(f["sY"], [float(r["sY"]) for r in rows])
    assert list(f["n_photos"]) == [int(r["n_photos"]) for r in rows]
    index = {pid: i for i, pid in enumerate(f["id"])}
    for c in rep["adjustment"]["control"]:
        assert (f["vX"][index[c["id"]]], f["vY"][index[c["id"]]]) == (c["vX"], c["vY"])
    for c in rep["adjustment"]["check"]:
        if c["id"] in index:
            assert (f["vX"][index[c["id"]]], f["vY"][index[c["id"]]]) == (c["dX"], c["dY"])
    tie = f["kind"] == "tie"
    assert np.all(np.isnan(f["vX"][tie]))
    # nadir points and footprints: one per photo, each footprint around its nadir point
    meta, _, geom, fields = pyogrio.raw.read(gpkg, layer="nadirs")
    nadir = {im: _wkb_xy(g) for im, g in zip(fields[0], geom)}
    assert nadir == {s["image"]: (s["X"], s["Y"]) for s in rep["adjustment"]["stations"]}
    meta, _, geom, fields = pyogrio.raw.read(gpkg, layer="footprints")
    assert sorted(fields[0]) == sorted(nadir)
    truth = _truth(run)
    for im, g in zip(fields[0], geom):
        n = struct.unpack_from("<I", g, 9)[0]
        ring = np.array(struct.unpack_from(f"<{2 * n}d", g, 13)).reshape(n, 2).astype(np.float32)
        assert cv2.pointPolygonTest(ring, tuple(map(float, nadir[im])), False) > 0
        # the corners against the truth: the format's corners cast onto the terrain
        k = truth.images.index(im)
        corners = cv2.perspectiveTransform((np.array([[-1, 1], [1, 1], [1, -1], [-1, -1]]) * 115.0)
                                           .reshape(-1, 1, 2), truth.film_to_pixel[k]).reshape(-1, 2)
        true = truth.pixel_to_ground(k, corners)[:, :2]
        assert np.abs(ring[:4] - true).max() < 0.05 * np.ptp(true[:, 0]), (im, ring[:4], true)
    # GeoJSON in WGS 84: back through pyproj to the control's system, against points.csv
    meta, _, geom, fields = pyogrio.raw.read(out / "export" / "gis" / "points.geojson")
    assert "4326" in meta["crs"]
    lonlat = np.array([_wkb_xy(g) for g in geom])
    back = np.column_stack(Transformer.from_crs("EPSG:4326", CRS, always_xy=True).transform(*lonlat.T))
    assert np.abs(back - want).max() < 1e-3
    page = (out / "report.html").read_text()
    assert "export/gis" in page and "export/colmap" in page and "export/frames" in page


def test_export_options_on_the_command_line():
    from pipeline.cli import _options, build_parser, main

    args = build_parser().parse_args(["run", "s", "--out", "o", "--export", "frames,gis", "--export", "colmap",
                                      "--crs", "EPSG:25832", "--frame-pixel-um", "20", "--frame-undistort"])
    opts = _options(args).export
    assert (opts.kinds, opts.crs, opts.frame_pixel_um, opts.frame_undistort) == (
        ("frames", "gis", "colmap"), "EPSG:25832", 20.0, True)
    assert _options(build_parser().parse_args(["run", "s", "--out", "o"])).export is None
    for bad in (["--export", "shapefile"], ["--crs", "EPSG:4326"], ["--export", "gis", "--crs", "EPSG:0"],
                ["--export", "frames", "--frame-pixel-um", "-5"]):
        with pytest.raises(SystemExit) as exc:
            main(["run", "s", "--out", "o", *bad])
        assert exc.value.code == 2


def test_gis_without_crs_says_the_coordinates_are_local(tmp_path):
    from pipeline.export import write_gis
    from test_report_html import _state

    state = _state(tmp_path)
    info = write_gis(state, tmp_path / "gis", crs=None)
    assert info["files"] == ["radtri.gpkg"] and info["crs"] is None
    for layer in ("points", "nadirs"):
        meta = pyogrio.read_info(tmp_path / "gis" / "radtri.gpkg", layer=layer)
        assert meta["crs"] is None
        assert "local" in meta["layer_metadata"]["DESCRIPTION"]
        _, _, geom, fields = pyogrio.raw.read(tmp_path / "gis" / "radtri.gpkg", layer=layer)
        assert all(v.startswith("local") for v in fields[-1])
    _, _, geom, fields = pyogrio.raw.read(tmp_path / "gis" / "radtri.gpkg", layer="points")
    assert list(fields[0]) == list(state.adjustment.point_id)
    assert np.array_equal([_wkb_xy(g) for g in geom], state.adjustment.XY_m)


def test_an_export_that_cannot_be_written_is_a_reported_failure(tmp_path):
    """No adjustment (or a broken export) costs the export, never the results: the
    failure is in the report and the exit status, the rest is written."""
    from pipeline.batch import RunOptions
    from pipeline.export import ExportOptions, run_exports
    from pipeline.report import write_outputs
    from test_report_html import _state

    state = _state(tmp_path)
    state.options = RunOptions(out_dir=state.out_dir, export=ExportOptions(kinds=("gis", "colmap")))
    run_exports(state)          # gis works from the adjustment; colmap needs the oriented strip
    assert set(state.exports) == {"gis"} and (state.out_dir / "export" / "gis" / "radtri.gpkg").is_file()
    failed = [p for p in state.failures if p.stage == "export"]
    assert [p.item for p in failed] == ["colmap"] and "the strip is not oriented" in failed[0].reason
    rep = write_outputs(state)
    assert rep["exports"]["gis"]["layers"]["points"] == 63 and state.exit_code == 1
    assert {"stage": "export", "item": "colmap", "reason": failed[0].reason} in rep["failures"]


@pytest.mark.slow
def test_frames_after_the_fiducial_stage_only(nominal_run, tmp_path):
    """``--only fiducials --export frames`` resamples the scans (all that frames need);
    the GIS layers, which need the triangulation, are a reported failure."""
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out, ignore=shutil.ignore_patterns("export"))
    rc, so, se, sec = radtri("run", nominal_run.scans, "--out", out, "--only", "fiducials",
                             "--export", "frames,gis", "--frame-pixel-um", "240")
    assert rc == 1, se[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["exports"]["frames"]["n"] == 5 and "240.00 um" in rep["exports"]["frames"]["summary"]
    assert [f["item"] for f in rep["failures"]] == ["gis"]
    side = json.loads((out / "export" / "frames" / "001.json").read_text())
    assert side["camera"]["width_px"] == 959 and not side["camera"]["radial_distortion_removed"]   # 230 / 0.24
    assert not (out / "export" / "gis").exists()
