"""Notches cut into the frame's edge: bumps of the dark outside reaching inwards."""

from __future__ import annotations

import math

import numpy as np
from scipy import ndimage


# ------------------------------------------------------------------ notches cut into the frame's edge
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


def _edge_notch_candidates(ov: np.ndarray, size_lo: float, size_hi: float,
                           max_depth: int | None = None) -> np.ndarray:
    """Notches cut into the frame's edge: bumps of the dark outside reaching inwards.

    Rows of (col, row, score, nan, outward angle) at each notch's apex. The
    score is the bump's depth against the edge's running median, relative to a
    notch as deep as it is wide (1 at the smallest plausible size).
    """
    out = []
    for side, o in _SIDES.items():
        img = _to_side(ov, side)
        if max_depth is None:
            reach = int(min(img.shape[0] // 4, 3 * size_hi + 0.05 * img.shape[0])) + 2
        else:
            reach = min(max_depth, img.shape[0] // 2)
        depth, contrast = _edge_depths(img, reach)
        if contrast <= 0:
            continue
        win = min(int(6 * size_hi), len(depth)) | 1
        base = ndimage.median_filter(depth, size=win, mode="nearest")
        bump = depth - base
        peak = (bump == ndimage.maximum_filter(bump, size=max(3, int(size_lo)) | 1)) & \
            (bump >= 0.4 * size_lo) & (bump <= 2.5 * size_hi)
        for t in np.nonzero(peak)[0]:
            # The notch's width at half its depth must be that of a notch (not a dark area).
            half = bump > 0.5 * bump[t]
            lo, hi = t, t
            while lo > 0 and half[lo - 1]:
                lo -= 1
            while hi < len(half) - 1 and half[hi + 1]:
                hi += 1
            width = hi - lo + 1
            if not (0.2 * size_lo <= width <= 1.5 * size_hi):
                continue
            tops = np.nonzero(depth[lo:hi + 1] >= depth[t] - 0.5)[0] + lo
            col, row = _from_side(float(tops.mean()), float(depth[t]) - 0.5, side, ov.shape)
            out.append((col, row, min(1.0, bump[t] / size_lo), np.nan, math.atan2(o[1], o[0])))
    return np.array(out, dtype=float).reshape(-1, 5)
