"""Notches cut into the frame's edge: bumps of the dark outside reaching inwards."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage


_SIDES = {"top": (0.0, -1.0), "bottom": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}


def _to_side(img: np.ndarray, side: str) -> np.ndarray:
    """The image turned so that ``side`` is on top (rows go inwards, columns along the side)."""
    return {"top": img, "bottom": img[::-1], "left": img.T, "right": img.T[::-1]}[side]


def _from_side(t: float, depth: float, side: str, shape: tuple[int, int]) -> tuple[float, float]:
    """(col, row) of the point ``t`` along ``side`` and ``depth`` inwards from it."""
    H, W = shape
    return {"top": (t, depth), "bottom": (t, H - 1 - depth), "left": (depth, t),
            "right": (W - 1 - depth, t)}[side]


def _edge_depths(img: np.ndarray, max_depth: int) -> tuple[np.ndarray, float]:
    """How far the dark outside reaches inwards from the top edge, per column (sub-pixel)."""
    band = np.nan_to_num(img[:max_depth].astype(np.float64), nan=0.0)
    dark_level = float(np.percentile(band[:2], 5)) if band.shape[0] >= 2 else 0.0
    inside_level = float(np.nanmedian(img[max_depth:3 * max_depth])) if img.shape[0] > max_depth else 255.0
    thr = 0.5 * (dark_level + inside_level)
    dark = band < thr
    first_light = np.where(dark.all(axis=0), max_depth, np.argmax(~dark, axis=0))
    # Sub-pixel: the threshold crossing between the last dark and the first light pixel.
    cols = np.arange(band.shape[1])
    r1 = np.clip(first_light, 1, max_depth - 1)
    a, b = band[r1 - 1, cols], band[r1, cols]
    frac = np.clip((thr - a) / np.where(b != a, b - a, 1.0), 0.0, 1.0)
    depth = np.where(first_light == 0, 0.0, r1 - 1 + frac + 0.5)
    return depth, inside_level - dark_level


@dataclass(frozen=True)
class EdgeNotch:
    """A notch cut into the frame's edge, found in one image (its pixels)."""

    col_px: float
    row_px: float
    score: float            # the bump's depth relative to a notch as deep as it is wide (at most 1)
    side: str               # the image's side it is cut into: top, bottom, left or right

    @property
    def outward_rad(self) -> float:
        """The direction it opens in, outwards (the pixel frame: col right, row down)."""
        o = _SIDES[self.side]
        return math.atan2(o[1], o[0])


def edge_notches(ov: np.ndarray, size_lo: float, size_hi: float, max_depth: int | None = None) -> list[EdgeNotch]:
    """Notches cut into the frame's edge: bumps of the dark outside reaching inwards.

    Per side, the depth the dark outside reaches inwards (:func:`_edge_depths`) less its
    running median is the bump profile. Its peaks (:func:`_bumps`: each the highest within a
    notch's smallest width) as deep as a notch of ``size_lo..size_hi`` can be are notches
    where their width at half their depth (:func:`scipy.signal.peak_widths`) is a notch's,
    not a dark area's. Each is
    placed at its apex: the middle of its deepest columns.
    """
    out = []
    for side in _SIDES:
        img = _to_side(ov, side)
        if max_depth is None:
            reach = int(min(img.shape[0] // 4, 3 * size_hi + 0.05 * img.shape[0])) + 2
        else:
            reach = min(max_depth, img.shape[0] // 2)
        depth, contrast = _edge_depths(img, reach)
        if contrast <= 0:
            continue
        win = min(int(6 * size_hi), len(depth)) | 1
        bump = depth - ndimage.median_filter(depth, size=win, mode="nearest")
        for t, lo, hi in _bumps(bump, 0.4 * size_lo, 2.5 * size_hi, max(3, int(size_lo)) | 1):
            if not (0.2 * size_lo <= hi - lo + 1 <= 1.5 * size_hi):
                continue
            tops = np.nonzero(depth[lo:hi + 1] >= depth[t] - 0.5)[0] + lo
            col, row = _from_side(float(tops.mean()), float(depth[t]) - 0.5, side, ov.shape)
            out.append(EdgeNotch(col, row, float(min(1.0, bump[t] / size_lo)), side))
    return out


def _bumps(bump: np.ndarray, low: float, high: float, width: int) -> list[tuple[int, int, int]]:
    """``(peak, first, last)`` column of each peak of ``bump`` within ``low..high`` that is the
    highest within ``width`` columns, and the columns about it above half its height.

    A peak is a column no lower than any within ``width`` (:func:`scipy.ndimage.maximum_filter`):
    every column of a flat top, and a flat run's shoulder, count. :func:`scipy.signal.find_peaks`
    would keep one column of a flat top and no shoulder, and on 8-bit scans the edge's depth
    often repeats exactly from column to column: tried, it dropped notches this rule finds.
    The half-height crossings are :func:`scipy.signal.peak_widths`' (with the peak's height
    above zero as its prominence), by :func:`_half_height_crossings`: the same numbers without
    importing scipy.signal (it pulls in scipy.stats: 0.4 s of a process's first scan at load 5)."""
    peaks = np.nonzero((bump == ndimage.maximum_filter(bump, size=width)) & (bump >= low) & (bump <= high))[0]
    if not len(peaks):
        return []
    half, left, right = _half_height_crossings(bump, peaks)
    first = np.floor(left).astype(int)
    first += bump[first] <= half            # the first column above half the height
    last = np.ceil(right).astype(int)
    last -= bump[last] <= half
    return list(zip(peaks.tolist(), first.tolist(), last.tolist()))


def _half_height_crossings(bump: np.ndarray, peaks: np.ndarray):
    """``(height, left, right)`` per peak: half its height above zero and where ``bump``
    crosses it on either side (interpolated), as ``scipy.signal.peak_widths(bump, peaks,
    rel_height=0.5, prominence_data=(bump[peaks], 0, len(bump) - 1))`` gives them (its
    algorithm, the same float64 arithmetic; tests/test_fiducials.py checks it against scipy)."""
    x = np.asarray(bump, dtype=np.float64)
    n = len(x)
    half, left, right = (np.empty(len(peaks)) for _ in range(3))
    for k, p in enumerate(np.asarray(peaks, dtype=np.intp)):
        height = x[p] - x[p] * 0.5
        i = p
        while 0 < i and height < x[i]:
            i -= 1
        lo = float(i)
        if x[i] < height:
            lo += (height - x[i]) / (x[i + 1] - x[i])
        i = p
        while i < n - 1 and height < x[i]:
            i += 1
        hi = float(i)
        if x[i] < height:
            hi -= (height - x[i]) / (x[i - 1] - x[i])
        half[k], left[k], right[k] = height, lo, hi
    return half, left, right
