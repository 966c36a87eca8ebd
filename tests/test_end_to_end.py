"""The whole pipeline through the command line, on rendered strips, against truth.

The nominal strip is run once per session (``nominal_run``); the rerun tests reuse
its results folder (its cache), so they cost only what they redo. The hard strip
is run once. Every figure is checked against the renderer's truth, read from the
results files (report.json, points.csv, tiepoints.csv) as a user would read them.
"""

from __future__ import annotations

import csv
import json
import os
import shutil

import numpy as np
import pytest

from e2e_runs import Run, check_contract, copy_scans, radtri

pytestmark = pytest.mark.slow


# ------------------------------------------------------------------ figures against truth
def fiducial_errors_px(run: Run) -> np.ndarray:
    from pipeline.synth import load_truth

    truth = load_truth(run.case_dir)
    err = []
    for im in run.report["images"]:
        true = truth.fiducials_px[truth.images.index(im["name"])]
        for mid, m in im["fiducials"].items():
            if m["status"] == "ok":
                err.append(np.hypot(m["col"] - true[mid][0], m["row"] - true[mid][1]))
    return np.array(err)


def tilt_errors_rad(run: Run) -> np.ndarray:
    from pipeline.synth import load_truth

    truth = load_truth(run.case_dir)
    err = []
    for im in run.report["images"]:
        t = truth.photos[truth.images.index(im["name"])]
        err.append([im["phi"] - t.phi_rad, im["omega"] - t.omega_rad,
                    im["sigma_phi"], im["sigma_omega"]])
    return np.array(err)


def check_point_errors(run: Run, prefix: str = "K"):
    """Planimetric errors of the check points (ids starting with ``prefix``) in
    points.csv against the truth, and the adjustment's predicted standard errors."""
    from pipeline.synth import load_truth

    truth = load_truth(run.case_dir)
    added = {r["id"]: {"X": float(r["X"]), "Y": float(r["Y"])}      # true by construction
             for r in csv.DictReader(open(run.scans / "control.csv", newline=""))}
    d, s = [], []
    for r in run.csv("points.csv"):
        if r["kind"] == "check" and r["id"].startswith(prefix):
            t = truth.points.get(r["id"]) or added[r["id"]]
            d.append([float(r["X"]) - t["X"], float(r["Y"]) - t["Y"]])
            s.append([float(r["sX"]), float(r["sY"])])
    return np.array(d), np.array(s), truth.gsd_m


def tiepoint_errors_px(run: Run) -> np.ndarray:
    """Error of every non-reference tie-point measurement in tiepoints.csv: the
    reference measurement (the pixel that defines the point, in the scan its id
    names) cast onto the true terrain and projected into the other scan. (The rays
    are cast per reference scan and projected per scan, all points at once: the
    same errors within 1e-12 px as point by point, in a thirtieth of the time.)"""
    from pipeline.synth import load_truth

    truth = load_truth(run.case_dir)
    kinds = {r["id"]: r["kind"] for r in run.csv("points.csv")}
    tracks: dict[str, list] = {}
    for r in run.csv("tiepoints.csv"):
        if kinds.get(r["id"]) == "tie":
            tracks.setdefault(r["id"], []).append((r["image"], float(r["col"]), float(r["row"])))
    refs: dict[str, list] = {}          # reference scan -> [(id, col, row)]
    others = []                         # (id, scan, col, row) of every other measurement
    for pid, ms in tracks.items():
        ref = [m for m in ms if pid.startswith(m[0] + ":") or pid == f"pp:{m[0]}"]
        if len(ref) != 1:
            continue
        im0, c0, r0 = ref[0]
        refs.setdefault(im0, []).append((pid, c0, r0))
        others += [(pid, im, c, rr) for im, c, rr in ms if im != im0]
    ground = {}
    for im0, rows in refs.items():
        XYZ = truth.pixel_to_ground(truth.images.index(im0), np.array([[c, r] for _, c, r in rows]))
        ground.update(zip((pid for pid, _, _ in rows), XYZ))
    by_scan: dict[str, list] = {}
    for k, (_, im, _, _) in enumerate(others):
        by_scan.setdefault(im, []).append(k)
    err = np.empty(len(others))
    for im, ks in by_scan.items():
        p = truth.project(truth.images.index(im), np.array([ground[others[k][0]] for k in ks]))
        err[ks] = np.hypot(np.array([others[k][2] for k in ks]) - p[:, 0],
                           np.array([others[k][3] for k in ks]) - p[:, 1])
    return err


# ------------------------------------------------------------------ nominal strip
def test_nominal_results_folder_per_contract(nominal_run):
    out = nominal_run.out
    for name in ("report.json", "points.csv", "tiepoints.csv", "report.html"):
        assert (out / name).is_file(), name
    for stage in ("fiducials", "tiepoints", "parallax"):
        assert list((out / "debug" / stage).glob("*.png")), f"no debug images of {stage}"
    assert (out / "debug" / "strip" / "strip_plot.png").is_file()
    rep = nominal_run.report
    assert rep["status"] == "ok" and rep["failures"] == []
    assert len(rep["images"]) == 5 and len(rep["pairs"]) == 4
    assert all(p["n_tiepoints"] >= 200 for p in rep["pairs"])
    # the summary on stdout names the figures a user looks for
    for word in ("scans", "pairs", "points", "sigma0", "check", "time"):
        assert word in nominal_run.stdout
    check_contract("results", out)


def test_nominal_fiducials_against_truth(nominal_run):
    err = fiducial_errors_px(nominal_run)
    assert len(err) == 5 * 4
    assert np.sqrt(np.mean(err ** 2)) <= 0.05, err


def test_nominal_tilts_against_truth(nominal_run):
    e = tilt_errors_rad(nominal_run)
    assert np.abs(e[:, :2]).max() <= 3e-4, e


def test_nominal_check_points_against_truth(nominal_run):
    # the renderer's check points on the flight line: only as good as predicted
    d, s, gsd = check_point_errors(nominal_run, prefix="C")
    assert np.all(np.abs(d) <= 4 * s), (d, s)
    # check points beside the line (see e2e_runs.add_check_points): the accuracy
    d, s, gsd = check_point_errors(nominal_run, prefix="K")
    assert len(d) >= 4
    rmse = np.sqrt(np.mean(np.sum(d ** 2, axis=1)))
    predicted = np.sqrt(np.mean(np.sum(s ** 2, axis=1)))
    assert predicted / 2 <= rmse <= 2 * predicted, (rmse, predicted)
    assert rmse < 0.5 * gsd, (rmse, gsd)


def test_nominal_tiepoints_csv_as_measured(nominal_run):
    rows = nominal_run.csv("tiepoints.csv")
    ids = {r["id"] for r in nominal_run.csv("points.csv")}
    assert {r["id"] for r in rows} <= ids
    # control/check measurements appear exactly as given in measurements.csv
    given = {(r["image"], r["id"]): (float(r["col"]), float(r["row"]))
             for r in csv.DictReader(open(nominal_run.scans / "measurements.csv", newline=""))}
    got = {(r["image"], r["id"]): (float(r["col"]), float(r["row"])) for r in rows if (r["image"], r["id"]) in given}
    assert got and all(got[k] == given[k] for k in got)
    err = tiepoint_errors_px(nominal_run)
    assert len(err) > 500
    assert np.sqrt(np.mean(err ** 2)) <= 0.15, np.sqrt(np.mean(err ** 2))


def test_nominal_report_html_has_every_section(nominal_run):
    page = (nominal_run.out / "report.html").read_text()
    for text in ("The strip on the ground", "Adjustment", "Check points", "Scans: interior orientation",
                 "Pairs: tie points", "Debug images", "Time and cache"):
        assert text in page
    n_debug = sum(1 for _ in (nominal_run.out / "debug").rglob("*.png"))
    assert page.count("data:image/png;base64,") >= n_debug


def test_rerun_with_nothing_changed_does_no_stage_work(nominal_run, nominal_rerun):
    out, rc, se = nominal_rerun.out, nominal_rerun.rc, nominal_rerun.stderr
    assert rc == 0, se[-3000:]
    rep = json.loads((out / "report.json").read_text())
    for stage, c in rep["cache"].items():
        assert c["computed"] == 0, (stage, c)
    assert rep["cache"]["fiducials"]["cached"] == 5 and rep["cache"]["tiepoints"]["cached"] == 4
    assert ": computed" not in se
    # the same figures as the first run
    assert rep["adjustment"]["sigma0"] == nominal_run.report["adjustment"]["sigma0"]


def test_changing_one_scan_redoes_its_scan_and_its_two_pairs(nominal_run, tmp_path):
    scans = copy_scans(nominal_run.case_dir, tmp_path / "scans")
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    st = os.stat(scans / "003.tif")
    os.utime(scans / "003.tif", ns=(st.st_atime_ns, st.st_mtime_ns + 10 ** 9))   # "fixed" scan
    rc, so, se, sec = radtri("run", scans, "--out", out, "--workers", "2")
    assert rc == 0, se[-3000:]
    c = json.loads((out / "report.json").read_text())["cache"]
    assert c["fiducials"] == {"computed": 1, "cached": 4, "failed": 0}
    assert c["tiepoints"] == {"computed": 2, "cached": 2, "failed": 0}
    assert "003.tif: computed" in se and "002.tif-003.tif: computed" in se and "003.tif-004.tif: computed" in se
    assert "001.tif-002.tif: cached" in se


# ------------------------------------------------------------------ hard strip
def test_hard_strip_against_truth(hard_run):
    err = fiducial_errors_px(hard_run)
    assert np.sqrt(np.mean(err ** 2)) <= 0.05, err
    tp = tiepoint_errors_px(hard_run)
    assert np.sqrt(np.mean(tp ** 2)) <= 0.2, np.sqrt(np.mean(tp ** 2))
    e = tilt_errors_rad(hard_run)
    assert np.abs(e[:, :2]).max() <= 4e-4, e
    d, s, gsd = check_point_errors(hard_run, prefix="K")
    assert len(d) >= 4
    rmse = np.sqrt(np.mean(np.sum(d ** 2, axis=1)))
    predicted = np.sqrt(np.mean(np.sum(s ** 2, axis=1)))
    assert rmse <= 2 * predicted, (rmse, predicted)
