"""Bad input through the command line: each problem is named (file and line, or
the scan), the rest of the batch completes, the report lists it, exit status 1.

The runs on damaged copies of the nominal strip start from the results folder of
the session's nominal run (its cache), so they redo only what the damage touches.
"""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest
import tifffile

from e2e_runs import Run, copy_scans, radtri

CAMERA = {
    "name": "test", "focal_length_mm": 153.0, "principal_point_mm": [0.0, 0.0],
    "format_mm": [230.0, 230.0],
    "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0], "3": [-106.0, 106.0]},
}


def small_folder(path, camera=CAMERA):
    path.mkdir(parents=True)
    for n in ("1.tif", "2.tif"):
        tifffile.imwrite(path / n, np.zeros((16, 16), np.uint8))
    if camera is not None:
        (path / "camera.json").write_text(json.dumps(camera) if isinstance(camera, dict) else camera)
    return path


# ------------------------------------------------------------------ no stage needed
@pytest.mark.parametrize("camera,expected", [
    (None, "camera.json: missing"),
    ("{ not json", "camera.json: not valid JSON"),
    (dict(CAMERA, focal_length_mm="153"), "focal_length_mm: must be a positive number"),
    ({k: v for k, v in CAMERA.items() if k != "format_mm"}, "format_mm: missing"),
    (dict(CAMERA, fiducials_mm={"1": [0, 0], "2": [1, "x"]}), "fiducials_mm.2: must be [number, number]"),
])
def test_missing_or_invalid_camera_is_named(tmp_path, camera, expected):
    scans = small_folder(tmp_path / "scans", camera)
    rc, so, se, _ = radtri("run", scans, "--out", tmp_path / "out")
    assert rc == 1
    assert expected in se and expected in so
    rep = json.loads((tmp_path / "out" / "report.json").read_text())
    assert rep["status"] == "failed" and expected in rep["failures"][0]["reason"]


def test_usage_errors_exit_2(tmp_path):
    assert radtri("run", tmp_path / "nowhere", "--out", tmp_path / "o")[0] == 2
    assert radtri("run", tmp_path, "--out", tmp_path / "o", "--workers", "0")[0] == 2
    assert radtri("run", tmp_path, "--out", tmp_path / "o", "--only", "nonsense")[0] == 2


# ------------------------------------------------------------------ damaged nominal strips
def _rewrite_csv(path, fn):
    rows = list(csv.reader(open(path, newline="")))
    rows = fn(rows)
    with open(path, "w", newline="") as fh:
        csv.writer(fh, lineterminator="\n").writerows(rows)
    return rows


@pytest.fixture(scope="module")
def damaged_inputs_run(nominal_run, tmp_path_factory) -> tuple[Run, dict]:
    """005.tif truncated; control.csv with a bad number and a duplicate id;
    measurements.csv naming no scan and ../x.tif; control id G1 renamed <script>."""
    work = tmp_path_factory.mktemp("damaged")
    scans = copy_scans(nominal_run.case_dir, work / "scans")
    data = (scans / "005.tif").read_bytes()
    (scans / "005.tif").write_bytes(data[: len(data) // 2])
    (work / "x.tif").write_bytes(data)
    lines = {}

    def control(rows):
        rows = [[("<script>" if c == "G1" else c) for c in r] for r in rows]
        rows.append(["G9", "12.5", "1e3x", "", "control"])
        lines["bad_number"] = len(rows)
        rows.append(rows[2][:])
        lines["dup"] = (3, len(rows))
        lines["dup_id"] = rows[2][0]
        return rows

    def measurements(rows):
        rows = [[("<script>" if c == "G1" else c) for c in r] for r in rows]
        rows.append(["017.tif", "G2", "10", "10", "0.1"])
        lines["no_scan"] = len(rows)
        rows.append(["../x.tif", "G2", "10", "10", "0.1"])
        lines["outside"] = len(rows)
        return rows

    _rewrite_csv(scans / "control.csv", control)
    _rewrite_csv(scans / "measurements.csv", measurements)
    out = work / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, sec = radtri("run", scans, "--out", out)
    return Run(nominal_run.case_dir, scans, out, rc, so, se, sec), lines


def _failures(run: Run) -> dict:
    return {f["item"]: f for f in run.report["failures"]}


def test_truncated_scan_named_and_the_rest_complete(damaged_inputs_run):
    run, _ = damaged_inputs_run
    assert run.rc == 1
    f = _failures(run)["005.tif"]
    assert f["stage"] == "fiducials" and "truncated" in f["reason"]
    rep = run.report
    assert [i["name"] for i in rep["images"] if "phi" in i] == ["001.tif", "002.tif", "003.tif", "004.tif"]
    assert [i["status"] for i in rep["images"]] == ["ok"] * 4 + ["failed"]
    assert rep["adjustment"]["check"] and len(run.csv("points.csv")) > 500
    assert "005.tif" in run.stderr and "truncated" in run.stdout


def test_control_file_bad_number_and_duplicate_named(damaged_inputs_run):
    run, lines = damaged_inputs_run
    f = _failures(run)
    bad = f[f"control.csv:{lines['bad_number']}"]
    assert "Y is not a number: '1e3x'" in bad["reason"]
    dup = f["control.csv:{},{}".format(*lines["dup"])]
    assert lines["dup_id"] in dup["reason"] and "2 times" in dup["reason"]
    # the duplicated point is used nowhere, neither as control nor check
    ids = {c["id"] for c in run.report["adjustment"]["control"] + run.report["adjustment"]["check"]}
    assert lines["dup_id"] not in ids


def test_measurement_of_no_scan_and_outside_path_refused(damaged_inputs_run):
    run, lines = damaged_inputs_run
    f = _failures(run)
    assert "'017.tif' is no scan" in f[f"measurements.csv:{lines['no_scan']}"]["reason"]
    out = f[f"measurements.csv:{lines['outside']}"]["reason"]
    assert "'../x.tif'" in out and "refused" in out


def test_script_id_is_text_in_report_html(damaged_inputs_run):
    run, _ = damaged_inputs_run
    assert "<script>" in {c["id"] for c in run.report["adjustment"]["control"]}
    page = (run.out / "report.html").read_text()
    assert "<script" not in page.lower() and "&lt;script&gt;" in page


@pytest.fixture(scope="module")
def broken_strip_run(nominal_run, tmp_path_factory) -> Run:
    """001.tif without its marks (only the middle of the photo kept), 006.tif a
    photo of elsewhere (no overlap with 005.tif), 007.png not an image at all."""
    work = tmp_path_factory.mktemp("broken")
    scans = copy_scans(nominal_run.case_dir, work / "scans")
    img = tifffile.imread(scans / "001.tif")
    shutil.copy2(scans / "001.tif", scans / "006.tif")
    h, w = img.shape[:2]
    blank = np.full_like(img, int(np.median(img)))
    blank[int(0.15 * h):int(0.85 * h), int(0.15 * w):int(0.85 * w)] = \
        img[int(0.15 * h):int(0.85 * h), int(0.15 * w):int(0.85 * w)]
    tifffile.imwrite(scans / "001.tif", blank)
    (scans / "007.png").write_bytes(b"\x89PNG\r\n\x1a\n this is no picture")
    out = work / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, sec = radtri("run", scans, "--out", out)
    return Run(nominal_run.case_dir, scans, out, rc, so, se, sec)


def test_scan_without_marks_pair_without_overlap_unreadable_scan(broken_strip_run):
    run = broken_strip_run
    assert run.rc == 1
    f = _failures(run)
    assert f["001.tif"]["stage"] == "fiducials"
    assert f["007.png"]["stage"] == "fiducials" and "007.png" in f["007.png"]["reason"]
    assert f["005.tif-006.tif"]["stage"] == "tiepoints"
    rep = run.report
    status = {i["name"]: i["status"] for i in rep["images"]}
    assert status["006.tif"] == "ok" and status["001.tif"] == "failed"
    assert {i["name"]: i.get("triangulated", True) for i in rep["images"]}["006.tif"] is False
    assert rep["strip"]["images"] == ["002.tif", "003.tif", "004.tif", "005.tif"]
    assert all("phi" in i for i in rep["images"] if i["name"] in rep["strip"]["images"])
    assert rep["adjustment"]["sigma0"] > 0 and len(run.csv("points.csv")) > 300
    pairs = {(p["left"], p["right"]): p["status"] for p in rep["pairs"]}
    assert pairs[("005.tif", "006.tif")] == "failed" and pairs[("002.tif", "003.tif")] == "ok"


def test_folder_of_folders_goes_on_after_a_bad_project(nominal_run, tmp_path):
    parent = tmp_path / "flights"
    copy_scans(nominal_run.case_dir, parent / "b_good")
    small_folder(parent / "a_bad", camera=dict(CAMERA, focal_length_mm=0))
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out / "b_good")
    rc, so, se, _ = radtri("run", parent, "--out", out)
    assert rc == 1
    summary = json.loads((out / "summary.json").read_text())
    status = {p["project"]: p["status"] for p in summary["projects"]}
    assert status == {"a_bad": "failed", "b_good": "ok"}
    good = json.loads((out / "b_good" / "report.json").read_text())
    assert good["status"] == "ok" and good["adjustment"]["check"]
    assert "focal_length_mm" in json.loads((out / "a_bad" / "report.json").read_text())["failures"][0]["reason"]


def test_failed_relative_orientation_cuts_the_strip_there(nominal_run, tmp_path, monkeypatch):
    """A pair whose relative orientation fails is reported, and the longest part of the
    strip on either side of it is still oriented and triangulated (in process, from the
    nominal run's cache: only the global steps are redone)."""
    from pipeline import batch
    from pipeline.stages import parallax

    scans = copy_scans(nominal_run.case_dir, tmp_path / "scans")
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    real = parallax.relative_orientation

    def failing(coords, left, right, **kw):
        if coords.images[right] == "005.tif":
            raise ValueError("singular normal equations (simulated)")
        return real(coords, left, right, **kw)

    monkeypatch.setattr(parallax, "relative_orientation", failing)
    state = batch.run_project(scans, batch.RunOptions(out_dir=out, progress="none", from_stage="parallax"))
    assert state.exit_code == 1
    failed = [p for p in state.failures if p.stage == "parallax"]
    assert [p.item for p in failed] == ["004.tif-005.tif"], state.failures
    assert "simulated" in failed[0].reason and "cut" in failed[0].reason
    assert state.segment == ("001.tif", "002.tif", "003.tif", "004.tif")
    assert state.adjustment is not None and len(state.adjustment.stations_XY_m) == 4
    rep = json.loads((out / "report.json").read_text())
    assert any(f["item"] == "004.tif-005.tif" for f in rep["failures"])
