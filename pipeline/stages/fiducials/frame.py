"""The frame's own evidence first: the picture area's border predicts where the marks are.

A whole-frame scan shows the picture area (the exposed format) inside the film's
surround; its four sides are long straight edges, each of one sign along its whole
length (surround darker than the picture on a print, lighter on a negative), while
scene edges are short and of either sign. So the signed gradient averaged across
each column (and row) of an overview peaks at the picture's sides, and two opposite
sides ``format_mm`` apart give the centre and the scale (per axis: prints differ by
up to about 1 % between x and y). Every mark of the certificate is then predicted,
and looked for in a window about its prediction (:class:`FrameParams.window_mm`,
which covers the scale's error over the mark's distance from the centre).

Inside a window the marks are found by point symmetry (crosses, rings, circles with
crosses, dots, a pinhole dot in a dark tab: every design of a corner or mid-side mark
that is its own 180-degree turn): the correlation of a disc with its point
reflection, on a level where one millimetre of film is about eight pixels
(:func:`symmetry_map`); picture corners, the border's edges and scene edges are not
point-symmetric. The candidates of all windows are then chosen together so that they
fit the certificate (:func:`_choose`), and centred at full resolution by
:func:`pipeline.stages.marks.refine_point_symmetry`.

Hypotheses (pairs of sides, the turns of an asymmetric layout) are tried strongest
first; the search stops at the first whose marks the verdict accepts (see
:func:`pipeline.stages.fiducials.interior_orientation`). A mark whose window holds
nothing point-symmetric that fits the others (a corner under handwriting, a mark cut
off by the scan's edge) is reported missing, with the reason.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from skimage.feature import peak_local_max

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.stages.fiducials.skew import split_turn, upright
from pipeline.stages.marks import MarkFitError, dihedral_correlation, refine_point_symmetry
from pipeline.types import FiducialMark

__all__ = ["FrameParams", "PictureArea", "Candidate", "picture_areas", "symmetry_map",
           "marks_in_frame"]


@dataclass(frozen=True)
class FrameParams:
    """Settings of the frame-first search (film mm, fractions or counts; none per scan)."""

    overview_side_px: int = 1024        # border search overview: ~0.25 mm of film per pixel, edges 1-2 px sharp
    edge_fraction: float = 0.08         # a side's signed projection at least this share of the strongest one
    max_edges: int = 10                 # per axis: the picture's two sides, the print's, strips, a ruler
    min_span_fraction: float = 0.45     # the picture spans at least this of the scan's shorter side
    aspect_tolerance: float = 0.05      # picture width/height vs the format's (prints: <= 1.2 %; edges +-1-2 px)
    max_areas: int = 6                  # hypotheses of the picture area tried, strongest first
    # A picture area's border is real when along most of each side's length the gradient has
    # the side's sign and is above the overview's typical gradient (median |gx| + |gy|): the
    # mean of the four sides' fractions (PictureArea.support). Measured (issue 18i): every
    # hypothesis of the 7 Canberra frames 0.60-0.94 (their strongest 0.72-0.94), the strongest
    # of 22 rendered looks 0.71-1.0 (their others 0.55-0.97, one 0.48); scene edges taken for
    # sides on both scans of the 11,500 px render, whose picture fills the scan, 0.28-0.42.
    # Below it the costly design searches (faint.py, pinhole.py) are not run for that
    # hypothesis (the point symmetry, cheap, still is).
    min_border_support: float = 0.5
    window_mm: float = 6.0              # half window about a prediction: 3 % of scale over 115 mm + 2.5 mm
    search_px_per_mm: float = 8.0       # search level: 1 mm of film is at least this many pixels
    radii_mm: tuple = (0.75, 1.0, 1.25) # discs compared with their reflection: every one symmetric for a mark
    extent_radii_mm: tuple = (1.5, 2.0, 2.5, 3.0)   # discs that tell a mark's centre from a point of it
    blur_px: float = 1.0                # search level blur (px): sub-pixel centres and JPEG noise
    background_mm: float = 0.5          # shading broader than this (a print's tone, the picture's rounded corner) removed
    min_symmetry: float = 0.45          # correlation of a disc with its point reflection, for a candidate
    min_snr: float = 4.0                # its symmetric energy over the window's noise (per pixel)
    candidates_per_mark: int = 16
    max_misfit_mm: float = 0.35         # residual of a mark under the others' affine (print distortion ~0.1 mm)
    max_misfit_px: float = 2.5          # ... or this many pixels, whichever is more
    scale_tolerance: float = 0.05       # the marks' scale vs the picture area's (its edges, format vs picture)
    max_anisotropy: float = 0.03        # prints: x and y differ by 0.4-1.2 %
    max_rotation_deg: float = 3.0       # the film in the scan, as the picture's sides allow
    max_skew_deg: float = 0.5           # film and paper stretch along their axes: the x and y axes stay square
    alike_mm: float = 1.5               # half size of the windows compared between marks
    min_alike: float = 0.5              # every two marks chosen correlate this well (turned, mirrored)
    min_marks_fraction: float = 0.6     # as the fit's: fewer than this means not this hypothesis


PARAMS = FrameParams()



@dataclass(frozen=True)
class PictureArea:
    """A hypothesis of the picture area: its centre (full-resolution px) and scale (px per mm)."""

    centre_px: tuple[float, float]
    px_per_mm: tuple[float, float]      # along columns, along rows
    strength: float                     # the weaker side's projection (share of |gradient|)
    support: float = 1.0                # how much of the sides' length shows the border (_support)


@dataclass(frozen=True)
class Candidate:
    """A point-symmetric spot in a mark's window (full-resolution px)."""

    col_px: float
    row_px: float
    symmetry: float
    radius_px: float
    extent_mm: float = 0.0          # the largest disc about it that is point-symmetric


# ------------------------------------------------------------------ picture area
def _sides(profile: np.ndarray, p: FrameParams) -> list[tuple[int, float]]:
    """Peaks of a signed projection: ``(index, signed value)``, strongest first."""
    a = np.abs(profile)
    if not np.isfinite(a).all() or a.max() <= 0:
        return []
    idx = _local_maxima(a)
    idx = idx[a[idx] >= p.edge_fraction * a.max()]
    order = np.argsort(-a[idx])[:p.max_edges]
    return [(int(idx[i]), float(profile[idx[i]])) for i in order]


def _local_maxima(x: np.ndarray) -> np.ndarray:
    """Indices of the local maxima of ``x`` (a flat top's middle, rounded down; never the
    ends), ascending: ``scipy.signal.find_peaks(x)[0]``, whose ``distance=2`` drops none of
    them, without importing scipy.signal (0.6-3 s of a process's first scan; issue 18i;
    tests/test_fiducials_designs.py compares the two)."""
    out = []
    i, i_max = 1, len(x) - 1
    while i < i_max:
        if x[i - 1] < x[i]:
            ahead = i + 1
            while ahead < i_max and x[ahead] == x[i]:
                ahead += 1
            if x[ahead] < x[i]:
                out.append((i + ahead - 1) // 2)
                i = ahead
        i += 1
    return np.array(out, dtype=np.intp)


def _pairs(sides, n: int, min_span: float):
    """Two sides of opposite sign (the picture between them) at least ``min_span`` apart."""
    out = []
    for i, (a, va) in enumerate(sides):
        for b, vb in sides[i + 1:]:
            lo, hi = (a, va), (b, vb)
            if lo[0] > hi[0]:
                lo, hi = hi, lo
            if hi[0] - lo[0] >= min_span and lo[1] * hi[1] < 0:
                out.append((lo[0], hi[0], min(abs(va), abs(vb))))
    return out


def picture_areas(scan: Scan, camera: Camera, params: FrameParams = PARAMS,
                  overview: np.ndarray | None = None) -> list[PictureArea]:
    """Hypotheses of the picture area from its border, strongest first.

    Each is a pair of opposite column sides and a pair of opposite row sides whose
    separations have the format's aspect (or its turn's), at least
    :attr:`FrameParams.min_span_fraction` of the scan's shorter side apart.
    ``overview``: the scan's overview at ``scan.level_for(params.overview_side_px)``, when
    the caller has it already.
    """
    level = scan.level_for(params.overview_side_px)
    k = 2 ** level
    ov = overview if overview is not None else \
        scan.overview(level, band_rows=max(k, 512)) if level else scan.read_window(0, 0, *scan.shape)
    ov = np.nan_to_num(ov, nan=float(np.nanmedian(ov)))
    g = ndimage.gaussian_filter(ov, 1.0)
    gx, gy = ndimage.sobel(g, axis=1), ndimage.sobel(g, axis=0)
    norm = float(np.median(np.abs(gx)) + np.median(np.abs(gy))) + 1e-9
    min_span = params.min_span_fraction * min(ov.shape)
    col_profile, row_profile = gx.mean(axis=0), gy.mean(axis=1)
    col_sides, row_sides = _sides(col_profile / norm, params), _sides(row_profile / norm, params)
    col_pairs = _pairs(col_sides, ov.shape[1], min_span)
    row_pairs = _pairs(row_sides, ov.shape[0], min_span)
    fmt = np.asarray(camera.format_mm, float)
    areas = []
    for c0, c1, sc in col_pairs:
        for r0, r1, sr in row_pairs:
            aspect = (c1 - c0) / (r1 - r0)
            for fx, fy in {(fmt[0], fmt[1]), (fmt[1], fmt[0])}:
                if abs(aspect / (fx / fy) - 1.0) <= params.aspect_tolerance:
                    # overview index i covers full-res [i k, (i + 1) k): an edge between i and i+1.
                    centre = (0.5 * (c0 + c1 + 1) * k - 0.5, 0.5 * (r0 + r1 + 1) * k - 0.5)
                    support = _area_support(gx, gy, col_profile, row_profile, (c0, c1), (r0, r1), norm)
                    areas.append((PictureArea(centre, ((c1 - c0) * k / fx, (r1 - r0) * k / fy), min(sc, sr),
                                              support), (c0, c1), (r0, r1)))
    from .cut import cut_areas    # 18k: a scan cut through the picture (one side off its edge)
    cut = [(PictureArea(c, px, st, _area_support(gx, gy, col_profile, row_profile, cols, rows, norm)), cols, rows)
           for c, px, st, cols, rows in cut_areas(col_sides, row_sides, ov.shape, fmt, k, min_span)]
    areas.sort(key=lambda a: -a[0].strength)
    cut.sort(key=lambda a: -a[0].strength)
    # One per place and scale; first those whose column and row sides are both new: a print on
    # a wider scanner bed has its own edges against the bed as the strongest pair on both axes,
    # and each of them with every other pair would outrank the picture's own sides. Areas of
    # three sides (a cut scan) after every area of four.
    out: list[PictureArea] = []
    used: set = set()
    for first, group in ((True, areas), (False, areas), (False, cut)):
        for a, cols, rows in group:
            if first and (("c", cols) in used or ("r", rows) in used) or any(a is b for b in out):
                continue
            if all(abs(a.px_per_mm[0] / b.px_per_mm[0] - 1) > 0.01 or
                   math.dist(a.centre_px, b.centre_px) > 2 * a.px_per_mm[0] for b in out):
                out.append(a)
                used |= {("c", cols), ("r", rows)}
    return out[:params.max_areas]


def _area_support(gx, gy, col_profile, row_profile, cols, rows, norm: float) -> float:
    """The mean :func:`_support` of an area's sides that lie on the overview (all four on a
    whole frame; three on a scan cut through the picture, :mod:`.cut`), each along its part
    on the overview."""
    (c0, c1), (r0, r1) = cols, rows
    h, w = gx.shape
    rlo, rhi, clo, chi = max(r0, 0), min(r1, h - 1), max(c0, 0), min(c1, w - 1)
    vals = [_support(gx, col_profile, c, rlo, rhi, norm) for c in (c0, c1) if 0 <= c < w] + \
           [_support(gy.T, row_profile, r, clo, chi, norm) for r in (r0, r1) if 0 <= r < h]
    return float(np.mean(vals)) if vals else 0.0


def _support(g: np.ndarray, profile: np.ndarray, at: int, lo: int, hi: int, norm: float) -> float:
    """The share of a side's length (``g``'s rows ``lo..hi`` at column ``at``, +-1 for the
    edge's place between two pixels) whose gradient has the side's sign (``profile[at]``'s) and
    exceeds ``norm``: a border runs along the whole side, a scene edge that peaks the
    projection (a field's side, a road) along a part of it."""
    sign = 1.0 if profile[at] > 0 else -1.0
    v = (sign * g[lo:hi + 1, max(at - 1, 0):at + 2]).max(axis=1)
    return float((v > norm).mean()) if v.size else 0.0


def border_is_real(area: PictureArea, params: FrameParams = PARAMS) -> bool:
    """Whether ``area``'s sides are a border (:attr:`FrameParams.min_border_support`), not
    scene edges that happen to peak the projections."""
    return area.support >= params.min_border_support


# ------------------------------------------------------------------ symmetry
def fill_nan_median(win: np.ndarray) -> np.ndarray:
    """``win`` with its NaN (outside the scan) set to its median (0 when all are NaN); the
    median is taken only where there are NaN (it is much of a small window's cost)."""
    bad = ~np.isfinite(win)
    if not bad.any():
        return win
    return np.where(bad, np.nanmedian(win) if not bad.all() else 0.0, win).astype(win.dtype)


@functools.lru_cache(maxsize=64)
def _half_disc(radius: float) -> np.ndarray:
    """Offsets ``(dr, dc)`` of the half disc (one of each pair of opposite offsets); cached,
    read-only."""
    R = int(math.floor(radius))
    dr, dc = np.mgrid[-R:R + 1, -R:R + 1]
    keep = (dc ** 2 + dr ** 2 <= radius ** 2) & ((dr > 0) | ((dr == 0) & (dc > 0)))
    out = np.column_stack([dr[keep], dc[keep]])
    out.flags.writeable = False
    return out


def symmetry_map(img: np.ndarray, radius_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Correlation of the disc about every pixel with its point reflection, and its energy.

    Returns ``(corr, energy)``: ``corr`` in [-1, 1] (1 for a point-symmetric
    pattern, about 0 for noise, negative across an edge), ``energy`` the disc's
    variance (DN^2). NaN within ``radius_px`` of the window's border.
    """
    return symmetry_maps(img, [radius_px])[0]


def symmetry_maps(img: np.ndarray, radii_px) -> list[tuple[np.ndarray, np.ndarray]]:
    """:func:`symmetry_map` for several radii in one pass (NaN within the largest radius of
    the border for all of them): the discs are nested, so the products of the smaller ones
    are summed on the way to the larger; a disc's mean and energy are disc filters of the
    window and its square."""
    radii = [float(r) for r in radii_px]
    R = int(math.floor(max(radii)))
    H, W = img.shape
    h, w = H - 2 * R, W - 2 * R
    if h <= 0 or w <= 0:
        return [(np.full(img.shape, np.nan), np.zeros(img.shape)) for _ in radii]
    x = img.astype(np.float64)
    d = _half_disc(max(radii))
    dist = np.hypot(d[:, 0], d[:, 1])
    order = np.argsort(dist, kind="stable")
    d, dist = d[order], dist[order]
    s_ab = np.zeros((h, w))
    tmp = np.empty((h, w))
    done = 0
    out = {}
    for radius in sorted(set(radii)):
        upto = int(np.searchsorted(dist, radius, side="right"))
        for dr, dc in d[done:upto]:
            np.multiply(x[R + dr:R + dr + h, R + dc:R + dc + w], x[R - dr:R - dr + h, R - dc:R - dc + w], out=tmp)
            s_ab += tmp
        done = upto
        # the half disc and its reflection are the whole disc less its centre
        rr = int(math.floor(radius))
        yy, xx = np.mgrid[-rr:rr + 1, -rr:rr + 1]
        kernel = (xx ** 2 + yy ** 2 <= radius ** 2).astype(np.float64)
        kernel[rr, rr] = 0.0
        n = upto
        s_a = cv2.filter2D(x, cv2.CV_64F, kernel, borderType=cv2.BORDER_REFLECT)[R:R + h, R:R + w]
        s_aa = cv2.filter2D(x * x, cv2.CV_64F, kernel, borderType=cv2.BORDER_REFLECT)[R:R + h, R:R + w]
        mu = 0.5 * s_a / n
        var = np.maximum(0.5 * s_aa / n - mu * mu, 0.0)
        cov = s_ab / n - mu * mu
        corr = np.full(img.shape, np.nan)
        energy = np.zeros(img.shape)
        corr[R:R + h, R:R + w] = cov / np.maximum(var, 1e-12)
        energy[R:R + h, R:R + w] = var
        out[radius] = (corr, energy)
    return [out[r] for r in radii]


def _noise_var(img: np.ndarray) -> float:
    """Pixel noise variance from neighbour differences (robust: the median absolute value)."""
    dx = np.diff(img, axis=1).ravel()
    mad = float(np.median(np.abs(dx - np.median(dx))))
    return max((1.4826 * mad) ** 2 / 2.0, 1e-6)


def _reduce(win: np.ndarray, k: int) -> np.ndarray:
    if k == 1:
        return win
    h, w = (win.shape[0] // k) * k, (win.shape[1] // k) * k
    return win[:h, :w].reshape(h // k, k, w // k, k).mean(axis=(1, 3))


def _flattened(win: np.ndarray, px_per_mm: float, params: FrameParams) -> np.ndarray:
    """The window less its shading broader than :attr:`FrameParams.background_mm`: a print's
    uneven tone and the dark rounded corner a mark sits in are not point-symmetric about the
    mark and would hide a faint one; a mark's strokes and dots are narrower."""
    if params.background_mm <= 0:
        return win
    return win - ndimage.gaussian_filter(win, params.background_mm * px_per_mm)


def window_candidates(scan: Scan, at_px: np.ndarray, px_per_mm: float,
                      params: FrameParams = PARAMS) -> list[Candidate]:
    """Point-symmetric spots in the window about ``at_px`` (full-res ``(col, row)``), best first."""
    level = max(0, int(math.floor(math.log2(max(px_per_mm / params.search_px_per_mm, 1.0)))))
    k = 2 ** level
    half = int(math.ceil(params.window_mm * px_per_mm / k)) * k
    c0, r0 = int(round(at_px[0])) - half, int(round(at_px[1])) - half
    win = scan.read_window(r0, c0, 2 * half + k, 2 * half + k)
    if not np.isfinite(win).any():
        return []
    win = _reduce(fill_nan_median(win), k)
    noise = _noise_var(win)
    win = _flattened(win, px_per_mm / k, params)
    # A slight blur: a small mark off the pixel grid, and JPEG noise, spoil the symmetry less.
    win = ndimage.gaussian_filter(win, params.blur_px)
    noise /= 4.0 * math.pi * params.blur_px ** 2
    # A mark on its own surround is point-symmetric at every radius up to the surround's
    # size; a blob of the scene only at its own (its neighbourhood is not): the score is
    # the least symmetry over the radii, and the smallest disc must stand out of the noise.
    radii = [max(2.0, r_mm * px_per_mm / k) for r_mm in params.radii_mm]
    score = None
    for i, (corr, energy) in enumerate(symmetry_maps(win, radii)):
        corr = np.nan_to_num(corr, nan=-1.0)
        if i == 0:
            corr = np.where(energy >= params.min_snr * noise, corr, -1.0)
        score = corr if score is None else np.minimum(score, corr)
    peaks = peak_local_max(score, min_distance=max(1, int(radii[0] // 2)), threshold_abs=params.min_symmetry,
                           num_peaks=params.candidates_per_mark, exclude_border=False)
    found = []
    for r, c in peaks:
        extent = _symmetric_extent(win, int(r), int(c), px_per_mm / k, params)
        found.append(Candidate(c0 + (c + 0.5) * k - 0.5, r0 + (r + 0.5) * k - 0.5, float(score[r, c]),
                               radii[-1] * k, extent))
    # One candidate per mark: of two within a mark's size, the one symmetric over the larger
    # disc is the centre (where a ring meets an arm is symmetric too, over a small disc only).
    found.sort(key=lambda q: (-q.extent_mm, -q.symmetry))
    out: list[Candidate] = []
    for q in found:
        if all(math.hypot(q.col_px - o.col_px, q.row_px - o.row_px) > params.alike_mm * px_per_mm for o in out):
            out.append(q)
    out.sort(key=lambda q: -q.symmetry)
    return out[:params.candidates_per_mark]


def _point_symmetry(img: np.ndarray, r: int, c: int, radius: float) -> float:
    """Correlation of the disc about pixel ``(r, c)`` with its point reflection (NaN off the window)."""
    d = _half_disc(radius)
    R = int(math.floor(radius))
    if r - R < 0 or c - R < 0 or r + R >= img.shape[0] or c + R >= img.shape[1]:
        return float("nan")
    a = img[r + d[:, 0], c + d[:, 1]].astype(np.float64)
    b = img[r - d[:, 0], c - d[:, 1]].astype(np.float64)
    mu = 0.5 * (a.mean() + b.mean())
    var = 0.5 * (((a - mu) ** 2).mean() + ((b - mu) ** 2).mean())
    return float(((a - mu) * (b - mu)).mean() / max(var, 1e-12))


def _symmetric_extent(img: np.ndarray, r: int, c: int, px_per_mm: float, params: FrameParams) -> float:
    """The largest radius (mm, of :attr:`FrameParams.extent_radii_mm`) up to which the disc
    about ``(r, c)`` stays point-symmetric; the search radii's largest at least."""
    extent = params.radii_mm[-1]
    for r_mm in params.extent_radii_mm:
        if not _point_symmetry(img, r, c, r_mm * px_per_mm) >= params.min_symmetry:
            break
        extent = r_mm
    return extent


# ------------------------------------------------------------------ choosing
def _affine(px: np.ndarray, mm: np.ndarray) -> np.ndarray:
    A = np.column_stack([px, np.ones(len(px))])
    coef, *_ = np.linalg.lstsq(A, mm, rcond=None)
    return coef


def _misfits_mm(px: np.ndarray, mm: np.ndarray) -> np.ndarray:
    """Leave-one-out misfit of each point (mm) under an affine of the others (needs >= 4)."""
    out = np.zeros(len(px))
    for i in range(len(px)):
        rest = np.arange(len(px)) != i
        coef = _affine(px[rest], mm[rest])
        out[i] = float(np.hypot(*(np.append(px[i], 1.0) @ coef - mm[i])))
    return out


def _consistent(px: np.ndarray, mm: np.ndarray, area: PictureArea, params: FrameParams) -> bool:
    """Whether marks at ``px`` are the certificate's ``mm`` seen in ``area``: an affine of them
    has the area's scale, little anisotropy and rotation, no mirror, and small residuals."""
    A = np.column_stack([mm, np.ones(len(mm))])
    coef, *_ = np.linalg.lstsq(A, px, rcond=None)
    L = coef[:2].T @ np.diag([1.0, -1.0])          # mm (y up) -> px (rows down), unmirrored
    if np.linalg.det(L) <= 0:
        return False
    sv = np.linalg.svd(L, compute_uv=False)
    s = 0.5 * sum(area.px_per_mm)
    if abs(sv.mean() / s - 1) > params.scale_tolerance or sv[0] / sv[1] - 1 > params.max_anisotropy:
        return False
    if abs(math.degrees(math.atan2(L[1, 0] - L[0, 1], L[0, 0] + L[1, 1]))) > params.max_rotation_deg:
        return False
    cos_skew = float(L[:, 0] @ L[:, 1]) / float(np.linalg.norm(L[:, 0]) * np.linalg.norm(L[:, 1]))
    if abs(90.0 - math.degrees(math.acos(max(-1.0, min(1.0, cos_skew))))) > params.max_skew_deg:
        return False
    if len(px) > 3:
        res = np.hypot(*(A @ coef - px).T)
        if res.max() > max(params.max_misfit_px, params.max_misfit_mm * s):
            return False
    return True


def misfit_sets(px_of: list, mm: np.ndarray, area: PictureArea, params: FrameParams = PARAMS) -> np.ndarray:
    """Every choice of one candidate per mark that :func:`_consistent` could accept by its
    residuals: rows of candidate indices (``px_of[i]`` holds mark ``i``'s candidates, ``(m_i, 2)``
    px, at the certificate's ``mm[i]``), in ``itertools.product`` order.

    With 4 or more marks every residual under their affine is at most ``R`` (the misfit bound of
    :func:`_consistent`). The affine through three of them differs from theirs by an affine that
    moves those three by at most ``R``, so it moves any other mark, at barycentric coordinates
    ``lam`` of the three, by at most ``R * sum(|lam|)``: every other mark lies within
    ``R * (1 + sum(|lam|))`` of where the three put it. That necessary test, per choice of the
    three (the layout's largest triangle), leaves few sets where the candidates are scattered.
    """
    n = len(mm)
    everything = lambda: np.array(list(itertools.product(*[range(len(p)) for p in px_of])),
                                  dtype=np.intp).reshape(-1, n)
    if n < 4:
        return everything()
    def tri(t):                                         # twice the triangle's area (mm^2)
        (x1, y1), (x2, y2), (x3, y3) = mm[t[0]], mm[t[1]], mm[t[2]]
        return abs((x2 - x1) * (y3 - y1) - (x3 - x1) * (y2 - y1))
    base = max(itertools.combinations(range(n), 3), key=tri)
    span = max(float(np.ptp(mm[:, 0])), float(np.ptp(mm[:, 1])), 1e-9)
    if tri(base) <= 1e-6 * span ** 2:                   # a (nearly) collinear layout: no bound
        return everything()
    rest = [i for i in range(n) if i not in base]
    B = np.column_stack([mm[list(base)], np.ones(3)])
    lam = np.linalg.solve(B.T, np.column_stack([mm[rest], np.ones(len(rest))]).T).T     # (rest, 3)
    s = 0.5 * sum(area.px_per_mm)
    R = max(params.max_misfit_px, params.max_misfit_mm * s)
    reach = R * (1 + np.abs(lam).sum(axis=1)) * (1 + _SCREEN_SLACK) + _SCREEN_SLACK        # (rest,)
    base_picks = np.array(list(itertools.product(*[range(len(px_of[i])) for i in base])), dtype=np.intp)
    base_px = np.stack([np.asarray(px_of[i], float)[base_picks[:, j]] for j, i in enumerate(base)], axis=1)
    where = np.einsum("rt,btk->brk", lam, base_px)     # (base picks, rest, 2): where the three put the rest
    fits = np.ones(len(base_picks), bool).reshape(-1, *[1] * len(rest))
    for j, i in enumerate(rest):                       # (base picks, rest 1's candidates, rest 2's, ...)
        d = np.asarray(px_of[i], float)[None, :, :] - where[:, [j], :]
        near = np.hypot(d[..., 0], d[..., 1]) <= reach[j]
        fits = fits & near.reshape(len(base_picks), *[len(px_of[i]) if jj == j else 1 for jj in range(len(rest))])
    hit = np.nonzero(fits)
    if not len(hit[0]):
        return np.zeros((0, n), np.intp)
    rows = np.empty((len(hit[0]), n), np.intp)
    rows[:, list(base)] = base_picks[hit[0]]
    for j, i in enumerate(rest):
        rows[:, i] = hit[1 + j]
    radix = np.ravel_multi_index(rows.T, [len(p) for p in px_of])
    return rows[np.argsort(radix, kind="stable")]


_SCREEN_SLACK = 1e-6   # the screen's margin on every bound: far above lstsq's rounding, far below any bound


def consistent_screen(px: np.ndarray, mm: np.ndarray, area: PictureArea, params: FrameParams = PARAMS) -> np.ndarray:
    """A necessary test of :func:`_consistent` for many sets of one layout at once.

    ``px`` holds ``(sets, n, 2)`` marks at the certificate's ``mm`` ``(n, 2)``. Returns a
    boolean per set; False only where :func:`_consistent` surely refuses it (every bound
    loosened by :data:`_SCREEN_SLACK`), so a set it passes is checked by :func:`_consistent`
    itself. The mm side is the same for every set, so the affines of all of them are one
    product with the pseudo-inverse of the layout; the 2 x 2 singular values, rotation and
    skew are closed forms.
    """
    px = np.asarray(px, float)
    A = np.column_stack([mm, np.ones(len(mm))])
    sv_A = np.linalg.svd(A, compute_uv=False)
    if len(mm) < 3 or sv_A[-1] <= 1e-6 * sv_A[0]:       # (nearly) collinear: lstsq's own rank rule decides
        return np.ones(len(px), bool)
    coef = np.einsum("ij,sjk->sik", np.linalg.pinv(A), px)       # (sets, 3, 2): mm -> px
    # L = coef[:2].T @ diag(1, -1): mm (y up) -> px (rows down), unmirrored
    p, q, r, t = coef[:, 0, 0], -coef[:, 1, 0], coef[:, 0, 1], -coef[:, 1, 1]
    s = 0.5 * sum(area.px_per_mm)
    eps = _SCREEN_SLACK
    det = p * t - q * r
    ok = ~(det <= -eps * s * s)                  # NaN never refuses: _consistent decides
    s_sum, s_dif = np.hypot(p + t, r - q), np.hypot(p - t, r + q)          # sv0 + sv1, sv0 - sv1
    sv0, sv1 = 0.5 * (s_sum + s_dif), 0.5 * (s_sum - s_dif)
    with np.errstate(divide="ignore", invalid="ignore"):
        ok &= ~(np.abs(0.5 * s_sum / s - 1) > params.scale_tolerance + eps)
        ok &= ~(sv0 / sv1 - 1 > params.max_anisotropy + eps)
        ok &= ~(np.abs(np.degrees(np.arctan2(r - q, p + t))) > params.max_rotation_deg + eps)
        cos_skew = (p * q + r * t) / (np.hypot(p, r) * np.hypot(q, t))
        skew = np.abs(90.0 - np.degrees(np.arccos(np.clip(cos_skew, -1.0, 1.0))))
        ok &= ~(skew > params.max_skew_deg + eps)
    if len(mm) > 3:
        res = np.hypot(*np.moveaxis(np.einsum("ij,sjk->sik", A, coef) - px, -1, 0)).max(axis=1)
        ok &= ~(res > max(params.max_misfit_px, params.max_misfit_mm * s) * (1 + eps) + eps)
    return ok


def _alike(scan: Scan, cands: dict, px_per_mm: float, params: FrameParams) -> dict:
    """How much each candidate's window looks like each other's (best over the 8 turns and
    mirrorings): ``{(id, j, id2, j2): corr}``. The marks of one camera are copies of a design."""
    flat = [(k, j, q) for k, qs in cands.items() for j, q in enumerate(qs)]
    if len(flat) < 2:
        return {}
    k_lvl = 2 ** max(0, int(math.floor(math.log2(max(px_per_mm / params.search_px_per_mm, 1.0)))))
    half = int(math.ceil(params.alike_mm * px_per_mm / k_lvl))
    wins = []
    for _, _, q in flat:
        w = scan.read_window(int(round(q.row_px)) - half * k_lvl, int(round(q.col_px)) - half * k_lvl,
                             (2 * half + 1) * k_lvl, (2 * half + 1) * k_lvl)
        w = _reduce(fill_nan_median(w), k_lvl)
        wins.append(_flattened(w, px_per_mm / k_lvl, params)[:2 * half + 1, :2 * half + 1])
    corr = dihedral_correlation(wins)
    return {(a[0], a[1], b[0], b[1]): float(corr[i, j]) for i, a in enumerate(flat)
            for j, b in enumerate(flat) if a[0] != b[0]}


def _pair_fits(q1: Candidate, q2: Candidate, d_mm: np.ndarray, area: PictureArea, params: FrameParams) -> bool:
    """Two candidates as far apart, and in the direction, the area's scale puts the two marks."""
    want = np.array([area.px_per_mm[0] * d_mm[0], -area.px_per_mm[1] * d_mm[1]])
    got = np.array([q2.col_px - q1.col_px, q2.row_px - q1.row_px])
    n = float(np.hypot(*want))
    slack = (params.scale_tolerance + params.max_anisotropy) * n + params.max_misfit_mm * n / np.hypot(*d_mm)
    cross = float(want[0] * got[1] - want[1] * got[0])
    turn = math.asin(max(-1.0, min(1.0, cross / max(n * np.hypot(*got), 1e-9))))
    return abs(np.hypot(*got) - n) <= slack and abs(math.degrees(turn)) <= params.max_rotation_deg


def _choose(cands: dict, mm_of: dict, area: PictureArea, alike: dict, params: FrameParams,
            skew_rad: float = 0.0) -> dict:
    """One candidate (or none) per mark: the most marks that are consistent, then the ones that
    look most alike (a camera's marks are copies of one design, scene spots are not).

    ``skew_rad``: the print's angle askew (:func:`.skew.split_turn`); the consistency is judged
    in the film's own frame (:func:`.skew.upright`), where paper stretched along the print's
    axes stays square (seen from the turned layout it is a shear: 0cec8b13 5 degrees askew,
    0.53 degrees off square, 0.5 allowed).

    A depth-first search over the marks, pruned by pairs: every two candidates chosen must
    look alike (:attr:`FrameParams.min_alike`) and lie as the area's scale puts their marks.
    """
    ids = list(cands)
    n_min = max(3, math.ceil(params.min_marks_fraction * len(ids)))
    best: dict = {}
    best_key = (0, -2.0)

    def ok(k, j, k2, j2):
        return alike[(k, j, k2, j2)] >= params.min_alike and _pair_fits(
            cands[k][j], cands[k2][j2], np.asarray(mm_of[k2]) - np.asarray(mm_of[k]), area, params)

    def search(i, use):
        nonlocal best, best_key
        if len(use) + (len(ids) - i) < max(n_min, best_key[0]):
            return
        if i == len(ids):
            pairs = [alike[(a[0], a[1], b[0], b[1])] for a, b in itertools.combinations(use, 2)]
            key = (len(use), float(np.mean(pairs)))
            if key <= best_key:
                return
            px = np.array([[cands[k][j].col_px, cands[k][j].row_px] for k, j in use])
            if _consistent(*upright(px, np.array([mm_of[k] for k, _ in use]), skew_rad), area, params):
                best, best_key = {k: cands[k][j] for k, j in use}, key
            return
        k = ids[i]
        for j in range(len(cands[k])):
            if all(ok(k2, j2, k, j) for k2, j2 in use):
                search(i + 1, use + [(k, j)])
        search(i + 1, use)

    search(0, [])
    return best


# ------------------------------------------------------------------ marks
_TURNS = [np.array([[1, 0], [0, 1]]), np.array([[0, -1], [1, 0]]),
          np.array([[-1, 0], [0, -1]]), np.array([[0, 1], [-1, 0]])]


def _turns(camera: Camera) -> list[tuple[str, np.ndarray]]:
    """The turns of the layout that put the marks elsewhere (a symmetric layout: nominal only)."""
    mm = np.asarray(camera.fiducials_mm, float)
    # A turn of the photo's mm frame (y up) by +90 degrees is the film turned counter-clockwise.
    names = ["nominal", "turned 90 degrees counter-clockwise", "turned 180 degrees",
             "turned 90 degrees clockwise"]
    out, seen = [], []
    for name, T in zip(names, _TURNS):
        pts = mm @ T.T
        key = sorted(map(tuple, np.round(pts, 1)))
        if key not in seen:
            seen.append(key)
            out.append((name, T))
    return out


def marks_in_frame(scan: Scan, camera: Camera, area: PictureArea, turn: np.ndarray,
                   params: FrameParams = PARAMS) -> tuple[list[FiducialMark], dict]:
    """The marks of ``camera`` about their places predicted by ``area`` (layout turned by ``turn``).

    Returns the marks (certificate order; missing ones with the reason) and the
    predicted positions ``{id: (col, row)}``. An area whose border is not real
    (:func:`border_is_real`: scene edges) gives every mark missing without a search: no mark
    is where its sides put them (issue 18m: 2.8 s of the 11,500 px scan's stage 1).
    """
    mm = np.asarray(camera.fiducials_mm, float) @ turn.T
    sx, sy = area.px_per_mm
    s = 0.5 * (sx + sy)
    predicted = {k: np.array([area.centre_px[0] + sx * x, area.centre_px[1] - sy * y])
                 for k, (x, y) in zip(camera.fiducial_ids, mm)}
    if not border_is_real(area, params):
        why = f"the picture area's border is not real (support {area.support:.2f}): not searched"
        return ([FiducialMark(k, float("nan"), float("nan"), "missing", reason=why) for k in camera.fiducial_ids],
                {k: tuple(v) for k, v in predicted.items()})
    cands = {k: window_candidates(scan, predicted[k], s, params) for k in camera.fiducial_ids}
    mm_of = dict(zip(camera.fiducial_ids, mm))
    chosen = _choose(cands, mm_of, area, _alike(scan, cands, s, params), params, split_turn(turn)[1])
    marks = []
    for k in camera.fiducial_ids:
        q = chosen.get(k)
        if q is None:
            why = ("nothing point-symmetric in its window" if not cands[k] else
                   "nothing point-symmetric in its window fits the other marks")
            marks.append(FiducialMark(k, float("nan"), float("nan"), "missing",
                                      reason=f"{why} (covered, damaged, or cut off by the scan's edge)"))
            continue
        marks.append(_refined(scan, k, q))
    return marks, {k: tuple(v) for k, v in predicted.items()}


def _refined(scan: Scan, fid: str, q: Candidate) -> FiducialMark:
    """Centre a candidate at full resolution by its point symmetry."""
    r = q.radius_px
    half = int(math.ceil(r)) + 4
    c0, r0 = int(round(q.col_px)) - half, int(round(q.row_px)) - half
    win = scan.read_window(r0, c0, 2 * half + 1, 2 * half + 1)
    try:
        loc = refine_point_symmetry(win, (q.col_px - c0, q.row_px - r0), r)
    except MarkFitError as exc:
        return FiducialMark(fid, float("nan"), float("nan"), "missing", reason=f"its centre: {exc}")
    if math.hypot(loc.col_px - (q.col_px - c0), loc.row_px - (q.row_px - r0)) > 0.5 * r:
        return FiducialMark(fid, float("nan"), float("nan"), "missing",
                            reason="its centre moved off the point-symmetric spot")
    return FiducialMark(fid, c0 + loc.col_px, r0 + loc.row_px, "ok", score=loc.score, contrast=loc.contrast,
                        sigma_px=loc.sigma_px)
