"""Blocks: several strips adjusted as one (issue 20), on rendered blocks against truth.

The rendered block: 3 strips x 4 scans (1,400 px), 30 % side lap, the middle strip
flown back (kappa near pi), 20 control and 12 check points (half of them in the
side lap), 0.1 px measuring noise. Its command-line run (with the GIS and COLMAP
exports) is shared by the tests (``block_run``, once per session); the variants
reuse its results cache: a scan's or a pair's entry is the same in the block, in
its strips run one by one and in the block with its strip folders swapped (the
block's names are given to the results when they are loaded), so they compute only
what is theirs.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from block_runs import angle_errors, check_errors_m, link_cache, link_tree, memo, run_block, split_into_strips
from conftest import render_block_cached
from e2e_runs import check_contract, radtri

pytestmark = pytest.mark.slow


@pytest.fixture(scope="session")
def block_case() -> Path:
    return render_block_cached()


@pytest.fixture(scope="session")
def block_truth(block_case):
    from pipeline.synth import load_truth
    return load_truth(block_case)


@pytest.fixture(scope="session")
def block_run(block_case, tmp_path_factory):
    run = memo("block", lambda: run_block(block_case, tmp_path_factory.mktemp("block"),
                                          "--export", "gis,colmap"))
    assert run.rc == 0, run.stdout + run.stderr[-4000:]
    return run


@pytest.fixture(scope="session")
def strips_run(block_run, tmp_path_factory):
    """The block's strips adjusted one by one on the same control (a batch of strips),
    their scans' and forward pairs' units from the block run's cache."""
    def make():
        work = tmp_path_factory.mktemp("strips")
        strips = split_into_strips(block_run.scans, work / "strips")
        for s in ("s1", "s2", "s3"):
            link_cache(block_run.out, work / "out" / s)
        rc, so, se, sec = radtri("run", strips, "--out", work / "out", "--workers", "2")
        assert rc == 0, so + se[-4000:]
        for s in ("s1", "s2", "s3"):
            cache = json.loads((work / "out" / s / "report.json").read_text())["cache"]
            assert cache["fiducials"]["cached"] == 4 and cache["tiepoints"]["cached"] == 3, (s, cache)
        return work / "out"
    return memo("strips", make)


# ------------------------------------------------------------------ the renderer
def test_rendered_block_is_laid_out_per_the_contract(block_case, block_truth):
    block = block_case / "block"
    assert (block / "camera.json").is_file() and (block / "control.csv").is_file()
    assert sorted(p.name for p in block.iterdir() if p.is_dir()) == ["s1", "s2", "s3"]
    assert block_truth.images[:5] == ("s1/001.tif", "s1/002.tif", "s1/003.tif", "s1/004.tif", "s2/001.tif")
    images = {line.split(",")[0] for line in (block / "measurements.csv").read_text().splitlines()[1:]}
    assert images <= set(block_truth.images) and len(images) >= 10
    kappa = np.array([p.kappa_rad for p in block_truth.photos]).reshape(3, 4)
    assert np.all(np.abs(kappa[[0, 2]]) < 0.03) and np.all(np.abs(kappa[1] - np.pi) < 0.03)
    X = np.array([p.center_m[0] for p in block_truth.photos]).reshape(3, 4)
    assert np.all(np.diff(X[0]) > 0) and np.all(np.diff(X[1]) < 0)      # the middle strip flown back
    # side lap from the truth: the share of a photo's ground width covered by the next strip
    Y = np.array([p.center_m[1] for p in block_truth.photos]).reshape(3, 4).mean(1)
    width = block_truth.camera.format_mm[0] / block_truth.camera.focal_mm * 1530.0
    assert np.allclose(1 - np.diff(Y) / width, 0.3, atol=0.02)


# ------------------------------------------------------------------ reading a block
def test_a_block_is_read_in_natural_order_with_strip_scan_names(block_case):
    from pipeline.project import load_block, load_project

    p = load_block(block_case / "block")
    assert p.is_block and [s[0] for s in p.strips] == ["s1/001.tif", "s2/001.tif", "s3/001.tif"]
    assert p.images == tuple(f"s{j}/{k:03d}.tif" for j in (1, 2, 3) for k in (1, 2, 3, 4))
    assert p.scan_path("s2/003.tif") == block_case / "block" / "s2" / "003.tif"
    assert {m.image for m in p.measurements} <= set(p.images) and p.measurements
    assert p.strip_of("s3/002.tif") == 2
    # without --block the block's folder is no strip; the message says what to do
    from pipeline.project import ProjectError
    with pytest.raises(ProjectError, match="--block"):
        load_project(block_case / "block")


def test_strip_folder_out_of_place_is_reported(block_run, tmp_path):
    """``radtri run --block`` on the block with its strip folders s2 and s3 swapped
    (the scans and measurements.csv follow their folders): the side lap found from
    the scans joins them as s1, s3, s2, and the report names the folders out of
    place; the block is still adjusted on the overlaps found. (The scans' units and
    the pairs that keep their order come from the block run's cache; the 16 overlap
    tries and 4 side pairs between the swapped folders are computed.)"""
    swap = {"s2": "s3", "s3": "s2"}
    block = link_tree(block_run.scans, tmp_path / "block", rename=swap)
    rows = (block / "measurements.csv").read_text().splitlines()
    (block / "measurements.csv").write_text("\n".join(
        rows[:1] + [swap.get(r.split("/", 1)[0], r.split("/", 1)[0]) + "/" + r.split("/", 1)[1] for r in rows[1:]]
    ) + "\n")
    run = run_block(block_run.case_dir, tmp_path, block=block, cache_from=block_run.out)
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    rep = run.report
    order = rep["block"]["strip_order"]
    assert order["order_found"] == ["s1", "s3", "s2"], order
    assert "not in flight-line order" in order["problem"] and "s1, s3, s2" in order["problem"]
    assert any("not in flight-line order" in w for w in rep["warnings"])
    assert "not in flight-line order" in (run.out / "report.html").read_text()
    assert "not in flight-line order" in run.stderr
    assert rep["cache"]["fiducials"] == {"computed": 0, "cached": 12, "failed": 0}
    assert rep["adjustment"]["check_rmse_m"]["n"] == 12


def test_strip_order_check_on_the_block_overlaps(block_run):
    """The order check alone (:func:`pipeline.batch._check_strip_order`): the block's
    own overlaps, renamed as if s2 and s3 were swapped, are reported; as they are, not."""
    from pipeline.batch import RunOptions, RunState, _check_strip_order
    from pipeline.project import load_block

    rep = block_run.report
    swap = {"s2": "s3", "s3": "s2"}
    side = [tuple(f"{swap.get(n.split('/')[0], n.split('/')[0])}/{n.split('/')[1]}" for n in (o["left"], o["right"]))
            for o in rep["block"]["overlaps"]]
    state = RunState(block_run.scans, block_run.out, RunOptions(out_dir=block_run.out, block=True))
    state.project = load_block(block_run.scans)
    _check_strip_order(state, side)
    entry = state.block["strip_order"]
    assert entry["order_found"] == ["s1", "s3", "s2"]
    assert any("not in flight-line order" in w and "s3" in w for w in state.warnings)
    # the block as it is: in order, no problem
    state.warnings, state.block = [], {}
    _check_strip_order(state, [tuple(p) for p in ((o["left"], o["right"]) for o in rep["block"]["overlaps"])])
    assert "problem" not in state.block["strip_order"] and not state.warnings


# ------------------------------------------------------------------ the block run against truth
def test_block_run_outputs_follow_the_contract(block_run):
    check_contract("results", block_run.out)
    rep = block_run.report
    assert [im["name"] for im in rep["images"]][:2] == ["s1/001.tif", "s1/002.tif"]
    assert {r["image"] for r in block_run.csv("tiepoints.csv")} <= {im["name"] for im in rep["images"]}
    ids = [r["id"] for r in block_run.csv("points.csv")]
    assert len(ids) == len(set(ids))
    assert rep["adjustment"]["datum"].startswith("ground control")


def test_side_lap_tie_points_keep_one_id_across_strips(block_run):
    """>= 100 tie points between each pair of neighbouring strips, each one track (one
    id) through all the scans of both strips that see it."""
    tracks: dict[str, set] = {}
    for r in block_run.csv("tiepoints.csv"):
        tracks.setdefault(r["id"], set()).add(r["image"].split("/")[0])
    for a, b in (("s1", "s2"), ("s2", "s3")):
        n = sum(1 for s in tracks.values() if {a, b} <= s)
        assert n >= 100, (a, b, n)
    assert not any({"s1", "s3"} <= s for s in tracks.values())       # no side lap between them
    side = block_run.report["block"]["side_lap"]
    assert side["s1-s2"]["n_tiepoints"] >= 100 and side["s2-s3"]["n_tiepoints"] >= 100


def test_block_check_points_and_their_predicted_errors(block_run, block_truth):
    adj = block_run.report["adjustment"]
    gsd = block_truth.gsd_m
    err = np.array(list(check_errors_m(block_run.report).values()))
    assert len(err) == 12
    rmse = float(np.sqrt(np.mean(err ** 2)))
    assert np.all(err < 0.3 * gsd), (err.max() / gsd, rmse / gsd)
    ratio = adj["check_predicted_m"]["planimetric"] / adj["check_rmse_m"]["planimetric"]
    assert 0.8 <= ratio <= 1.25, ratio


def test_block_tilts_against_truth(block_run, block_truth):
    e = np.array(list(angle_errors(block_run.report, block_truth).values()))
    assert len(e) == 12
    assert np.all(np.abs(e[:, :2]) < 1.2e-4), np.abs(e[:, :2]).max(0)
    assert np.all(np.abs(e[:, :2]) < 3.0 * e[:, 2:]), (e[:, :2] / e[:, 2:])


def test_block_better_than_its_strips_one_by_one(block_run, strips_run, block_truth):
    """The same control, the same scans: the block's check points and tilts against
    its strips adjusted one by one (each check point as often as the strips give it)."""
    blk = block_run.report
    strip_reps = {s: json.loads((strips_run / s / "report.json").read_text()) for s in ("s1", "s2", "s3")}
    e_blk = np.array(list(check_errors_m(blk).values()))
    e_str = np.concatenate([list(check_errors_m(r).values()) for r in strip_reps.values()])
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    a_blk = np.array(list(angle_errors(blk, block_truth).values()))[:, :2]
    a_str = np.concatenate([np.array(list(angle_errors(r, block_truth, s + "/").values()))[:, :2]
                            for s, r in strip_reps.items()])
    print(f"\ncheck RMSE block {rms(e_blk):.3f} m ({len(e_blk)}), strips {rms(e_str):.3f} m ({len(e_str)}); "
          f"phi/omega RMS error block {rms(a_blk):.2e}, strips {rms(a_str):.2e} rad; "
          f"max block {np.abs(a_blk).max():.2e}, strips {np.abs(a_str).max():.2e}")
    assert rms(a_blk) < rms(a_str)
    assert rms(e_blk) <= 1.05 * rms(e_str)
    # the side lap's check points: one coordinate in the block, one per strip apart
    lap = [c for c in blk["adjustment"]["check"] if sum(c["id"] in check_errors_m(r) for r in strip_reps.values()) > 1]
    assert lap, "no check point in the side lap"


def test_block_without_control_is_relative(block_run, tmp_path):
    """No control.csv: a relative block (exit 0, the datum named), from the cache of
    the block's scans and pairs."""
    block = link_tree(block_run.scans, tmp_path / "block")
    (block / "control.csv").unlink()
    (block / "measurements.csv").unlink()
    run = run_block(block_run.case_dir, tmp_path, block=block, cache_from=block_run.out)
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    rep = run.report
    assert rep["status"] == "relative"
    assert rep["adjustment"]["datum"].startswith("local")
    assert rep["strip"]["levelling"] == "terrain-plane"
    assert rep["cache"]["tiepoints"]["cached"] >= 17 and rep["cache"]["tiepoints"].get("computed", 0) == 0
    check_contract("results", run.out)


def test_a_failed_side_pair_orientation_leaves_the_pair_out(block_run, tmp_path, monkeypatch):
    """A side pair whose relative orientation fails is reported and left out; the block
    stays joined by its other pairs and is adjusted whole (in process, from the block
    run's cache: only the global steps are redone, the parallax step twice)."""
    from pipeline import batch
    from pipeline.stages import parallax

    out = tmp_path / "out"
    link_cache(block_run.out, out)
    real = parallax.relative_orientation

    def failing(coords, left, right, **kw):
        if (coords.images[left], coords.images[right]) == ("s1/002.tif", "s2/003.tif"):
            raise ValueError("singular normal equations (simulated)")
        return real(coords, left, right, **kw)

    monkeypatch.setattr(parallax, "relative_orientation", failing)
    state = batch.run_project(block_run.scans, batch.RunOptions(out_dir=out, progress="none", block=True,
                                                                from_stage="parallax"))
    assert [(p.stage, p.item) for p in state.failures] == [("parallax", "s1/002.tif-s2/003.tif")]
    assert "simulated" in state.failures[0].reason and "left out of the block" in state.failures[0].reason
    assert len(state.segment) == 12 and len(state.adjustment.stations_XY_m) == 12
    assert ("s1/002.tif", "s2/003.tif") not in batch._segment_pairs(state)
    assert state.cache_counts["parallax"] == {"computed": 2, "cached": 0, "failed": 1}


def test_too_little_side_lap_is_a_named_failure_the_rest_completes(tmp_path_factory):
    """Strips 2 and 3 overlap by 3 %: that pair is a named failure, s1 + s2 are adjusted.
    (3 strips of 2 scans, 800 px: the smallest block whose rest is a block; the scans' size
    does not enter: a 30 % side lap of 800 px scans gives thousands of tie points, the 2 x 3
    block's 2,335, a 3 % one too little ground to match.)"""
    case = render_block_cached("block-narrow", side_lap=(0.3, 0.03), n_photos=2, n_control=12, n_check=6,
                               scan_size_px=800)
    run = run_block(case, tmp_path_factory.mktemp("narrow"))
    assert run.rc == 1, run.stdout + run.stderr[-3000:]
    rep = run.report
    fail = {(f["stage"], f["item"]): f["reason"] for f in rep["failures"]}
    assert ("overlap", "s2-s3") in fail and "side lap" in fail[("overlap", "s2-s3")]
    assert any(k[0] == "block" and k[1].startswith("s3/") for k in fail)
    assert rep["strip"]["images"] == [f"s{j}/{k:03d}.tif" for j in (1, 2) for k in (1, 2)]
    assert rep["block"]["side_lap"]["s1-s2"]["n_tiepoints"] >= 100
    assert rep["adjustment"]["check_rmse_m"]["n"] >= 2


# ------------------------------------------------------------------ the stages alone, from the truth
def _truth_ios(truth):
    from pipeline.types import InteriorOrientation
    return [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
            for i, im in enumerate(truth.images)]


def test_coarse_overlap_finds_the_side_lap_and_not_the_frame(block_case, block_truth):
    """Every scan shows the same frame and marks: matched whole, two scans that do not
    overlap look like one; matched inside the format only, they do not."""
    from pipeline.camera import load_camera
    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import MatchError, coarse_overlap

    camera = load_camera(block_case / "block" / "camera.json")
    ios = dict(zip(block_truth.images, _truth_ios(block_truth)))

    def overlap(a, b, use_io=True):
        sa, sb = (open_scan(block_case / "block" / n) for n in (a, b))
        try:
            return coarse_overlap(sa, sb, ios[a] if use_io else None, ios[b] if use_io else None,
                                  camera if use_io else None)
        except MatchError:
            return {"fraction": 0.0, "n_matches": 0}

    side = overlap("s1/002.tif", "s2/003.tif")          # side by side (s2 flown back)
    assert 0.25 < side["fraction"] < 0.45 and side["n_matches"] >= 60, side
    far = overlap("s1/001.tif", "s3/004.tif")           # no common ground
    assert far["fraction"] == 0.0 or far["n_matches"] < 30, far


def test_orient_block_on_the_truth(block_case, block_truth):
    """orient_block on observations cast from the truth (the image stages left out):
    forward and side pairs, one bundle of the block, phi and omega against truth."""
    from block_runs import truth_observations
    from pipeline.project import load_block
    from pipeline.stages.parallax import orient_block, relative_orientation
    from pipeline.stages.photo import photo_coordinates

    truth, project = block_truth, load_block(block_case / "block")
    n = len(truth.images)
    coords = photo_coordinates(truth_observations(truth, project), _truth_ios(truth), project.camera)
    strip = [project.strip_of(im) for im in truth.images]
    pairs = [(i, i + 1) for i in range(n - 1) if strip[i] == strip[i + 1]]
    X = np.array([p.center_m[0] for p in truth.photos])
    pairs += [(i, j) for i in range(n) for j in range(n) if strip[j] == strip[i] + 1 and abs(X[i] - X[j]) < 300]
    ros = [relative_orientation(coords, i, j) for i, j in pairs]
    so = orient_block(coords, ros, list(project.control), control_sigma_m=0.02)
    assert so.levelling == "control"
    err = np.array([[o.phi_rad - t.phi_rad, o.omega_rad - t.omega_rad] for o, t in zip(so.photos, truth.photos)])
    sig = np.array([[o.sigma_phi_rad, o.sigma_omega_rad] for o in so.photos])
    assert np.all(np.abs(err) < 6e-5), np.abs(err).max(0)
    assert np.all(np.abs(err) < 3.5 * sig), (np.abs(err) / sig).max(0)


def test_exports_cover_the_block(block_run):
    """GIS and COLMAP exports of the block (``--export gis,colmap`` of the block run):
    every photo's nadir and footprint, frames named STRIP_SCAN, the whole block's points."""
    import sqlite3

    out = block_run.out
    with sqlite3.connect(out / "export" / "gis" / "radtri.gpkg") as db:
        assert db.execute("select count(*) from nadirs").fetchone()[0] == 12
        assert db.execute("select count(*) from footprints").fetchone()[0] == 12
        assert db.execute("select count(*) from points").fetchone()[0] == len(block_run.csv("points.csv"))
        images = {r[0] for r in db.execute("select image from footprints")}
    assert images == {im["name"] for im in block_run.report["images"]}
    lines = (out / "export" / "colmap" / "images.txt").read_text().splitlines()
    names = [ln.split()[9] for ln in lines if not ln.startswith("#") and len(ln.split()) == 10]
    assert sorted(names) == sorted(f"s{j}_{k:03d}.tif" for j in (1, 2, 3) for k in (1, 2, 3, 4))
