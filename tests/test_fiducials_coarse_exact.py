"""The global search's speed-ups (issue 18n) give exactly the old answers: the coarse correlation
whose window statistics the designs of one scale share is OpenCV's ``TM_CCOEFF_NORMED``, bit for
bit, in the candidates it gives; the search with every design's correlations made first finds
the coarse solutions it found without; the look-alike check's block means are the old ones.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from pipeline.camera import load_camera
from pipeline.scan import open_scan
from pipeline.stages.fiducials import coarse, lookalike
from pipeline.stages.fiducials.designs import DESIGN, _highpass_px, _render, no_hint_designs
from pipeline.stages.marks import highpass
from pipeline.synth import load_truth
from pipeline.synth.looks import APPEARANCES, BASE, no_hint, seeded

TEMPLATE_DESIGNS = [d for d in no_hint_designs("first") if d.candidates == "template"]


def _scene(seed: int, offset: float, gain: float) -> np.ndarray:
    """Smooth noise with marks of every design pasted in, a flat patch (OpenCV's 'flat window':
    0) and a corner outside the scan (NaN), shifted by ``offset`` and scaled by ``gain`` (a large
    mean against a small spread is where a float32 shortcut would be off)."""
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.normal(0.0, 1.0, (260, 300)).astype(np.float32), (0, 0), 1.5)
    for k, design in enumerate(TEMPLATE_DESIGNS):
        tpl = _render(design, 12.0 + k, None)
        r, c = 30 + 35 * k, 40 + 40 * k
        img[r:r + tpl.shape[0], c:c + tpl.shape[1]] += 3.0 * tpl
    img[200:250, 10:70] = 0.25
    img = img * np.float32(gain) + np.float32(offset)
    img[230:, 260:] = np.nan
    return img


def _same(a: coarse.Candidates, b: coarse.Candidates) -> bool:
    return len(a) == len(b) and all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("col", "row", "score"))


@pytest.mark.parametrize("seed,offset,gain,high_passed", [
    (1, 0.0, 1.0, True), (2, 3.0e4, 40.0, True), (3, 3.0e4, 0.05, False), (4, 120.0, 30.0, False)])
def test_shared_correlation_gives_opencvs_candidates(seed, offset, gain, high_passed):
    """Every template design at three sizes, on high-passed and raw images: the same candidates
    (positions and float32 scores, bit for bit) as match_template's cv2.matchTemplate."""
    img = _scene(seed, offset, gain)
    n = 0
    for size in (9.0, 12.5, 17.0):
        for design in TEMPLATE_DESIGNS:
            hp = _highpass_px(size, design)
            image = highpass(img, hp) if high_passed else img
            tpl = highpass(_render(design, size, None), hp)
            want = coarse._candidates(image, tpl)
            got = coarse._Correlation(image, tpl.shape).peaks(tpl)
            assert _same(want, got), (design.name, size)
            n += len(want)
    assert n > 0     # there were peaks to compare


def test_correlations_reusing_one_buffers_give_opencvs_candidates():
    """18s: correlations of templates growing, shrinking and growing again, each released
    before the next and all taking their arrays from one :class:`coarse._Buffers` (blocks
    reused, too small ones let go), give match_template's candidates bit for bit; the buffers
    hold no more blocks of a type than one correlation uses at once."""
    img = highpass(_scene(6, 50.0, 2.0), 2.0)
    buffers = coarse._Buffers()
    n = 0
    for size in (17.0, 9.0, 12.5, 23.0, 11.0, 23.0):
        for design in TEMPLATE_DESIGNS[:3]:
            tpl = highpass(_render(design, size, None), 2.0)
            corr = coarse._Correlation(img, tpl.shape, buffers)
            got = corr.peaks(tpl)
            corr.release()
            want = coarse._candidates(img, tpl)
            assert _same(want, got), (design.name, size)
            n += len(want)
    assert n > 0
    assert not buffers._lent
    assert len(buffers._free[np.dtype(np.float64).str]) <= 5 and len(buffers._free[np.dtype(np.float32).str]) <= 6


def test_shared_correlation_of_a_flat_template_and_image():
    """A template with no spread finds nothing (as match_template); a flat image neither."""
    img = _scene(5, 0.0, 1.0)
    flat = np.full((15, 15), 0.5, np.float32)
    assert len(coarse._Correlation(img, flat.shape).peaks(flat)) == 0
    tpl = _render(DESIGN["cross"], 10.0, None)
    blank = np.full((120, 130), 7.0, np.float32)
    assert _same(coarse._candidates(blank, tpl), coarse._Correlation(blank, tpl.shape).peaks(tpl))


@pytest.mark.parametrize("look", ["dark-crosses-on-clear", "faint-dark-rings-dust"])
def test_prefetched_correlations_give_the_same_coarse_solutions(render, look):
    """On a rendered look's overview with no hint, each design's coarse consensus with the
    correlations made first (scale by scale, shared) is the one made design by design, with
    no cache: the same marks at the same overview positions, the same similarity."""
    case = render("nominal", **{**BASE, **seeded(APPEARANCES[look], 1)[0]})
    truth = load_truth(case)
    camera = no_hint(load_camera(case / "scans" / "camera.json"))
    scan = open_scan(case / "scans" / truth.images[0])
    mark_mm = coarse._mark_size_mm(camera)
    s_hi = coarse._max_px_per_mm(scan, camera, mark_mm)
    s_lo = 0.5 * s_hi
    level = coarse._overview_level(scan, mark_mm * s_lo)
    cache: dict = {}
    ov = coarse._overview(scan, level, cache)
    k = 2 ** level
    designs = list(no_hint_designs("first"))
    coarse._prefetch(ov, camera, designs, mark_mm, s_lo / k, s_hi / k, level, None, cache)
    assert any(key[0] == "correlation answers" and val for key, val in cache.items() if isinstance(key, tuple))
    found = 0
    for design in designs:
        a, _ = coarse._coarse(ov, camera, design, mark_mm, s_lo / k, s_hi / k, level, None, None)
        b, _ = coarse._coarse(ov, camera, design, mark_mm, s_lo / k, s_hi / k, level, None, cache)
        assert (a is None) == (b is None), design.name
        if a is not None:
            assert a.found == b.found and np.array_equal(a.mm_to_overview, b.mm_to_overview), design.name
            assert a.score == b.score and a.orientation == b.orientation
            found += len(a.found)
    assert found >= len(camera.fiducial_ids)


@pytest.mark.parametrize("f", [2, 4, 8])
@pytest.mark.parametrize("max_value", [255, 65535])
def test_look_alike_block_means_are_the_old_ones(f, max_value):
    """Integer samples and half-integer medians: the sums along rows then columns give the
    numbers of the mean over both block axes (the code before 18n), bit for bit."""
    rng = np.random.default_rng(f * max_value)
    img = rng.integers(0, max_value + 1, (f * 41, f * 41)).astype(np.float32)
    img[:7] = np.float32(max_value - 0.5)      # a window's NaN set to a median between two samples
    old = img.reshape(41, f, 41, f).mean(axis=(1, 3))
    new = lookalike._block_mean(img, f, exact_sums=True)
    assert new.dtype == old.dtype and np.array_equal(new, old)
    colour = (img * np.float32(0.587)).astype(np.float32)   # not integers: the old way, as it was
    assert np.array_equal(lookalike._block_mean(colour, f, exact_sums=False),
                          colour.reshape(41, f, 41, f).mean(axis=(1, 3)))


@pytest.mark.parametrize("polarity", ["both", "dark"])
def test_fine_search_with_the_kept_template_high_pass_is_match_templates(polarity):
    """The full-resolution search's score map with the template's high-pass kept (18n) is the
    one match_template makes with ``highpass_px`` (a window straddling the scan's edge too)."""
    from pipeline.stages.fiducials.fine import _highpassed
    from pipeline.stages.marks import match_template

    rng = np.random.default_rng(7)
    for size in (20.0, 60.0):
        tpl = _render(DESIGN["ring"], size, None)
        n = int(size * 2.2)
        win = rng.normal(100.0, 10.0, (n, n)).astype(np.float32)
        win[:5] = np.nan
        hp = 0.25 * size
        want = match_template(win, tpl, polarity=polarity, highpass_px=hp)
        for _ in range(2):       # made, then kept
            assert np.array_equal(match_template(highpass(win, hp), _highpassed(tpl, hp), polarity=polarity), want)


@pytest.mark.parametrize("seed", range(4))
def test_spline_grid_gives_map_coordinates_samples(seed):
    """18q: the symmetry fit's samples at ``c +- d`` (integer ``d``) from one grid of the spline
    (``_Sampler.grid``) are ``map_coordinates``' (the old way) to 1e-13 of the window's largest
    value: windows of odd sizes, NaN corners, centres at the fit's bounds and off the window
    (mirrored taps)."""
    from scipy import ndimage

    from pipeline.stages.marks import _disc_offsets, _pair_samples, _Sampler
    rng = np.random.default_rng(seed)
    for trial in range(40):
        H, W = (int(v) for v in rng.integers(9, 120, 2))
        img = rng.normal(100.0, 30.0, (H, W)).astype(np.float32)
        if trial % 3 == 0:
            img[: H // 4, : W // 5] = np.nan
        smp = _Sampler(img)
        radius = float(rng.uniform(1.0, max(1.5, min(H, W) / 2 - 1.5)))
        c = np.array([rng.uniform(radius, W - 1 - radius), rng.uniform(radius, H - 1 - radius)])
        if trial % 5 == 1:
            c = np.array([radius, H - 1 - radius])          # the fit's bounds: taps mirrored
        if trial % 7 == 2:
            c = c + rng.uniform(-1.0, 1.0, 2)               # the last step may leave the window a little
        d = _disc_offsets(radius, half_plane=True)
        if trial % 2:
            d = d[rng.random(len(d)) < 0.6]                 # a mark's support: some offsets only
        if not len(d):
            continue
        got = _pair_samples(smp, c, d)
        scale = float(np.abs(smp.coef).max())
        for k, which in enumerate("ixy"):
            coef = {"i": smp.coef, "x": smp.cgx, "y": smp.cgy}[which]
            for sign, v in ((1, got[2 * k]), (-1, got[2 * k + 1])):
                p = c + sign * d
                ref = ndimage.map_coordinates(coef, [p[:, 1], p[:, 0]], order=3, mode="mirror", prefilter=False)
                assert np.max(np.abs(v - ref)) <= 1e-13 * scale, (trial, which, sign)


def test_look_alike_nan_fill_of_integer_windows_is_frame_fill_nan_median():
    """18q: the look-alike windows' NaN fill from a histogram (integer samples) gives
    :func:`frame.fill_nan_median`'s numbers exactly: odd and even counts, many ties, 8 to 16
    bit, every share of NaN."""
    from pipeline.stages.fiducials.frame import fill_nan_median
    rng = np.random.default_rng(18)
    for t in range(1500):
        h, w = (int(v) for v in rng.integers(1, 60, 2))
        top = int(rng.choice([1, 255, 4095, 65535]))
        win = rng.integers(0, top + 1, (h, w)).astype(np.float32)
        if t % 3 == 0:
            win = np.round(win / max(1, top // 3)).astype(np.float32)
        win[rng.random((h, w)) < rng.uniform(0.0, 1.0)] = np.nan
        a, b = fill_nan_median(win.copy()), lookalike._fill_nan_median_integers(win.copy())
        assert a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True), t
