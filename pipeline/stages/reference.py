"""Ground control from a modern orthophoto and DEM (after the relative strip).

Most archives have no ground control; what users have is a modern orthophoto
and a DEM of the same ground. This stage finds control points on them for a
strip (later a block) already adjusted in a local datum:

1. **Rectified scans.** Every scan is resampled into the strip's local datum
   through its own tie points (scan pixel -> local ``X, Y``, linear between the
   tie points' Delaunay triangles, so the relief is followed).
2. **A consensus over the whole strip.** SIFT features of those rectified scans
   and of the orthophoto, both on a representation that survives decades
   (:func:`structure`: the gradient magnitude of the locally normalised image,
   the same where a field's brightness was inverted or the tone curve differs),
   matched with Lowe's ratio test; the matches of *all* scans are pooled and one
   2D similarity (local datum -> reference CRS) is found by RANSAC. A reference
   of another area, one that misses the strip, or too little unchanged ground
   give too few inliers, or inliers from too few scans: a named failure
   (:class:`ReferenceError`), never a transformation.
3. **Control points.** At tie points spread over every scan, a window of the
   scan is rectified into the orthophoto's grid (through the similarity and the
   tie points) and found in the orthophoto by the normalised correlation of the
   same representation; each scan that sees the point measures it once, the
   mean is its ``X, Y``.
4. **Verification and outliers.** The measured points against the similarity of
   the strip: residuals beyond 3.5 robust standard deviations (and beyond two
   cells) are outliers, named with their residual, and left out.
5. **Heights and precision.** ``Z`` from the DEM (bilinear); the standard error of
   ``X, Y`` from the match: the scatter of the scans' measurements of the same
   points (pooled) over the number of scans, plus what every scan's measurement
   of a point shares (the same ground under them, the same change on the
   reference), from the differences of neighbouring points' residuals
   (:func:`_neighbour_sigma`); plus the orthophoto's stated accuracy where it
   states one (none is assumed, with a note, where it does not); of ``Z`` from
   the DEM's stated accuracy (1 m where none is stated) and the slope times the
   ``X, Y`` error.

Everything runs on the CPU with OpenCV (SIFT, RANSAC with a fixed seed,
``matchTemplate``): the same results on every machine, nothing downloaded.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from pipeline.matching import nearest_two_l2
from pipeline.types import ControlPoint, GeoRaster, Observations

__all__ = ["ReferenceError", "AutoControl", "ScanImage", "structure", "find_control", "locate",
           "overview_factor",
           "MIN_INLIERS", "MIN_SCANS", "WHOLE_MAX_CELLS"]

MIN_INLIERS = 40
"""Fewest consensus matches (all scans together) taken as a verified registration."""
MIN_SCANS = 2
"""Fewest scans that must each give at least :data:`MIN_SCAN_INLIERS` consensus matches."""
MIN_SCAN_INLIERS = 8
MIN_CONTROL = 6
"""Fewest verified control points for an absolute result."""
DEFAULT_DEM_SIGMA_M = 1.0
"""Height error assumed for a DEM that states no accuracy (a note says so)."""


class ReferenceError(ValueError):
    """The reference cannot give control for this strip (the reason is the message)."""


@dataclass(frozen=True)
class ScanImage:
    """One scan as the stage sees it: grey ``image`` (an overview) and the factor
    ``scale`` from scan pixels to its pixels (``0.5 ** level``)."""

    name: str
    image: np.ndarray
    scale: float = 1.0


@dataclass(frozen=True)
class AutoControl:
    """The control points found on a reference, and how they were verified."""

    points: tuple[ControlPoint, ...]          # role 'control', with sigma_m, sigma_z_m, source
    outliers: tuple[dict, ...]                # {'id', 'dX', 'dY', 'reason'}
    crs: str
    source: str                               # the orthophoto and DEM
    similarity: dict                          # local -> reference: scale, rotation_rad, shift, rms_m
    figures: dict = field(default_factory=dict)
    notes: tuple[str, ...] = ()


def structure(image: np.ndarray, sigma_px: float = 1.0, window_px: float = 8.0) -> np.ndarray:
    """The image's structure as uint8: the gradient magnitude of the image after a
    local normalisation (mean and contrast over ``window_px``).

    The same for a field whose brightness is inverted (the gradient's sign does not
    count), under another tone curve (the local contrast is divided out) and
    another exposure; what stays is where the edges and the texture are.
    """
    img = image.astype(np.float32)
    if sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), sigma_px)
    mu = cv2.GaussianBlur(img, (0, 0), window_px)
    sd = np.sqrt(np.maximum(cv2.GaussianBlur((img - mu) ** 2, (0, 0), window_px), 1e-6))
    n = (img - mu) / (sd + 0.05 * float(np.median(sd)) + 1e-6)
    gx = cv2.Sobel(n, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(n, cv2.CV_32F, 0, 1, ksize=3)
    g = np.sqrt(gx * gx + gy * gy)
    hi = float(np.percentile(g, 99.5)) or 1.0
    return np.clip(g * (255.0 / hi), 0, 255).astype(np.uint8)


# ------------------------------------------------------------------ one scan's mapping
@dataclass
class _Scan:
    name: str
    image: np.ndarray            # grey float32 overview
    scale: float                 # overview px per scan px
    ids: np.ndarray              # tie points in this scan
    px: np.ndarray               # (n, 2) their overview px
    local: np.ndarray            # (n, 2) their local X, Y
    to_px: object = None         # local X, Y -> overview px (linear on the Delaunay triangles)


def _scans(scans: list[ScanImage], obs: Observations, point_id, XY_local, exclude=frozenset()) -> list[_Scan]:
    from scipy.interpolate import LinearNDInterpolator

    where = {p: i for i, p in enumerate(np.asarray(point_id).astype(str))}
    pid = np.asarray(obs.point_id).astype(str)
    out = []
    for s in scans:
        k = obs.images.index(s.name)
        rows = np.flatnonzero((obs.image_index == k) & np.array([p in where for p in pid]))
        rows = rows[[not p.startswith(("nadir:", "pp:")) and p not in exclude for p in pid[rows]]]
        if len(rows) < 10:
            continue
        ids = pid[rows]
        local = np.asarray(XY_local, float)[[where[p] for p in ids]]
        px = obs.px[rows] * s.scale
        sc = _Scan(s.name, s.image.astype(np.float32), s.scale, ids, px, local)
        sc.to_px = LinearNDInterpolator(_triangulation(local), px)
        out.append(sc)
    return out


def _triangulation(xy: np.ndarray):
    """The Delaunay triangulation of ``xy`` with its barycentric transforms computed
    here, in one vectorised step: scipy computes them lazily with one LAPACK call per
    triangle, which took 0.8-8 s per scan where BLAS threads contended on a loaded
    machine (0.02-0.04 s on one thread)."""
    from scipy.spatial import Delaunay

    tri = Delaunay(xy)
    if hasattr(tri, "_transform"):
        v = xy[tri.simplices]                               # (n, 3, 2)
        T = np.stack([v[:, 0] - v[:, 2], v[:, 1] - v[:, 2]], axis=2)   # columns: the edges to vertex 2
        det = T[:, 0, 0] * T[:, 1, 1] - T[:, 0, 1] * T[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.stack([np.stack([T[:, 1, 1], -T[:, 0, 1]], 1), np.stack([-T[:, 1, 0], T[:, 0, 0]], 1)], 1) \
                / det[:, None, None]
        inv[~np.isfinite(inv).all(axis=(1, 2))] = np.nan     # degenerate triangles, as scipy marks them
        tri._transform = np.concatenate([inv, v[:, 2][:, None, :]], axis=1)
    return tri


def _units_per_px(sc: _Scan) -> float:
    """Local datum units per overview pixel (median over neighbouring tie points)."""
    rng = np.random.default_rng(0)
    i = rng.integers(0, len(sc.ids), 2000)
    j = rng.integers(0, len(sc.ids), 2000)
    dp = np.hypot(*(sc.px[i] - sc.px[j]).T)
    ok = dp > 20
    return float(np.median(np.hypot(*(sc.local[i] - sc.local[j]).T)[ok] / dp[ok]))


def _rectify(sc: _Scan, Xl: np.ndarray, Yl: np.ndarray, blur_px: float = 0.0, image=None) -> np.ndarray:
    """The scan sampled at the local ``X, Y`` grids ``Xl, Yl`` (NaN outside its tie
    points' hull); the mapping is evaluated on every 8th node and interpolated."""
    h, w = Xl.shape
    cn = np.unique(np.r_[np.arange(0, w, 8), w - 1])
    rn = np.unique(np.r_[np.arange(0, h, 8), h - 1])
    xs, ys = Xl[np.ix_(rn, cn)], Yl[np.ix_(rn, cn)]
    p = sc.to_px(np.column_stack([xs.ravel(), ys.ravel()])).astype(np.float32).reshape(xs.shape + (2,))
    mx, my = np.meshgrid(np.interp(np.arange(w), cn, np.arange(len(cn))).astype(np.float32),
                         np.interp(np.arange(h), rn, np.arange(len(rn))).astype(np.float32))
    p = [cv2.remap(np.ascontiguousarray(p[..., c]), mx, my, cv2.INTER_LINEAR,
                   borderMode=cv2.BORDER_REPLICATE) for c in (0, 1)]
    bad = ~(np.isfinite(p[0]) & np.isfinite(p[1]))
    img = image if image is not None else (cv2.GaussianBlur(sc.image, (0, 0), blur_px) if blur_px > 0.3
                                           else sc.image)
    out = cv2.remap(img, np.where(bad, -1e5, p[0]).astype(np.float32), np.where(bad, -1e5, p[1]).astype(np.float32),
                    cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=np.nan)
    out[bad] = np.nan
    return out


# ------------------------------------------------------------------ the consensus
def _features(img: np.ndarray, valid: np.ndarray | None, n: int):
    """SIFT keypoints ``(n, 2)`` and descriptors on :func:`structure` of ``img``."""
    fill = float(np.nanmean(img)) if np.isfinite(img).any() else 0.0
    st = structure(np.nan_to_num(img, nan=fill))
    mask = None
    if valid is not None:
        mask = cv2.erode(valid.astype(np.uint8) * 255, np.ones((9, 9), np.uint8))
    kp, des = cv2.SIFT_create(nfeatures=n).detectAndCompute(st, mask)
    if des is None:
        return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32)
    return np.array([k.pt for k in kp], np.float32), des


def _match(des_a, des_b, ratio: float = 0.8, rows: int = 1024):
    """Nearest neighbours of ``des_a`` in ``des_b`` that pass Lowe's ratio test:
    ``(i, j)`` pairs. The brute-force L2 search as one matrix product per block of
    rows (:func:`pipeline.matching.nearest_two_l2`), about 5x quicker than OpenCV's
    BFMatcher.knnMatch here, with the same neighbours."""
    if len(des_a) < 2 or len(des_b) < 2:
        return np.zeros((0, 2), int)
    first, dist1, dist2 = nearest_two_l2(des_a, des_b, rows)
    ok = np.flatnonzero(dist1 < ratio * dist2)            # float32, as it always was here
    return np.column_stack([ok, first[ok]]).astype(int)


def _similarity_fit(src: np.ndarray, dst: np.ndarray):
    """Least-squares 2D similarity ``dst ~ z src + t`` (complex form): (z, t)."""
    a, b = src[:, 0] + 1j * src[:, 1], dst[:, 0] + 1j * dst[:, 1]
    am, bm = a.mean(), b.mean()
    z = np.vdot(a - am, b - bm) / np.vdot(a - am, a - am)
    return z, bm - z * am


def _apply(z, t, xy):
    w = z * (xy[:, 0] + 1j * xy[:, 1]) + t
    return np.column_stack([w.real, w.imag])


WHOLE_MAX_CELLS = 16_000_000
"""Largest orthophoto (cells) read whole; a larger one is read in two passes: an
overview to find the strip (:func:`locate`), then only the strip's window."""
OVERVIEW_MAX_CELLS = 64_000_000
"""Largest overview of the first pass: its cells are the coarse consensus level
(:data:`CONSENSUS_CELLS_M`'s coarsest) or coarser where the file is larger."""


def overview_factor(rows: int, cols: int, cell_m: float) -> int:
    """The power of two by which the first pass shrinks an orthophoto of
    ``rows x cols`` cells of ``cell_m`` (see :data:`OVERVIEW_MAX_CELLS`)."""
    f = 1
    while cell_m * f * 2 <= CONSENSUS_CELLS_M[1] or rows * cols / (f * f) > OVERVIEW_MAX_CELLS:
        f *= 2
    return f


LOCATE_SIDES_PX = (150, 300, 600)
"""Longer sides of the scans rectified for the overview of a large orthophoto."""
RECTIFIED_SIDE_PX = 600
"""Longer side of a scan rectified for the first, coarse pass of the consensus."""
CONSENSUS_CELLS_M = (3.0, 12.0)
"""The orthophoto's levels tried in the coarse pass: cells of ``cell * 2**k`` in this range."""
FINE_CELL_M = 3.0
"""The cell of the second pass (or the orthophoto's, where coarser): fields, roads and
woods show at it, not the texture that changes first."""


def _rectified(sc: _Scan, cell_local: float):
    """The scan rectified into the local datum at ``cell_local``; SIFT on it: local
    ``X, Y`` of the keypoints and their descriptors."""
    u = _units_per_px(sc)
    lo, hi = sc.local.min(0), sc.local.max(0)
    w, h = int((hi[0] - lo[0]) / cell_local) + 1, int((hi[1] - lo[1]) / cell_local) + 1
    if max(w, h) > 4 * max(sc.image.shape):
        raise ReferenceError(f"{sc.name}: the orthophoto's cells would be {cell_local / u:.3g} of its "
                             "pixels: an implausible scale (a reference of another area?)")
    Xl, Yl = np.meshgrid(lo[0] + cell_local * np.arange(w), hi[1] - cell_local * np.arange(h))
    rect = _rectify(sc, Xl, Yl, blur_px=0.5 * cell_local / u)
    pts, des = _features(rect, np.isfinite(rect), 3000)
    return np.column_stack([lo[0] + cell_local * pts[:, 0], hi[1] - cell_local * pts[:, 1]]), des


def _ortho_level(grey: np.ndarray, f: int, n: int):
    small = cv2.resize(grey, (max(1, grey.shape[1] // f), max(1, grey.shape[0] // f)),
                       interpolation=cv2.INTER_AREA) if f > 1 else grey
    pts, des = _features(small, None, n)
    return pts * f + (f - 1) / 2, des


def _pooled_ransac(rect, o_pts, o_des, ortho: GeoRaster, thr: float, footprints=None):
    """Match every scan's features against the orthophoto's (within the scan's
    predicted footprint, where given), pool, and RANSAC one similarity."""
    src, dst, which = [], [], []
    OX, OY = ortho.to_ground(o_pts[:, 0], o_pts[:, 1])
    for i, (pts, des) in enumerate(rect):
        sel = np.arange(len(o_pts))
        if footprints is not None:
            (x0, x1, y0, y1) = footprints[i]
            sel = np.flatnonzero((OX >= x0) & (OX <= x1) & (OY >= y0) & (OY <= y1))
        m = _match(des, o_des[sel])
        if not len(m):
            continue
        src.append(pts[m[:, 0]])
        dst.append(np.column_stack([OX[sel[m[:, 1]]], OY[sel[m[:, 1]]]]))
        which.append(np.full(len(m), i))
    if not src:
        return None
    src, dst, which = np.vstack(src), np.vstack(dst), np.concatenate(which)
    if len(src) < 3:
        return None
    origin = dst.mean(0)
    cv2.setRNGSeed(0)
    _, inl = cv2.estimateAffinePartial2D(src.astype(np.float64), (dst - origin).astype(np.float64),
                                         method=cv2.RANSAC, ransacReprojThreshold=thr, maxIters=20000,
                                         confidence=0.9999, refineIters=10)
    inl = np.zeros(len(src), bool) if inl is None else inl.ravel().astype(bool)
    return inl, src, dst, which


def _consensus(scans: list[_Scan], grey: np.ndarray, ortho: GeoRaster, figures: dict, notes: list,
               n_ortho: int = 12000, side_px: int = 0):
    """One similarity local -> reference CRS from the pooled SIFT matches of all scans.

    The scans rectified at :data:`RECTIFIED_SIDE_PX` against the orthophoto's levels
    from fine to coarse until one gives a clear consensus; the level with the most
    inliers (each a distinct orthophoto feature: a similarity that squeezes the
    strip onto a few features is no consensus) is verified: enough of them, from
    enough scans, and a plausible scale.
    """
    rect = [_rectified(sc, _units_per_px(sc) * max(1.0, np.ptp(sc.px, 0).max() / (side_px or RECTIFIED_SIDE_PX)))
            for sc in scans]
    levels = [k for k in range(8) if CONSENSUS_CELLS_M[0] <= ortho.cell_m * 2 ** k <= CONSENSUS_CELLS_M[1]]
    if not levels:
        levels = [0] if ortho.cell_m > CONSENSUS_CELLS_M[1] else [int(np.ceil(np.log2(CONSENSUS_CELLS_M[0] / ortho.cell_m)))]
    tried, best = {}, None
    for k in sorted(levels):
        f = 2 ** k
        o_pts, o_des = _ortho_level(grey, f, n_ortho)
        thr = 2.0 * ortho.cell_m * f
        r = _pooled_ransac(rect, o_pts, o_des, ortho, thr)
        n = 0
        if r is not None:
            inl, src, dst, which = r
            n = len(np.unique(np.round(dst[inl] / thr), axis=0)) if inl.any() else 0
        tried[f"{ortho.cell_m * f:g} m"] = {"inliers": int(n), "matches": 0 if r is None else int(len(r[0]))}
        if r is not None and (best is None or n > best[0]):
            best = (n, r, thr, ortho.cell_m * f)
        if n >= 4 * MIN_INLIERS:
            break
    figures["consensus_levels"] = tried
    if best is None:
        raise ReferenceError("no feature of the scans matches the orthophoto (another area, or "
                             "nothing unchanged)")
    n, (inl, src, dst, which), thr, cell_m = best
    per_scan = {scans[k].name: int(np.sum(inl & (which == k))) for k in range(len(scans))}
    figures.update({"matches": int(len(src)), "consensus_inliers": int(n),
                    "consensus_threshold_m": thr, "consensus_cell_m": cell_m,
                    "consensus_per_scan": per_scan})
    good_scans = [nm for nm, c in per_scan.items() if c >= MIN_SCAN_INLIERS]
    if n < MIN_INLIERS or len(good_scans) < min(MIN_SCANS, len(scans)):
        raise ReferenceError(
            f"the orthophoto does not match the strip: {int(n)} of {len(src)} feature matches "
            f"agree on one strip-to-ground similarity (at least {MIN_INLIERS} needed, from at least "
            f"{MIN_SCANS} scans with {MIN_SCAN_INLIERS} each; per scan {per_scan}): another area, a "
            "reference that misses the strip, or too little unchanged ground")
    z, t = _similarity_fit(src[inl], dst[inl])
    px_m = [_units_per_px(sc) * abs(z) for sc in scans]
    if not all(0.02 * ortho.cell_m < p < 50.0 * ortho.cell_m for p in px_m):
        raise ReferenceError(f"the consensus gives the scans a ground pixel of {min(px_m):.3g}-{max(px_m):.3g} m "
                             f"on an orthophoto of {ortho.cell_m:g} m cells: implausible (another area?)")
    return z, t


# ------------------------------------------------------------------ control points
def _pick(sc: _Scan, n_side: int, seen: dict) -> list[int]:
    """Indices of tie points spread over the scan (one per cell of a grid), seen in two scans or more."""
    lo, hi = sc.px.min(0), sc.px.max(0)
    cell = (hi - lo) / n_side
    best = {}
    for i, (p, q) in enumerate(zip(sc.px, sc.ids)):
        if seen.get(q, 0) < 2:
            continue
        c = tuple(np.minimum(((p - lo) / cell).astype(int), n_side - 1))
        d = np.hypot(*(p - lo - (np.array(c) + 0.5) * cell))
        if c not in best or d < best[c][0]:
            best[c] = (d, i)
    return [i for _, i in sorted(best.values(), key=lambda v: v[1])]


def _measure(sc: _Scan, i: int, z, t, ortho: GeoRaster, ortho_img: np.ndarray, half: int, search: int,
             blurred: np.ndarray):
    """The point's ``X, Y`` on the orthophoto from this scan, and the correlation score."""
    guess = _apply(z, t, sc.local[i:i + 1])[0]
    c0, r0 = ortho.to_pixel(*guess)
    c0, r0 = int(round(float(c0))), int(round(float(r0)))
    R = half + search
    rows, cols = ortho_img.shape
    if not (R <= c0 < cols - R and R <= r0 < rows - R):
        return None
    win = ortho_img[r0 - R:r0 + R + 1, c0 - R:c0 + R + 1]
    cc, rr = np.meshgrid(np.arange(c0 - half, c0 + half + 1), np.arange(r0 - half, r0 + half + 1))
    X, Y = ortho.to_ground(cc, rr)
    zi = 1.0 / z
    loc = _apply(zi, -t * zi, np.column_stack([X.ravel(), Y.ravel()])).reshape(X.shape + (2,))
    tpl = _rectify(sc, loc[..., 0], loc[..., 1], image=blurred)
    if not np.all(np.isfinite(tpl)):
        return None
    a, b = structure(tpl).astype(np.float32), win
    if a.std() < 1e-3:
        return None
    score = cv2.matchTemplate(b, a, cv2.TM_CCOEFF_NORMED)
    from pipeline.geometry import subpixel_peak

    x, y, best = subpixel_peak(score)
    if not (0 < x < score.shape[1] - 1 and 0 < y < score.shape[0] - 1):
        return None
    dx, dy = x - search, y - search
    # the next-best peak away from this one: a repeated pattern is no measurement
    s2 = score.copy()
    cv2.circle(s2, (int(round(x)), int(round(y))), 3, -1.0, -1)
    second = float(s2.max())
    return guess + np.array([dx, -dy]) * ortho.cell_m, best, second


def find_control(scans: list[ScanImage], observations: Observations, point_id, XY_local,
                 ortho: GeoRaster, dem: GeoRaster, *, exclude=(), points_per_side: int = 6,
                 min_score: float = 0.35, debug_dir: Path | None = None) -> AutoControl:
    """Control points for a strip in a local datum from a modern orthophoto and DEM.

    Parameters
    ----------
    scans : list of ScanImage
        The strip's scans (grey overviews of a size the stage can hold; the tie
        points' pixels are scaled by ``ScanImage.scale``).
    observations : Observations
        The tie points' measurements in scan pixels.
    point_id, XY_local : array
        The relative adjustment's points and their local ``X, Y`` (any datum:
        unit base or metres).
    ortho, dem : GeoRaster
        The reference, in one projected CRS.
    points_per_side : int
        Tie points tried per scan: one per cell of a ``points_per_side``-square grid.
    exclude : iterable of str
        Point ids never made control (the hand-measured control and check points).
    min_score : float
        Least correlation of a measurement.

    Returns
    -------
    AutoControl

    Raises
    ------
    ReferenceError
        A named failure: no consensus (another area, a reference that misses the
        strip, too little unchanged ground), too few verified control points, a DEM
        in another CRS or not covering the points.
    """
    notes: list[str] = []
    figures: dict = {}
    if dem.crs != ortho.crs:
        raise ReferenceError(f"the DEM ({dem.crs}, {dem.path}) and the orthophoto ({ortho.crs}, "
                             f"{ortho.path}) are in different CRSs")
    grey = _grey(ortho)
    sc_list = _scans(scans, observations, point_id, XY_local, set(map(str, exclude)))
    if len(sc_list) < 2:
        raise ReferenceError("fewer than two scans with tie points in the relative strip")
    z, t = _consensus(sc_list, grey, ortho, figures, notes)
    ortho_st32 = structure(grey, 1.0, 8.0).astype(np.float32)
    seen: dict = {}
    for sc in sc_list:
        for q in sc.ids:
            seen[q] = seen.get(q, 0) + 1
    half, search = 24, 8
    # the scan's ground pixel in orthophoto cells: blur the scan window down to it
    gsd_px = []
    meas: dict = {}
    for sc in sc_list:
        u_m = _units_per_px(sc) * abs(z)
        g = ortho.cell_m / max(u_m, 1e-9)             # overview px per ortho cell
        blurred = cv2.GaussianBlur(sc.image, (0, 0), 0.5 * g) if g > 0.6 else sc.image
        for i in _pick(sc, points_per_side, seen):
            r = _measure(sc, i, z, t, ortho, ortho_st32, half, search, blurred)
            if r is None or r[1] < min_score or r[2] > 0.9 * r[1]:
                continue
            meas.setdefault(sc.ids[i], []).append((sc.name, r[0], r[1], sc.local[i]))
        gsd_px.append(g)
    ids = sorted(p for p, m in meas.items() if len(m) >= 1)
    if len(ids) < MIN_CONTROL:
        raise ReferenceError(f"only {len(ids)} tie points could be found on the orthophoto "
                             f"(at least {MIN_CONTROL} needed): too little unchanged ground")
    XY = np.array([np.mean([m[1] for m in meas[p]], axis=0) for p in ids])
    local = np.array([meas[p][0][3] for p in ids])
    n_scans = np.array([len(meas[p]) for p in ids])
    # the scans' agreement on the same point (pooled): the measurement's own error
    dev = [m[1] - XY[k] for k, p in enumerate(ids) for m in meas[p] if len(meas[p]) > 1]
    dof = int(sum(n - 1 for n in n_scans if n > 1))
    s_single = float(np.sqrt(np.sum(np.square(dev)) / max(2 * dof, 1))) if dof >= 5 else 0.5 * ortho.cell_m
    keep, outliers = _verify(ids, local, XY, ortho.cell_m)
    if keep.sum() < MIN_CONTROL:
        raise ReferenceError(f"only {int(keep.sum())} control points agree with the strip's shape "
                             f"(at least {MIN_CONTROL} needed); {len(outliers)} outliers")
    zz, tt = _similarity_fit(local[keep], XY[keep])
    res = XY[keep] - _apply(zz, tt, local[keep])
    # each point's error: the scans' own (s_single^2 / n) and what all scans share
    # (the same ground under them, the same change on the reference), the latter from
    # the neighbours' residuals; the orthophoto's stated accuracy on top
    s_own2 = s_single ** 2 / n_scans
    s_nb, n_edges = _neighbour_sigma(local[keep], res)
    if not n_edges:
        s_nb = float(np.sqrt(np.sum(res ** 2) / max(2 * len(res) - 4, 1)))
        notes.append("too few control points for their neighbours' differences: their error taken from "
                     "their residuals from the strip's similarity (pessimistic)")
    s_common = float(np.sqrt(max(s_nb ** 2 - float(np.mean(s_own2[keep])), 0.0)))
    ortho_sigma = ortho.accuracy_m if np.isfinite(ortho.accuracy_m) else 0.0
    if not np.isfinite(ortho.accuracy_m):
        notes.append(f"the orthophoto {Path(ortho.path).name} states no accuracy: the control's X, Y errors "
                     "are the match's only (a shift of the whole orthophoto is not in them)")
    sig_xy = np.sqrt(s_common ** 2 + s_own2 + ortho_sigma ** 2)
    Zs, slope = _dem_height(dem, XY)
    dem_sigma = dem.accuracy_m if np.isfinite(dem.accuracy_m) else DEFAULT_DEM_SIGMA_M
    if not np.isfinite(dem.accuracy_m):
        notes.append(f"the DEM {Path(dem.path).name} states no accuracy: {DEFAULT_DEM_SIGMA_M:g} m assumed")
    sig_z = np.sqrt(dem_sigma ** 2 + (slope * sig_xy) ** 2)
    source = f"reference {Path(ortho.path).name} + {Path(dem.path).name}"
    pts = []
    for k, p in enumerate(ids):
        if not keep[k]:
            continue
        if not np.isfinite(Zs[k]):
            outliers.append({"id": p, "dX": 0.0, "dY": 0.0, "reason": "outside the DEM"})
            continue
        pts.append(ControlPoint(p, float(XY[k, 0]), float(XY[k, 1]), float(Zs[k]), "control",
                                float(sig_xy[k]), float(sig_z[k]), source))
    if len(pts) < MIN_CONTROL:
        raise ReferenceError(f"only {len(pts)} control points inside the DEM {dem.path}")
    figures.update({"n_measured": len(ids), "n_control": len(pts), "n_outliers": len(outliers),
                    "match_sigma_m": s_single, "neighbour_sigma_m": s_nb, "neighbour_edges": int(n_edges),
                    "common_sigma_m": s_common, "ortho_sigma_m": float(ortho_sigma),
                    "dem_sigma_m": float(dem_sigma),
                    "strip_fit_rms_m": float(np.sqrt(np.mean(np.sum(res ** 2, 1)))),
                    "scan_px_per_cell": [float(g) for g in gsd_px]})
    sim = {"scale": float(abs(zz)), "rotation_rad": float(np.angle(zz)),
           "shift": [float(tt.real), float(tt.imag)]}
    if debug_dir is not None:
        _draw_debug(Path(debug_dir), ortho, grey, XY[keep], outliers, ids, XY)
    return AutoControl(tuple(pts), tuple(outliers), ortho.crs, source, sim, figures, tuple(notes))


def _grey(ortho: GeoRaster) -> np.ndarray:
    """The orthophoto's luminance as float32, nodata cells filled with the median."""
    v = ortho.values
    grey = v if v.ndim == 2 else v[..., :3].astype(np.float32) @ \
        np.array([0.299, 0.587, 0.114], np.float32)[:len(v[0, 0, :3])]
    grey = grey.astype(np.float32)
    if np.isfinite(ortho.nodata):
        valid = grey != ortho.nodata
        grey = np.where(valid, grey, float(np.median(grey[valid])) if valid.any() else 0.0)
    if min(grey.shape) < 32:
        raise ReferenceError(f"the orthophoto {ortho.path} does not cover the strip (its window is "
                             f"{grey.shape[1]} x {grey.shape[0]} cells)")
    return grey


def locate(scans: list[ScanImage], observations: Observations, point_id, XY_local, overview: GeoRaster,
           *, exclude=(), margin: float = 0.05, margin_m: float = 200.0) -> dict:
    """Where the strip lies on an overview of a large orthophoto: the first of two passes.

    The consensus of :func:`find_control` (one similarity from all scans' pooled
    matches, verified the same way) on ``overview`` (coarse cells, read from the
    whole file one tile at a time, :func:`pipeline.project.read_geotiff_overview`),
    and the box of the strip's tie points mapped through it, grown by ``margin``
    of its size and ``margin_m``: the window :func:`find_control` is then given,
    read at full resolution. Raises :class:`ReferenceError` as
    :func:`find_control` does (no consensus: another area, too little unchanged
    ground).

    Returns
    -------
    dict
        ``box_m`` (xmin, xmax, ymin, ymax) in the reference's CRS, ``figures`` of
        the coarse consensus.
    """
    sc_list = _scans(scans, observations, point_id, XY_local, set(map(str, exclude)))
    if len(sc_list) < 2:
        raise ReferenceError("fewer than two scans with tie points in the relative strip")
    # the overview's cells are coarse: the scans rectified as coarse (their ground pixel
    # is unknown before the consensus: sides of 150-600 px, the first clear one kept)
    grey, best, failure = _grey(overview), None, None
    for side in LOCATE_SIDES_PX:
        tried: dict = {}
        try:
            z, t = _consensus(sc_list, grey, overview, tried, [], n_ortho=0, side_px=side)
        except ReferenceError as exc:
            failure = failure or exc
            continue
        if best is None or tried["consensus_inliers"] > best[2]["consensus_inliers"]:
            best = (z, t, {**tried, "rectified_side_px": side})
        if tried["consensus_inliers"] >= 2 * MIN_INLIERS:     # clear: the window needs no more
            break
    if best is None:
        raise failure
    z, t, figures = best
    XY = _apply(z, t, np.vstack([sc.local for sc in sc_list]))
    lo, hi = XY.min(0), XY.max(0)
    grow = margin * (hi - lo).max() + margin_m
    box = (float(lo[0] - grow), float(hi[0] + grow), float(lo[1] - grow), float(hi[1] + grow))
    return {"box_m": box, "figures": figures}


def _neighbour_sigma(local: np.ndarray, res: np.ndarray) -> tuple[float, int]:
    """The control points' own error (m, per coordinate) from the differences of
    neighbours' residuals: ``var(r_i - r_j) = 2 sigma^2`` over the edges of their
    Delaunay triangulation (the longer half of the hull's edges left out).

    Neighbours see nearly the same error of the relative strip (its scale, its
    bending), so their difference holds the measurement's own error: what the
    scans' agreement on a point cannot see (the same ground, the same change on the
    reference, under every scan's measurement of it) included. Returns the sigma
    and the number of edges (0: too few points, NaN)."""
    from scipy.spatial import Delaunay, QhullError

    if len(local) < 4:
        return float("nan"), 0
    try:
        tri = Delaunay(local)
    except QhullError:
        return float("nan"), 0
    e = np.sort(np.vstack([tri.simplices[:, [0, 1]], tri.simplices[:, [1, 2]], tri.simplices[:, [0, 2]]]), 1)
    e = np.unique(e, axis=0)
    length = np.hypot(*(local[e[:, 0]] - local[e[:, 1]]).T)
    e = e[length <= 2.0 * np.median(length)]
    d = res[e[:, 0]] - res[e[:, 1]]
    return float(np.sqrt(np.mean(d ** 2) / 2.0)), len(e)


def _verify(ids, local, XY, cell_m):
    """Robust similarity of the strip onto the measurements: outliers named."""
    keep = np.ones(len(ids), bool)
    outliers = []
    for _ in range(10):
        zz, tt = _similarity_fit(local[keep], XY[keep])
        r = XY - _apply(zz, tt, local)
        e = np.hypot(*r.T)
        s = 1.4826 * np.median(e[keep]) / np.sqrt(np.log(4.0))   # Rayleigh median -> sigma
        bad = keep & (e > max(3.5 * s * 1.4142, 2.0 * cell_m))
        if not bad.any():
            break
        keep &= ~bad
    zz, tt = _similarity_fit(local[keep], XY[keep])
    r = XY - _apply(zz, tt, local)
    for k in np.flatnonzero(~keep):
        outliers.append({"id": str(ids[k]), "dX": float(r[k, 0]), "dY": float(r[k, 1]),
                         "reason": "disagrees with the strip's shape (robust similarity)"})
    return keep, outliers


def _dem_height(dem: GeoRaster, XY: np.ndarray):
    """Bilinear DEM heights and slopes at ``XY`` (NaN outside it or on nodata)."""
    v = dem.values.astype(np.float64)
    if v.ndim == 3:
        v = v[..., 0]
    if np.isfinite(dem.nodata):
        v = np.where(v == dem.nodata, np.nan, v)
    c, r = dem.to_pixel(XY[:, 0], XY[:, 1])
    ok = (c >= 0) & (r >= 0) & (c <= v.shape[1] - 1) & (r <= v.shape[0] - 1)
    c0 = np.clip(np.floor(c).astype(int), 0, v.shape[1] - 2)
    r0 = np.clip(np.floor(r).astype(int), 0, v.shape[0] - 2)
    tc, tr = c - c0, r - r0
    a, b, d, e = v[r0, c0], v[r0, c0 + 1], v[r0 + 1, c0], v[r0 + 1, c0 + 1]
    z = (a * (1 - tc) + b * tc) * (1 - tr) + (d * (1 - tc) + e * tc) * tr
    gx = ((b - a) * (1 - tr) + (e - d) * tr) / dem.cell_m
    gy = ((d - a) * (1 - tc) + (e - b) * tc) / dem.cell_m
    return np.where(ok, z, np.nan), np.hypot(gx, gy)


def _draw_debug(debug_dir: Path, ortho: GeoRaster, grey, XY, outliers, ids, XY_all):
    from pipeline import debug as dbg

    f = max(1.0, max(grey.shape) / 1600.0)
    small = cv2.resize(grey, (int(grey.shape[1] / f), int(grey.shape[0] / f)), interpolation=cv2.INTER_AREA)
    img = cv2.cvtColor(np.clip(small, 0, 255).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    c, r = ortho.to_pixel(XY[:, 0], XY[:, 1])
    for p in np.column_stack([c, r]) / f:
        dbg.draw_marker(img, p, "triangle", 6, dbg.COLOURS["control"], 2)
    pos = {p: k for k, p in enumerate(ids)}
    for o in outliers:
        k = pos.get(o["id"])
        if k is not None:
            c, r = ortho.to_pixel(XY_all[k, 0], XY_all[k, 1])
            dbg.draw_marker(img, np.array([c, r]) / f, "square", 6, dbg.COLOURS["bad"], 2)
    dbg.draw_legend(img, [(f"{len(XY)} automatic control points (triangles), {len(outliers)} outliers "
                           "(squares) on the orthophoto", dbg.COLOURS["text"])])
    debug_dir.mkdir(parents=True, exist_ok=True)
    dbg.save_png(debug_dir / "reference_debug.png", img)
