"""The verdict on a scan's interior orientation: never a wrong answer reported as ``ok``.

On a rendered strip (true mark centres known): a whole frame with every mark is
``ok``; a fit with no redundancy or a missing mark is ``unverified`` with the reason;
a crop of the picture area, a blank page, scene points taken for marks and the
wrong camera file are refused (``failed``, FiducialError) with the reason. File
resolution tags (TIFF, JPEG JFIF, PNG pHYs) are read and compared.
"""

from __future__ import annotations

import dataclasses
import json
import struct
import zlib

import cv2
import numpy as np
import pytest
import tifffile

from pipeline.camera import camera_from_dict, load_camera
from pipeline.project import load_project
from pipeline.scan import open_scan
from pipeline.stages.fiducials import (FiducialError, check_plausibility, file_pixel_size_um,
                                       fit_interior_orientation, interior_orientation)
from pipeline.synth import load_truth
from pipeline.types import FiducialMark

CASE_A = dict(seed=1, n_photos=2, mark_shape="cross", mark_layout="corner", grain_dn=3.0)  # as test_fiducials


@pytest.fixture(scope="module")
def case_a(render):
    case = render("nominal", **CASE_A)
    truth = load_truth(case)
    return case, truth, load_camera(case / "scans" / "camera.json")


def _true_marks(truth, i, scale=1.0, centre=(999.5, 999.5)):
    c = np.array(centre)
    return [FiducialMark(id=k, col_px=float(c[0] + scale * (v[0] - c[0])), row_px=float(c[1] + scale * (v[1] - c[1])),
                         status="ok") for k, v in truth.fiducials_px[i].items()]


def test_whole_frame_is_ok_and_agrees_with_its_tiff_tag(case_a, tmp_path):
    case, truth, camera = case_a
    name = truth.images[0]
    img = tifffile.imread(case / "scans" / name)
    px_um = 1e3 * truth.strip_case.pixel_mm
    tifffile.imwrite(tmp_path / name, img, resolution=(1e4 / px_um, 1e4 / px_um), resolutionunit="CENTIMETER")
    assert file_pixel_size_um(tmp_path / name)[0] == pytest.approx((px_um, px_um))
    io = interior_orientation(open_scan(tmp_path / name), camera)
    assert io.status == "ok" and io.doubts == ()
    assert any("agrees with the file's resolution tag" in w for w in io.warnings)
    # The same scan tagged at half the resolution (a resampled file, or not the marks): unverified.
    tifffile.imwrite(tmp_path / name, img, resolution=(0.5e4 / px_um, 0.5e4 / px_um), resolutionunit="CENTIMETER")
    io = interior_orientation(open_scan(tmp_path / name), camera)
    assert io.status == "unverified" and any("the file says" in d for d in io.doubts)


def test_resolution_tags_of_png_and_jpeg(tmp_path):
    img = np.full((64, 80), 128, np.uint8)
    # PNG: a pHYs chunk of 1 / 42.5 um per pixel, inserted after IHDR.
    cv2.imwrite(str(tmp_path / "a.png"), img)
    data = (tmp_path / "a.png").read_bytes()
    ppm = round(1e6 / 42.5)
    body = b"pHYs" + struct.pack(">IIB", ppm, ppm, 1)
    chunk = struct.pack(">I", 9) + body + struct.pack(">I", zlib.crc32(body) & 0xFFFFFFFF)
    (tmp_path / "a.png").write_bytes(data[:33] + chunk + data[33:])
    um, what = file_pixel_size_um(tmp_path / "a.png")
    assert um == pytest.approx((1e6 / ppm, 1e6 / ppm)) and "per m" in what
    # JPEG: OpenCV writes JFIF with an aspect ratio only (unit 0): no resolution.
    cv2.imwrite(str(tmp_path / "a.jpg"), img)
    assert file_pixel_size_um(tmp_path / "a.jpg") is None
    data = bytearray((tmp_path / "a.jpg").read_bytes())
    at = data.find(b"JFIF\x00")
    data[at + 7] = 1                                   # dots per inch
    data[at + 8:at + 12] = struct.pack(">HH", 600, 600)
    (tmp_path / "a.jpg").write_bytes(bytes(data))
    um, _ = file_pixel_size_um(tmp_path / "a.jpg")
    assert um == pytest.approx((25400 / 600, 25400 / 600))
    data[at + 8:at + 12] = struct.pack(">HH", 72, 72)  # what software writes when it knows nothing
    (tmp_path / "a.jpg").write_bytes(bytes(data))
    assert "software default" in file_pixel_size_um(tmp_path / "a.jpg")[1]


def test_no_redundancy_or_a_missing_mark_is_unverified(case_a):
    case, truth, camera = case_a
    scan = open_scan(case / "scans" / truth.images[0])
    marks = _true_marks(truth, 0)
    marks[1] = FiducialMark(id=marks[1].id, col_px=float("nan"), row_px=float("nan"), status="missing",
                            reason="painted out")
    io = check_plausibility(scan, camera, fit_interior_orientation(scan.name, marks, camera))
    assert io.status == "unverified"
    assert any("no redundancy" in d for d in io.doubts)
    assert any(f"mark {marks[1].id} missing" in d for d in io.doubts)
    # All four: verified.
    io = check_plausibility(scan, camera, fit_interior_orientation(scan.name, _true_marks(truth, 0), camera))
    assert io.status == "ok"


def test_pixel_size_that_does_not_fit_the_scan_is_refused(case_a):
    """The marks found, the certificate's pattern at another scale (the wrong camera file, or
    scene points at the wrong spacing): the scan's implied size cannot be a whole frame."""
    case, truth, camera = case_a
    scan = open_scan(case / "scans" / truth.images[0])
    for factor, why in ((1.8, "would be"), (0.55, "covers only")):
        d = camera.to_dict()
        d["fiducials_mm"] = {k: [factor * v[0], factor * v[1]] for k, v in d["fiducials_mm"].items()}
        d["format_mm"] = [230.0, 230.0]
        wrong = camera_from_dict(d)
        io = fit_interior_orientation(scan.name, _true_marks(truth, 0), wrong)
        with pytest.raises(FiducialError, match=f"{scan.name}: refused: .*{why}"):
            check_plausibility(scan, wrong, io)


def test_scene_points_in_the_pattern_are_refused(case_a):
    """Four scene points that form the certificate's pattern (at a plausible scale): they do
    not look alike, so the scan is refused although the fit is perfect."""
    case, truth, camera = case_a
    scan = open_scan(case / "scans" / truth.images[0])
    from pipeline.stages.fiducials import lookalike as fid
    marks = _true_marks(truth, 0, scale=0.8)
    io = fit_interior_orientation(scan.name, marks, camera)
    assert io.rms_um < 1.0          # a perfect fit: the geometry alone cannot tell
    look = fid._look_alike(scan, marks, 3.0 / truth.strip_case.pixel_mm)
    with pytest.raises(FiducialError, match="do not look alike"):
        check_plausibility(scan, camera, io, look)
    # The true marks look alike, and much more like each other than like the scene.
    look = fid._look_alike(scan, _true_marks(truth, 0), 3.0 / truth.strip_case.pixel_mm)
    assert min(v[0] for v in look.values()) > 0.9
    assert max(v[1] for v in look.values()) < 0.7


def test_scans_without_marks_are_refused(case_a, tmp_path):
    case, truth, camera = case_a
    img = tifffile.imread(case / "scans" / truth.images[0])
    no_hint = camera_from_dict({k: v for k, v in camera.to_dict().items() if k != "fiducial_mark"})
    scans = {"crop.tif": (img[250:1750, 250:1750], camera), "crop_off_centre.tif": (img[400:1400, 300:1500], no_hint),
             "blank.tif": (np.full((1200, 1200), 230, np.uint8), no_hint),
             "grain.tif": (np.random.default_rng(1).normal(200, 20, (1000, 1000)).clip(0, 255).astype(np.uint8),
                           camera)}
    for name, (pixels, cam) in scans.items():
        tifffile.imwrite(tmp_path / name, pixels)
        with pytest.raises(FiducialError, match=name):
            interior_orientation(open_scan(tmp_path / name), cam, debug_dir=tmp_path / "debug")
        assert (tmp_path / "debug" / f"{name[:-4]}_fiducials.png").is_file()


def test_one_scan_folder_and_template_image(case_a, tmp_path):
    """``--only fiducials`` on a folder of one scan; a template image named in camera.json is
    not a scan; a point-symmetric template's mark is centred by symmetry (truth < 0.05 px)."""
    from e2e_runs import radtri
    case, truth, camera = case_a
    scans = tmp_path / "scans"
    scans.mkdir()
    name = truth.images[0]
    (scans / name).write_bytes((case / "scans" / name).read_bytes())
    # The template: cut off-centre by 1.3 px, so a fit that trusted the cut would be off.
    c, r = truth.fiducials_px[0]["1"]
    img = tifffile.imread(case / "scans" / name)
    ci, ri = int(round(c + 1.3)), int(round(r - 1.3))
    cv2.imwrite(str(scans / "mark.png"), img[ri - 20:ri + 21, ci - 20:ci + 21])
    cam = camera.to_dict()
    cam["fiducial_mark"] = {"shape": "mark.png", "size_mm": 3.0}
    (scans / "camera.json").write_text(json.dumps(cam))
    project = load_project(scans, min_scans=1)
    assert project.images == (name,)
    out = tmp_path / "out"
    rc, stdout, stderr, _ = radtri("run", scans, "--out", out, "--only", "fiducials", "--debug")
    rep = json.loads((out / "report.json").read_text())
    assert rc == 0, (stdout, stderr, rep.get("failures"))
    [entry] = rep["images"]
    assert entry["name"] == name and entry["status"] == "ok" and entry["failures"] == []
    errs = [np.hypot(v["col"] - truth.fiducials_px[0][k][0], v["row"] - truth.fiducials_px[0][k][1])
            for k, v in entry["fiducials"].items()]
    assert len(errs) == 4 and np.sqrt(np.mean(np.square(errs))) < 0.05
    assert (out / "debug" / "fiducials" / f"{name[:-4]}_fiducials.png").is_file()
    # Without --only, one scan is not a strip: the run says so.
    rc, *_ = radtri("run", scans, "--out", tmp_path / "out2")
    rep = json.loads((tmp_path / "out2" / "report.json").read_text())
    assert rc != 0 and "at least two" in json.dumps(rep["failures"])


def test_marks_of_both_polarities(case_a):
    """A camera's marks are all bright or all dark. Two bright and two dark "marks" (scene blobs:
    a crop of the picture area had four in the pattern, at a plausible scale) are refused; one
    odd mark among bright ones is a doubt that names it."""
    case, truth, camera = case_a
    scan = open_scan(case / "scans" / truth.images[0])
    marks = _true_marks(truth, 0)
    for signs, refused in (((1, 1, -1, -1), True), ((1, 1, 1, -1), False), ((1, 1, 1, 1), False)):
        signed = [dataclasses.replace(m, contrast=30.0 * s) for m, s in zip(marks, signs)]
        io = fit_interior_orientation(scan.name, signed, camera)
        if refused:
            with pytest.raises(FiducialError, match="both polarities"):
                check_plausibility(scan, camera, io)
            continue
        io = check_plausibility(scan, camera, io)
        odd = [d for d in io.doubts if "where the others are bright" in d]
        assert len(odd) == (1 if -1 in signs else 0)
        if odd:
            assert f"mark {marks[3].id} is dark" in odd[0]


# ------------------------------------------------------------------ 18r: fits with no redundancy
def _three(marks):
    """The marks with the first one missing: three left, an exact affine fit."""
    return [FiducialMark(id=marks[0].id, col_px=float("nan"), row_px=float("nan"), status="missing",
                         reason="painted out")] + list(marks[1:])


def _moved(marks, A, centre=(999.5, 999.5)):
    """The marks moved by the 2 x 2 ``A`` about ``centre`` (col, row)."""
    c = np.asarray(centre)
    return [dataclasses.replace(m, col_px=float(p[0]), row_px=float(p[1])) if m.status == "ok" else m
            for m, p in ((m, c + A @ (np.array([m.col_px, m.row_px]) - c)) for m in marks)]


def test_fit_shape_is_square_for_a_print_askew_and_stretched():
    """verdict.fit_shape: film and paper stretch along their own axes, so a print 5 degrees askew
    and 1.2 % stretched has its axes square (shear 0) and its x/y scale apart by the stretch; a
    shear of the pixels shows as the axes off square."""
    from types import SimpleNamespace
    from pipeline.stages.fiducials.verdict import fit_shape

    def io_of(L):                                   # mm (x, y up) -> px (col, row down) = L
        H = np.eye(3)
        H[:2, :2] = np.linalg.inv(L @ np.diag([1.0, -1.0]))
        H[:2, 2] = -H[:2, :2] @ np.array([1000.0, 900.0])
        J = H[:2, :2]
        return SimpleNamespace(marks=[FiducialMark("1", 1000.0, 900.0, "ok")],
                               jacobian_mm_per_px=lambda px: np.repeat(J[None], len(px), axis=0))
    t = np.radians(5.0)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    aniso, shear = fit_shape(io_of(R @ np.diag([7.874 * 1.012, 7.874])))
    assert aniso == pytest.approx(1 / 1.012 - 1, abs=1e-9) and shear == pytest.approx(0.0, abs=1e-9)
    aniso, shear = fit_shape(io_of(np.array([[7.874, 7.874 * np.tan(np.radians(0.4))], [0.0, 7.874]])))
    assert shear == pytest.approx(0.4, abs=1e-3)


def test_an_unchecked_fit_two_witnesses_contradict_is_refused(case_a, tmp_path):
    """Three marks fit an affine exactly whatever they are: three scene spots 4 % inside the marks
    (18o's 0fe0563c: three spots 41 px off, +4.0 % on the tag, +3.6 % on the picture area's border)
    do too. The unchecked-fit rule asks three witnesses, the file's resolution tag, the picture
    area's border and the fit's shape (film and prints), and refuses where two contradict the fit,
    naming each; one alone never does (a tag may be wrong, a border the film's edge, a print
    stretched or a layout nominal), and the true three marks with all three stand, unverified."""
    from pipeline.stages.fiducials.frame import PictureArea
    case, truth, camera = case_a
    name = truth.images[0]
    px_um = 1e3 * truth.strip_case.pixel_mm
    tifffile.imwrite(tmp_path / name, tifffile.imread(case / "scans" / name), resolution=(1e4 / px_um, 1e4 / px_um),
                     resolutionunit="CENTIMETER")
    tagged, untagged = open_scan(tmp_path / name), open_scan(case / "scans" / name)
    area = PictureArea((999.5, 999.5), (1e3 / px_um, 1e3 / px_um), 1.0)
    true3 = _three(_true_marks(truth, 0))
    spots = _three(_true_marks(truth, 0, scale=0.96))
    shear = np.array([[1.0, np.tan(np.radians(0.4))], [0.0, 1.0]])
    stretched = np.diag([1.025, 1.0])             # 2.5 %: more than prints (the fit's own rule: 3 %)
    standing = [(tagged, area, true3), (tagged, None, spots), (untagged, area, spots),
                (tagged, area, _moved(true3, shear)), (untagged, None, _moved(spots, stretched))]
    for scan, at, marks in standing:
        io = check_plausibility(scan, camera, fit_interior_orientation(scan.name, marks, camera), area=at)
        assert io.status == "unverified" and any("no redundancy" in d for d in io.doubts)
    refused = [(tagged, area, spots, r"2 of 3 .*tag .*\(\+4\.2 / \+4\.2 %.*border .*\(\+4\.2 / \+4\.2 %"),
               (tagged, None, _moved(spots, shear), r"2 of 2 .*tag .*\+4\.2 .*0\.[34]\d degrees off square"),
               (untagged, area, _moved(spots, stretched), r"2 of 2 .*border .*differ by -2\.4 %")]
    for scan, at, marks, why in refused:
        io = fit_interior_orientation(scan.name, marks, camera)
        with pytest.raises(FiducialError, match=r"refused by the unchecked-fit rule: 3 marks .*" + why):
            check_plausibility(scan, camera, io, area=at)
    # four marks: their residuals check them; not this rule's
    io = fit_interior_orientation(tagged.name, _true_marks(truth, 0, scale=0.96), camera)
    assert "unchecked-fit" not in " ".join(check_plausibility(tagged, camera, io, area=area).doubts)
