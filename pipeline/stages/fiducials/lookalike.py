"""How much each mark's window looks like the other marks', and like the scene."""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.scan import Scan
from pipeline.stages.marks import dihedral_correlation, highpass
from pipeline.types import FiducialMark

from . import frame
from .params import PARAMS


def _look_alike(scan: Scan, marks: list[FiducialMark], size_px: float, cache: dict | None = None) -> dict:
    """Per found mark, how much its window looks like another mark's, and like the scene.

    The windows (about 1.5 mark sizes, centred on the fitted centres, high-passed so
    that an exposure gradient does not count) are compared with every other one and
    its seven turns and mirrorings: the marks of one camera are copies of one or two
    designs, each turned to its own place (a notch points outwards, diagonal arms
    point at the corner). Scene detail can look like other scene detail (craters lit
    from one side, trees): so each mark is also compared with windows at
    :attr:`Params.n_scene_windows` fixed (seeded) places of the scan. A mark must look more
    like the other marks than like the scene.

    Big marks are compared on a pyramid level where they span about
    :attr:`Params.look_alike_mark_px` pixels (a mark of 150 px at full resolution is the same
    design at 37 px; its full-resolution windows and their high-pass cost seconds).
    ``cache`` (a dict the caller keeps for one scan) holds the scene's windows, which
    are the same for every design of one size.

    Returns ``{id: (best correlation with another mark, best with the scene)}``.
    """
    found = [m for m in marks if m.status == "ok" and math.isfinite(m.col_px)]
    if len(found) < 2:
        return {}
    factor = _look_alike_factor(size_px)
    size = size_px / factor
    half = int(math.ceil(0.75 * size)) + 2
    hp = max(1.5, 0.5 * size)
    # Windows twice as large, high-passed, then their middle: no border effects of the filter.
    inner = lambda ws: [highpass(w, hp)[half:3 * half + 1, half:3 * half + 1] for w in ws]
    wins = inner(_mark_windows(scan, found, 2 * half, factor))
    key = ("scene", half, factor)
    if cache is None or key not in cache:
        rows, cols = scan.shape
        rng = np.random.default_rng(20261215)
        lo = 4 * half * factor
        places = [FiducialMark(id="", col_px=float(c), row_px=float(r), status="ok")
                  for c, r in zip(rng.uniform(lo, max(lo + 1, cols - 1 - lo), PARAMS.n_scene_windows),
                                  rng.uniform(lo, max(lo + 1, rows - 1 - lo), PARAMS.n_scene_windows))]
        scene = inner(_mark_windows(scan, places, 2 * half, factor))
        if cache is not None:
            cache[key] = scene
    else:
        scene = cache[key]
    marks_vs = dihedral_correlation(wins)
    scene_vs = dihedral_correlation(wins, scene).max(axis=1)
    return {m.id: (float(marks_vs[i].max()), float(scene_vs[i])) for i, m in enumerate(found)}


def _look_alike_factor(size_px: float) -> int:
    """The reduction (a power of two) at which a mark of ``size_px`` spans at least
    :attr:`Params.look_alike_mark_px` pixels (1 for marks up to twice that)."""
    return 2 ** max(0, int(math.floor(math.log2(max(size_px / PARAMS.look_alike_mark_px, 1.0)))))


def _mark_windows(scan: Scan, marks: list[FiducialMark], half: int, factor: int = 1) -> list[np.ndarray]:
    """Windows of ``2 half + 1`` pixels centred (sub-pixel) on each mark's fitted centre;
    with ``factor`` > 1 on the pyramid level reduced by it (area averaging, as an overview)."""
    out = []
    f = int(factor)
    reach = 2 * half * f + f      # full-resolution pixels read on each side of the mark
    # A grey scan's windows hold its integer samples, and the median (an integer or a half) where
    # they leave the scan: float32 sums of f * f of them are exact while they stay below 2**24.
    # (a scan-like object that does not say so, the old way)
    dtype = np.dtype(getattr(scan, "dtype", np.float32))
    exact_sums = getattr(scan, "samples", 0) == 1 and dtype.kind == "u" and 2 * f * f * np.iinfo(dtype).max < 2 ** 24
    for m in marks:
        c, r = int(round(m.col_px)), int(round(m.row_px))
        r0, c0, n_read = (r - reach, c - reach, 2 * reach + f) if f > 1 else (r - 2 * half, c - 2 * half, 4 * half + 1)
        big = scan.read_window(r0, c0, n_read, n_read)          # float32 already: no copy
        if not (r0 >= 0 and c0 >= 0 and r0 + n_read <= scan.shape[0] and c0 + n_read <= scan.shape[1]):
            # NaN only where the window leaves the scan
            big = _fill_nan_median_integers(big) if exact_sums else frame.fill_nan_median(big)
        if f > 1:
            n = big.shape[0] // f
            big = _block_mean(big[:n * f, :n * f], f, exact_sums)
            # the mark's centre in the reduced window's pixels; the window's middle pixel is ``mid``
            mid = (n - 1) // 2
            du = (m.col_px - (c - reach) + 0.5) / f - 0.5 - mid
            dv = (m.row_px - (r - reach) + 0.5) / f - 0.5 - mid
            lo = mid - 2 * half
        else:
            du, dv, lo = m.col_px - c, m.row_px - r, 0
        shift = np.float32([[1, 0, -du], [0, 1, -dv]])
        big = cv2.warpAffine(big, shift, big.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        big = big[lo:lo + 4 * half + 1, lo:lo + 4 * half + 1]
        out.append(big[half:3 * half + 1, half:3 * half + 1])
    return out


def _block_mean(img: np.ndarray, f: int, exact_sums: bool) -> np.ndarray:
    """Means of the ``f x f`` blocks of a float32 image whose size is a multiple of ``f``.
    With ``exact_sums`` (every partial sum exact in float32, see :func:`_mark_windows`) the sums
    are made along rows, then along columns: any order gives the same exact sums, and so the
    same numbers as the mean over both block axes at once, at a small part of its time (those
    strided sums were 0.8 s of the 11,500 px scan's look-alike check)."""
    n_r, n_c = img.shape[0] // f, img.shape[1] // f
    if not exact_sums:
        return img.reshape(n_r, f, n_c, f).mean(axis=(1, 3))
    rows = img[0::f].copy()
    for k in range(1, f):
        rows += img[k::f]
    s = rows[:, 0::f].copy()
    for k in range(1, f):
        s += rows[:, k::f]
    return s / (f * f)


def _fill_nan_median_integers(win: np.ndarray) -> np.ndarray:
    """:func:`.frame.fill_nan_median` of a window of integer samples (float32, below 2**24; NaN
    off the scan), the same numbers: the median from a histogram of the samples, not a
    partition of the window (18q: 0.2-0.3 s of the 11,500 px scan's look-alike windows at its
    corners). numpy's median of an even count is the mean of the two middle values in float32,
    exact for integers below 2**24, as is ``(a + b) / 2`` here."""
    bad = ~np.isfinite(win)
    if not bad.any():
        return win
    if bad.all():
        return np.zeros_like(win)
    values = win[~bad].astype(np.int64)
    counts = np.cumsum(np.bincount(values))
    n = int(counts[-1])
    lo = int(np.searchsorted(counts, (n - 1) // 2, side="right"))   # the (n-1)//2-th smallest
    hi = int(np.searchsorted(counts, n // 2, side="right"))         # the n//2-th smallest
    med = (np.float32(lo) + np.float32(hi)) / np.float32(2.0)
    return np.where(bad, med, win).astype(win.dtype)
