"""Scans turned by 90, 180 or 270 degrees (stage 1's turn.py, the strip's re-identification).

Every case is a cached render turned exactly (``numpy.rot90``, :func:`pipeline.synth.substrip.turn_scan`),
so the true mark centres and ids are known: each found mark is checked against the true centre
of the mark of its own id, on the scan as turned.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
import tifffile

from pipeline.camera import camera_from_dict, load_camera
from pipeline.scan import open_scan
from pipeline.stages.fiducials import FiducialError, interior_orientation
from pipeline.stages.fiducials import turn
from pipeline.synth import load_truth
from pipeline.synth.substrip import first_scans, turn_matrix, turn_scan, turned_px

FRAMES = Path("/tmp/radtri-realframes/canberra")
# the symmetric 4-corner crosses and their data strip (the renderer draws it beside the left side)
SYMMETRIC = dict(n_photos=3, mark_shape="cross", mark_layout="corner", grain_dn=3.0)
ASYMMETRIC = dict(seed=2, n_photos=2, mark_shape="dot", mark_layout="corner+side", grain_dn=3.0,
                  film_shrink=(-1.2e-3, -4e-4), film_shear=4e-4, scan_offset_px=40.0, dust=60, scratches=6,
                  bit_depth=16, rgb=True, occluded_marks=((0, "2"),))


def _camera(case: Path, keep: str | None = None, data_strip: str | None = "left"):
    cam = load_camera(case / "scans" / "camera.json").to_dict()
    if keep:
        cam["fiducials_mm"] = {k: v for k, v in cam["fiducials_mm"].items() if k in keep}
    if data_strip:
        cam["data_strip"] = data_strip
    return camera_from_dict(cam)


def _errors_by_id(io, true_px: dict) -> dict:
    """Each found mark's distance (px) from the true centre of the mark of its id."""
    return {m.id: float(np.hypot(m.col_px - true_px[m.id][0], m.row_px - true_px[m.id][1]))
            for m in io.marks if m.status == "ok"}


def _turned_truth(truth_px: dict, shape, k: int) -> dict:
    return {fid: turned_px([xy], shape, k)[0] for fid, xy in truth_px.items()}


@pytest.fixture(scope="module")
def symmetric_cases(render):
    """Seed 1: test_fiducials' two-photo render (shared); seed 5: three photos, for the strips."""
    return {1: render("nominal", seed=1, **{**SYMMETRIC, "n_photos": 2}), 5: render("nominal", seed=5, **SYMMETRIC)}


@pytest.mark.parametrize("seed", [1, 5])
def test_data_strip_tells_the_turn_of_a_symmetric_layout(symmetric_cases, tmp_path, seed):
    """Four corner crosses look the same turned four ways: the data strip beside the left side
    (camera.json's ``data_strip``) tells the turn, on two seeds (a photo of each). Every
    mark takes its true id (within 0.1 px of its own centre), ``turn_deg`` is the turn and
    ``pixel_to_mm`` maps the true centres onto the certificate's positions; the warning says it."""
    case = symmetric_cases[seed]
    truth = load_truth(case)
    camera = _camera(case)
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    for i in ((0,) if seed == 1 else (1,)):
        name = truth.images[i]
        for k in range(4):
            dst = tmp_path / f"k{k}_{name}"
            shape = turn_scan(case / "scans" / name, dst, k)
            io = interior_orientation(open_scan(dst), camera)
            true_px = _turned_truth(truth.fiducials_px[i], shape, k)
            errs = _errors_by_id(io, true_px)
            assert len(errs) == 4 and max(errs.values()) < 0.1, (k, errs)
            assert io.turn_deg == 90 * k
            ids = list(true_px)
            mm = io.px_to_mm(np.array([true_px[f] for f in ids]))
            assert np.abs(mm - np.array([mm_of[f] for f in ids])).max() < 0.02
            assert any("data strip lies beside" in w for w in io.warnings), io.warnings
            assert io.data_strip_side == "left"         # as now read: where the camera prints it
            assert io.status == "ok", io.doubts


def test_without_the_data_strip_side_a_symmetric_layout_is_nominal_with_a_warning(symmetric_cases, tmp_path):
    """camera.json does not say where the data strip is: the turned scan is read nominal (as
    the contract allows) and the warnings say that a turn cannot be told."""
    case = symmetric_cases[1]
    truth = load_truth(case)
    dst = tmp_path / truth.images[0]
    turn_scan(case / "scans" / truth.images[0], dst, 1)
    io = interior_orientation(open_scan(dst), _camera(case, data_strip=None))
    assert io.turn_deg == 0
    assert any("nominal orientation assumed" in w for w in io.warnings), io.warnings


@pytest.fixture(scope="module")
def asymmetric(render, tmp_path_factory):
    """The corners and the left side mark (1-5) of a corner+side render, the other side marks
    painted out, photo 2: a layout whose marks tell each turn."""
    from test_fiducials import _paint_out_marks

    case = render("nominal", **ASYMMETRIC)
    truth = load_truth(case)
    base = tmp_path_factory.mktemp("asym") / truth.images[1]
    others = {k: v for k, v in truth.fiducials_px[1].items() if k in "678"}
    _paint_out_marks(case / "scans" / truth.images[1], base, others, radius_px=20)
    keep = {k: v for k, v in truth.fiducials_px[1].items() if k in "12345"}
    return case, base, keep


@pytest.mark.parametrize("k", [1, 2, 3])
def test_asymmetric_marks_tell_the_turn(asymmetric, tmp_path, k):
    """The marks 1-5 tell each turn: every mark found under its own id (0.1 px), ``turn_deg``
    the turn, a warning naming it. The layout's mirror image is one of its turns (mark 5 lies
    on the x axis), so a mirrored scan would look the same: the scan is ``unverified``, naming
    the mirroring."""
    case, base, keep = asymmetric
    dst = tmp_path / base.name
    shape = turn_scan(base, dst, k)
    io = interior_orientation(open_scan(dst), _camera(case, keep="12345", data_strip=None))
    errs = _errors_by_id(io, _turned_truth(keep, shape, k))
    assert len(errs) == 5 and max(errs.values()) < 0.1, errs
    assert io.turn_deg == 90 * k
    assert any("the marks' layout tells it" in w for w in io.warnings)
    assert io.status == "unverified" and any("mirrored" in d for d in io.doubts), io.doubts


def test_a_mirrored_scan_of_a_layout_without_symmetry_is_refused(asymmetric, tmp_path):
    """Marks 1, 2, 3 and 5 (no turn or mirroring maps them onto themselves): mirrored, the scan
    is refused and the reason names the mirroring; turned by 90 degrees it is read turned."""
    case, base, keep = asymmetric
    from test_fiducials import _paint_out_marks

    truth = load_truth(case)
    src = tmp_path / "no4.tif"
    _paint_out_marks(base, src, {"4": truth.fiducials_px[1]["4"]}, radius_px=20)
    camera = _camera(case, keep="1235", data_strip=None)
    img = tifffile.imread(src)
    tifffile.imwrite(tmp_path / "mirrored.tif", np.ascontiguousarray(img[:, ::-1]))
    with pytest.raises(FiducialError, match="mirrored"):
        interior_orientation(open_scan(tmp_path / "mirrored.tif"), camera)
    shape = turn_scan(src, tmp_path / "turned.tif", 1)
    io = interior_orientation(open_scan(tmp_path / "turned.tif"), camera)
    keep4 = {f: keep[f] for f in "1235"}
    errs = _errors_by_id(io, _turned_truth(keep4, shape, 1))
    assert io.turn_deg == 90 and len(errs) == 4 and max(errs.values()) < 0.1, errs


@pytest.mark.parametrize("case_overrides", [
    dict(seed=1, n_photos=2, mark_shape="cross", mark_layout="corner", grain_dn=3.0),
    dict(seed=3, n_photos=2, mark_shape="ring", mark_layout="corner+side", grain_dn=3.0, camera_fiducial_error_mm=0.5),
    dict(seed=4, n_photos=2, mark_shape="circle_cross", mark_layout="corner", grain_dn=3.0),
], ids=["seed1", "seed3", "seed4"])
def test_data_strip_found_on_renders_turned_four_ways(render, tmp_path, case_overrides):
    """The data strip alone, with each scan's true interior orientation (test_fiducials' renders
    of three more seeds, shared with its tests): on every photo turned 0/90/180/270 degrees it is
    found beside the side the turn puts the render's strip (the left one), clearly."""
    from pipeline.types import InteriorOrientation

    case = render("nominal", **case_overrides)
    truth = load_truth(case)
    camera = _camera(case)
    for i, name in enumerate(truth.images):
        for k in range(4):
            dst = tmp_path / f"{k}_{name}"
            shape = turn_scan(case / "scans" / name, dst, k)
            H = np.asarray(truth.pixel_to_film[i]) @ np.linalg.inv(turn_matrix(shape, k))
            io = InteriorOrientation(name, "affine", H, (), 0.0, 0.0, (125.0, 125.0))
            strip = turn.find_data_strip(open_scan(dst), camera, io)
            assert strip.screen_side == ["left", "bottom", "right", "top"][k] and strip.clear, (k, strip)


def _label_side(what: str) -> str | None:
    for side in ("left", "right", "bottom", "top"):
        if f"data strip on the {side}" in what.lower() or f"data strip at the {side}" in what.lower() or \
                f"data strip is at the {side}" in what.lower() or f"data strip (level, clock, altimeter) on the {side}" \
                in what.lower():
            return side
    return None


def test_data_strip_side_on_the_real_frames(realdata):
    """Every development frame whose label says where its data strip is (all seven): the side
    found, with the interior orientation of the labelled marks (the truth, not stage 1's), is the
    label's, or none is told (a print cut at the picture on three sides); never another side."""
    from pipeline.stages.fiducials import fit_interior_orientation
    from pipeline.types import FiducialMark

    if not FRAMES.is_dir():
        pytest.skip(f"{FRAMES} is absent: run ../shared/tools/realframes.py")
    found, told = {}, 0
    for path in sorted((realdata / "canberra").glob("*.json")):
        label = json.loads(path.read_text())
        side = _label_side(label["what"])
        if side is None:
            continue
        camera = camera_from_dict({**label["camera"], "data_strip": "left"})
        marks = [FiducialMark(k, *label["marks"][k], "ok") if k in label["marks"] else
                 FiducialMark(k, float("nan"), float("nan"), "missing") for k in camera.fiducial_ids]
        io = fit_interior_orientation(label["frame"], marks, camera)
        strip = turn.find_data_strip(open_scan(FRAMES / label["frame"]), camera, io)
        found[path.stem] = (side, strip.screen_side, round(strip.ratio, 2))
        assert strip.screen_side in (side, None), found
        told += strip.screen_side == side
    assert len(found) == 7 and told >= 5, found


def test_strip_turns_takes_the_turn_most_scans_share():
    """The rule alone: in a run of four scans the one read a quarter off its neighbours is turned
    back (no doubt: three agree); a run of two that disagree turns the later one, in doubt; a
    rotation far from a quarter (no consistent matching) breaks the run."""
    camera = camera_from_dict({"name": "c", "focal_length_mm": 150.0, "principal_point_mm": [0, 0],
                               "format_mm": [230, 230], "fiducials_mm": {"1": [-106, -106], "2": [106, 106],
                                                                         "3": [-106, 106], "4": [106, -106]}})
    names = ["a", "b", "c", "d"]
    # b read turned: mm_b = R(90) mm_a, and mm_c = R(-90) mm_b
    got = turn.strip_turns(names, {("a", "b"): 91.0, ("b", "c"): -88.5, ("c", "d"): 2.0}, {}, camera)
    assert got == {"b": (1, None)}
    got = turn.strip_turns(["a", "b"], {("a", "b"): 179.0}, {}, camera)
    assert list(got) == ["b"] and got["b"][0] == 2 and "nothing tells which" in got["b"][1]
    assert turn.strip_turns(names, {("a", "b"): 45.0, ("b", "c"): 1.0, ("c", "d"): 0.0}, {}, camera) == {}


def _turned_strip(case: Path, dst: Path, turned: dict, camera: dict) -> Path:
    """The first scans of ``case`` as a strip, scans ``turned`` ({index: quarter turns}) turned,
    their measurements turned with them."""
    truth = load_truth(case)
    first_scans(case, dst, camera, 3)
    shapes = {}
    for i, k in turned.items():
        name = truth.images[i]
        shapes[name] = (k, turn_scan(case / "scans" / name, dst / name, k))
    with open(dst / "measurements.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for r in rows:
        if r["image"] in shapes:
            k, shape = shapes[r["image"]]
            c, rr = turned_px([(float(r["col"]), float(r["row"]))], shape, k)[0]
            r["col"], r["row"] = f"{c:.4f}", f"{rr:.4f}"
    with open(dst / "measurements.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return dst


def test_a_scan_turned_unlike_its_neighbours_is_re_identified(symmetric_cases, tmp_path):
    """A strip of three scans of the symmetric layout, the middle one turned by 90 degrees, and
    a camera file that does not say where the data strip is: stage 1 reads the middle scan
    nominal; the coarse matching with its two neighbours shows it turned, it is read again
    turned (its marks under their true ids, ``turn_deg`` 90) and the report says so."""
    from pipeline.batch import RunOptions, run_project

    case = symmetric_cases[5]
    truth = load_truth(case)
    cam = load_camera(case / "scans" / "camera.json").to_dict()
    scans = _turned_strip(case, tmp_path / "scans", {1: 1}, cam)
    state = run_project(scans, RunOptions(out_dir=tmp_path / "out", only="fiducials", progress="none",
                                          use_cache=False))
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    images = {im["name"]: im for im in report["images"]}
    middle = truth.images[1]
    assert images[middle]["interior"]["turn_deg"] == 90
    assert [images[n]["interior"]["turn_deg"] for n in (truth.images[0], truth.images[2])] == [0, 0]
    assert any("re-identified" in w for w in images[middle]["interior"]["warnings"])
    assert any(middle in w and "re-identified" in w for w in report["warnings"])
    shape = tifffile.imread(case / "scans" / middle).shape[:2]
    errs = _errors_by_id(state.ios[middle], _turned_truth(truth.fiducials_px[1], shape, 1))
    assert len(errs) == 4 and max(errs.values()) < 0.1, errs


def test_a_data_strip_against_the_marks_turn_is_a_doubt(asymmetric, tmp_path):
    """The marks tell the half turn; a camera file that puts the data strip on the right (the
    render prints it on the left) contradicts them: the scan is read as the marks say, in doubt."""
    case, base, keep = asymmetric
    turn_scan(base, tmp_path / "t.tif", 2)
    io = interior_orientation(open_scan(tmp_path / "t.tif"), _camera(case, keep="12345", data_strip="right"))
    assert io.turn_deg == 180
    assert any("the turn is in doubt" in d for d in io.doubts), io.doubts


def test_a_turn_from_a_weak_data_strip_is_unverified(symmetric_cases, tmp_path, monkeypatch):
    """A data strip that stands out less than the clear ratio (here: the ratio raised out of
    reach) still gives the turn, but the scan is unverified and says why."""
    case = symmetric_cases[1]
    truth = load_truth(case)
    shape = turn_scan(case / "scans" / truth.images[0], tmp_path / "t.tif", 1)
    monkeypatch.setattr(turn, "STRIP", turn.StripParams(clear_ratio=1e9))
    io = interior_orientation(open_scan(tmp_path / "t.tif"), _camera(case))
    assert io.turn_deg == 90 and io.status == "unverified"
    assert any("weak sign" in d for d in io.doubts), io.doubts
    errs = _errors_by_id(io, _turned_truth(truth.fiducials_px[0], shape, 1))
    assert len(errs) == 4 and max(errs.values()) < 0.1


@pytest.mark.slow
def test_a_strip_with_a_turned_scan_adjusts_with_the_true_kappa(symmetric_cases, tmp_path):
    """The whole run on the strip whose last scan is turned by 270 degrees: the scan is
    re-identified, so every photo's kappa is the true one (read nominal, at 542abe6, such a
    scan's kappa took the turn: 1.589 rad against 0.018 on seed 1's strip), and the check
    points lie within 0.5 m (0.22 m at most on seed 1's, turned or not)."""
    from pipeline.batch import RunOptions, run_project

    case = symmetric_cases[5]
    truth = load_truth(case)
    cam = load_camera(case / "scans" / "camera.json").to_dict()
    scans = _turned_strip(case, tmp_path / "scans", {2: 3}, cam)
    state = run_project(scans, RunOptions(out_dir=tmp_path / "out", progress="none", use_cache=False))
    assert state.exit_code == 0, state.failures
    report = json.loads((tmp_path / "out" / "report.json").read_text())
    kappa = [im["kappa"] for im in report["images"]]
    true = [p.kappa_rad for p in truth.photos[:3]]
    assert np.abs(np.array(kappa) - true).max() < 0.01, (kappa, true)
    assert [im["interior"]["turn_deg"] for im in report["images"]] == [0, 0, 270]
    # one coarse step per pair, read by the turn check and then by the tie points (the
    # check had a coarse matching of its own per pair: 0.72 s per 2,000 px pair)
    assert report["cache"]["coarse"]["computed"] == 2 and report["cache"]["tiepoints"]["computed"] == 2
    checks = report["adjustment"]["check"]
    assert checks and max(np.hypot(c["dX"], c["dY"]) for c in checks) < 0.5, checks
