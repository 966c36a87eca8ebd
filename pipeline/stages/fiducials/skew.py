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
Where that search leaves marks unfound, it runs once more about the layout as the marks
found lie (their angle, centre and scale), kept where it finds more (issue 18o). An
oriented design (:mod:`.pinhole`'s tabs) takes the quarter turn and the angle apart
(:func:`split_turn`) and judges its marks' consistency in the film's own frame
(:func:`upright`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

__all__ = ["SkewParams", "SKEW", "skew_deg", "split_turn", "turned_px", "upright", "frame_search_askew"]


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


def split_turn(turn: np.ndarray) -> tuple[np.ndarray, float]:
    """A layout's turn (2 x 2, photo mm, y up) as ``(quarter, skew_rad)``: the quarter turn
    (or mirroring) of the layout on the film's axes, entries 0 and +-1, and the print's own
    angle askew (radians, counter-clockwise, within +-45 degrees), ``turn = R(skew) @ quarter``.

    The frame search composes the angle a print lies askew with each quarter turn of the
    layout (:func:`frame_search_askew`); an oriented design needs both apart: the quarter
    tells which side of the format a mark sits at, the angle how its shape lies on the scan
    (:mod:`.pinhole`'s tabs; the same would turn :mod:`.faint`'s cross templates)."""
    turn = np.asarray(turn, float)
    first = turn[:, 0]                                  # the film's x axis as the layout lies
    angle = math.atan2(first[1], first[0])
    skew = angle - (math.pi / 2) * round(angle / (math.pi / 2))
    c, s = math.cos(skew), math.sin(skew)
    quarter = np.round(np.array([[c, s], [-s, c]]) @ turn) + 0.0     # + 0.0: no -0.0
    return quarter, float(skew)


def turned_px(vec_px: tuple[float, float], skew_rad: float) -> tuple[float, float]:
    """A direction on the scan (``(col, row)``, rows down) turned as a print lying ``skew_rad``
    askew (counter-clockwise on the screen, as :func:`split_turn` gives it) turns it."""
    u, v = float(vec_px[0]), float(vec_px[1])
    c, s = math.cos(skew_rad), math.sin(skew_rad)
    return (u * c + v * s, -u * s + v * c)


def upright(px: np.ndarray, mm: np.ndarray, skew_rad: float) -> tuple[np.ndarray, np.ndarray]:
    """Marks' pixels ``(n, 2)`` and their layout's mm ``(n, 2)`` (turned by ``R(skew) @ quarter``)
    with the print's angle askew taken out of both (the pixels turned back about their mean):
    the affine between them is then the film's own, whose x and y stay square
    (:func:`.frame._consistent`). Paper stretches along the print's axes (0.4-3 %); seen from
    axes turned by the angle that stretch is a shear of about ``stretch x sin(2 angle)``:
    0cec8b13 5 degrees askew, its three crosses' affine 2.4 % anisotropic, 0.53 degrees off square."""
    if not skew_rad:
        return np.asarray(px, float), np.asarray(mm, float)
    c, s = math.cos(skew_rad), math.sin(skew_rad)
    mm = np.asarray(mm, float) @ np.array([[c, -s], [s, c]])          # each row turned by -skew (y up)
    px = np.asarray(px, float)
    d = px - px.mean(axis=0)
    return px.mean(axis=0) + np.column_stack([d[:, 0] * c - d[:, 1] * s, d[:, 0] * s + d[:, 1] * c]), mm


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
    # 18o: not read between the fine steps (the vertex of a parabola): on 0fe0563c under noise and
    # blur 0.98 degrees instead of 1.0 made the frame search askew take three scene spots 41 px off
    # (unverified, where it was refused); the search again about the marks found (below) reads
    # 0ae1abdc 2 degrees askew without it
    return (best, gain) if gain >= params.min_gain else (0.0, gain)


def frame_search_askew(scan, camera, shared: dict, params: SkewParams = SKEW):
    """The frame search (:func:`.plan._detect_in_frame`) on the picture areas of the overview
    turned back by :func:`skew_deg`, the layout turned by the same angle; a
    :class:`.verdict.Refusal` where the print does not lie askew, or nothing is found."""
    from . import frame
    from .plan import _overview
    from .verdict import Refusal

    level = scan.level_for(frame.PARAMS.overview_side_px)
    ov = _overview(scan, level, shared)
    deg, gain = skew_deg(ov, params)
    if abs(deg) < params.min_deg:
        return Refusal(f"{scan.name}: the picture's sides do not lie askew (sharpest on the scan's axes, "
                       f"{gain:.2f} x at best askew)")
    found = _search_at(scan, camera, shared, ov, level, deg)
    how = "its picture's sides project sharpest so"
    # 18o: marks unfound: the marks found place the layout better than the picture's sides do
    # (a few tenths of a degree and 3 % of scale are 5 mm at a corner mark, its window's edge):
    # the search once more about the layout as they lie, kept where it finds more marks
    n_ok = lambda f: -1 if isinstance(f, Refusal) else sum(m.status == "ok" for m in f[0])
    if 3 <= n_ok(found) < len(camera.fiducial_ids):
        placed = _layout_of_marks(found[0], camera, found[1].get("turn_name", "nominal"),
                                found[1].get("askew_areas", ()))
        if placed is not None and abs(placed[1]) <= params.max_deg:
            second = _search_at(scan, camera, shared, ov, level, placed[1], areas=[placed[0]])
            if n_ok(second) > n_ok(found):
                final = _layout_of_marks(second[0], camera, second[1].get("turn_name", "nominal"), [placed[0]])
                found, deg, how = second, (placed if final is None else final)[1], "as its marks lie"
    if isinstance(found, Refusal):
        return found
    marks, ctx = found
    ctx.pop("askew_areas", None)
    ctx["warnings"] = list(ctx.get("warnings", ())) + [
        f"the print lies {deg:.2f} degrees askew on the scanner ({how}): the "
        "frame search looked for the marks with the layout turned by it"]
    return marks, ctx


def _search_at(scan, camera, shared: dict, ov: np.ndarray, level: int, deg: float, areas: list | None = None):
    """The frame search with the layout turned by ``deg``, on the picture areas of the
    overview ``ov`` (of pyramid ``level``) turned back by it (or on ``areas``): ``(marks, ctx)``
    or a Refusal (the areas it searched in ``ctx["askew_areas"]``)."""
    from . import frame
    from .plan import _detect_in_frame
    from .verdict import Refusal

    t = math.radians(deg)        # the print turned counter-clockwise on the screen: so is its photo frame (y up)
    skew = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    if areas is not None:
        return _detect_in_frame(scan, camera, areas, shared, skew=skew)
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
    found = _detect_in_frame(scan, camera, areas, shared, skew=skew)
    if not isinstance(found, Refusal):
        found[1]["askew_areas"] = areas
    return found


def _layout_of_marks(marks, camera, turn_name: str, areas: list):
    """The picture area and angle (degrees, counter-clockwise on the screen) the marks found
    put the layout at, turned by the quarter ``turn_name`` (:func:`.frame._turns`): the angle
    of the least-squares similarity from the layout's mm (y up) to the marks' pixels (rows
    flipped), then per axis the centre and scale; ``(area, angle)``, or None with fewer than
    three marks. The area keeps the best support of ``areas`` (the border the marks were
    found within is real)."""
    from . import frame

    T = dict(frame._turns(camera)).get(turn_name)
    if T is None or not areas:
        return None
    mm_of = dict(zip(camera.fiducial_ids, np.asarray(camera.fiducials_mm, float) @ np.asarray(T, float).T))
    ok = [m for m in marks if m.status == "ok" and m.id in mm_of]
    if len(ok) < 3:
        return None
    a = np.array([mm_of[m.id] for m in ok])
    b = np.array([[m.col_px, -m.row_px] for m in ok])
    a0, b0 = a - a.mean(axis=0), b - b.mean(axis=0)
    t = math.atan2(float((a0[:, 0] * b0[:, 1] - a0[:, 1] * b0[:, 0]).sum()), float((a0 * b0).sum()))
    xy = a @ np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]]).T    # the layout as it lies
    (sx, c0), *_ = np.linalg.lstsq(np.column_stack([xy[:, 0], np.ones(len(ok))]), b[:, 0], rcond=None)
    (sy, r0), *_ = np.linalg.lstsq(np.column_stack([xy[:, 1], np.ones(len(ok))]), b[:, 1], rcond=None)
    if sx <= 0 or sy <= 0:
        return None
    return replace(max(areas, key=lambda a: a.support), centre_px=(float(c0), float(-r0)), px_per_mm=(float(sx), float(sy))), math.degrees(t)
