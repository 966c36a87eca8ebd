"""A rendered strip without control.csv through the command line, against truth.

The nominal strip's scans with their measurements.csv (the case's points and the
check points off the flight line that the end-to-end runs add), but no control:
the run must finish (exit 0) with status ``relative`` in a local datum, every
measured point triangulated under its own id, and after a 2D similarity onto the
truth the points must agree within half a ground pixel (RMS), with standard errors
that predict the disagreement within a factor 1.5. The run reuses the nominal run's
results folder (its cache), so only the parallax, tilt and strip steps are redone.
"""

from __future__ import annotations

import csv
import json
import shutil

import numpy as np
import pytest

from e2e_runs import check_contract, radtri

pytestmark = pytest.mark.slow


def _run_without_control(nominal_run, work, *extra):
    scans = work / "scans"
    shutil.copytree(nominal_run.scans, scans, copy_function=shutil.copy2)
    truth = {r["id"]: (float(r["X"]), float(r["Y"]))
             for r in csv.DictReader(open(scans / "control.csv", newline=""))}
    (scans / "control.csv").unlink()
    out = work / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, _ = radtri("run", scans, "--out", out, *extra)
    return rc, so + se, out, truth


@pytest.fixture(scope="module")
def no_control(nominal_run, tmp_path_factory):
    return _run_without_control(nominal_run, tmp_path_factory.mktemp("no_control"))


def _similarity_onto(xy, truth):
    """Residuals ``S(xy) - truth`` of the least-squares 2D similarity, and its scale."""
    a, b = xy[:, 0] + 1j * xy[:, 1], truth[:, 0] + 1j * truth[:, 1]
    am, bm = a.mean(), b.mean()
    z = np.vdot(a - am, b - bm) / np.vdot(a - am, a - am)
    r = z * (a - am) + bm - b
    return np.column_stack([r.real, r.imag]), abs(z)


def _compare(out, truth):
    pts = [r for r in csv.DictReader(open(out / "points.csv", newline="")) if r["id"] in truth]
    xy = np.array([[float(r["X"]), float(r["Y"])] for r in pts])
    s = np.array([[float(r["sX"]), float(r["sY"])] for r in pts])
    res, k = _similarity_onto(xy, np.array([truth[r["id"]] for r in pts]))
    return [r["id"] for r in pts], res, s * k, k


def test_without_control_the_run_is_relative_and_follows_the_contract(no_control):
    rc, text, out, truth = no_control
    assert rc == 0, text[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["status"] == "relative" and rep["failures"] == []
    datum = rep["adjustment"]["datum"]
    assert datum.startswith("local: nadir point of") and "unit base" in datum, datum
    assert "RELATIVE" in text
    check_contract("results", out)


def test_without_control_the_measured_points_keep_their_ids(no_control):
    rc, text, out, truth = no_control
    kinds = {r["id"]: r["kind"] for r in csv.DictReader(open(out / "points.csv", newline=""))}
    added = [p for p in truth if p.startswith("K")]
    assert added and all(kinds.get(p) == "tie" for p in added), added
    assert sum(p in kinds for p in truth) >= 0.75 * len(truth)


def test_without_control_the_shape_agrees_with_the_truth_within_its_errors(no_control, render):
    from pipeline.synth import load_truth

    rc, text, out, truth = no_control
    ids, res, s, _ = _compare(out, truth)
    gsd = load_truth(render("nominal")).gsd_m
    err = np.hypot(*res.T)
    rms, pred = np.sqrt(np.mean(err ** 2)), np.sqrt(np.mean((s ** 2).sum(axis=1)))
    print(f"\nno control: {len(ids)} points, after a similarity RMS {rms:.3f} m = {rms / gsd:.3f} GSD, "
          f"max {err.max() / gsd:.3f} GSD; predicted {pred:.3f} m (ratio {pred / rms:.2f})")
    # RMS, as the README's figures: without height control the vertical is the
    # terrain plane's normal, and its error (the terrain's mean slope) moves each
    # point by its height times that error, the largest part of these differences
    assert rms < 0.5 * gsd and err.max() < 1.0 * gsd, dict(zip(ids, err / gsd))
    assert 1 / 1.5 < pred / rms < 1.5


def test_flying_height_gives_the_scale(nominal_run, render, tmp_path):
    from pipeline.synth import load_truth

    t = load_truth(render("nominal"))
    C = np.array([p.center_m for p in t.photos])
    H = float(np.mean(C[:, 2] - np.asarray(t.height(C[:, 0], C[:, 1])).ravel()))   # over the nadir points
    rc, text, out, truth = _run_without_control(nominal_run, tmp_path, "--flying-height", f"{H:.1f}", "-q")
    assert rc == 0, text[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert f"flying height {float(f'{H:.1f}'):g} m" in rep["adjustment"]["datum"]
    _, _, _, k = _compare(out, truth)
    print(f"\nflying height {H:.0f} m: scale onto the truth {k:.4f}")
    assert abs(k - 1) < 0.03
