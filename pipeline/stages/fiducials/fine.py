"""One mark at full resolution, in a window around its coarse position."""

from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import apply_homogeneous, subpixel_peak
from pipeline.scan import Scan
from pipeline.stages.marks import (MarkFitError, _Sampler, highpass, mark_support,
                                   match_template, refine_notch, refine_point_symmetry, refine_template)
from pipeline.types import FiducialMark

from .coarse import CoarseSolution
from .designs import _centred, _highpass_px, _outward_px, _render, _template_cover, _template_image, _template_symmetry
from .notches import _SIDES, edge_notches
from .params import PARAMS


# ------------------------------------------------------------------ fine
def _fine(scan: Scan, camera: Camera, sol: CoarseSolution, fid: str, xy_mm: np.ndarray,
          mark_mm: float, predicted: dict, learnt: np.ndarray | None = None,
          notch_shapes: dict | None = None, cache: dict | None = None) -> FiducialMark:
    """One mark at full resolution, in a window around its coarse position.

    ``learnt``: a template of the mark learnt from this scan's other marks
    (:func:`_learnt_template`), used instead of the shape's. ``notch_shapes``: where a
    notch's fitted :class:`NotchShape` is put, by mark id. ``cache`` (a dict the caller keeps
    while it measures the designs of one scan): each window's high-pass and spline, the same
    for every design measured in that window (18q: on the 11,500 px scan two designs read the
    same eight windows)."""
    k = 2 ** sol.level
    s_full = sol.px_per_mm
    size_px = mark_mm * s_full
    A_full = sol.mm_to_overview[:2, :2] * k
    if fid in sol.found:
        c_ov = np.array(sol.found[fid])
        search = 2.0 * k + 3.0
        how = "identified on the overview"
    else:
        c_ov = apply_homogeneous(sol.mm_to_overview, xy_mm[None])[0]
        search = sol.tolerance_mm * s_full + 6.0 * k    # certificate errors, deformation, coarse error
        how = "predicted from the other marks"
    start = (c_ov + 0.5) * k - 0.5
    predicted[fid] = (float(start[0]), float(start[1]))
    design = sol.design
    outward = _outward_px(xy_mm, A_full)
    if design.refine == "edge profile" and learnt is None:
        return _fine_edge_notch(scan, fid, start, outward, size_px, search, how)
    symmetric = design.symmetric
    if learnt is not None or design.mark == "template":
        if learnt is not None:
            tpl, how = learnt, how + " (template learnt from the other marks)"
        else:
            tpl = _template_image(camera, size_px)
        # A point-symmetric template: the centre by symmetry, not where the template was cut.
        sym, offset = _template_symmetry(tpl)
        symmetric = sym >= PARAMS.min_template_symmetry
        if symmetric:
            tpl = _centred(tpl, offset)
    else:
        tpl = _render(design, size_px, outward)
    half = tpl.shape[0] // 2
    r_win = int(math.ceil(half + search + 3))
    row0, col0 = int(round(start[1])) - r_win, int(round(start[0])) - r_win
    win = scan.read_window(row0, col0, 2 * r_win + 1, 2 * r_win + 1)
    if np.isnan(win).mean() > 0.6:
        return _missing(fid, f"{how}: the mark's window lies outside the scan")
    hp = _highpass_px(size_px, design)
    # match_template(win, tpl, highpass_px=hp)'s numbers, the template's high-pass made once for
    # every mark of a design (18n: on the 11,500 px scan a 150 px mark's blur is 10-20 ms)
    win_key = ("fine window", row0, col0, win.shape, float(hp))
    kept = cache.get(win_key) if cache is not None else None
    if kept is None:
        kept = {"highpassed": highpass(win, hp)}
        kept["highpassed"].flags.writeable = False
        if cache is not None:
            cache[win_key] = kept
    score_map = match_template(kept["highpassed"], _highpassed(tpl, hp), polarity=design.polarity)
    yy, xx = np.mgrid[0:win.shape[0], 0:win.shape[1]]
    score_map[np.hypot(xx - r_win, yy - r_win) > search] = 0.0
    col, row, score = _peak(score_map)
    if score < (PARAMS.min_fine_score_identified if fid in sol.found else PARAMS.min_fine_score):
        return _missing(fid, f"{how}: no mark there (correlation {score:.2f})")
    try:
        if symmetric:
            radius = 0.5 * size_px * 1.15 + 2.0
            cover = tpl if design.symmetric and learnt is None else _template_cover(tpl)
            support = mark_support(cover, max(2.0, 0.08 * size_px))
            if "sampler" not in kept:
                kept["sampler"] = _Sampler(win)
            loc = refine_point_symmetry(win, (col, row), radius, support=support, coverage=cover,
                                        sampler=kept["sampler"])
            quality = loc.score
            if quality < PARAMS.min_symmetry:
                return _missing(fid, f"{how}: the mark is not symmetric (score {quality:.2f}): damaged?")
        elif design.refine == "notch" and learnt is None:
            # The notch's own edge model, V or U: the V template's best fit on a U is a pixel off.
            loc, notch = refine_notch(win, (col, row), outward, size_px)
            if notch_shapes is not None:   # with the direction the pattern says it opens in
                notch_shapes[fid] = (notch, math.atan2(outward[1], outward[0]))
        else:
            loc = refine_template(win, tpl, (col, row))
    except MarkFitError as exc:
        return _missing(fid, f"{how}: sub-pixel fit failed ({exc})")
    moved = math.hypot(loc.col_px - col, loc.row_px - row)
    # The notch model searches its axis itself: the template's peak on a notch whose base
    # merges into the frame's edge can lie a third of the notch off.
    notch_fit = loc.method.startswith("notch-") and loc.score >= PARAMS.min_notch_fit
    if moved > max(2.0, 0.25 * size_px) and not notch_fit:
        if symmetric:
            return _missing(fid, f"{how}: sub-pixel fit moved {moved:.1f} px")
        # The mark is not quite the template's shape: keep the correlation peak.
        col, row, _ = subpixel_peak(score_map)
        loc = dataclasses.replace(loc, col_px=col, row_px=row, sigma_px=0.5, method="correlation-peak")
    return FiducialMark(id=fid, col_px=col0 + loc.col_px, row_px=row0 + loc.row_px, status="ok",
                        score=float(score), contrast=float(loc.contrast), sigma_px=float(loc.sigma_px))


def _fine_edge_notch(scan: Scan, fid: str, start: np.ndarray, outward, size_px: float,
                     search: float, how: str) -> FiducialMark:
    """A notch in the frame's edge at full resolution: its apex from the edge's depth profile."""
    side = max(_SIDES, key=lambda k: _SIDES[k][0] * outward[0] + _SIDES[k][1] * outward[1])
    H, W = scan.shape
    reach = int(math.ceil(search + 2 * size_px)) + 2
    if side in ("top", "bottom"):
        depth_px = int(min(H, (start[1] if side == "top" else H - 1 - start[1]) + 2 * size_px + search + 3))
        row0 = 0 if side == "top" else H - depth_px
        col0 = int(round(start[0])) - reach
        win = scan.read_window(row0, col0, depth_px, 2 * reach + 1)
    else:
        depth_px = int(min(W, (start[0] if side == "left" else W - 1 - start[0]) + 2 * size_px + search + 3))
        col0 = 0 if side == "left" else W - depth_px
        row0 = int(round(start[1])) - reach
        win = scan.read_window(row0, col0, 2 * reach + 1, depth_px)
    cand = [n for n in edge_notches(win, 0.7 * size_px, 1.4 * size_px, max_depth=int(depth_px - size_px))
            if n.side == side]
    if not cand:
        return _missing(fid, f"{how}: no notch in the frame's edge there")
    c = min(cand, key=lambda n: math.hypot(n.col_px + col0 - start[0], n.row_px + row0 - start[1]))
    col, row = c.col_px + col0, c.row_px + row0
    if math.hypot(col - start[0], row - start[1]) > search + 2:
        return _missing(fid, f"{how}: the nearest notch is {math.hypot(col - start[0], row - start[1]):.0f} px away")
    return FiducialMark(id=fid, col_px=float(col), row_px=float(row), status="ok", score=c.score,
                        contrast=float("nan"), sigma_px=0.5)


def _peak(score: np.ndarray) -> tuple[float, float, float]:
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(c), float(r), float(score[r, c])


def _missing(fid: str, reason: str) -> FiducialMark:
    """A mark not found, with the reason (its prediction is in the search's ``predicted``)."""
    return FiducialMark(id=fid, col_px=float("nan"), row_px=float("nan"), status="missing", reason=reason)


def _highpassed(tpl: np.ndarray, hp_px: float) -> np.ndarray:
    """``highpass`` of a template as match_template makes it (float32 first), kept for the
    templates asked again (a design's rendered template is one object for all its marks)."""
    t = np.asarray(tpl, np.float32)
    return _highpassed_bytes(t.tobytes(), t.shape, float(hp_px))


@functools.lru_cache(maxsize=32)
def _highpassed_bytes(data: bytes, shape: tuple, hp_px: float) -> np.ndarray:
    out = highpass(np.frombuffer(data, np.float32).reshape(shape), hp_px)
    out.flags.writeable = False
    return out
