"""The frame search on a print lying askew on the scanner (a few degrees off the scan's axes).

The contract allows the nominal orientation within about +-10 degrees. The frame search
(:mod:`.frame`) finds the picture area's sides by projecting the overview's gradient along
the scan's columns and rows: a side 2 degrees askew is smeared over 2 degrees x 230 mm
(8 mm), its projection no longer peaks, and the marks are predicted along the scan's axes
(a corner mark 5 mm off at 2 degrees, at the edge of its window). So, where the frame
search finds nothing, the angle at which the overview's sides project sharpest is
measured (:func:`skew_deg`), the overview is turned back by it, the picture areas are
found on the turned overview and brought back to the scan, and the frame search runs
again with the layout turned by that angle: its windows, the marks' geometry and their
choice all see the layout as it lies (:func:`frame_search_askew`). The marks are centred
on the scan itself, as always; the fit of the interior orientation carries the rotation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["SkewParams", "SKEW", "skew_deg", "frame_search_askew"]


@dataclass(frozen=True)
class SkewParams:
    """How the angle of a print askew is looked for (degrees)."""

    max_deg: float = 10.0          # the contract's "within about +-10 degrees"
    coarse_step_deg: float = 1.0   # a side smeared over 1 degree x 230 mm (4 mm) still peaks
    fine_step_deg: float = 0.125   # 0.125 degrees over 115 mm: 0.25 mm, a quarter of a window's slack
    min_deg: float = 0.5           # below this the frame search on the scan's axes has already looked
    min_gain: float = 1.05         # the sides project this much sharper askew than on the axes (a print on a wide bed 1 degree askew: 1.13; on the axes: 1.00)
    side_px: int = 320             # the angle measured on the overview reduced to this (0.7 mm per pixel)


SKEW = SkewParams()


def _turned(ov: np.ndarray, deg: float) -> tuple[np.ndarray, np.ndarray]:
    """The overview turned by ``deg`` counter-clockwise on the screen about its centre (same
    shape; the edges replicated, so the canvas adds no sides), and the 2 x 3 matrix."""
    import cv2

    h, w = ov.shape
    M = cv2.getRotationMatrix2D(((w - 1) / 2.0, (h - 1) / 2.0), deg, 1.0)
    return cv2.warpAffine(ov.astype(np.float32), M, (w, h), flags=cv2.INTER_LINEAR,
                          borderMode=cv2.BORDER_REPLICATE), M


def _gradients(ov: np.ndarray, side_px: int) -> tuple[np.ndarray, np.ndarray, float]:
    """The signed gradients of the overview reduced to about ``side_px`` (the sides are long
    straight lines at any reduction), and their median size."""
    from scipy import ndimage

    f = max(1, int(max(ov.shape) // side_px))
    h, w = (ov.shape[0] // f) * f, (ov.shape[1] // f) * f
    small = ov[:h, :w].reshape(h // f, f, w // f, f).mean(axis=(1, 3))
    g = ndimage.gaussian_filter(small, 1.0)
    gx, gy = ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)
    return gx.astype(np.float32), gy.astype(np.float32), float(np.median(np.abs(gx)) + np.median(np.abs(gy))) + 1e-9


def _sharpness(gx: np.ndarray, gy: np.ndarray, norm: float, deg: float) -> float:
    """How sharply the long straight sides project along the axes with the gradients turned
    by ``deg``: the two largest peaks of the mean signed gradient per column and per row (as
    :func:`.frame.picture_areas` projects them), over the gradient's median. (The gradient's
    own direction turns too; within 10 degrees that mixes in at most 17 % of the other
    component, whose projection along the side averages out.)"""
    if deg:
        gx, gy = _turned(gx, deg)[0], _turned(gy, deg)[0]
    total = 0.0
    for prof in (np.abs(gx.mean(axis=0)), np.abs(gy.mean(axis=1))):
        total += float(np.sort(prof)[-2:].sum())
    return total / norm


def skew_deg(ov: np.ndarray, params: SkewParams = SKEW) -> tuple[float, float]:
    """The angle (degrees, counter-clockwise on the screen) by which the picture's sides lie
    off the overview's axes, and how much sharper they project turned back by it than on the
    axes (``(angle, gain)``; the angle 0 where none is sharper by :attr:`SkewParams.min_gain`).
    Measured on the overview reduced to :attr:`SkewParams.side_px` (a few ms per angle)."""
    ov = np.nan_to_num(np.asarray(ov, np.float32), nan=float(np.nanmedian(ov)))
    gx, gy, norm = _gradients(ov, params.side_px)
    on_axes = _sharpness(gx, gy, norm, 0.0)
    coarse = np.arange(-params.max_deg, params.max_deg + 1e-9, params.coarse_step_deg)
    scores = {float(a): _sharpness(gx, gy, norm, -float(a)) if a else on_axes for a in coarse}
    best = max(scores, key=scores.get)
    fine = best + np.arange(-params.coarse_step_deg, params.coarse_step_deg + 1e-9, params.fine_step_deg)
    for a in fine:
        if abs(a) <= params.max_deg and float(a) not in scores:
            scores[float(a)] = _sharpness(gx, gy, norm, -float(a))
    best = max(scores, key=scores.get)
    gain = scores[best] / max(on_axes, 1e-9)
    return (best, gain) if gain >= params.min_gain else (0.0, gain)


def frame_search_askew(scan, camera, shared: dict, params: SkewParams = SKEW):
    """The frame search (:func:`.plan._detect_in_frame`) on the picture areas of the overview
    turned back by :func:`skew_deg`, the layout turned by the same angle; a
    :class:`.verdict.Refusal` where the print does not lie askew, or nothing is found."""
    from . import frame
    from .plan import _detect_in_frame, _overview
    from .verdict import Refusal

    level = scan.level_for(frame.PARAMS.overview_side_px)
    ov = _overview(scan, level, shared)
    deg, gain = skew_deg(ov, params)
    if abs(deg) < params.min_deg:
        return Refusal(f"{scan.name}: the picture's sides do not lie askew (sharpest on the scan's axes, "
                       f"{gain:.2f} x at best askew)")
    turned, M = _turned(np.nan_to_num(ov, nan=float(np.nanmedian(ov))), -deg)
    k = 2 ** level
    back = np.linalg.inv(np.vstack([M, [0.0, 0.0, 1.0]]))[:2]
    areas = []
    for a in frame.picture_areas(scan, camera, overview=turned):
        o = (np.asarray(a.centre_px, float) + 0.5) / k - 0.5          # the turned overview's pixels
        p = back @ np.array([o[0], o[1], 1.0])
        areas.append(replace(a, centre_px=(float((p[0] + 0.5) * k - 0.5), float((p[1] + 0.5) * k - 0.5))))
    if not areas:
        return Refusal(f"{scan.name}: no picture area on the scan turned back by {deg:.2f} degrees")
    t = math.radians(deg)        # the print turned counter-clockwise on the screen: so is its photo frame (y up)
    skew = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    found = _detect_in_frame(scan, camera, areas, shared, skew=skew)
    if isinstance(found, Refusal):
        return found
    marks, ctx = found
    ctx["warnings"] = list(ctx.get("warnings", ())) + [
        f"the print lies {deg:.2f} degrees askew on the scanner (its picture's sides project sharpest so): the "
        "frame search looked for the marks with the layout turned by it"]
    return marks, ctx
