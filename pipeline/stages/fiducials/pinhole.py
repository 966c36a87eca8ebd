"""A pinhole in a dark tab: the oriented mid-side marks of the Zeiss RMK.

The mark is a dark tab that juts into the picture from the middle of a side, its
inner edge cut into a W (two light teeth beside a central dark tooth), and on the
tab's axis, about 2 mm outward of the W's apex, a pinhole of about 0.2 mm: the
fiducial point, a 1-2 px light dot on a 200 dpi print (dark on a negative). The dot
alone is too small to find in a whole frame (any speck of dust is one), and the tab
alone is too coarse to centre; together they are sure:

1. where the picture area's border puts the mark (:mod:`.frame`), the tab is found
   by normalised correlation with its design (:class:`TabDesign`) turned to face
   inwards from its side, on a level where 1 mm of film is about eight pixels. The
   design is oriented: its turns towards the other sides must match worse, so the
   tab's shape tells the side (a dark blob of the scene matches every turn alike);
2. at full resolution, the dot is the strongest spot of the opposite polarity near
   where the design puts the pinhole on the tab's axis, and must stand out of the
   tab's noise (:attr:`TabParams.min_dot_snr`);
3. its centre is a least-squares fit of a 2-D Gaussian (free width and
   background), which a pinhole of a pixel or two is, once blurred by lens, print
   and scanner;
4. the marks are copies of one design: every dot lies where its own tab puts it
   within :attr:`TabParams.max_offset_spread_mm` of where the others' tabs put
   theirs (in each tab's own frame), every tab has one polarity, and the dots fit
   the layout as the picture area's scale says (:func:`.frame._consistent`).

A tab whose dot is not found (dust on it, a weak pinhole) is reported missing with
the reason, and the others are kept.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage

from pipeline.camera import Camera
from pipeline.geometry import parabolic_peak_offset
from pipeline.scan import Scan
from pipeline.types import FiducialMark

from . import frame
from .skew import split_turn, turned_px, upright

__all__ = ["TabDesign", "TabParams", "W_TAB", "TabMatch", "tab_template", "find_tab", "find_pinhole",
           "marks_in_tabs"]


@dataclass(frozen=True)
class TabDesign:
    """One oriented mark design: a dark tab with a W-shaped inner edge and a pinhole on its axis.

    Film mm in the tab's own frame, origin at the pinhole: ``a`` outwards (towards the
    side the tab juts from), ``b`` across. ``w_edge_mm`` is the tab's inner edge as
    ``(b, a)`` vertices from one side to the other (b ascending); the tab is dark
    outward of it, over ``|b| <= half_width_mm``.
    """

    name: str
    half_width_mm: float
    w_edge_mm: tuple
    pinhole_mm: float                 # the pinhole's diameter
    outward_mm: float                 # how far outwards the design is compared (the format edge lies beyond)
    look_mm: float                    # the size of the windows compared between marks (the W and the pinhole)


W_TAB = TabDesign(
    name="pinhole in a W tab (Zeiss RMK mid-side)",
    half_width_mm=5.0,
    # The W: the tab's inner edge 2.4 mm inward of the pinhole beside the W, two light teeth
    # reaching to 1.15 mm at b = +-1.3 mm, the central dark tooth's apex at 2.2 mm.
    w_edge_mm=((-5.0, -2.4), (-2.6, -2.4), (-1.3, -1.15), (0.0, -2.2), (1.3, -1.15), (2.6, -2.4), (5.0, -2.4)),
    pinhole_mm=0.2,
    outward_mm=1.0,
    look_mm=4.0,      # +-3 mm about the pinhole: not the data strip or the scanner bed beyond the format
)
"""The Zeiss RMK's mid-side mark (mm from a 200 dpi print of an RMK A frame; the OrientAL
project's mask of the RMK's tab has the same 10 mm width)."""


@dataclass(frozen=True)
class TabParams:
    """Settings of the tab search (film mm, fractions; none per scan)."""

    search_px_per_mm: float = 8.0     # tab level: 1 mm of film is at least this many pixels
    inward_mm: float = 4.5            # the design compared this far inward of the pinhole ...
    across_mm: float = 7.5            # ... and this far to either side of its axis (picture beside the tab)
    min_match: float = 0.6            # the tab's correlation with its design
    min_turn_margin: float = 0.15     # ... and by this much more than with its turns to the other sides
    scales: tuple = (0.96, 1.0, 1.04)  # the design's scale against the picture area's
    dot_along_mm: float = 0.8         # the dot is looked for this far along the axis from the design's place ...
    dot_across_mm: float = 0.4        # ... and this far across it (the tab located to ~1 px)
    min_dot_snr: float = 4.0          # the dot's filtered peak over the tab's filtered noise
    min_dot_sigma_px: float = 0.6     # the dot filter's width at least (a 1 px dot, blurred)
    fit_half_px: int = 3              # Gaussian fit window half size, at least
    max_offset_spread_mm: float = 0.3  # a dot this far off where the other tabs put theirs: not the pinhole
    min_marks: int = 3                # fewer tabs with a dot: not this design here
    min_hidden_match: float = 0.3     # a tab the scene hides: its correlation where the other marks put it
    hidden_reach_mm: float = 0.35     # ... and its pinhole this near their prediction
    off_axis_fraction: float = 0.05   # a mark this close to an axis (of its distance) is at a side's middle


TAB_PARAMS = TabParams()


@dataclass(frozen=True)
class TabMatch:
    """A tab found in a mark's window: where its design puts the pinhole (full-res px)."""

    col_px: float
    row_px: float
    score: float                      # correlation with the design facing the expected way
    turn_margin: float                # ... minus the best correlation facing any other way
    polarity: int                     # -1: a dark tab (a print), +1: a light one (a negative)


# ------------------------------------------------------------------ the design as an image
def _signed_distance(a: np.ndarray, b: np.ndarray, design: TabDesign) -> np.ndarray:
    """Signed distance (mm) of points ``(a, b)`` to the tab's outline: negative inside."""
    hw, top = design.half_width_mm, design.outward_mm + 50.0     # the tab runs on outwards
    outline = [(hw, top)] + [(bb, aa) for bb, aa in design.w_edge_mm[::-1]] + [(-hw, top)]
    poly = np.array([(aa, bb) for bb, aa in outline])             # (a, b) vertices, closed below
    pts = np.column_stack([a.ravel(), b.ravel()])
    d = np.full(len(pts), np.inf)
    for p, q in zip(poly, np.roll(poly, -1, axis=0)):
        pq = q - p
        t = np.clip(((pts - p) @ pq) / max(float(pq @ pq), 1e-12), 0.0, 1.0)
        d = np.minimum(d, np.hypot(*(pts - p - t[:, None] * pq).T))
    from skimage.measure import points_in_poly

    inside = points_in_poly(pts, poly)
    return np.where(inside, -d, d).reshape(a.shape)


def tab_template(design: TabDesign, px_per_mm: tuple[float, float], outward: tuple[float, float],
                 params: TabParams = TAB_PARAMS) -> tuple[np.ndarray, tuple[float, float]]:
    """The tab's darkness (1 on the tab, 0 on the picture) facing ``outward`` (unit, pixel frame).

    Returns the template (rows, cols, read-only) and the pinhole's place in it ``(col, row)``.
    Each pixel is the fraction of its area on the tab (the outline blurred by half a
    pixel), so the template is as sharp as the level it is matched on. Kept for the
    scan's marks: every mid-side mark of one picture area compares the same four facings.
    """
    px_per_mm = tuple(float(v) for v in px_per_mm)
    outward = tuple(float(v) for v in outward)
    signs = tuple(math.copysign(1.0, v) for v in px_per_mm + outward)      # -0.0 is its own key
    return _tab_template(design, px_per_mm, outward, params, signs)


@functools.lru_cache(maxsize=64)
def _tab_template(design: TabDesign, px_per_mm: tuple[float, float], outward: tuple[float, float],
                  params: TabParams, signs: tuple) -> tuple[np.ndarray, tuple[float, float]]:
    ox, oy = outward
    reach = math.hypot(max(params.inward_mm, design.outward_mm), params.across_mm)
    half_c = int(math.ceil(reach * px_per_mm[0]))
    half_r = int(math.ceil(reach * px_per_mm[1]))
    rr, cc = np.mgrid[-half_r:half_r + 1, -half_c:half_c + 1].astype(float)
    x_mm, y_mm = cc / px_per_mm[0], rr / px_per_mm[1]
    a = x_mm * ox + y_mm * oy
    b = -x_mm * oy + y_mm * ox
    sd = _signed_distance(a, b, design)
    sigma_mm = 0.5 / min(px_per_mm)
    tpl = 0.5 * (1.0 - np.tanh(sd / (0.8 * sigma_mm)))     # ~ the outline blurred by sigma_mm
    keep = (a >= -params.inward_mm) & (a <= design.outward_mm) & (np.abs(b) <= params.across_mm)
    tpl = np.where(keep, tpl, np.nan)
    rows = np.where(np.isfinite(tpl).any(axis=1))[0]
    cols = np.where(np.isfinite(tpl).any(axis=0))[0]
    tpl = tpl[rows[0]:rows[-1] + 1, cols[0]:cols[-1] + 1].copy()
    tpl.flags.writeable = False
    return tpl, (float(half_c - cols[0]), float(half_r - rows[0]))


# ------------------------------------------------------------------ one tab
def _outward_px(mm_xy: np.ndarray) -> tuple[float, float]:
    """Unit vector (col, row) square to the side a mark at ``mm_xy`` (photo mm, y up) sits at."""
    x, y = float(mm_xy[0]), float(mm_xy[1])
    return (math.copysign(1.0, x), 0.0) if abs(x) >= abs(y) else (0.0, -math.copysign(1.0, y))


def _ncc(win: np.ndarray, tpl: np.ndarray) -> np.ndarray:
    """Normalised correlation of ``tpl`` (NaN = not compared) at every place of ``win``."""
    mask = np.isfinite(tpl).astype(np.float32)
    t = np.nan_to_num(tpl).astype(np.float32)
    return cv2.matchTemplate(win.astype(np.float32), t, cv2.TM_CCOEFF_NORMED, mask=mask)


def _within(score: np.ndarray, ref: tuple[float, float], origin: tuple[int, int], at: tuple[float, float],
            reach: tuple[float, float]) -> np.ndarray:
    """``score`` where the design's pinhole (``ref`` in the template, the window at
    ``origin``) lies within ``reach`` (level px, per axis) of ``at``; -1 elsewhere."""
    rr, cc = np.mgrid[:score.shape[0], :score.shape[1]]
    ok = (np.abs(origin[0] + cc + ref[0] - at[0]) <= reach[0]) & (np.abs(origin[1] + rr + ref[1] - at[1]) <= reach[1])
    return np.where(ok, np.nan_to_num(score, nan=-1.0, posinf=-1.0, neginf=-1.0), -1.0)


def find_tab(scan: Scan, at_px: np.ndarray, outward: tuple[float, float], px_per_mm: tuple[float, float],
             design: TabDesign = W_TAB, params: TabParams = TAB_PARAMS,
             window_mm: float = frame.PARAMS.window_mm, polarity: int | None = None) -> TabMatch | None:
    """The tab whose pinhole lies within ``window_mm`` of ``at_px`` (full-res ``(col, row)``),
    facing ``outward``, of either tone or the ``polarity`` given; None when none matches.

    The window's level puts about :attr:`TabParams.search_px_per_mm` pixels on a mm.
    """
    s = 0.5 * (px_per_mm[0] + px_per_mm[1])
    k = 2 ** max(0, int(math.floor(math.log2(max(s / params.search_px_per_mm, 1.0)))))
    lvl_ppm = (px_per_mm[0] / k, px_per_mm[1] / k)
    at = ((at_px[0] + 0.5) / k - 0.5, (at_px[1] + 0.5) / k - 0.5)
    best = None
    for f in params.scales:
        ppm = (lvl_ppm[0] * f, lvl_ppm[1] * f)
        reach = (window_mm * ppm[0], window_mm * ppm[1])
        tpl, ref = tab_template(design, ppm, outward, params)
        # room for the design facing any side (its turns are compared in the same window)
        half = int(math.ceil(max(reach))) + max(tpl.shape)
        c0, r0 = int(round(at[0])) - half, int(round(at[1])) - half
        win = scan.read_window(r0 * k, c0 * k, (2 * half + 1) * k, (2 * half + 1) * k)
        if not np.isfinite(win).any():
            return None
        win = frame._reduce(np.nan_to_num(win, nan=float(np.nanmedian(win))), k)
        ncc = _ncc(win, tpl)
        for pol in ((-1, 1) if polarity is None else (polarity,)):
            score = _within(pol * ncc, ref, (c0, r0), at, reach)   # a dark tab: anti-correlated
            r, c = np.unravel_index(int(np.argmax(score)), score.shape)
            if best is None or score[r, c] > best[0]:
                best = (float(score[r, c]), pol, ppm, reach, win, (r, c), score, (c0, r0), ref)
    val, pol, ppm, reach, win, (r, c), score, origin, ref = best
    if val < params.min_match:
        return None
    # The design facing the other sides must fit worse there: the tab's shape tells its side.
    others = []
    for turn in ((-outward[1], outward[0]), (-outward[0], -outward[1]), (outward[1], -outward[0])):
        t2, ref2 = tab_template(design, ppm, turn, params)
        others.append(float(np.max(_within(pol * _ncc(win, t2), ref2, origin, at, reach))))
    margin = val - max(others)
    if margin < params.min_turn_margin:
        return None
    dc = parabolic_peak_offset(*score[r, c - 1:c + 2]) if 0 < c < score.shape[1] - 1 else 0.0
    dr = parabolic_peak_offset(*score[r - 1:r + 2, c]) if 0 < r < score.shape[0] - 1 else 0.0
    col_l, row_l = origin[0] + c + dc + ref[0], origin[1] + r + dr + ref[1]   # level px: the pinhole's place
    return TabMatch((col_l + 0.5) * k - 0.5, (row_l + 0.5) * k - 0.5, val, margin, pol)


# ------------------------------------------------------------------ the pinhole
def _gaussian_fit(win: np.ndarray, start: tuple[float, float], sigma0: float):
    """Least-squares fit of a 2-D Gaussian integrated over each pixel (centre, volume, width,
    background) in ``win``: a dot of a pixel or two is no sampled Gaussian, and the pixel
    integral keeps a narrow one well-posed. Returns the centre ``(col, row)``, its standard
    error (px), the peak contrast and the width; None when it does not converge."""
    from scipy.optimize import least_squares    # here, not at the top: 0.5 s of every start-up
    from scipy.special import ndtr

    rows, cols = np.arange(win.shape[0], dtype=float), np.arange(win.shape[1], dtype=float)
    v = win.astype(float)
    bg0 = float(np.median(v))
    vol0 = (float(v.sum()) - bg0 * v.size) or 1.0

    def model(q):
        c, r, vol, sig, bg = q
        gc = ndtr((cols + 0.5 - c) / sig) - ndtr((cols - 0.5 - c) / sig)
        gr = ndtr((rows + 0.5 - r) / sig) - ndtr((rows - 0.5 - r) / sig)
        return bg + vol * np.outer(gr, gc)

    q0 = np.array([start[0], start[1], vol0, sigma0, bg0])
    big = 10.0 * (abs(vol0) + float(np.ptp(v)) * v.size)
    lo = [0.0, 0.0, -big, 0.3, -np.inf]
    hi = [win.shape[1] - 1.0, win.shape[0] - 1.0, big, 0.5 * min(win.shape), np.inf]
    try:
        fit = least_squares(lambda q: (model(q) - v).ravel(), q0, bounds=(lo, hi), method="trf",
                            x_scale=np.array([1.0, 1.0, abs(vol0) + 1.0, 0.3, 10.0]))
    except (ValueError, np.linalg.LinAlgError):
        return None
    c, r, vol, sig, _ = fit.x
    if not fit.success:
        return None
    s2 = float(fit.fun @ fit.fun) / max(1, v.size - 5)
    try:
        cov = np.linalg.inv(fit.jac.T @ fit.jac) * s2
        se = float(math.sqrt(0.5 * (cov[0, 0] + cov[1, 1])))
    except np.linalg.LinAlgError:
        se = float("nan")
    peak = float(vol) * float((ndtr(0.5 / sig) - ndtr(-0.5 / sig)) ** 2)
    return (float(c), float(r)), se, peak, float(sig)


def find_pinhole(scan: Scan, tab: TabMatch, outward: tuple[float, float], px_per_mm: float,
                 design: TabDesign = W_TAB, params: TabParams = TAB_PARAMS) -> tuple[FiducialMark | None, str]:
    """The pinhole near where ``tab`` puts it: a mark (id blank) and '' or None and why not."""
    sigma = max(params.min_dot_sigma_px, 0.5 * design.pinhole_mm * px_per_mm / 2.0)
    reach = params.dot_along_mm * px_per_mm
    half = int(math.ceil(reach + 6 * sigma)) + 2
    c0, r0 = int(round(tab.col_px)) - half, int(round(tab.row_px)) - half
    win = scan.read_window(r0, c0, 2 * half + 1, 2 * half + 1)
    if not np.isfinite(win).all():
        return None, "its pinhole's window is off the scan"
    # A spot of the tab's opposite polarity (light on a print's dark tab), against its ring.
    dog = -tab.polarity * (ndimage.gaussian_filter(win, sigma) - ndimage.gaussian_filter(win, 3 * sigma))
    rr, cc = np.mgrid[:win.shape[0], :win.shape[1]]
    u, v = cc - (tab.col_px - c0), rr - (tab.row_px - r0)
    along = u * outward[0] + v * outward[1]
    across = -u * outward[1] + v * outward[0]
    near = (np.abs(along) <= reach) & (np.abs(across) <= params.dot_across_mm * px_per_mm)
    # The tab's noise: the filtered window on the tab, away from the search zone (robust).
    ring = ~near & (np.hypot(u, v) <= half - 3 * sigma)
    noise = 1.4826 * float(np.median(np.abs(dog[ring] - np.median(dog[ring])))) + 1e-6
    score = np.where(near, dog, -np.inf)
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    snr = float(score[r, c]) / noise
    if snr < params.min_dot_snr:
        return None, f"no pinhole on its tab's axis (best spot {snr:.1f} x the tab's noise, {params.min_dot_snr} needed)"
    h = max(params.fit_half_px, int(math.ceil(3 * sigma)))
    if not (h <= r < win.shape[0] - h and h <= c < win.shape[1] - h):
        return None, "its pinhole lies at its window's edge"
    sub = win[r - h:r + h + 1, c - h:c + h + 1]
    fit = _gaussian_fit(sub, (float(h), float(h)), sigma)
    if fit is None:
        return None, "the fit of its pinhole did not converge"
    (fc, fr), se, amp, _ = fit
    if math.hypot(fc - h, fr - h) > 1.5 + sigma or amp * tab.polarity > 0:
        return None, "the fit of its pinhole moved off the spot"
    return FiducialMark("", c0 + c - h + fc, r0 + r - h + fr, "ok", score=tab.score, contrast=amp,
                        sigma_px=se), ""


# ------------------------------------------------------------------ all marks
def _offsets_mm(marks: dict, tabs: dict, outward: dict, px_per_mm: float) -> dict:
    """Each dot's place against where its tab puts it, in the tab's frame (along, across), mm."""
    out = {}
    for k, m in marks.items():
        d = np.array([m.col_px - tabs[k].col_px, m.row_px - tabs[k].row_px]) / px_per_mm
        o = outward[k]
        out[k] = np.array([d @ np.array(o), d @ np.array([-o[1], o[0]])])
    return out


def _hidden_tabs(scan: Scan, dots: dict, tabs: dict, why: dict, outward: dict, mm_of: dict, side_ids: list,
                 px_per_mm: tuple[float, float], design: TabDesign, params: TabParams) -> None:
    """The pinholes of tabs the scene beside them hides (a dark field about a dark tab), in place.

    The dots found put the others within a pixel or two (an affine of them); there a tab of
    their tone must match the design loosely (:attr:`TabParams.min_hidden_match`), and the
    dot is looked for within :attr:`TabParams.hidden_reach_mm` of the prediction.
    """
    if len(dots) < 3:
        return
    ids = list(dots)
    px = np.array([[dots[k].col_px, dots[k].row_px] for k in ids])
    A = np.column_stack([np.array([mm_of[k] for k in ids]), np.ones(len(ids))])
    coef, *_ = np.linalg.lstsq(A, px, rcond=None)
    polarity = next(iter(tabs.values())).polarity
    s = 0.5 * (px_per_mm[0] + px_per_mm[1])
    loose = dataclasses.replace(params, min_match=params.min_hidden_match, min_turn_margin=-1.0)
    near = dataclasses.replace(params, dot_along_mm=params.hidden_reach_mm, dot_across_mm=params.hidden_reach_mm)
    for k in side_ids:
        if k in dots:
            continue
        at = np.append(mm_of[k], 1.0) @ coef
        tab = find_tab(scan, at, outward[k], px_per_mm, design, loose, window_mm=params.hidden_reach_mm,
                       polarity=polarity)
        if tab is None:
            why[k] += f"; where the other marks put it, no tab of their tone (correlation {params.min_hidden_match})"
            continue
        mark, reason = find_pinhole(scan, TabMatch(float(at[0]), float(at[1]), tab.score, tab.turn_margin, polarity),
                                    outward[k], s, design, near)
        if mark is None:
            why[k] += f"; where the other marks put it, {reason}"
            continue
        dots[k], tabs[k] = mark, tab


def marks_in_tabs(scan: Scan, camera: Camera, area: frame.PictureArea, turn: np.ndarray,
                  design: TabDesign = W_TAB, params: TabParams = TAB_PARAMS
                  ) -> tuple[list[FiducialMark], dict] | None:
    """The pinholes of ``camera``'s marks in tabs where ``area`` puts them (layout turned by ``turn``).

    Returns the marks (certificate order; missing ones with the reason) and the
    predicted positions ``{id: (col, row)}``, or None when fewer than
    :attr:`TabParams.min_marks` tabs with a pinhole are found (not this design), or when the
    area's border is not real (:func:`.frame.border_is_real`).
    """
    if not frame.border_is_real(area):
        return None
    mm = np.asarray(camera.fiducials_mm, float) @ turn.T
    # 18o: a print askew turns the layout by a few degrees too: the sides are the quarter
    # turn's, the tabs face them turned by the print's angle (templates and pinhole search)
    quarter, skew_rad = split_turn(turn)
    mm_sides = np.asarray(camera.fiducials_mm, float) @ quarter.T
    sx, sy = area.px_per_mm
    s = 0.5 * (sx + sy)
    # A tab juts from the middle of a side: only a mark on one of the format's axes can be one.
    on_axis = np.abs(mm_sides).min(axis=1) <= params.off_axis_fraction * np.abs(mm_sides).max(axis=1)
    if on_axis.sum() < params.min_marks:
        return None
    predicted, outward, tabs, dots, why = {}, {}, {}, {}, {}
    sides_left = int(on_axis.sum())
    for k, (x, y), xy_side, side in zip(camera.fiducial_ids, mm, mm_sides, on_axis):
        predicted[k] = (area.centre_px[0] + sx * x, area.centre_px[1] - sy * y)
        outward[k] = turned_px(_outward_px(xy_side), skew_rad) if skew_rad else _outward_px(xy_side)
        if not side:
            why[k] = "not at the middle of a side: no tab of the design"
            continue
        if len(dots) + sides_left < params.min_marks:
            # 18q: the marks left cannot make min_marks: None, as after the whole loop (on the
            # looks whose areas hold no tabs this search is a third of the frame search's time)
            return None
        sides_left -= 1
        tab = find_tab(scan, np.array(predicted[k]), outward[k], (sx, sy), design, params)
        if tab is None:
            why[k] = "no tab of the design facing its side where the picture area puts it"
            continue
        mark, why[k] = find_pinhole(scan, tab, outward[k], s, design, params)
        if mark is not None:
            tabs[k], dots[k] = tab, mark
    if len(dots) < params.min_marks or len({t.polarity for t in tabs.values()}) > 1:
        return None
    # Copies of one design: each dot where its tab puts it, as the others' are.
    off = _offsets_mm(dots, tabs, outward, s)
    med = np.median(np.array(list(off.values())), axis=0)
    for k in list(dots):
        if float(np.hypot(*(off[k] - med))) > params.max_offset_spread_mm:
            why[k] = (f"its spot lies {float(np.hypot(*(off[k] - med))):.2f} mm off where its tab puts the "
                      "pinhole, against the other tabs' (dust, not the pinhole)")
            del dots[k]
    mm_of = dict(zip(camera.fiducial_ids, mm))
    if len(dots) < params.min_marks or not frame._consistent(*upright(
            np.array([[m.col_px, m.row_px] for m in dots.values()]), np.array([mm_of[k] for k in dots]), skew_rad),
            area, frame.PARAMS):
        return None
    side_ids = [k for k, a in zip(camera.fiducial_ids, on_axis) if a]
    _hidden_tabs(scan, dots, tabs, why, outward, mm_of, side_ids, (sx, sy), design, params)
    marks = []
    for k in camera.fiducial_ids:
        if k in dots:
            m = dots[k]
            marks.append(FiducialMark(k, m.col_px, m.row_px, "ok", score=m.score, contrast=m.contrast,
                                      sigma_px=m.sigma_px))
        else:
            marks.append(FiducialMark(k, float("nan"), float("nan"), "missing", reason=why[k]))
    return marks, predicted
