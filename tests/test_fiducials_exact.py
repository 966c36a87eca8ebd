"""The faint-cross search's speed-ups give exactly the old answers: the choice of one candidate
per mark (batched) is the choice of trying every set in turn (the reference below, the code it
replaced); the median by OpenCV is scipy's.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from scipy import ndimage

from pipeline.stages.fiducials import faint, frame

CORNERS = {"1": (-106.0, -106.0), "2": (106.0, 106.0), "3": (-106.0, 106.0), "4": (106.0, -106.0)}
SIDES = {"5": (-110.0, 0.0), "6": (110.0, 0.0), "7": (0.0, 110.0), "8": (0.0, -110.0)}


def _choose_every_set(cands, mm_of, area, params):
    """The reference: every subset (most marks first) x every product of candidates, in turn."""
    ids = [k for k in cands if cands[k]]
    best, best_key = {}, (0, 0.0)
    for n in range(len(ids), params.min_marks - 1, -1):
        for subset in itertools.combinations(ids, n):
            for pick in itertools.product(*[range(len(cands[k])) for k in subset]):
                chosen = {k: cands[k][j] for k, j in zip(subset, pick)}
                key = (n, sum(q[2] for q in chosen.values()))
                if key <= best_key:
                    continue
                px = np.array([q[:2] for q in chosen.values()])
                if frame._consistent(px, np.array([mm_of[k] for k in chosen]), area, frame.PARAMS):
                    best, best_key = chosen, key
        if best:
            return best
    return best


def _case(rng, layout, n_true, n_cands, noise_px, scale_err, score_levels=None):
    """Candidates about the marks of ``layout`` seen at 10 px/mm: ``n_true`` marks hold their
    true place among distractors (within +-6 mm, as the windows are)."""
    area = frame.PictureArea((1100.0, 1100.0), (10.0, 10.0), 1.0)
    ids = list(layout)
    turn = np.deg2rad(rng.uniform(-2, 2))
    R = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]])
    sx, sy = 10.0 * (1 + scale_err), 10.0 * (1 + scale_err) * (1 + rng.uniform(-0.01, 0.01))
    true_ids = set(rng.choice(ids, size=n_true, replace=False)) if n_true else set()
    cands = {}
    for k in ids:
        x, y = R @ np.asarray(layout[k])
        at = np.array([1100.0 + sx * x, 1100.0 - sy * y])
        qs = []
        for j in range(n_cands):
            if j == 0 and k in true_ids:
                c, r = at + rng.normal(0, noise_px, 2)
            else:
                c, r = at + rng.uniform(-60, 60, 2)
            score = float(rng.choice(score_levels)) if score_levels else float(rng.uniform(0.25, 0.6))
            qs.append((float(c), float(r), score))
        cands[k] = qs
    return cands, {k: np.asarray(v) for k, v in layout.items()}, area


@pytest.mark.parametrize("layout", [CORNERS, {**CORNERS, **SIDES}], ids=["4 marks", "8 marks"])
def test_batched_choice_is_the_choice_of_trying_every_set(layout):
    rng = np.random.default_rng(18)
    found = 0
    most = 5 if len(layout) == 4 else 3           # the reference tries up to most^8 sets in turn
    for trial in range(30 if len(layout) == 4 else 3):
        n_true = int(rng.integers(0, len(layout) + 1))
        levels = [0.3, 0.4] if trial % 3 == 0 else None          # ties: the first enumerated wins
        cands, mm_of, area = _case(rng, layout, n_true, int(rng.integers(1, most)), float(rng.uniform(0, 3)),
                                   float(rng.uniform(-0.06, 0.06)), levels)
        if trial % 5 == 0:
            cands[next(iter(cands))] = []                      # a window with no candidate
        want = _choose_every_set(cands, mm_of, area, faint.FAINT_PARAMS)
        got = faint._choose(cands, mm_of, area, faint.FAINT_PARAMS)
        assert got == want
        found += bool(want)
    assert found >= (3 if len(layout) == 4 else 1)     # the cases hold consistent sets, not only refusals


def test_screen_never_refuses_a_consistent_set():
    rng = np.random.default_rng(7)
    for layout in (CORNERS, {**CORNERS, **SIDES}):
        for n in range(3, len(layout) + 1):
            for subset in list(itertools.combinations(layout, n))[:3]:
                cands, mm_of, area = _case(rng, {k: layout[k] for k in subset}, n, 1, 1.0, 0.0)
                mm = np.array([mm_of[k] for k in subset])
                px = np.array([[cands[k][0][:2] for k in subset]])
                spread = rng.uniform(0.0, 6.0, (120, 1, 1))     # near the bounds: some pass, some not
                px = px + spread * rng.normal(0, 1.0, (120, n, 2))
                screen = frame.consistent_screen(px, mm, area)
                exact = np.array([frame._consistent(p, mm, area, frame.PARAMS) for p in px])
                assert not np.any(exact & ~screen)
                assert exact.any() and (~screen).any()


@pytest.mark.parametrize("size", [3, 5, 7, 9, 15])
def test_median_is_scipys(size):
    rng = np.random.default_rng(size)
    wins = [rng.integers(0, 256, (61, 47)).astype(np.float32)]                  # 8-bit values: any size
    if size <= 5:
        wins += [rng.normal(100, 20, (61, 47)).astype(np.float32),              # any float32
                 rng.integers(0, 65536, (61, 47)).astype(np.float64)]           # 16-bit values, float64
    for win in wins:
        assert np.array_equal(faint._median(win, size), ndimage.median_filter(win, size=size, mode="reflect"))


def test_wide_median_of_16_bit_values_is_the_background():
    """Wider than 5 px on 16-bit values: the median of block means, within the noise (150 DN) of
    scipy's, and a 0.25 mm stroke (12 px at 50 px/mm) leaks no more into the background."""
    rng = np.random.default_rng(5)
    yy, xx = np.mgrid[:300, :300]
    bg = 20000 + 3000 * np.sin(xx / 150) + 2000 * np.cos(yy / 120)
    win = (bg + rng.normal(0, 150, bg.shape)).astype(np.float32)
    win[140:152] += 800
    want = ndimage.median_filter(win, size=25, mode="reflect")
    got = faint._median(win, 25)
    assert np.median(np.abs(got - want)) < 0.1 * 150 and np.percentile(np.abs(got - want), 99) < 2 * 150
    stroke = lambda m: float(np.median(m[140:152] - bg[140:152]))      # of the stroke's 800 DN
    assert stroke(got) <= stroke(want) + 50


def test_misfit_sets_keep_every_consistent_set():
    rng = np.random.default_rng(11)
    kept = 0
    for layout in (CORNERS, {**CORNERS, **SIDES}):
        ids = list(layout)[:5]
        for trial in range(6):
            cands, mm_of, area = _case(rng, {k: layout[k] for k in ids}, len(ids), 3, 0.0, 0.0)
            for k in ids:                  # candidates about the true place, some inside the bound, some not
                c, r, q = cands[k][0]
                cands[k] = [(c + dc, r + dr, q) for dc, dr in rng.normal(0, 2.5, (3, 2))]
            px_of = [np.array(cands[k])[:, :2] for k in ids]
            mm = np.array([mm_of[k] for k in ids])
            rows = {tuple(r) for r in frame.misfit_sets(px_of, mm, area)}
            for pick in itertools.product(*[range(3)] * len(ids)):
                px = np.array([px_of[i][j] for i, j in enumerate(pick)])
                if frame._consistent(px, mm, area, frame.PARAMS):
                    assert pick in rows
                    kept += 1
    assert kept > 0
