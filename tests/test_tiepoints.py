"""Tie-point matching on rendered strips, against the renderer's exact geometry.

The true position in scan j of a reference pixel p of scan i is
``truth.project(j, truth.pixel_to_ground(i, p))``: every figure below compares the
matcher with that, never with its own earlier output.
"""

from __future__ import annotations

import dataclasses
import pickle

import cv2
import numpy as np
import pytest
import torch

from pipeline.scan import Scan, open_scan
from pipeline.stages.tiepoints import (MatchError, PairMatches, TiePointParams, match_pair,
                                       merge_pairs, rename_pair)
from pipeline.types import InteriorOrientation, PairTiePointStats

from pipeline import synth
torch.set_num_threads(2)


def io_from_truth(truth, i) -> InteriorOrientation:
    """The true interior orientation (the fiducial stage is tested on its own)."""
    return InteriorOrientation(image=truth.images[i], model="projective",
                               pixel_to_mm=np.asarray(truth.pixel_to_film[i], float), marks=(),
                               rms_um=0.0, sigma0_um=0.0, pixel_size_um=(0.0, 0.0))


def match_rendered(case, i, j, debug_dir=None, **params):
    truth = synth.load_truth(case)
    scans = [open_scan(case / "scans" / truth.images[k]) for k in (i, j)]
    pm = match_pair(scans[0], scans[1], io_from_truth(truth, i), io_from_truth(truth, j),
                    truth.camera, params=TiePointParams(**params), debug_dir=debug_dir)
    return truth, pm


def errors(truth, i, j, pm: PairMatches):
    """Error (M, 2) of each matched observation against truth, and its covariance."""
    err = np.full((len(pm), 2), np.nan)
    cov = np.zeros((len(pm), 2, 2))
    for side, (src, dst) in enumerate(((i, j), (j, i))):
        m = pm.reference == side
        p, q = (pm.px_left[m], pm.px_right[m]) if side == 0 else (pm.px_right[m], pm.px_left[m])
        cov[m] = pm.cov_right_px[m] if side == 0 else pm.cov_left_px[m]
        err[m] = q - truth.project(dst, truth.pixel_to_ground(src, p))
    ok = np.isfinite(err).all(axis=1)
    assert ok.mean() > 0.99          # truth exists for (nearly) every accepted point
    return err[ok], cov[ok]


def rms_per_axis(err):
    return float(np.sqrt((err ** 2).mean()))


def predicted_per_axis(cov):
    return float(np.sqrt(np.trace(cov, axis1=1, axis2=2).mean() / 2))


def error_over_sigma(err, cov):
    """RMS over points and axes of the error whitened by its own covariance: 1 when
    the predicted precision is honest (the issue's predicted / actual figure)."""
    z = np.linalg.solve(np.linalg.cholesky(cov), err[..., None])[..., 0]
    return float(np.sqrt((z ** 2).mean()))


def error_over_sigma_per_axis(err, cov, truth, i, j, pm):
    """The same figure along and across the epipolar lines (their direction at each
    matched observation from the pair's fundamental matrix)."""
    from pipeline.stages.tiepoints import epipolar_directions

    ok = _finite(truth, i, j, pm)
    along = epipolar_directions(pm.fundamental, pm.px_left[ok], pm.px_right[ok], pm.reference[ok])
    out = []
    for d in (along, np.column_stack([-along[:, 1], along[:, 0]])):
        e = (err * d).sum(1)
        v = np.einsum("ni,nij,nj->n", d, cov, d)
        out.append(float(np.sqrt((e ** 2 / v).mean())))
    return tuple(out)


def assert_honest(truth, i, j, pm):
    """Predicted / actual within HONEST in both directions and along / across the
    epipolar lines; returns (rms, ratio, along, across)."""
    err, cov = errors(truth, i, j, pm)
    rms, ratio = rms_per_axis(err), error_over_sigma(err, cov)
    along, across = error_over_sigma_per_axis(err, cov, truth, i, j, pm)
    info = (rms, predicted_per_axis(cov), ratio, along, across, pm.model_sigma_px, pm.model_sigma_along_px)
    assert HONEST[0] <= ratio <= HONEST[1], info
    assert HONEST[0] <= along <= HONEST[1], info
    assert HONEST[0] <= across <= HONEST[1], info
    return rms, ratio, along, across


def _finite(truth, i, j, pm):
    err = np.full((len(pm), 2), np.nan)
    for side, (src, dst) in enumerate(((i, j), (j, i))):
        m = pm.reference == side
        p = pm.px_left[m] if side == 0 else pm.px_right[m]
        err[m] = truth.project(dst, truth.pixel_to_ground(src, p))
    return np.isfinite(err).all(axis=1)


HONEST = (0.8, 1.25)       # bounds of error_over_sigma asserted on every rendered strip


# ------------------------------------------------------------------ nominal strip
@pytest.fixture(scope="module")
def nominal(render, tmp_path_factory):
    case = render("nominal")
    debug = tmp_path_factory.mktemp("tiepoints-debug")
    # A coarser reference grid than the default (48) keeps the suite fast; the
    # default's figures (about 2,000 points per pair) are in docs/tiepoints.md.
    out = [match_rendered(case, 0, 1, debug_dir=debug, grid_cells=30),
           match_rendered(case, 1, 2, grid_cells=30)]
    return case, out, debug


def test_nominal_accuracy_and_honest_precision(nominal):
    _, pairs, _ = nominal
    for k, (truth, pm) in enumerate(pairs):
        err, cov = errors(truth, k, k + 1, pm)
        rms = rms_per_axis(err)
        assert rms <= 0.07, (k, rms)
        assert np.linalg.norm(err, axis=1).max() <= 0.5, k
        assert_honest(truth, k, k + 1, pm)
        # The model error estimated from the pair's data is in every matched
        # covariance: across the epipolar lines from the epipolar residuals, along
        # them at least the floor (0.015 px) and never less than across.
        assert 0.005 <= pm.model_sigma_px < 0.05, pm.model_sigma_px
        assert max(0.015, pm.model_sigma_px) <= pm.model_sigma_along_px < 0.06, pm.model_sigma_along_px


def test_nominal_many_points_over_the_whole_overlap(nominal):
    _, pairs, _ = nominal
    for _, pm in pairs:
        assert len(pm) >= 600                     # ~2,000 with the default grid
        assert pm.stats.n_tiepoints == len(pm)
        assert len(pm.cell_counts) == 9 and min(pm.cell_counts) >= 20
        assert pm.stats.cells_covered == 9
        assert len(pm.gruber_counts) == 6 and min(pm.gruber_counts) >= 10
        both = set(pm.reference.tolist())
        assert both == {0, 1}                     # both photos' reference points matched


def test_nominal_principal_points_transferred(nominal):
    case, pairs, _ = nominal
    for k, (truth, pm) in enumerate(pairs):
        pp = truth.camera.principal_point_mm[None]
        transfers = pm.stats.principal_point_transfer_px
        for src, dst in ((k, k + 1), (k + 1, k)):
            key = f"pp:{truth.images[src]} -> {truth.images[dst]}"
            assert key in transfers, (key, pm.stats.n_rejected)
            p = io_from_truth(truth, src).mm_to_px(pp)
            true = truth.project(dst, truth.pixel_to_ground(src, p))[0]
            assert np.linalg.norm(np.array(transfers[key]) - true) <= 0.1, key
            assert f"pp:{truth.images[src]}" in set(pm.point_id.tolist())


def test_nominal_triple_overlap_tracks(nominal):
    _, pairs, _ = nominal
    truth = pairs[0][0]
    images = tuple(truth.images)
    tp = merge_pairs(images, [pm for _, pm in pairs])
    obs = tp.observations
    ids, counts = np.unique(obs.point_id, return_counts=True)
    tracks = ids[counts == 3]
    assert len(tracks) >= 80
    # A track of photo 2's reference point: observed in photos 1, 2, 3, all true.
    mid = [t for t in tracks if t.startswith(f"{images[1]}:")]
    assert len(mid) >= 50
    for t in mid[:50]:
        rows = obs.select(obs.point_id == t)
        assert sorted(rows.image_index.tolist()) == [0, 1, 2]
        ref = rows.px[rows.image_index == 1]
        ground = truth.pixel_to_ground(1, ref)
        for r in (0, 2):
            q = rows.px[rows.image_index == r][0]
            assert np.linalg.norm(q - truth.project(r, ground)[0]) < 0.5
    # Reference rows: correlation 1 and the floor covariance; one row per (id, image).
    assert len(set(zip(obs.point_id.tolist(), obs.image_index.tolist()))) == len(obs)
    assert obs.cov_px.shape == (len(obs), 2, 2) and np.all(np.linalg.eigvalsh(obs.cov_px) > 0)
    assert len(tp.pairs) == 2 and len(tp.correlation) == len(obs)


def test_nominal_debug_images_and_pickling(nominal):
    _, pairs, debug = nominal
    names = sorted(p.name for p in debug.iterdir())
    assert any("matches-left" in n for n in names) and any("matches-right" in n for n in names)
    assert any("coverage" in n for n in names) and any("histogram" in n for n in names)
    img = cv2.imread(str(next(debug.glob("*coverage.png"))))
    assert img is not None and img.shape[0] > 500
    pm = pairs[0][1]
    again = pickle.loads(pickle.dumps(pm))
    assert np.array_equal(again.px_right, pm.px_right) and again.stats == pm.stats


# ------------------------------------------------------------------ other strips
def test_grain_free_strip(render, monkeypatch):
    case = render("nominal", grain_dn=0.0, n_photos=2)
    # Record every read: full resolution must come in windows, never the whole scan.
    reads = []
    original = Scan.read_window

    def logged(self, row0, col0, rows, cols, fill=None):
        reads.append((rows, cols, self.shape))
        return original(self, row0, col0, rows, cols, fill)

    monkeypatch.setattr(Scan, "read_window", logged)
    truth, pm = match_rendered(case, 0, 1, grid_cells=24, tile_px=256)
    monkeypatch.undo()
    overview_bands = [r for r in reads if r[1] == r[2][1]]          # Scan.overview's bands
    windows = [r for r in reads if r[1] != r[2][1]]
    assert len(windows) > 20
    assert max(r[0] * r[1] for r in windows) <= (256 + 150) ** 2
    assert all(r[0] <= 2048 for r in overview_bands)
    err, cov = errors(truth, 0, 1, pm)
    rms = rms_per_axis(err)
    assert rms <= 0.03, rms
    assert_honest(truth, 0, 1, pm)
    assert len(pm) >= 300


def test_hard_strip(render):
    case = render("hard")
    truth, pm = match_rendered(case, 0, 1, grid_cells=24)
    err, cov = errors(truth, 0, 1, pm)
    rms = rms_per_axis(err)
    assert rms <= 0.15, rms
    assert np.linalg.norm(err, axis=1).max() <= 1.0
    assert_honest(truth, 0, 1, pm)
    assert len(pm) >= 200 and pm.stats.cells_covered == 9
    # Without the pair's variance component the precision would be over-stated here
    # (relief, 16-bit dust and a stronger grain): it is what makes the ratio honest.
    assert pm.model_sigma_px > 0.02, pm.model_sigma_px


# ------------------------------------------------------------------ units
# ------------------------------------------------------------------ a block's side pair
@pytest.fixture(scope="module")
def block_2x3():
    """The 2 x 3 block of 800 px scans (test_block_small's render, 30 % side lap, the
    second strip flown back): the side pair s1/002-s2/002 joins two scans of one file
    name, 002.tif. Its pair and the forward pairs of both its photos, matched with the
    true interior orientations, as the block names them (``rename_pair``)."""
    from conftest import render_block_cached

    case = render_block_cached("block-2x3-800", n_strips=2, n_photos=3, n_control=10, n_check=6,
                               scan_size_px=800)
    truth = synth.load_truth(case)
    out = {}
    for a, b in (("s1/002.tif", "s2/002.tif"), ("s1/001.tif", "s1/002.tif"), ("s2/002.tif", "s2/003.tif")):
        i, j = truth.images.index(a), truth.images.index(b)
        pm = match_pair(open_scan(case / "block" / a), open_scan(case / "block" / b),
                        io_from_truth(truth, i), io_from_truth(truth, j), truth.camera)
        out[a, b] = pm
    return truth, out


def test_side_pair_of_one_file_name_matched_right_and_kept_apart(block_2x3):
    """A side pair of two scans of one file name: the matcher's matches lie within their
    stated errors of the truth, and named for the block each photo keeps its points.
    (Renamed by name, every point took s2/002's name and joined s2/002's own points of
    the same cells: 353 of the block's 451 s1/002-s2/002 tracks were hundreds of pixels
    wrong, the pair's relative orientation sigma0 254.9; docs/tiepoints.md.)"""
    truth, pairs = block_2x3
    side = pairs["s1/002.tif", "s2/002.tif"]
    i, j = truth.images.index("s1/002.tif"), truth.images.index("s2/002.tif")
    assert (side.left, side.right) == ("002.tif", "002.tif") and len(side) > 300
    err, cov = errors(truth, i, j, side)
    assert np.abs(err).max() < 0.5, np.abs(err).max()
    assert HONEST[0] <= error_over_sigma(err, cov) <= HONEST[1], error_over_sigma(err, cov)
    with pytest.raises(ValueError, match="both scans have one name"):
        merge_pairs(tuple(truth.images), [side])

    named = [rename_pair(pm, a, b) for (a, b), pm in pairs.items()]
    assert named[0].stats.n_rejected.get("pp not transferred into s1/002.tif", 0) + \
        len([k for k in named[0].stats.principal_point_transfer_px if k.endswith("-> s1/002.tif")]) == 1
    assert set(np.char.partition(named[0].point_id.astype(str), ":")[:, 0]) == {"s1/002.tif", "s2/002.tif"}
    obs = merge_pairs(tuple(truth.images), named).observations
    ids = obs.point_id.astype(str)
    # Every matched observation of a track against the truth of its defining photo's
    # pixel (the photo its id names: the track's reference observation).
    defining = np.array([truth.images.index(p[3:] if p.startswith("pp:") else p.rpartition(":")[0])
                         for p in ids])
    is_ref = obs.image_index == defining
    ref = dict(zip(ids[is_ref], obs.px[is_ref]))
    assert set(ids) == set(ref)                       # every track holds its defining photo
    e = np.full((len(ids), 2), np.nan)
    for src in np.unique(defining):
        for dst in np.unique(obs.image_index):
            m = ~is_ref & (defining == src) & (obs.image_index == dst)
            if m.any():
                p = np.array([ref[k] for k in ids[m]])
                e[m] = obs.px[m] - truth.project(dst, truth.pixel_to_ground(src, p))
    m = ~is_ref & np.isfinite(e).all(axis=1)
    assert m.sum() > 0.99 * (~is_ref).sum()
    z = np.linalg.solve(np.linalg.cholesky(obs.cov_px[m]), e[m][..., None])[..., 0]
    in_s1, in_s2 = (set(ids[obs.image_index == truth.images.index(n)]) for n in ("s1/002.tif", "s2/002.tif"))
    assert len(in_s1 & in_s2) == len(side)            # the side pair's points, none lost or joined
    assert np.abs(e[m]).max() < 0.5, np.abs(e[m]).max()
    assert HONEST[0] <= float(np.sqrt((z ** 2).mean())) <= HONEST[1], float(np.sqrt((z ** 2).mean()))


def _epipolar_pair(rng, n, sigma_matched, sigma_extra):
    """Points of a pair of cameras with known F; the matched observation (right)
    carries noise of std sqrt(sigma_matched^2 + sigma_extra^2) per axis."""
    K = np.array([[1000.0, 0, 500], [0, 1000, 500], [0, 0, 1]])
    X = np.column_stack([rng.uniform(-1, 1, (n, 2)), rng.uniform(4.5, 5.5, n)])
    R = cv2.Rodrigues(np.array([0.01, -0.02, 0.015]))[0]
    tvec = np.array([-0.6, 0.02, 0.01])
    xl = X @ K.T
    xr = (X @ R.T + tvec) @ K.T
    pl, pr = xl[:, :2] / xl[:, 2:], xr[:, :2] / xr[:, 2:]
    tx = np.array([[0, -tvec[2], tvec[1]], [tvec[2], 0, -tvec[0]], [-tvec[1], tvec[0], 0]])
    Kinv = np.linalg.inv(K)
    F_true = Kinv.T @ tx @ R @ Kinv
    pr = pr + rng.normal(0, np.hypot(sigma_matched, sigma_extra), (n, 2))
    F, _ = cv2.findFundamentalMat(pl, pr, cv2.FM_8POINT)
    cov = np.tile(np.eye(2) * sigma_matched ** 2, (n, 1, 1))
    return F, F_true, pl, pr, cov


def test_epipolar_variance_component_recovers_the_missing_error():
    from pipeline.stages.tiepoints import epipolar_variance_component

    rng = np.random.default_rng(5)
    ref = np.zeros(3000, int)
    F, _, pl, pr, cov = _epipolar_pair(rng, 3000, 0.03, 0.04)
    s = np.sqrt(epipolar_variance_component(F, pl, pr, cov, ref))
    assert 0.036 < s < 0.044, s                     # 0.04 px missing from the covariances
    # Covariances that already predict the residuals: nothing is added.
    F, _, pl, pr, cov = _epipolar_pair(rng, 3000, 0.05, 0.0)
    assert np.sqrt(epipolar_variance_component(F, pl, pr, cov, ref)) < 0.012
    # Too few points for a variance: none.
    assert epipolar_variance_component(F, pl[:10], pr[:10], cov[:10], ref[:10]) == 0.0


def _pm(left, right, ids, ref, pl, pr, corr):
    n = len(ids)
    cov = np.tile(np.eye(2) * 0.01, (n, 1, 1))
    stats = PairTiePointStats(left, right, n, n, 0.1, 9)
    return PairMatches(left, right, np.array(ids), np.array(ref), np.array(pl, float),
                       np.array(pr, float), cov * np.where(np.array(ref)[:, None, None] == 0, 0.04, 1),
                       cov * np.where(np.array(ref)[:, None, None] == 1, 0.04, 1), np.array(corr, float),
                       np.zeros(n), np.zeros(n, int), np.ones(n), np.zeros(n), np.zeros(n),
                       np.eye(3), np.zeros((7, 7)), stats)


def test_merge_pairs_joins_tracks_by_id():
    images = ("a.tif", "b.tif", "c.tif")
    p1 = _pm("a.tif", "b.tif", ["b.tif:r01c01", "a.tif:r02c02"], [1, 0],
             [[10, 10], [20, 20]], [[5, 5], [15, 15]], [0.9, 0.8])
    p2 = _pm("b.tif", "c.tif", ["b.tif:r01c01"], [0], [[5, 5]], [[1, 1]], [0.7])
    tp = merge_pairs(images, [p1, p2])
    obs = tp.observations
    track = obs.select(obs.point_id == "b.tif:r01c01")
    assert sorted(track.image_index.tolist()) == [0, 1, 2]       # one track, three photos
    ref_row = track.image_index.tolist().index(1)
    assert tp.correlation[obs.point_id == "b.tif:r01c01"][ref_row] == 1.0
    assert np.allclose(track.px[track.image_index == 2], [[1, 1]])
    assert len(obs) == 5
    with pytest.raises(ValueError, match="b.tif is not in the strip"):
        merge_pairs(("a.tif", "x.tif"), [p1])


def test_non_overlapping_scans_raise_naming_both(tmp_path):
    rng = np.random.default_rng(0)
    for name in ("u.png", "v.png"):
        img = cv2.GaussianBlur(rng.uniform(0, 255, (400, 400)), (0, 0), 1.5)
        cv2.imwrite(str(tmp_path / name), np.clip(img * 3 - 255, 0, 255).astype(np.uint8))
    with pytest.raises(MatchError, match="u.png / v.png"):
        match_pair(open_scan(tmp_path / "u.png"), open_scan(tmp_path / "v.png"), None, None, None)
    # two scans of one file name (the same frame number in two strips) are named by folder
    for strip, name in (("s1", "u.png"), ("s2", "v.png")):
        (tmp_path / strip).mkdir()
        (tmp_path / strip / "w.png").hardlink_to(tmp_path / name)
    with pytest.raises(MatchError, match="s1/w.png / s2/w.png"):
        match_pair(open_scan(tmp_path / "s1" / "w.png"), open_scan(tmp_path / "s2" / "w.png"), None, None, None)


def test_coarse_ratio_matching_is_opencvs_bit_for_bit():
    """The coarse step's ratio-test matching of whole-number descriptors (``_knn2_whole``,
    matrix products) gives OpenCV's ``BFMatcher(NORM_L2).knnMatch(k=2)`` answer exactly:
    on SIFT features of two rendered scans (ratios either side of the default) and on
    random descriptors of 4 levels with copied rows, where ties for the nearest and
    ratios exactly at the threshold are common (a float rounding of the distances or of
    the ratio would change some answers there)."""
    from conftest import render_block_cached
    from pipeline.stages.tiepoints import _knn2_whole, overview_features

    def opencv(a, b, ratio):
        knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.astype(np.float32), b.astype(np.float32), k=2)
        good = [m[0] for m in knn if len(m) == 2 and m[0].distance < ratio * m[1].distance]
        return [m.queryIdx for m in good], [m.trainIdx for m in good]

    case = render_block_cached("block-2x3-800", n_strips=2, n_photos=3, n_control=10, n_check=6,
                               scan_size_px=800)
    fl, fr = (overview_features(open_scan(case / "block" / n)).descriptors for n in ("s1/001.tif", "s2/003.tif"))
    sets = [(fl, fr, r) for r in (0.6, TiePointParams().sift_ratio, 0.95)]
    rng = np.random.default_rng(3)
    for _ in range(20):
        a, b = rng.integers(0, 4, (300, 128)).astype(np.uint8), rng.integers(0, 4, (200, 128)).astype(np.uint8)
        b[:40], b[40:50] = a[:40], a[:10]          # exact neighbours, and ties for the nearest
        sets += [(a, b, r) for r in (0.5, 0.8, 1.0)]
    n_matched = 0
    for a, b, ratio in sets:
        il, ir = _knn2_whole(a, b, ratio, rows=128)          # blocks of rows as well
        want = opencv(a, b, ratio)
        assert il.tolist() == want[0] and ir.tolist() == want[1]
        n_matched += len(il)
    assert n_matched > 1000


def test_features_once_per_scan_give_the_same_answers():
    """A scan's SIFT features computed once (``overview_features``, as the batch does for
    all the pairs and overlap tries of a scan), and a pair's coarse step done once
    (``coarse_match``, which the check of turned scans reads first), give every coarse
    answer and every tie point that computing them inside each call gives, bit for bit.
    The descriptors are stored as uint8 (SIFT's values are whole numbers)."""
    from conftest import render_block_cached
    from pipeline.stages.tiepoints import (coarse_match, coarse_overlap, coarse_rotation_deg, frame_rotation_deg,
                                           overview_features)

    case = render_block_cached("block-2x3-800", n_strips=2, n_photos=3, n_control=10, n_check=6,
                               scan_size_px=800)
    truth = synth.load_truth(case)
    names = ("s1/001.tif", "s1/002.tif", "s2/002.tif")
    k = [truth.images.index(n) for n in names]
    scans = [open_scan(case / "block" / n) for n in names]
    ios = [io_from_truth(truth, i) for i in k]
    pair = [overview_features(s) for s in scans]
    fmt = [overview_features(s, io, truth.camera, kind="format") for s, io in zip(scans, ios)]
    assert all(f.descriptors.dtype == np.uint8 and len(f.px) > 500 for f in pair + fmt)
    for i, j in ((0, 1), (1, 2), (0, 2)):
        alone = coarse_overlap(scans[i], scans[j], ios[i], ios[j], truth.camera)
        once = coarse_overlap(scans[i], scans[j], ios[i], ios[j], truth.camera, features=(fmt[i], fmt[j]))
        assert alone["n_matches"] == once["n_matches"] and alone["fraction"] == once["fraction"]
        assert np.array_equal(alone["H"], once["H"])
    assert coarse_rotation_deg(scans[0], scans[1], ios[0], ios[1], truth.camera) == \
        coarse_rotation_deg(scans[0], scans[1], ios[0], ios[1], truth.camera, features=(fmt[0], fmt[1]))
    params = TiePointParams(grid_cells=12)
    alone = match_pair(scans[1], scans[2], ios[1], ios[2], truth.camera, params=params)
    assert len(alone) > 50
    coarse = coarse_match(scans[1], scans[2], params=params, features=(pair[1], pair[2]))
    assert np.array_equal(coarse.H, coarse_match(scans[1], scans[2], params=params).H)
    for once in (match_pair(scans[1], scans[2], ios[1], ios[2], truth.camera, params=params,
                            features=(pair[1], pair[2])),
                 match_pair(scans[1], scans[2], ios[1], ios[2], truth.camera, params=params, coarse=coarse)):
        for f in dataclasses.fields(alone):
            a, b = getattr(alone, f.name), getattr(once, f.name)
            assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b, f.name
    # the turn check's rotation from the pair's own coarse step: the scans' frames as read
    # turn by the few degrees of kappa between consecutive photos (the format-only
    # coarse matching of 18h's check gives the same, within a degree)
    rotation = frame_rotation_deg(coarse_match(scans[0], scans[1], params=params).H, ios[0], ios[1])
    assert abs(rotation - coarse_rotation_deg(scans[0], scans[1], ios[0], ios[1], truth.camera)["rotation_deg"]) < 1.0
    assert abs(rotation) < 10.0
    with pytest.raises(ValueError, match="features of levels"):
        match_pair(scans[1], scans[2], ios[1], ios[2], truth.camera, params=params,
                   features=(dataclasses.replace(pair[1], level=pair[1].level + 1), pair[2]))


def test_same_result_on_one_and_two_threads(render):
    """The pair's two halves run on two threads or one: the same numbers, bit for bit
    (on the hard strip: zlib TIFFs, read through one file handle per scan)."""
    case = render("hard")
    out = [match_rendered(case, 0, 1, grid_cells=12, threads=k)[1] for k in (1, 2, 2)]
    for other in out[1:]:
        for field in ("point_id", "reference", "px_left", "px_right", "cov_left_px", "cov_right_px",
                      "correlation", "forward_backward_px", "fundamental", "acf_kernel"):
            assert np.array_equal(getattr(out[0], field), getattr(other, field)), field
        assert out[0].model_sigma_along_px == other.model_sigma_along_px
        assert out[0].stats == other.stats
    assert len(out[0]) > 50


def test_torch_is_imported_only_where_the_matcher_runs():
    """``merge_pairs``, the report and a worker's start-up import the module; only
    matching a pair may load torch and kornia (2-4 s)."""
    import subprocess
    import sys

    code = ("import sys, pipeline.batch as b; from pipeline.stages.tiepoints import merge_pairs; "
            "b._init_worker(); print(sorted({'torch', 'kornia'} & set(sys.modules)))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout
