"""A pair whose tie points fit no relative orientation (most matches wrong) is a named
failure, and a block goes on without it (issue 20: the 2 x 3 block of 800 px scans
whose side pair s1/002-s2/002 had sigma0 254.9 and made the block's bundle singular).

That pair's matches were right (all 788 within 0.23 px of the truth); the block named
them wrongly: its two scans share the file name 002.tif, and every point took
s2/002's name (``rename_pair`` now renames by the side that defines each point). The
block now orients every pair; the failure is tested with injected wrong matches.

Against truth: the synthetic pair's wrong matches are made here; the block's tilts
and check points are compared with its render's truth.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from helpers import SimStrip
from pipeline.stages.parallax import RO_MAX_SIGMA0, relative_orientation
from pipeline.stages.photo import photo_coordinates


def test_a_pair_of_mostly_wrong_matches_fails_naming_the_pair():
    """75 % of the tie points of a pair matched up to 60 px off (wrong points nearby):
    the robust step breaks down (it copes with 50 %), and the orientation says so
    instead of giving a wrong answer; the same pair with its true matches fits
    (sigma0 near 1, far below the limit)."""
    sim = SimStrip(n_photos=2, n_per_pair=400, seed=11)
    good = relative_orientation(photo_coordinates(sim.obs, sim.ios, sim.camera), 0, 1)
    assert 0.8 < good.sigma0 < 1.2 < RO_MAX_SIGMA0
    obs = sim.obs
    rng = np.random.default_rng(0)
    right = np.flatnonzero((obs.image_index == 1) & ~np.char.startswith(obs.point_id.astype(str), "G"))
    wrong = rng.choice(right, int(0.75 * len(right)), replace=False)
    px = obs.px.copy()
    px[wrong] += rng.uniform(-60.0, 60.0, (len(wrong), 2))
    bad = photo_coordinates(dataclasses.replace(obs, px=px), sim.ios, sim.camera)
    with pytest.raises(ValueError, match=r"001\.tif / 002\.tif: the tie points do not fit one relative "
                                         r"orientation \(sigma0 [0-9.]+ > 20"):
        relative_orientation(bad, 0, 1)


@pytest.mark.slow
def test_small_2x3_block_of_800px_scans_adjusts_against_truth(block_2x3_case, block_2x3_run):
    """2 strips x 3 scans of 800 px, 10 control, 6 check points: every pair oriented
    (the side pair s1/002-s2/002 of one file name in both strips included: it failed,
    sigma0 254.9, while its tracks were named wrongly), every photo's tilts and every
    check point against the truth. (The session's run of this block, tests/conftest.py.)"""
    from block_runs import angle_errors, check_errors_m
    from pipeline.synth import load_truth

    truth = load_truth(block_2x3_case)
    run = block_2x3_run
    rep = run.report
    assert run.rc == 0 and rep["failures"] == [], run.stdout + run.stderr[-3000:]
    pairs = {(p["left"], p["right"]): p for p in rep["pairs"]}
    assert len(pairs) == 7 and ("s1/002.tif", "s2/002.tif") in pairs
    for p in pairs.values():                      # rendered pairs: 0.84-0.98 (docs/parallax.md)
        assert p["status"] == "ok" and 0.7 < p["ro_sigma0"] < 1.2, p
    e = np.array(list(angle_errors(rep, truth).values()))
    assert len(e) == 6
    # 800 px scans: a pixel is 0.29 mm, 1.9e-3 rad at the focal length; 5e-4 rad is a quarter of it
    assert np.all(np.abs(e[:, :2]) < 5e-4), np.abs(e[:, :2]).max(0)
    assert np.all(np.abs(e[:, :2]) < 4.0 * e[:, 2:]), e[:, :2] / e[:, 2:]
    err = np.array(list(check_errors_m(rep).values()))
    # Issue 20's bound (0.295 GSD at most here). Predicted / actual is not asserted: the
    # 6 points' RMSE is 0.658 m against 0.396 m predicted (0.675 m with the side pair
    # left out: not this pair's doing; every photo's phi error is +1.5 to +2.8e-4 rad).
    assert len(err) == 6 and np.all(err < 0.3 * truth.gsd_m), err / truth.gsd_m
    # the right camera is not named (20i: it was, 165.2 +- 1.2 mm, before the interior
    # orientations' own uncertainty went into the focal-length check)
    fc = rep["focal_length_check"]
    assert fc["status"] != "off" and all(abs(c["z"]) < 3 for c in fc["cameras"]), fc["text"]


def test_a_singular_block_adjustment_is_named_as_a_block(monkeypatch):
    """orient_block's failures name orient_block (they said orient_strip)."""
    import pipeline.stages.parallax as parallax

    sim = SimStrip(n_photos=3, n_per_pair=200, seed=12)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(2)]

    def singular(*a, **kw):
        raise np.linalg.LinAlgError("simulated")

    monkeypatch.setattr(parallax, "_bundle", singular)
    with pytest.raises(ValueError, match=r"^orient_block: the joint adjustment of 001\.tif \.\. 003\.tif is singular"):
        parallax.orient_block(coords, ros, sim.control)
    with pytest.raises(ValueError, match=r"^orient_strip: the joint adjustment"):
        parallax.orient_strip(coords, ros, sim.control)
