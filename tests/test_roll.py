"""``radtri camera``: the marks' coordinates of a camera estimated from the scans of a roll,
against the truth of a rendered roll whose true marks lie 0.1-0.25 mm off the nominal layout
(issue 19); and on the labelled real RC10 frames of the ACT archive."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipeline.camera import camera_from_dict
from pipeline.geometry import apply_homogeneous, fit_plane_transform
from pipeline.roll import ScanMarks, estimate_pattern, format_report, report_dict
from pipeline.synth import load_truth
from pipeline.synth.substrip import first_scans

ROOT = Path(__file__).resolve().parent.parent
ROLL = dict(seed=19, n_photos=6, mark_layout="corner+side", fiducial_offset_mm=(0.1, 0.25),
            film_shrink=(-3e-4, -3e-4), film_shear=0.0, scan_size_px=3000)
"""Six 3000 px scans (83 um): the film shrinks alike in x and y (a roll's mean anisotropic
shrinkage cannot be told from the pattern, see the README)."""


def _rms_um(a_mm, b_mm, model="similarity") -> float:
    H = fit_plane_transform(a_mm, b_mm, model)
    return float(1e3 * np.sqrt(((apply_homogeneous(H, a_mm) - b_mm) ** 2).sum(1).mean()))


@pytest.fixture(scope="module")
def roll_case(render):
    """The rendered roll (cached across sessions): the tests on its true marks need no run."""
    return render("nominal", **ROLL)


@pytest.fixture(scope="module")
def roll(roll_case, tmp_path_factory):
    """``radtri camera`` run once on the roll, as a user runs it; its file and report are
    shared by the tests of the estimate and by the strip runs."""
    case = roll_case
    out = tmp_path_factory.mktemp("roll") / "camera.json"
    r = subprocess.run([sys.executable, "-m", "pipeline", "camera", str(case / "scans"), "--out", str(out)],
                       capture_output=True, text=True, cwd=ROOT, timeout=900)
    assert r.returncode == 0, r.stdout + r.stderr[-3000:]
    return case, out, r.stdout


def _estimate(out: Path, ids):
    d = json.loads(out.read_text())
    return (np.array([d["fiducials_mm"][k] for k in ids]), np.array([d["fiducial_sigma_mm"][k] for k in ids]),
            np.array([d["fiducials_mm_nominal"][k] for k in ids]), d)


@pytest.mark.slow
def test_roll_estimate_within_3_um_of_the_true_marks(roll):
    case, out, stdout = roll
    truth = load_truth(case)
    ids, true = truth.camera.fiducial_ids, truth.camera.fiducials_mm
    est, sigma, nominal, d = _estimate(out, ids)
    assert _rms_um(nominal, true) > 100.0            # the nominal layout is well off
    err = _rms_um(est, true)
    assert err < 3.0, err
    # the standard errors agree with the errors
    sig = float(1e3 * np.sqrt((sigma ** 2).sum(1).mean()))
    assert 0.5 < err / sig < 2.0, (err, sig)
    # the rest of the input file, and what the file now is
    scans_cam = json.loads((case / "scans" / "camera.json").read_text())
    for k in ("focal_length_mm", "principal_point_mm", "format_mm", "radial_distortion", "name"):
        assert d[k] == scans_cam[k], k
    assert d["fiducial_layout"] == "estimated"
    assert camera_from_dict(d).fiducial_sigma_mm is not None
    # the report: per-scan residuals and each mark's shift from the nominal layout
    rep = json.loads(Path(str(out) + ".report.json").read_text())
    assert [s["name"] for s in rep["scans"]] == list(truth.images) and all(s["used"] for s in rep["scans"])
    assert rep["transform"] == "similarity"
    assert "shift from nominal" in stdout and Path(str(out) + ".report.txt").is_file()


def _scan_marks(truth, bad: dict | None = None, tags_um: dict | None = None) -> list[ScanMarks]:
    out = []
    for name, fids in zip(truth.images, truth.fiducials_px):
        marks = {k: tuple(v) for k, v in fids.items()}
        for k, (dc, dr) in (bad or {}).get(name, {}).items():
            marks[k] = (marks[k][0] + dc, marks[k][1] + dr)
        tag = None
        if tags_um and name in tags_um:
            um, text = tags_um[name]
            tag = ((um, um), text)
        out.append(ScanMarks(name, marks, file_pixel_size_um=tag))
    return out


def test_a_bad_scan_and_a_bad_mark_are_named_and_left_out(roll_case):
    case = roll_case
    truth = load_truth(case)
    cam = camera_from_dict(json.loads((case / "scans" / "camera.json").read_text()))
    first, second = truth.images[1], truth.images[3]
    every = {k: (4.0 * (i % 2) - 2.0, 3.0) for i, k in enumerate(cam.fiducial_ids)}
    est = estimate_pattern(_scan_marks(truth, {first: every, second: {"5": (6.0, 0.0)}}), cam)
    fits = {s.name: s for s in est.scans}
    assert not fits[first].used and fits[first].reason, fits[first]
    assert fits[second].used and "mark 5" in fits[second].reason, fits[second]
    order = [est.ids.index(k) for k in cam.fiducial_ids]
    assert _rms_um(est.fiducials_mm[order], truth.camera.fiducials_mm) < 3.0


def test_prints_scale_differences_go_to_a_per_scan_affine(roll_case):
    """Paper prints of the roll (x and y scale differ by 0.4-1.2 % on each): the automatic
    choice takes an affine per scan, whose residuals are those of the film scans."""
    case = roll_case
    truth = load_truth(case)
    cam = camera_from_dict(json.loads((case / "scans" / "camera.json").read_text()))
    rng = np.random.default_rng(5)
    prints = []
    for s in _scan_marks(truth):
        k = rng.uniform(0.004, 0.012)
        prints.append(ScanMarks(s.name, {m: (1500 + (c - 1500) * (1 + k), r) for m, (c, r) in s.marks.items()}))
    est = estimate_pattern(prints, cam)
    assert est.transform == "affine", est.transform_reason
    assert all(s.used and s.rms_px < 0.05 for s in est.scans), est.scans
    order = [est.ids.index(k) for k in cam.fiducial_ids]
    # an affine per scan cannot see the pattern's own affine part: it is the nominal one
    assert _rms_um(est.fiducials_mm[order], truth.camera.fiducials_mm, "affine") < 3.0


def test_the_resolution_tags_check_the_pattern_scale_and_a_wrong_tag_is_named(roll_case):
    """The scans' resolution tags against the pixel size each scan's fit gives in the
    pattern's datum (the nominal layout's scale, not the tags'): the renderer's scanner
    pixel (250 mm of film over 3000 px) agrees; a file tagged at the wrong resolution, and
    a pattern whose scale disagrees with every tag alike, are named; the fit is unchanged."""
    truth = load_truth(roll_case)
    cam = camera_from_dict(json.loads((roll_case / "scans" / "camera.json").read_text()))
    scanner_um = 1e3 * truth.case["scan_film_mm"] / truth.case["scan_size_px"]
    tagged = {n: (scanner_um, "304.8 x 304.8 per inch (TIFF XResolution/YResolution)") for n in truth.images}
    est = estimate_pattern(_scan_marks(truth, tags_um=tagged), cam)
    assert est.scale_check.startswith("6 of 6 tagged scans agree"), est.scale_check
    for s, H in zip(est.scans, truth.pixel_to_film):
        true_um = 1e3 * np.linalg.norm(np.asarray(H)[:2, :2], axis=0)     # film shrinkage included
        # the pattern's scale is the nominal layout's: 0.1-0.25 mm mark offsets make it < 0.1 % off
        assert np.abs(np.asarray(s.pixel_um) / true_um - 1.0).max() < 1e-3, (s.name, s.pixel_um, true_um)
        assert s.tag.startswith("the file says") and "DISAGREES" not in s.tag, s.tag
    # one file tagged at twice its resolution (resampled after tagging): named, still used
    wrong = truth.images[2]
    est2 = estimate_pattern(_scan_marks(truth, tags_um=tagged | {wrong: (scanner_um / 2, "609.6 x 609.6 per inch")}), cam)
    fit = {s.name: s for s in est2.scans}[wrong]
    assert fit.used and fit.tag.startswith("DISAGREES") and "(+100.1" in fit.tag, fit.tag
    assert "5 of 6" in est2.scale_check and wrong in est2.scale_check, est2.scale_check
    np.testing.assert_allclose(est2.fiducials_mm, est.fiducials_mm, atol=1e-9)
    # every tag 5 % off alike: the pattern's scale (a wrong model?) is named
    off = {n: (1.05 * scanner_um, t) for n, (_, t) in tagged.items()}
    est3 = estimate_pattern(_scan_marks(truth, tags_um=off), cam)
    assert est3.scale_check.startswith("DISAGREES: every one of the 6") and "-4.7" in est3.scale_check, \
        est3.scale_check
    # software defaults say nothing about the scan
    est4 = estimate_pattern(_scan_marks(truth, tags_um={n: (25.4e3 / 72, "72 x 72 per inch (a software default)")
                                                      for n in truth.images}), cam)
    assert est4.scale_check.startswith("no used scan has a resolution tag"), est4.scale_check
    assert "scale against the resolution tags" in format_report(est3)
    assert report_dict(est2)["scans"][2]["resolution_tag"] == fit.tag


# ------------------------------------------------------------------ real frames
CANBERRA = ROOT.parent / "shared" / "realdata" / "canberra"
FRAMES = Path("/tmp/radtri-realframes/canberra")
LABEL_TO_LIBRARY = {"1": "4", "2": "1", "3": "3", "4": "2", "5": "7", "6": "8", "7": "5", "8": "6"}
"""The labels name marks by where they sit (1 bottom-right, 2 bottom-left, 3 top-left, 4
top-right, 5 top, 6 bottom, 7 left, 8 right); the library by the contract's ids."""
RC10 = ("08320661", "5bdd5cf4", "0b50b18e", "0ae1abdc")      # lens nos. 13043, 13043, 13022, 13022 (?)
RC10_DETECTED = RC10[:3]     # the sure 13043 and 13022 frames (the 5159 px 0ae1abdc is the slowest)


def _labelled(stem: str, tag: bool = False) -> ScanMarks:
    """A frame's labelled marks in the library's ids; with ``tag`` its file's resolution tag."""
    from pipeline.stages.fiducials import file_pixel_size_um     # the header only, no decode

    lab = json.loads((CANBERRA / f"{stem}.json").read_text())
    pixel = file_pixel_size_um(FRAMES / f"{stem}.jpg") if tag else None
    return ScanMarks(f"{stem}.jpg", {LABEL_TO_LIBRARY[k]: tuple(v) for k, v in lab["marks"].items()},
                     file_pixel_size_um=pixel)


@pytest.mark.realdata
def test_rc10_frames_labelled_marks_give_one_pattern_with_a_per_scan_affine(realdata):
    cam = camera_from_dict({"model": "Wild RC10 corners", "focal_length_mm": 153.0})
    est = estimate_pattern([_labelled(s) for s in RC10], cam)
    assert est.transform == "affine", est.transform_reason     # prints: 0.45 % and more
    assert all(s.used for s in est.scans), est.scans
    # one pattern: the four prints agree with it within their labels' precision (0.3 px)
    # one pattern: every print agrees with it as an affine fit of its labels to a layout can
    # (the labels README: 0.2-1 px of non-affine print distortion)
    assert max(s.rms_px for s in est.scans) < 1.2, [(s.name, s.rms_px) for s in est.scans]
    assert np.abs(est.shift_mm).max() < 0.5
    if FRAMES.is_dir():
        # the pattern's scale (the nominal layout's) against the JPEGs' JFIF densities (200, 400
        # and 300 dpi): the prints were scanned at the scale they declare, within 1 %
        tagged = estimate_pattern([_labelled(s, tag=True) for s in RC10], cam)
        assert tagged.scale_check.startswith("4 of 4 tagged scans agree"), tagged.scale_check
        for s, d in zip(tagged.scans, (127.0, 127.0, 63.5, 84.667)):
            assert np.abs(np.asarray(s.pixel_um) / d - 1.0).max() < 0.01, (s.name, s.pixel_um, d)


@pytest.fixture(scope="module")
def rc10_folder(tmp_path_factory):
    if not FRAMES.is_dir():
        pytest.skip("the real frames are not extracted (../shared/tools/realframes.py)")
    d = tmp_path_factory.mktemp("rc10")
    for s in RC10_DETECTED:
        shutil.copy2(FRAMES / f"{s}.jpg", d / f"{s}.jpg")
    (d / "camera.json").write_text(json.dumps({"name": "Wild RC10 15/4 UAG", "focal_length_mm": 153.0,
                                               "model": "Wild RC10 corners"}))
    return d


@pytest.mark.slow
@pytest.mark.realdata
def test_radtri_camera_on_the_rc10_frames_gives_one_pattern(rc10_folder, tmp_path, capsys):
    """``radtri camera``'s function in this process (the command line itself runs on the
    rendered roll): the marks found on three RC10 prints give the labels' pattern."""
    from pipeline.roll import camera_command

    out = tmp_path / "camera.json"
    assert camera_command(rc10_folder, out) == 0, capsys.readouterr()
    rep = json.loads(Path(str(out) + ".report.json").read_text())
    assert rep["transform"] == "affine"
    assert all(s["used"] and s["rms_px"] < 1.2 for s in rep["scans"]), rep["scans"]
    assert rep["scale_check"].startswith("3 of 3 tagged scans agree"), rep["scale_check"]
    ref = estimate_pattern([_labelled(s) for s in RC10_DETECTED], camera_from_dict(json.loads(
        (rc10_folder / "camera.json").read_text())))
    got = np.array([rep["marks"][k]["mm"] for k in ref.ids])
    assert float(np.abs(got - ref.fiducials_mm).max()) < 0.1


STRIP_SCANS = 4
"""The strip runs take the roll's first four scans (three pairs, control G1-G7, check points
C1-C3; the estimate itself comes from all six): each run costs two thirds of a six-scan run
and the comparison keeps its meaning (on these four, the nominal file's check points are
far outside the bound). The run with the true file starts from the results cache of
test_short_strip's run of the same four scans and camera file (tests/conftest.py,
``roll_short_strip``: it adds check points, which no scan or pair unit depends on), so it
redoes only the global steps; the run with the estimated file computes everything."""


@pytest.mark.slow
def test_the_strip_run_with_the_estimated_file_matches_one_with_the_true_file(roll, roll_short_strip, tmp_path):
    """The same scans run twice: with the camera.json ``radtri camera`` wrote and with the
    true certificate. Their check points agree within half the run's own standard errors
    (RMS), and every interior orientation with the estimated file is ``ok`` at the true
    file's residuals (the nominal file's are ~120 um, every scan unverified)."""
    from e2e_runs import radtri

    case, est_file, _ = roll
    truth = load_truth(case)
    checks, reports = {}, {}
    for kind, cam in (("true", truth.camera.to_dict()), ("estimated", json.loads(est_file.read_text()))):
        scans = first_scans(case, tmp_path / kind, cam, STRIP_SCANS)
        if kind == "true":          # the same scans and camera file as the short strip's run
            shutil.copytree(roll_short_strip[1] / "cache", tmp_path / f"out-{kind}" / "cache")
        rc, out, err, _ = radtri("run", scans, "--out", tmp_path / f"out-{kind}", "-q")
        assert rc == 0, out + err[-3000:]
        reports[kind] = json.loads((tmp_path / f"out-{kind}" / "report.json").read_text())
        checks[kind] = {c["id"]: c for c in reports[kind]["adjustment"]["check"]}
    assert reports["true"]["cache"]["tiepoints"] == {"computed": 0, "cached": STRIP_SCANS - 1, "failed": 0}
    ids = sorted(checks["true"])
    assert len(ids) >= 3 and set(ids) == set(checks["estimated"]), (ids, sorted(checks["estimated"]))
    diff = np.array([[checks["estimated"][i]["dX"] - checks["true"][i]["dX"],
                      checks["estimated"][i]["dY"] - checks["true"][i]["dY"]] for i in ids])
    sig = np.array([[checks["true"][i]["sX"], checks["true"][i]["sY"]] for i in ids])
    assert np.sqrt((diff ** 2).mean()) < 0.5 * np.sqrt((sig ** 2).mean()), (diff, sig)
    ios = {im["name"]: im for im in reports["estimated"]["images"]}
    assert len(ios) == STRIP_SCANS and all(im["status"] == "ok" for im in ios.values()), ios
    true_rms = max(im["interior"]["rms_um"] for im in reports["true"]["images"])
    assert max(im["interior"]["rms_um"] for im in ios.values()) < true_rms + 2.0


TYPES = {"08320661": "Wild RC10 corners", "0b4cb981": "Zeiss RMK A", "0fe0563c": "Wild RC5a"}
"""One development frame of each camera type among them (RC10 corner rings, RMK mid-side
dots, Wild corner-only crosses)."""


TYPES_NOT_YET: dict = {}
"""What stage 1 does not yet do with a library model alone (measured; per frame, so that a
frame that passes is not hidden by the others)."""


@pytest.mark.slow
@pytest.mark.realdata
@pytest.mark.parametrize("stem", [pytest.param(s, marks=[pytest.mark.xfail(strict=True, reason=TYPES_NOT_YET[s])]
                                               if s in TYPES_NOT_YET else [], id=s) for s in TYPES])
def test_each_camera_type_is_found_with_its_model_alone(stem):
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import detect_fiducials

    if not FRAMES.is_dir():
        pytest.skip("the real frames are not extracted (../shared/tools/realframes.py)")
    lab = json.loads((CANBERRA / f"{stem}.json").read_text())
    cam = camera_from_dict({"model": TYPES[stem], "focal_length_mm": lab["camera"]["focal_length_mm"]})
    assert cam.layout_nominal
    got = {m.id: m for m in detect_fiducials(open_scan(FRAMES / f"{stem}.jpg"), cam)}
    for k, (c, r) in lab["marks"].items():
        m = got[LABEL_TO_LIBRARY[k]]
        assert m.status == "ok", (k, m.reason)
        assert np.hypot(m.col_px - c, m.row_px - r) < 1.0, (k, m.col_px, m.row_px, c, r)


def test_camera_command_says_what_is_wrong(tmp_path, capsys):
    from pipeline.roll import camera_command

    assert camera_command(tmp_path, tmp_path / "out.json") == 1
    assert "camera.json" in capsys.readouterr().err
    (tmp_path / "camera.json").write_text(json.dumps({"model": "Wild RC10", "focal_length_mm": 153.0}))
    assert camera_command(tmp_path, tmp_path / "out.json") == 1
    assert "no scans" in capsys.readouterr().err
    assert not (tmp_path / "out.json").exists()


def test_scans_without_marks_are_named_and_too_few_scans_refused():
    cam = camera_from_dict({"model": "Wild RC10 corners", "focal_length_mm": 153.0})
    good = _labelled("0b50b18e")
    with pytest.raises(ValueError, match="usable scan.*a.jpg: marks not found: no marks here"):
        estimate_pattern([good, ScanMarks("a.jpg", {}, "marks not found: no marks here")], cam)
