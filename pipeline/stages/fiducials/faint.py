"""Faint crosses where the picture area puts them: a matched design, not point symmetry.

Thin light crosses in the dark rounded corners of a print (Wild RC5/RC8: an X of
lines about 0.25 mm wide, a few grey levels above the frame's JPEG noise) are too
faint for point symmetry: over a disc, a cross's few stroke pixels are outweighed by
the noise and by shading, and a window holds dozens of scene spots as symmetric. A
matched filter sums every stroke pixel: the normalised correlation with the design
(:func:`pipeline.stages.marks.render_mark`, a cross upright or turned by 45 degrees,
2-3 mm) on each window, robustly flattened (less its median over 0.5 mm, so that the
bright strokes of handwriting beside a mark leave no halo, and clipped at a few
noise sigmas, so that they do not outweigh the mark's strokes), peaks at the mark.

For every design of the table (:attr:`FaintParams.designs`) in turn:

1. each window's best peaks are candidates (:attr:`FaintParams.min_match`);
2. one candidate (or none) per mark is chosen, the most marks, then the best summed
   correlation, among the sets that fit the layout as the picture area's scale says
   (:func:`.frame._consistent`);
3. a mark left out is looked for again close to where the chosen ones put it (an
   affine of them), in :attr:`FaintParams.reach_mm`;
4. copies of one design: every chosen mark's window must correlate with the mean of
   the others' (each centred on its own mark, flattened the same way): averaging
   the others cuts their noise, so a faint cross correlates with it where it would
   not with any single other (:attr:`FaintParams.min_alike`);
5. centres by point symmetry at full resolution (:func:`.frame._refined`).

The design with the most marks (then the best mean correlation) is kept.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from skimage.feature import peak_local_max

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.stages.marks import match_template, render_mark
from pipeline.types import FiducialMark

from . import frame

__all__ = ["FaintParams", "FAINT_PARAMS", "flattened", "design_scores", "look_alike", "marks_by_design"]


@dataclass(frozen=True)
class FaintParams:
    """Settings of the faint-mark search (film mm, fractions, counts; none per scan)."""

    designs: tuple = (("cross", 45.0), ("cross", 0.0))   # (shape, turn in degrees) tried in turn
    sizes_mm: tuple = (2.0, 2.5, 3.0)   # arm to arm: the Wild crosses (2-3 mm)
    line_mm: float = 0.25               # stroke width
    median_mm: float = 0.5              # background: the median over this size (no halo of bright strokes)
    sigma_floor: float = 0.5            # 18p: the noise sigma at least this share of the one the 90th percentile implies
    clip_sigma: float = 4.0             # brighter or darker than this many noise sigmas: not the mark's strokes
    min_match: float = 0.25             # correlation of a candidate with the design
    # 18p: a mark left out, where the chosen ones put it (reach_mm): the layout tells the place, so
    # less is enough (0fe0563c under 4 DN noise and a 0.7 px blur: mark 3 at 0.24), the copies test decides
    min_match_predicted: float = 0.15
    candidates_per_mark: int = 4
    min_marks: int = 3
    reach_mm: float = 0.4               # a mark left out, looked for this near where the others put it
    # 18p: ... then this near (4 x FrameParams.max_misfit_mm: the leave-one-out error of a corner of
    # four under the other three is up to 4 times its residual under all four, leverage 3/4)
    reach_wide_mm: float = 1.4
    min_alike: float = 0.3              # a mark's correlation with the mean of the others (leave one out) ...
    min_lead: float = 0.05              # ... and by this much more than anywhere else in its window
    min_mean_fit: float = 0.43          # 18p: the marks' mean fits the design this well (_mean_fit: 0.45-0.61 vs 0.31-0.41)
    # The search's level (block means of k x k pixels) on scans finer than level_from_px_per_mm
    # (below it level 0, as the frame search: the 200-300 dpi prints and 63 um scans this search
    # was made on, 7.8-16 px per mm, keep their numbers): the smallest k that leaves 1 mm at most
    # level_px_per_mm pixels, so 7-10.5 px (the strokes, 0.25 mm, 2-3 px as on those prints).
    # Not a power of two on purpose: the flattening's median is then at most 5 px wide, which
    # OpenCV takes exactly; a wider median of a level's fractional means takes _median's
    # approximation, and that lost all four faint crosses of 0fe0563c upscaled 4x and searched
    # at 15.7 px per mm (found at 10.5, and at full resolution). An 11,500 px scan (50 px per mm)
    # is searched on a level of 1/25 of its pixels, then centred at full resolution (frame._refined).
    level_from_px_per_mm: float = 16.0
    level_px_per_mm: float = 10.5


FAINT_PARAMS = FaintParams()


class _Level:
    """A scan seen on a pyramid level: ``read_window`` in level pixels returns the block means
    of ``k x k`` full-resolution pixels (windows only: the scan is never whole in float).
    Level pixel ``i`` covers full-resolution ``[i k, (i + 1) k)``, its centre at ``(i + 0.5) k - 0.5``."""

    def __init__(self, scan: Scan, k: int):
        self.scan, self.k = scan, k
        self.shape = (scan.shape[0] // k, scan.shape[1] // k)
        self.name = scan.name

    def read_window(self, row0: int, col0: int, rows: int, cols: int) -> np.ndarray:
        k = self.k
        return frame._reduce(self.scan.read_window(row0 * k, col0 * k, rows * k, cols * k), k)


def _level_factor(px_per_mm: float, params: FaintParams = FAINT_PARAMS) -> int:
    """The search level's reduction ``k`` (:attr:`FaintParams.level_px_per_mm`; 1 below
    :attr:`FaintParams.level_from_px_per_mm`)."""
    if px_per_mm < params.level_from_px_per_mm:
        return 1
    return int(math.ceil(px_per_mm / params.level_px_per_mm))


def _to_level(at_px, k: int) -> tuple[float, float]:
    return ((at_px[0] + 0.5) / k - 0.5, (at_px[1] + 0.5) / k - 0.5)


def _from_level(at_px, k: int) -> tuple[float, float]:
    return ((at_px[0] + 0.5) * k - 0.5, (at_px[1] + 0.5) * k - 0.5)


def flattened(win: np.ndarray, px_per_mm: float, params: FaintParams = FAINT_PARAMS) -> np.ndarray:
    """The window less its median over :attr:`FaintParams.median_mm`, clipped at
    :attr:`FaintParams.clip_sigma` noise sigmas (robust, from neighbour differences)."""
    size = max(3, int(round(params.median_mm * px_per_mm)) | 1)
    flat = win - _median(win, size)
    sigma = math.sqrt(frame._noise_var(win))
    # 18p: a JPEG of low quality has smooth blocks whose neighbour differences are mostly 0 (the
    # noise estimate 0-2 DN on 0cec8b13/0fe0563c at q20, 0.001 where the median difference is 0),
    # and a clip at 4 such sigmas turned the window into the sign of its blocks' edges. So the
    # sigma is at least half what the window's 90th percentile of |flat| implies for Gaussian noise
    # (1.645 sigma): where noise is what the window holds, that floor is below the estimate.
    sigma = max(sigma, params.sigma_floor * float(np.percentile(np.abs(flat), 90)) / 1.645)
    return np.clip(flat, -params.clip_sigma * sigma, params.clip_sigma * sigma)


def _median(win: np.ndarray, size: int) -> np.ndarray:
    """``ndimage.median_filter(win, size, mode="reflect")``, by OpenCV where it gives the same
    numbers (a median picks one of the values: float32 up to 5 px, 8-bit values any size),
    padded as scipy's "reflect" (numpy's "symmetric"); 20-50x faster.

    Wider than 5 px on other values (16-bit scans at 12 px per mm and finer; scipy's took 3 s
    per 700 px window of an 11,500 px scan, 835 s per scan with no hint), the median over the
    same 0.5 mm of the window's ``k x k`` means, brought back by bilinear interpolation: the
    background is smooth over 0.5 mm (the mark's strokes, 0.25 mm, are what it must leave out).
    """
    p = size // 2
    if win.dtype == np.float32 and size <= 5:
        return cv2.medianBlur(np.pad(win, p, mode="symmetric"), size)[p:-p, p:-p]
    if win.size and win.min() >= 0 and win.max() <= 255 and np.array_equal(win, np.round(win)):
        byte = np.pad(win, p, mode="symmetric").astype(np.uint8)
        return cv2.medianBlur(byte, size)[p:-p, p:-p].astype(win.dtype)
    if size <= 5 or min(win.shape) < 4 * size:
        return ndimage.median_filter(win, size=size, mode="reflect")
    k = -(-size // 5)
    h, w = win.shape
    small = cv2.resize(np.asarray(win, np.float32), (max(1, w // k), max(1, h // k)), interpolation=cv2.INTER_AREA)
    med = _median(small, max(3, (size // k) | 1))
    return cv2.resize(med, (w, h), interpolation=cv2.INTER_LINEAR).astype(win.dtype)


def _template(shape: str, turn_deg: float, size_mm: float, px_per_mm: float, params: FaintParams) -> np.ndarray:
    return render_mark(shape, size_mm * px_per_mm, max(1.0, params.line_mm * px_per_mm), margin=0.1,
                       angle_deg=turn_deg)


def _window(scan: Scan, at_px, half: int) -> tuple[np.ndarray, int, int]:
    c0, r0 = int(round(at_px[0])) - half, int(round(at_px[1])) - half
    win = scan.read_window(r0, c0, 2 * half + 1, 2 * half + 1)
    nan = np.isnan(win)
    if not nan.any():                   # inside the scan: nothing to fill
        return win, c0, r0
    fill = float(np.nanmedian(win)) if not nan.all() else 0.0
    return np.nan_to_num(win, nan=fill), c0, r0


def design_scores(scan: Scan, at_px, half_mm: float, px_per_mm: float, tpl: np.ndarray,
                  params: FaintParams = FAINT_PARAMS, polarity: str = "bright",
                  mask: np.ndarray | None = None, memo: dict | None = None) -> tuple[np.ndarray, int, int]:
    """The design's correlation about ``at_px`` (full res) over +-``half_mm`` (over ``mask`` of
    the template where given), and the window's origin.

    ``memo`` (a dict kept by the caller for one scale) keeps each flattened window and each
    template's bright correlation on it: the designs of one size read the same window, and a
    dark design's correlation is the bright one's negative (:func:`match_template`).
    """
    half = int(math.ceil(half_mm * px_per_mm)) + tpl.shape[0] // 2 + 1
    if memo is None:
        win, c0, r0 = _window(scan, at_px, half)
        return match_template(flattened(win, px_per_mm, params), tpl, polarity=polarity, mask=mask), c0, r0
    key = (float(at_px[0]), float(at_px[1]), half)
    if key not in memo:
        win, c0, r0 = _window(scan, at_px, half)
        memo[key] = (flattened(win, px_per_mm, params), c0, r0)
    flat, c0, r0 = memo[key]
    if polarity not in ("bright", "dark") or mask is not None:
        return match_template(flat, tpl, polarity=polarity, mask=mask), c0, r0
    tkey = key + (tpl.shape, tpl.tobytes())
    if tkey not in memo:
        memo[tkey] = match_template(flat, tpl, polarity="bright")
    score = memo[tkey]
    return (score if polarity == "bright" else -score), c0, r0


def _candidates(scan: Scan, at_px, px_per_mm: float, tpl: np.ndarray, params: FaintParams,
                polarity: str, memo: dict | None = None) -> list:
    """``[(col, row, score)]`` of the window's best peaks (full-res px), best first."""
    score, c0, r0 = design_scores(scan, at_px, frame.PARAMS.window_mm, px_per_mm, tpl, params, polarity,
                                  memo=memo)
    pk = peak_local_max(score, min_distance=max(2, int(0.5 * frame.PARAMS.alike_mm * px_per_mm)),
                        threshold_abs=params.min_match, num_peaks=params.candidates_per_mark,
                        exclude_border=False)
    return [(c0 + float(c), r0 + float(r), float(score[r, c])) for r, c in pk]


def _choose(cands: dict, mm_of: dict, area: frame.PictureArea, params: FaintParams) -> dict:
    """One candidate (or none) per mark: the most marks, then the best summed correlation, that
    fit the layout as the area's scale puts it.

    Every subset of the marks (most first) times every product of their candidates is a set;
    among the sets of the largest size that has a consistent one, the one with the best sum
    (the first enumerated on a tie) is chosen. The sets of one size are those
    :func:`frame.misfit_sets` leaves, sorted by their sum, screened all at once by
    :func:`frame.consistent_screen` (both are necessary tests: they never refuse a set
    :func:`frame._consistent` accepts), and only the screened ones are checked by
    :func:`frame._consistent` itself, best first. So the choice is exactly the one of
    trying every set in turn, at a fraction of the cost where none fits (a refusal).
    """
    ids = [k for k in cands if cands[k]]
    for n in range(len(ids), params.min_marks - 1, -1):
        sums, passed, sets = [], [], []
        for subset in itertools.combinations(ids, n):
            table = [np.array(cands[k], float) for k in subset]        # rows (col, row, score)
            mm = np.array([mm_of[k] for k in subset], float)
            picks = frame.misfit_sets([t[:, :2] for t in table], mm, area, frame.PARAMS)
            if not len(picks):
                continue
            px = np.stack([table[i][picks[:, i], :2] for i in range(n)], axis=1)   # (sets, n, 2)
            total = 0
            for i in range(n):              # summed in the set's order, as sum() would
                total = total + table[i][picks[:, i], 2]
            sums.append(total)
            passed.append(frame.consistent_screen(px, mm, area, frame.PARAMS))
            sets.append((subset, picks, px, mm))
        if not sets:
            continue
        which = np.concatenate([np.full(len(s[1]), i) for i, s in enumerate(sets)])
        row = np.concatenate([np.arange(len(s[1])) for s in sets])
        total = np.concatenate(sums)
        order = np.lexsort((np.arange(len(total)), -total))     # best sum first, enumeration order on ties
        ok = np.concatenate(passed)
        for t in order[ok[order]]:
            subset, picks, px, mm = sets[which[t]]
            if frame._consistent(px[row[t]], mm, area, frame.PARAMS):
                return {k: cands[k][j] for k, j in zip(subset, picks[row[t]])}
    return {}


def _predict(chosen: dict, mm_of: dict, k: str) -> np.ndarray:
    ids = list(chosen)
    A = np.column_stack([np.array([mm_of[i] for i in ids]), np.ones(len(ids))])
    coef, *_ = np.linalg.lstsq(A, np.array([chosen[i][:2] for i in ids]), rcond=None)
    return np.append(mm_of[k], 1.0) @ coef


def _support(tpl: np.ndarray, px_per_mm: float) -> np.ndarray:
    """The design's strokes and their edges: where a copy of it differs from its surround."""
    return ndimage.binary_dilation(tpl > 0.05, iterations=max(1, int(round(0.15 * px_per_mm))))


def _learnt(scan: Scan, marks: dict, px_per_mm: float, tpl: np.ndarray, params: FaintParams) -> dict:
    """Each mark against the mean of the others (a template learnt from them, each centred on
    its own mark): ``{id: (correlation at the mark, best correlation elsewhere in its window)}``.

    Averaging the others cuts their noise, so a faint copy of their design correlates with
    it where it would not with any single one; a scene spot is not where the others' mean
    finds its window's best match.
    """
    half = tpl.shape[0] // 2
    support = _support(tpl, px_per_mm).astype(np.uint8)
    wins = {}
    for k, (c, r) in marks.items():
        w, _, _ = _window(scan, (c, r), 2 * half)
        wins[k] = flattened(w, px_per_mm, params)[half:3 * half + 1, half:3 * half + 1].astype(np.float32)
    out = {}
    apart = 0.45 * tpl.shape[0]           # off the mark itself (an arm of it matches the design partly)
    for k, (c, r) in marks.items():
        mean = np.mean([wins[j] for j in wins if j != k], axis=0)
        score, c0, r0 = design_scores(scan, (c, r), frame.PARAMS.window_mm, px_per_mm, mean, params, "signed",
                                      mask=support)
        rr, cc = np.mgrid[:score.shape[0], :score.shape[1]]
        d = np.hypot(c0 + cc - c, r0 + rr - r)
        out[k] = (float(score[d <= 1.5].max()), float(score[d > apart].max()))
    return out


def look_alike(scan: Scan, marks: list[FiducialMark], design: str, px_per_mm: float,
               params: FaintParams = FAINT_PARAMS, n_scene: int = 64) -> dict:
    """The verdict's look-alike test for faint marks: per found mark, how well its window
    correlates with the mean of the others' over the design's strokes, and how well that
    mean correlates with the scene (its best over ``n_scene`` seeded places of the scan).

    Over the whole window a faint cross is mostly noise, and a single other mark is as
    noisy: two copies of it correlate 0.3-0.5. Over its strokes and their edges (the
    design's support, dilated by a pixel) and against the others' mean, a copy correlates
    well and a scene spot does not. Returns ``{id: (with the marks, with the scene)}``.
    """
    k = _level_factor(px_per_mm, params)      # on the search's level, as the marks were found
    if k > 1:
        scan, px_per_mm = _Level(scan, k), px_per_mm / k
        marks = [dataclasses.replace(m, col_px=c, row_px=r) for m in marks
                 for c, r in [_to_level((m.col_px, m.row_px), k)]]
    _, shape_turn, size = design.split()[:3]
    shape, turn_deg = shape_turn.split("@")
    tpl = _template(shape, float(turn_deg), float(size), px_per_mm, params)
    support = _support(tpl, px_per_mm)
    half = tpl.shape[0] // 2

    def window(c, r):
        w, c0, r0 = _window(scan, (c, r), 2 * half)
        flat = flattened(w, px_per_mm, params).astype(np.float32)
        # 18p: centred sub-pixel on the mark's fitted centre (the window's origin is the rounded
        # one): strokes of 2-3 px, half a pixel apart in two copies, correlate much less
        M = np.float32([[1, 0, -(c - c0 - 2 * half)], [0, 1, -(r - r0 - 2 * half)]])
        flat = cv2.warpAffine(flat, M, flat.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        return flat[half:3 * half + 1, half:3 * half + 1][support]

    found = {m.id: window(m.col_px, m.row_px) for m in marks if m.status == "ok" and math.isfinite(m.col_px)}
    if len(found) < 2:
        return {}
    rows, cols = scan.shape
    rng = np.random.default_rng(20261221)
    lo = 4 * half
    scene = [window(c, r) for c, r in zip(rng.uniform(lo, max(lo + 1, cols - 1 - lo), n_scene),
                                          rng.uniform(lo, max(lo + 1, rows - 1 - lo), n_scene))]
    ncc = lambda a, b: float(np.corrcoef(a, b)[0, 1]) if a.std() > 0 and b.std() > 0 else 0.0
    out = {}
    for k, w in found.items():
        rest = np.mean([v for j, v in found.items() if j != k], axis=0)
        out[k] = (ncc(w, rest), max(ncc(rest, v) for v in scene))
    return out


def marks_by_design(scan: Scan, camera: Camera, area: frame.PictureArea, turn: np.ndarray,
                    params: FaintParams = FAINT_PARAMS, at_least: int = 0) -> tuple[list[FiducialMark], dict, str] | None:
    """The marks of ``camera`` matched by one design of the table where ``area`` puts them.

    Returns the marks (certificate order; missing ones with the reason), the predicted
    positions ``{id: (col, row)}`` and the design's name, or None when no design gives
    :attr:`FaintParams.min_marks` marks, or when the area's border is not real
    (:func:`.frame.border_is_real`: scene edges, so no mark is where it puts them).

    ``at_least``: the caller uses an answer only when it has this many marks found (18s: the
    frame search's, more than point symmetry found and than the best area so far); a design
    that cannot give that many is not tested further (:func:`_chosen_by_design`), and None is
    returned where no design can. Every answer with that many marks is the one it was without.
    """
    if not frame.border_is_real(area):
        return None
    mm = np.asarray(camera.fiducials_mm, float) @ turn.T
    sx, sy = area.px_per_mm
    predicted = {k: (area.centre_px[0] + sx * x, area.centre_px[1] - sy * y)
                 for k, (x, y) in zip(camera.fiducial_ids, mm)}
    # Searched on the level (:class:`_Level`), centred at full resolution.
    lvl = _level_factor(0.5 * (sx + sy), params)
    found = _chosen_by_design(scan if lvl == 1 else _Level(scan, lvl), camera, frame.PictureArea(
        _to_level(area.centre_px, lvl), (sx / lvl, sy / lvl), area.strength, area.support), mm, params, turn,
        at_least=at_least)
    if found is None:
        return None
    chosen, why, name = found
    size_px = float(name.split()[2]) * 0.5 * (sx + sy)
    marks = []
    for k in camera.fiducial_ids:
        q = chosen.get(k)
        if q is None:
            marks.append(FiducialMark(k, float("nan"), float("nan"), "missing",
                                      reason=why.get(k, f"no {name} cross in its window fits the other marks "
                                                        "(covered, damaged, or cut off by the scan's edge)")))
            continue
        col, row = _from_level(q[:2], lvl) if lvl > 1 else q[:2]
        reach = 0.5 * size_px + params.line_mm * 0.5 * (sx + sy)      # the design's arms, to their ends
        if min(col, row) < reach or col > scan.shape[1] - 1 - reach or row > scan.shape[0] - 1 - reach:
            # 18p: a cross cut by the scan's edge (0fe0563c cut-half: the edge through mark 2's centre)
            # is matched by its part on the scan and centred against filled pixels: not measured
            marks.append(FiducialMark(k, float("nan"), float("nan"), "missing",
                                      reason=f"its {name} cross reaches beyond the scan's edge at ({col:.0f}, "
                                             f"{row:.0f}): cut off, not measured"))
            continue
        marks.append(frame._refined(scan, k, frame.Candidate(col, row, q[2], 0.45 * size_px)))
    return marks, predicted, name


def _chosen_by_design(scan: Scan | _Level, camera: Camera, area: frame.PictureArea, mm: np.ndarray,
                      params: FaintParams, turn: np.ndarray = np.eye(2), at_least: int = 0
                      ) -> tuple[dict, dict, str] | None:
    """The search of :func:`marks_by_design` on ``scan`` (a level of the scan, ``area`` on it):
    ``(chosen, why, name)``, the candidate ``(col, row, score)`` chosen per mark id (``scan``'s
    pixels), the reasons of the marks left out, the design's name; None when no design gives
    :attr:`FaintParams.min_marks` marks (``at_least``, where more: see :func:`marks_by_design`).

    18s: the copies test and the mean fit (:func:`_copies`, :func:`_mean_fit`) only remove marks
    or refuse the design, so a design is not tested when its marks so far cannot win: fewer
    than ``at_least``, or a key ``(marks, mean correlation)`` no better than the best design's
    (after the tests the key is either the same, no mark removed, or has fewer marks). The
    design kept is the same; the tests cost 15-20 % of this search where it finds nothing."""
    sx, sy = area.px_per_mm
    s = 0.5 * (sx + sy)
    predicted = {k: (area.centre_px[0] + sx * x, area.centre_px[1] - sy * y)
                 for k, (x, y) in zip(camera.fiducial_ids, mm)}
    mm_of = dict(zip(camera.fiducial_ids, mm))
    best, memo = None, {}
    # 18p: a print askew (the layout turned by skew.py's angle, composed into ``turn``): the designs
    # are drawn as they lie, turned clockwise in render_mark's angle for a counter-clockwise print
    askew = math.degrees(math.atan2(turn[1, 0], turn[0, 0]))
    askew -= 90.0 * round(askew / 90.0)
    for (shape, turn_deg), size_mm, polarity in itertools.product(params.designs, params.sizes_mm,
                                                                  ("bright", "dark")):
        turn_deg = turn_deg - askew if abs(askew) > 1e-6 else turn_deg
        tpl = _template(shape, turn_deg, size_mm, s, params)
        cands = {k: _candidates(scan, predicted[k], s, tpl, params, polarity, memo) for k in camera.fiducial_ids}
        chosen = _choose(cands, mm_of, area, params)
        if len(chosen) < params.min_marks:
            continue
        for k in camera.fiducial_ids:       # left out: looked for where the chosen ones put it
            if k not in chosen:
                chosen = _left_out(scan, chosen, k, mm_of, area, s, tpl, params, polarity, memo)
        if len(chosen) < at_least or (best is not None and
                                      (len(chosen), float(np.mean([q[2] for q in chosen.values()]))) <= best[0]):
            continue            # 18s: cannot win (see above)
        # 18p: copies of one design, per design: a design whose marks are scene spots (an upright
        # cross on 0fe0563c under noise, 0.34-0.46 against the true X's 0.31-0.35) no longer wins
        # on its mean correlation and then fails this test, hiding the design that passes it
        chosen, why = _copies(scan, chosen, s, tpl, params)
        if len(chosen) < params.min_marks or _mean_fit(scan, chosen, s, tpl, params, polarity) < params.min_mean_fit:
            continue
        key = (len(chosen), float(np.mean([q[2] for q in chosen.values()])))
        if best is None or key > best[0]:
            best = (key, chosen, why, f"{polarity} {shape}@{turn_deg:g} {size_mm:g} mm")
    if best is None:
        return None
    _, chosen, why, name = best
    return chosen, why, name


def _left_out(scan: Scan | _Level, chosen: dict, k: str, mm_of: dict, area: frame.PictureArea, s: float,
              tpl: np.ndarray, params: FaintParams, polarity: str, memo: dict) -> dict:
    """``chosen`` with mark ``k`` added where the chosen ones put it (an affine of them), when a
    match there keeps the set consistent (:func:`.frame._consistent`).

    First the best match within :attr:`FaintParams.reach_mm`; 18p: where that fails, the local
    peaks within :attr:`FaintParams.reach_wide_mm`, best first, the first that keeps the set
    consistent (a corner predicted by three others is off by up to four times the residual
    the consistency allows: 0fe0563c's mark 3 under noise, 4.6 px = 0.6 mm off).
    """
    at = _predict(chosen, mm_of, k)

    def trial(q):
        t = {**chosen, k: q}
        px = np.array([v[:2] for v in t.values()])
        return t if frame._consistent(px, np.array([mm_of[i] for i in t]), area, frame.PARAMS) else None

    score, c0, r0 = design_scores(scan, at, params.reach_mm, s, tpl, params, polarity, memo=memo)
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    if score[r, c] >= params.min_match_predicted:
        t = trial((c0 + float(c), r0 + float(r), float(score[r, c])))
        if t is not None:
            return t
    score, c0, r0 = design_scores(scan, at, params.reach_wide_mm, s, tpl, params, polarity, memo=memo)
    half = (score.shape[0] - 1) / 2.0
    for r, c in peak_local_max(score, min_distance=1, threshold_abs=params.min_match_predicted,
                               num_peaks=params.candidates_per_mark, exclude_border=False):
        if math.hypot(r - half, c - half) > params.reach_wide_mm * s:
            continue
        t = trial((c0 + float(c), r0 + float(r), float(score[r, c])))
        if t is not None:
            return t
    return chosen


def _subpixel(scan: Scan | _Level, q, s: float, tpl: np.ndarray, params: FaintParams,
              polarity: str) -> tuple[float, float]:
    """The design's correlation peak about candidate ``q``, sub-pixel (a parabola per axis)."""
    score, c0, r0 = design_scores(scan, q[:2], 1.5 / s, s, tpl, params, polarity)
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)

    def vertex(a, b, d):
        den = a - 2 * b + d
        return 0.0 if den >= 0 else 0.5 * (a - d) / den
    dc = vertex(*score[r, c - 1:c + 2]) if 0 < c < score.shape[1] - 1 else 0.0
    dr = vertex(*score[r - 1:r + 2, c]) if 0 < r < score.shape[0] - 1 else 0.0
    return c0 + c + dc, r0 + r + dr


def _mean_fit(scan: Scan | _Level, chosen: dict, s: float, tpl: np.ndarray, params: FaintParams,
              polarity: str) -> float:
    """How well the mean of the chosen marks' windows (each centred sub-pixel on its match,
    flattened) fits the design: the correlation, of the design's polarity.

    18p: faint copies of the design average to it (their noise falls); copies of another design
    do not, however alike they are (a point of a ring's edge, where a ring meets its arm). Measured
    (:attr:`FaintParams.min_mean_fit`): the faint crosses of 0fe0563c and 0cec8b13 read by this
    search (noise and blur, askew, cut, 16 bit, the negative) 0.45-0.61; sets that passed the
    copies test on the rendered rings of ``faint-dark-rings-dust`` and
    ``rc10-bright-diagonal-dark-corner`` (14 and 10 px off their centres, or centred on rings
    with diagonal arms) 0.31-0.41.
    """
    half = tpl.shape[0] // 2
    wins = []
    for q in chosen.values():
        c, r = _subpixel(scan, q, s, tpl, params, polarity)
        w, c0, r0 = _window(scan, (c, r), 2 * half)
        flat = flattened(w, s, params).astype(np.float32)
        M = np.float32([[1, 0, -(c - c0 - 2 * half)], [0, 1, -(r - r0 - 2 * half)]])
        flat = cv2.warpAffine(flat, M, flat.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        wins.append(flat[half:3 * half + 1, half:3 * half + 1])
    m = np.mean(wins, axis=0).ravel()
    t = tpl.ravel().astype(np.float32)
    m, t = m - m.mean(), t - t.mean()
    norm = float(np.sqrt((m @ m) * (t @ t)))
    fit = float(m @ t) / norm if norm > 0 else 0.0
    return fit if polarity == "bright" else -fit


def _copies(scan: Scan | _Level, chosen: dict, px_per_mm: float, tpl: np.ndarray,
            params: FaintParams) -> tuple[dict, dict]:
    """The marks of ``chosen`` that pass the copies-of-one-design test (:func:`_learnt`,
    :attr:`FaintParams.min_alike`, :attr:`FaintParams.min_lead`), and the reasons of those that
    do not."""
    chosen, why = dict(chosen), {}
    learnt = _learnt(scan, {k: q[:2] for k, q in chosen.items()}, px_per_mm, tpl, params)
    for k, (at, elsewhere) in learnt.items():
        if at < max(params.min_alike, elsewhere + params.min_lead):
            why[k] = (f"the mean of the other marks correlates {at:.2f} with it, {elsewhere:.2f} elsewhere in its "
                      f"window (at least {params.min_alike}, and {params.min_lead} more than elsewhere, needed): "
                      "not a copy of their design")
            del chosen[k]
    return chosen, why
