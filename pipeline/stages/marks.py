"""Fiducial mark templates and sub-pixel mark location in one image window.

The window-level half of the fiducial stage (:mod:`pipeline.stages.fiducials`
does the scan-level half: finding, identifying and fitting). Everything here
takes plain float arrays in the pixel convention of the contract (``col`` right,
``row`` down, centre of the top-left pixel at ``(0, 0)``).

Three ways to fix a mark's centre to a fraction of a pixel:

* **point symmetry** (:func:`refine_point_symmetry`) for marks that look the same
  turned by 180 degrees about their centre (cross, dot, ring, circle with cross):
  the centre ``c`` minimises ``sum_d w(d) (I(c + d) - I(c - d) - 2 g.d)^2``. It needs
  no model of the mark's line width or polarity, and the plane ``g`` absorbs an
  exposure gradient across the window;
* **notch edge model** (:func:`refine_notch`) for V and U notches: a least-squares fit
  of the notch's blurred sides (the V exact, a bivariate normal probability), which
  also tells a V from a U;
* **least-squares template fit** (:func:`refine_template`) ``I(p) = a + b T(p - c)``
  for a given template image without point symmetry;
* **mirror symmetry** (:func:`locate_mark` with ``shape=None``) for unknown marks:
  the best mirror axis, and along it the strongest edge.

Integer-level search is normalised cross-correlation in both polarities
(:func:`match_template`): a film positive shows dark marks, a negative bright ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import ndimage
from scipy.fft import irfft, next_fast_len, rfft
from scipy.special import ndtr, owens_t

from pipeline.geometry import parabolic_peak_offset, subpixel_peak

__all__ = [
    "MarkLocation",
    "MarkFitError",
    "render_mark",
    "mark_support",
    "highpass",
    "match_template",
    "refine_point_symmetry",
    "refine_template",
    "refine_notch",
    "NotchShape",
    "notch_coverage",
    "locate_mark",
    "dihedral_correlation",
    "POINT_SYMMETRIC",
]

POINT_SYMMETRIC = ("cross", "dot", "ring", "circle_cross")
"""Shapes that are unchanged by a turn of 180 degrees about their centre."""

_LINE_FRACTION = 0.1    # line width of crosses and rings as a fraction of the mark size


class MarkFitError(ValueError):
    """A sub-pixel fit that did not converge or left the window."""


@dataclass(frozen=True)
class MarkLocation:
    """A mark located in a window (window pixel coordinates).

    ``score`` is the normalised correlation with the template (or the symmetry
    score, -1..1), ``contrast`` the mark minus the background in the window's
    units (negative for a dark mark), ``sigma_px`` the standard error of the
    centre from the fit's residuals (one coordinate, the mean of both).
    """

    col_px: float
    row_px: float
    score: float
    contrast: float
    sigma_px: float
    method: str


# ------------------------------------------------------------------ templates
def render_mark(shape: str, size_px: float, line_px: float | None = None,
                outward: tuple[float, float] = (0.0, -1.0), supersample: int = 5,
                margin: float = 0.35, half: str = "both", angle_deg: float = 0.0) -> np.ndarray:
    """An anti-aliased template of a mark, 1 on the mark and 0 on the background.

    Parameters
    ----------
    shape : {'cross', 'dot', 'ring', 'circle_cross', 'notch'}
    size_px : float
        Overall size of the mark (cross arm to arm, circle diameter, notch base).
    line_px : float, optional
        Line width of crosses and rings; default ``0.1 * size_px`` (at least 1).
    outward : (dcol, drow)
        Notches only: direction from the apex to the film edge in the window's
        pixel frame; the default ``(0, -1)`` is a notch in the top side.
    supersample : int
        Sub-samples per pixel along each axis for the anti-aliasing.
    margin : float
        Background around the mark, as a fraction of ``size_px`` on each side.
    half : {'both', 'left', 'right'}
        Notches only: an isosceles notch (sides at 1:2), or a right-angled one
        that has its square side on the left or the right (looking outwards).
    angle_deg : float
        The design turned about its centre (45: a cross with diagonal arms, an X).

    Returns
    -------
    template : ndarray, shape (n, n), float32
        ``n`` is odd; the mark's centre (a notch's apex) is the central pixel
        ``((n - 1) / 2, (n - 1) / 2)``.
    """
    if size_px <= 0:
        raise ValueError(f"mark size must be positive, got {size_px}")
    reach = 1.0 if shape == "notch" else 0.5   # a notch reaches ``size`` from its apex
    radius = int(math.ceil(size_px * (reach + margin))) + 1
    n = 2 * radius + 1
    k = int(supersample)
    # Sub-sample coordinates about the central pixel, in pixels.
    s = (np.arange(n * k) - (n * k - 1) / 2.0) / k
    x, y = np.meshgrid(s, s)          # x = col offset, y = row offset (down)
    if angle_deg:
        a = math.radians(angle_deg)
        x, y = x * math.cos(a) + y * math.sin(a), -x * math.sin(a) + y * math.cos(a)
    w = max(1.0, line_px if line_px is not None else _LINE_FRACTION * size_px)
    r = np.hypot(x, y)
    R = size_px / 2.0
    if shape == "cross":
        inside = ((np.abs(x) <= R) & (np.abs(y) <= w / 2)) | ((np.abs(y) <= R) & (np.abs(x) <= w / 2))
    elif shape == "dot":
        inside = r <= R
    elif shape == "ring":
        inside = (r <= R) & (r >= R - w)
    elif shape == "circle_cross":
        arm = R - w  # the cross fills the circle's inside
        inside = ((r <= R) & (r >= R - w)) | \
                 ((np.abs(x) <= arm) & (np.abs(y) <= w / 2)) | ((np.abs(y) <= arm) & (np.abs(x) <= w / 2))
    elif shape == "notch":
        ou = np.asarray(outward, dtype=float)
        ou = ou / np.hypot(*ou)
        # u: from the apex towards the film edge, v: across; the notch is a
        # triangle of depth ``size`` and base ``size`` (its sides at 1:2).
        u = x * ou[0] + y * ou[1]
        v = -x * ou[1] + y * ou[0]
        if half == "both":
            inside = (u >= 0) & (np.abs(v) <= 0.5 * u) & (u <= size_px)
        else:
            side = v if half == "left" else -v
            inside = (u >= 0) & (side >= 0) & (side <= u) & (u <= size_px)
    else:
        raise ValueError(f"unknown mark shape {shape!r}")
    t = inside.astype(np.float32).reshape(n, k, n, k).mean(axis=(1, 3))
    return t


def mark_support(template: np.ndarray, dilate_px: float) -> np.ndarray:
    """Weights for the symmetry fit: the template's mark, grown by ``dilate_px``, softly edged."""
    t = np.asarray(template, dtype=np.float32)
    r = max(1, int(math.ceil(dilate_px)))
    yy, xx = np.mgrid[-r:r + 1, -r:r + 1]
    disc = (xx ** 2 + yy ** 2 <= dilate_px ** 2).astype(np.uint8)
    grown = cv2.dilate((t > 0.05).astype(np.uint8), disc).astype(np.float32)
    return np.clip(cv2.GaussianBlur(grown, (0, 0), 1.0), 0, 1)


# ------------------------------------------------------------------ integer search
def _fill_nan(image: np.ndarray) -> np.ndarray:
    """Pixels outside the scan (NaN) repeat the scan's edge (or take the median of the real ones)."""
    bad = ~np.isfinite(image)
    if not bad.any():
        return image
    rows = np.nonzero(~bad.all(axis=1))[0]
    cols = np.nonzero(~bad.all(axis=0))[0]
    if len(rows) and len(cols):
        r0, r1, c0, c1 = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        sub = image[r0:r1, c0:c1]
        if np.isfinite(sub).all():   # a window straddling the scan's border
            return np.pad(sub, ((r0, image.shape[0] - r1), (c0, image.shape[1] - c1)), mode="edge")
    out = image.copy()
    out[bad] = np.median(image[~bad]) if (~bad).any() else 0.0
    return out


def highpass(image: np.ndarray, sigma_px: float) -> np.ndarray:
    """``image`` minus its Gaussian blur: removes the background larger than a mark."""
    img = _fill_nan(np.asarray(image, dtype=np.float32))
    return img - cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REFLECT)


def match_template(image: np.ndarray, template: np.ndarray, polarity: str = "both",
                   highpass_px: float | None = None, mask: np.ndarray | None = None) -> np.ndarray:
    """Normalised cross-correlation of ``template`` at every position of ``image``.

    Parameters
    ----------
    image : ndarray, shape (H, W), float
        May contain NaN (outside the scan).
    template : ndarray, shape (h, w)
    polarity : {'both', 'bright', 'dark'}
        'both' returns ``|ncc|`` so that a mark is found whatever its polarity.
    highpass_px : float, optional
        When given, image and template are first high-passed (:func:`highpass`)
        with this Gaussian sigma, so that scene detail behind a mark and uneven
        exposure weigh less than the mark's own lines.
    mask : ndarray of uint8, shape (h, w), optional
        Template pixels to compare (1) and to ignore (0).

    Returns
    -------
    score : ndarray, shape (H, W), float32
        Score at each pixel when the template's central pixel lies there (beyond
        the image's border its edge pixels are repeated).
    """
    img = _fill_nan(np.asarray(image, dtype=np.float32))
    tpl = np.asarray(template, dtype=np.float32)
    if highpass_px is not None:
        img = highpass(img, highpass_px)
        tpl = highpass(tpl, highpass_px)
    h, w = tpl.shape
    if np.ptp(tpl) == 0:
        return np.zeros(img.shape, np.float32)
    # Marks at the very edge of a scan (notches) are searched with the border repeated.
    padded = cv2.copyMakeBorder(img, h // 2, h - 1 - h // 2, w // 2, w - 1 - w // 2, cv2.BORDER_REPLICATE)
    if mask is None:
        ncc = cv2.matchTemplate(padded, tpl, cv2.TM_CCOEFF_NORMED)
    else:
        ncc = cv2.matchTemplate(padded, tpl, cv2.TM_CCOEFF_NORMED, mask=mask.astype(np.float32))
    ncc[~np.isfinite(ncc)] = 0.0     # flat places (0/0): no match; as nan_to_num, in place
    if polarity == "both":
        ncc = np.abs(ncc)
    elif polarity == "dark":
        ncc = -ncc
    return ncc


# ------------------------------------------------------------------ sub-pixel fits
def _disc_offsets(radius_px: float, half_plane: bool) -> np.ndarray:
    """Integer offsets ``(dcol, drow)`` within ``radius_px``; with ``half_plane`` one of each +-d pair."""
    R = int(math.floor(radius_px))
    dr, dc = np.mgrid[-R:R + 1, -R:R + 1]
    keep = dc ** 2 + dr ** 2 <= radius_px ** 2
    if half_plane:
        keep &= (dr > 0) | ((dr == 0) & (dc > 0))
    return np.column_stack([dc[keep], dr[keep]]).astype(np.float64)


def _taper(d: np.ndarray, radius_px: float) -> np.ndarray:
    """Weights that fall smoothly to zero at ``radius_px`` (so the fit is smooth in ``c``)."""
    rho = np.hypot(d[:, 0], d[:, 1]) / radius_px
    return np.where(rho < 0.7, 1.0, np.cos(np.clip((rho - 0.7) / 0.3, 0, 1) * np.pi / 2) ** 2)


class _Sampler:
    """Cubic-spline interpolation of a window and of its derivatives."""

    def __init__(self, image: np.ndarray):
        img = _fill_nan(np.asarray(image, dtype=np.float64))
        self.shape = img.shape
        self.coef = ndimage.spline_filter(img, order=3, mode="mirror")
        gy, gx = np.gradient(img)
        self.cgx = ndimage.spline_filter(gx, order=3, mode="mirror")
        self.cgy = ndimage.spline_filter(gy, order=3, mode="mirror")

    def __call__(self, pts: np.ndarray, which: str = "i") -> np.ndarray:
        coef = {"i": self.coef, "x": self.cgx, "y": self.cgy}[which]
        return ndimage.map_coordinates(coef, [pts[:, 1], pts[:, 0]], order=3,
                                       mode="mirror", prefilter=False)

    def grid(self, c: np.ndarray, reach_px: int, which: str = "i") -> np.ndarray:
        """The spline at ``c + (dcol, drow)`` for every integer offset within ``reach_px`` of each
        axis: ``out[reach_px + drow, reach_px + dcol]``.

        ``self(c + d)``'s values for integer ``d`` (issue 18q: to 1.5e-14 of the window's largest
        value, over 300 random windows, offsets and edges): every such point has the fraction of
        ``c``, so its four weights per axis are computed once and the spline is a separable
        4-tap sum over one block of coefficients, where ``map_coordinates`` weighs 16
        coefficients per point (5x the time on a 150 px mark). Taps beyond the window are
        mirrored as ``mode="mirror"`` mirrors them."""
        coef = {"i": self.coef, "x": self.cgx, "y": self.cgy}[which]
        fl = np.floor(c)
        wx, wy = _cubic_weights(float(c[0] - fl[0])), _cubic_weights(float(c[1] - fl[1]))
        m = 2 * reach_px + 1
        r0, c0 = int(fl[1]) - reach_px - 1, int(fl[0]) - reach_px - 1
        H, W = coef.shape
        if r0 >= 0 and c0 >= 0 and r0 + m + 3 <= H and c0 + m + 3 <= W:
            b = coef[r0:r0 + m + 3, c0:c0 + m + 3]
        else:
            b = coef[np.ix_(_mirrored(np.arange(r0, r0 + m + 3), H), _mirrored(np.arange(c0, c0 + m + 3), W))]
        rows = wy[0] * b[0:m] + wy[1] * b[1:m + 1] + wy[2] * b[2:m + 2] + wy[3] * b[3:m + 3]
        return (wx[0] * rows[:, 0:m] + wx[1] * rows[:, 1:m + 1] + wx[2] * rows[:, 2:m + 2]
                + wx[3] * rows[:, 3:m + 3])


def _cubic_weights(t: float) -> tuple[float, float, float, float]:
    """The cubic B-spline's weights of the taps ``floor(x) - 1 .. floor(x) + 2`` at ``x``'s
    fraction ``t``."""
    s = 1.0 - t
    return (s * s * s / 6.0, (3.0 * t * t * (t - 2.0) + 4.0) / 6.0, (3.0 * s * s * (s - 2.0) + 4.0) / 6.0,
            t * t * t / 6.0)


def _mirrored(idx: np.ndarray, n: int) -> np.ndarray:
    """Indices beyond ``0 .. n - 1`` mirrored about the end samples (scipy.ndimage's "mirror")."""
    if n == 1:
        return np.zeros_like(idx)
    period = 2 * (n - 1)
    idx = np.abs(idx) % period
    return np.where(idx >= n, period - idx, idx)


def refine_point_symmetry(image: np.ndarray, start: tuple[float, float], radius_px: float,
                          max_iter: int = 20, tol_px: float = 1e-4,
                          support: np.ndarray | None = None,
                          coverage: np.ndarray | None = None,
                          sampler: "_Sampler | None" = None) -> MarkLocation:
    """Sub-pixel centre of a point-symmetric mark by Gauss-Newton on its 180-degree symmetry.

    Parameters
    ----------
    image : ndarray, shape (H, W)
        The window (float; NaN outside the scan).
    start : (col, row)
        Starting centre, within about a quarter of the mark size.
    radius_px : float
        Radius of the disc compared with its turned copy (about the mark's half size
        plus a little background).
    support : ndarray, shape (n, n), optional
        Weights (0..1) about the centre (its central pixel), point-symmetric: only
        pixels on and near the mark are compared, so scene detail behind a thin
        mark does not pull the centre. See :func:`mark_support`.
    coverage : ndarray, shape (n, n), optional
        The mark's template (1 on the mark), same layout as ``support``: the
        background gradient is seen only where the mark does not cover it.
    sampler : _Sampler, optional
        ``_Sampler(image)`` when the caller has it (the same window fitted again).

    Returns
    -------
    MarkLocation
        ``score`` is the correlation of the disc with its turned copy, ``contrast``
        the mean of the inner half of the disc minus that of its outer ring,
        ``sigma_px`` from the residuals and the normal matrix.

    Raises
    ------
    MarkFitError
        When the fit diverges or the disc leaves the window.
    """
    smp = _Sampler(image) if sampler is None else sampler
    d = _disc_offsets(radius_px, half_plane=True)
    w = _taper(d, radius_px)
    bg = np.ones(len(d))
    if support is not None:
        h0 = support.shape[0] // 2
        inside = (np.abs(d) <= h0).all(axis=1)
        d, w = d[inside], w[inside]
        idx = ((d[:, 1] + h0).astype(int), (d[:, 0] + h0).astype(int))
        w = w * support[idx]
        bg = 1.0 - np.clip(coverage[idx], 0, 1) if coverage is not None else np.ones(len(d))
        keep = w > 1e-3
        d, w, bg = d[keep], w[keep], bg[keep]
    # The background's odd part up to cubic terms (the even part cancels in I(c+d) - I(c-d)).
    u = d / max(radius_px, 1.0)
    odd = np.column_stack([u[:, 0], u[:, 1], u[:, 0] ** 3, u[:, 0] ** 2 * u[:, 1],
                           u[:, 0] * u[:, 1] ** 2, u[:, 1] ** 3])
    dg = 2 * odd * bg[:, None]
    c = np.array(start, dtype=float)
    H, W = smp.shape
    for it in range(max_iter):
        if not (radius_px <= c[0] <= W - 1 - radius_px and radius_px <= c[1] <= H - 1 - radius_px):
            raise MarkFitError(f"symmetry fit left the window at (col {c[0]:.1f}, row {c[1]:.1f})")
        ip, im, xp, xm, yp, ym = _pair_samples(smp, c, d)
        r = ip - im
        # Unknowns: centre shift (2) and background gradient (2): r = J dc + 2 g.d.
        J = np.column_stack([xp - xm, yp - ym, dg])
        JW = J * w[:, None]
        N = JW.T @ J
        try:
            step = np.linalg.solve(N, -(JW.T @ (r - 0)))
        except np.linalg.LinAlgError:
            raise MarkFitError("symmetry fit is singular (flat window)") from None
        # The gradient unknowns enter linearly; only the centre moves.
        c = c + step[:2]
        if np.max(np.abs(step[:2])) > radius_px:
            raise MarkFitError("symmetry fit diverged")
        if np.max(np.abs(step[:2])) < tol_px:
            break
    if not np.isfinite(c).all():    # a last step of NaN: the grid below needs a finite centre
        raise MarkFitError("symmetry fit diverged (no finite centre)")
    ip, im, xp, xm, yp, ym = _pair_samples(smp, c, d)
    J = np.column_stack([xp - xm, yp - ym, dg])
    JW = J * w[:, None]
    N = JW.T @ J
    x = np.linalg.solve(N, -(JW.T @ (ip - im)))
    res = (ip - im) + J @ x
    dof = max(1.0, w.sum() - J.shape[1])
    s2 = float((w * res ** 2).sum() / dof)
    cov = s2 * np.linalg.inv(N)[:2, :2]
    sigma = float(math.sqrt(max(0.0, 0.5 * (cov[0, 0] + cov[1, 1]))))
    # Quality: correlation of the half disc with its point reflection, gradient removed.
    half_grad = 0.5 * dg @ x[2:]
    a, b = ip + half_grad, im - half_grad
    a, b = a - a.mean(), b - b.mean()
    score = float((a * b).sum() / max(np.sqrt((a * a).sum() * (b * b).sum()), 1e-12))
    contrast = _contrast(smp, c, radius_px)
    return MarkLocation(float(c[0]), float(c[1]), score, contrast, sigma, "point-symmetry")


def _pair_samples(smp: _Sampler, c: np.ndarray, d: np.ndarray):
    """The window and its two derivatives at ``c + d`` and ``c - d``: ``(i+, i-, x+, x-, y+, y-)``,
    ``d`` integer offsets: from one grid of the spline about ``c`` per array (:meth:`_Sampler.grid`)."""
    reach = int(np.abs(d).max()) if len(d) else 0
    dc, dr = d[:, 0].astype(np.intp), d[:, 1].astype(np.intp)
    out = []
    for which in ("i", "x", "y"):
        g = smp.grid(c, reach, which)
        out += [g[reach + dr, reach + dc], g[reach - dr, reach - dc]]
    return tuple(out)


def _contrast(smp: _Sampler, c: np.ndarray, radius_px: float) -> float:
    """Mark minus background: the extreme tenth of the inner disc against the outer ring's median."""
    d = _disc_offsets(radius_px, half_plane=False)
    reach = int(math.floor(radius_px))
    v = smp.grid(c, reach)[reach + d[:, 1].astype(np.intp), reach + d[:, 0].astype(np.intp)]
    rho = np.hypot(d[:, 0], d[:, 1]) / radius_px
    bg = float(np.median(v[rho > 0.85])) if (rho > 0.85).any() else float(np.median(v))
    inner = v[rho <= 0.85] - bg
    if inner.size == 0:
        return 0.0
    lo, hi = np.percentile(inner, [5, 95])
    return float(lo if abs(lo) > abs(hi) else hi)


def refine_template(image: np.ndarray, template: np.ndarray, start: tuple[float, float],
                    max_iter: int = 30, tol_px: float = 1e-4,
                    mask: np.ndarray | None = None) -> MarkLocation:
    """Least-squares template fit ``I(p) = a + b T(p - c)`` for the centre ``c``.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    template : ndarray, shape (n, n)
        Odd size; the mark's reference point is the central pixel.
    start : (col, row)
        Starting position of the template's central pixel in ``image``.
    mask : ndarray of bool, shape (n, n), optional
        Template pixels to use (default: all).

    Returns
    -------
    MarkLocation
        ``score`` is the correlation between the image and the fitted template,
        ``contrast`` the fitted ``b``.
    """
    smp = _Sampler(image)
    tpl = np.asarray(template, dtype=np.float64)
    n = tpl.shape[0]
    h = (n - 1) / 2.0
    rr, cc = np.mgrid[0:n, 0:n]
    keep = np.ones(tpl.shape, bool) if mask is None else mask
    d = np.column_stack([cc[keep] - h, rr[keep] - h]).astype(float)
    t = tpl[keep]
    gy, gx = np.gradient(tpl)
    tx, ty = gx[keep], gy[keep]
    c = np.array(start, dtype=float)
    Hh, Ww = smp.shape
    # Move the image under the fixed template: I(c + d) = a + b T(d).
    for _ in range(max_iter):
        if not (h <= c[0] <= Ww - 1 - h and h <= c[1] <= Hh - 1 - h):
            raise MarkFitError(f"template fit left the window at (col {c[0]:.1f}, row {c[1]:.1f})")
        p = c + d
        v = smp(p)
        A = np.column_stack([np.ones_like(t), t])
        a, b = np.linalg.lstsq(A, v, rcond=None)[0]
        r = v - (a + b * t)
        J = np.column_stack([smp(p, "x"), smp(p, "y")])
        try:
            step = -np.linalg.solve(J.T @ J, J.T @ r)
        except np.linalg.LinAlgError:
            raise MarkFitError("template fit is singular (flat window)") from None
        c = c + step
        if np.max(np.abs(step)) > h:
            raise MarkFitError("template fit diverged")
        if np.max(np.abs(step)) < tol_px:
            break
    p = c + d
    v = smp(p)
    A = np.column_stack([np.ones_like(t), t])
    (a, b), *_ = np.linalg.lstsq(A, v, rcond=None)
    r = v - (a + b * t)
    # Precision: the template's gradients scaled by b are the design of the shift.
    Jt = np.column_stack([b * tx, b * ty, np.ones_like(t), t])
    s2 = float((r ** 2).sum() / max(1, len(r) - 4))
    try:
        cov = s2 * np.linalg.inv(Jt.T @ Jt)[:2, :2]
        sigma = float(math.sqrt(max(0.0, 0.5 * (cov[0, 0] + cov[1, 1]))))
    except np.linalg.LinAlgError:
        sigma = float("inf")
    tv = t - t.mean()
    vv = v - v.mean()
    score = float(abs((tv * vv).sum()) / max(np.sqrt((tv ** 2).sum() * (vv ** 2).sum()), 1e-12))
    return MarkLocation(float(c[0]), float(c[1]), score, float(b), sigma, "template-lsq")


# ------------------------------------------------------------------ notches: an edge model fit
_V_HALF_ANGLE_RAD = math.atan(0.5)   # render_mark's V: sides at 1:2


def _bivariate_normal_cdf(h: np.ndarray, k: np.ndarray, rho: float) -> np.ndarray:
    """``P(X <= h, Y <= k)`` for standard normals of correlation ``rho`` (Owen's T function)."""
    h = np.where(np.abs(h) < 1e-9, 1e-9, h)
    k = np.where(np.abs(k) < 1e-9, 1e-9, k)
    q = math.sqrt(max(1.0 - rho * rho, 1e-12))
    beta = np.where(h * k > 0, 0.0, 0.5)
    return (0.5 * ndtr(h) + 0.5 * ndtr(k) - owens_t(h, (k - rho * h) / (h * q))
            - owens_t(k, (h - rho * k) / (k * q)) - beta)


def notch_coverage(design: str, d: np.ndarray, theta_rad: float, shape_param: float,
                   sigma_px: float) -> np.ndarray:
    """Blurred coverage (0..1) of a notch with its reference point at ``d = 0``.

    Parameters
    ----------
    design : {'V', 'U'}
        ``'V'``: a wedge of half angle ``shape_param`` (radians), the reference point its
        apex. ``'U'``: parallel sides ``2 * shape_param`` (px) apart and a half-round
        bottom, the reference point the innermost point of the round.
    d : ndarray, shape (N, 2)
        Offsets ``(dcol, drow)`` from the reference point.
    theta_rad : float
        Direction in which the notch opens (from its reference point towards the film
        edge), ``atan2(drow, dcol)``.
    sigma_px : float
        The edge's blur (Gaussian standard deviation).

    Notes
    -----
    The V is exact: the Gaussian's mass inside the wedge, a bivariate normal probability
    of the two sides' signed distances; ``theta_rad`` is its bisector, so a V turned off
    the outward direction is a right-angled or skewed notch. The U is the blurred signed
    distance to its boundary, its round corrected to first order for the blur's pull on
    a curve (``sigma**2 / (2 * radius)``, the 0.5 contour of a blurred disc).
    """
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    a = d[:, 0] * c + d[:, 1] * s          # along the notch, outwards
    b = -d[:, 0] * s + d[:, 1] * c         # across it
    sig = max(float(sigma_px), 0.05)
    if design == "V":
        # The Gaussian's mass inside both sides: a bivariate normal probability.
        ca, sa = math.cos(shape_param), math.sin(shape_param)
        return _bivariate_normal_cdf((a * sa - b * ca) / sig, (a * sa + b * ca) / sig,
                                     sa * sa - ca * ca)
    if design == "U":
        rc = max(float(shape_param), 0.05)
        dist = np.where(a >= rc, np.abs(b) - rc, np.hypot(a - rc, b) - rc)
        # A blur pulls a convex round's half level in by sigma^2 / (2 radius) (a blurred
        # disc's 0.5 contour), along the round only: in full below the round's centre.
        dist = dist + sig * sig / (2.0 * rc) * ndtr((rc - a) / sig)
        return ndtr(-dist / sig)
    raise ValueError(f"unknown notch design {design!r}")


_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _phi(x: np.ndarray) -> np.ndarray:
    """The standard normal density."""
    return _INV_SQRT_2PI * np.exp(-0.5 * x * x)


def notch_coverage_jacobian(design: str, d: np.ndarray, theta_rad: float, shape_param: float,
                            sigma_px: float) -> np.ndarray:
    """The derivatives of :func:`notch_coverage` by the notch's parameters, analytically.

    Returns an ``(N, 5)`` array: by the reference point's ``col`` and ``row`` (``d`` is the
    offset from it, so ``d`` moves against them), by ``theta_rad``, and by the logarithms of
    ``shape_param`` and ``sigma_px`` (the parameters :func:`refine_notch` fits). Where
    :func:`notch_coverage` clamps a parameter (a blur under 0.05 px, a U radius under
    0.05 px) its derivative is zero, as the clamped function's is.

    Notes
    -----
    V: the coverage is the bivariate normal probability ``F(h, k; rho)`` of the sides'
    signed distances; ``dF/dh = phi(h) Phi((k - rho h) / sqrt(1 - rho^2))`` (and the same
    with ``h``, ``k`` swapped) and ``dF/drho`` is the bivariate normal density. U: the
    coverage is ``Phi(-dist / sigma)`` with ``dist`` the blurred distance to the boundary.
    """
    c, s = math.cos(theta_rad), math.sin(theta_rad)
    a = d[:, 0] * c + d[:, 1] * s
    b = -d[:, 0] * s + d[:, 1] * c
    # d(a, b) / d(col, row, theta): d = pts - centre moves against the centre
    da = (-c, -s, b)
    db = (s, -c, -a)
    sig_free = float(sigma_px) > 0.05
    sig = max(float(sigma_px), 0.05)
    out = np.zeros((len(d), 5))
    if design == "V":
        alpha = float(shape_param)
        ca, sa = math.cos(alpha), math.sin(alpha)
        h = (a * sa - b * ca) / sig
        k = (a * sa + b * ca) / sig
        rho = sa * sa - ca * ca
        q = math.sqrt(max(1.0 - rho * rho, 1e-12))
        Fh = _phi(h) * ndtr((k - rho * h) / q)
        Fk = _phi(k) * ndtr((h - rho * k) / q)
        Frho = np.exp(-(h * h - 2.0 * rho * h * k + k * k) / (2.0 * q * q)) / (2.0 * math.pi * q)
        for j in range(3):
            dh = (da[j] * sa - db[j] * ca) / sig
            dk = (da[j] * sa + db[j] * ca) / sig
            out[:, j] = Fh * dh + Fk * dk
        # by log(alpha): alpha d/dalpha; rho = -cos(2 alpha)
        dh_da = (a * ca + b * sa) / sig
        dk_da = (a * ca - b * sa) / sig
        out[:, 3] = alpha * (Fh * dh_da + Fk * dk_da + Frho * 2.0 * math.sin(2.0 * alpha))
        if sig_free:    # h, k scale as 1 / sigma
            out[:, 4] = -(Fh * h + Fk * k)
        return out
    if design == "U":
        rc_free = float(shape_param) > 0.05
        rc = max(float(shape_param), 0.05)
        side = a >= rc
        rho_ = np.maximum(np.hypot(a - rc, b), 1e-12)
        dist0 = np.where(side, np.abs(b) - rc, rho_ - rc)
        g = (rc - a) / sig
        Pg, pg = ndtr(g), _phi(g)
        dist = dist0 + sig * sig / (2.0 * rc) * Pg
        u = -dist / sig
        pu = _phi(u)
        # d dist / d a, d b, d rc, d sigma
        dd_a = np.where(side, 0.0, (a - rc) / rho_) - sig / (2.0 * rc) * pg
        dd_b = np.where(side, np.sign(b), b / rho_)
        dd_rc = np.where(side, -1.0, -(a - rc) / rho_ - 1.0) - sig * sig / (2.0 * rc * rc) * Pg \
            + sig / (2.0 * rc) * pg
        dd_sig = sig / rc * Pg - (rc - a) / (2.0 * rc) * pg
        for j in range(3):
            out[:, j] = -pu * (dd_a * da[j] + dd_b * db[j]) / sig
        if rc_free:
            out[:, 3] = -pu * dd_rc / sig * rc
        if sig_free:    # u = -dist / sigma: du/dsigma = -dd_sig / sigma + dist / sigma^2
            out[:, 4] = pu * (-dd_sig / sig + dist / (sig * sig)) * sig
        return out
    raise ValueError(f"unknown notch design {design!r}")


@dataclass(frozen=True)
class NotchShape:
    """The fitted shape of a notch (:func:`refine_notch`): the notches of one camera are copies,
    so these agree between its marks and not between scene details taken for notches.

    ``design`` 'V' or 'U'; ``shape`` the V's half angle (radians) or the U's radius (px);
    ``theta_rad`` the direction it opens in; ``blur_px`` the edge's Gaussian blur.
    """

    design: str
    shape: float
    theta_rad: float
    blur_px: float


def refine_notch(image: np.ndarray, start: tuple[float, float], outward: tuple[float, float],
                 size_px: float, designs: tuple[str, ...] = ("V", "U")) -> tuple[MarkLocation, NotchShape]:
    """Sub-pixel reference point of a V or U notch: a least-squares fit of a blurred edge model.

    ``I(p) = a + b C(p - c; theta, shape, sigma)`` with ``C`` from :func:`notch_coverage`,
    fitted on the disc of radius ``0.8 * size_px`` about the notch's bottom, where only its two
    sides show (not the film edge or a pad beyond it). Each design is fitted and the one with
    the smaller residual kept: a U fitted as a V (or the reverse) is off by a pixel or more,
    the same at every mark, which no interior-orientation residual would show.

    Parameters
    ----------
    image : ndarray, shape (H, W)
    start : (col, row)
        The notch's reference point within about a fifth of ``size_px``.
    outward : (dcol, drow)
        Roughly the direction in which the notch opens (to the film edge).
    size_px : float
        The notch's depth (about its width).
    designs : tuple of {'V', 'U'}

    Returns
    -------
    (MarkLocation, NotchShape)
        ``score`` is the correlation of the fitted model with the window, ``contrast`` the
        fitted ``b``, ``sigma_px`` from the residuals and the Jacobian.

    Raises
    ------
    MarkFitError
        When no design converges inside the window or the window is flat.
    """
    raw = np.asarray(image, dtype=np.float64)
    valid = np.isfinite(raw)          # pixels off the scan (a notch at its edge) do not count
    img = _fill_nan(raw)
    size = float(size_px)
    radius = 0.8 * size
    o = np.asarray(outward, dtype=float)
    o = o / max(float(np.hypot(*o)), 1e-12)
    theta0 = math.atan2(o[1], o[0])
    shape0 = {"V": _V_HALF_ANGLE_RAD, "U": 0.25 * size}
    best = None
    for design in designs:
        # Where along the notch's axis the bottom lies, on a grid: a start a third of the notch
        # off (a coarse position on the frame's edge) is outside the fit's reach.
        tries = [np.asarray(start, float) + t * size * o for t in np.linspace(-0.35, 0.35, 15)]
        costs = [_notch_cost(img, c, radius, design, theta0, shape0[design], 1.0, valid) for c in tries]
        if not np.isfinite(costs).any():
            continue
        c_start = tries[int(np.nanargmin(np.where(np.isfinite(costs), costs, np.nan)))]
        pts, vals, w = _disc_samples(img, c_start, radius, valid)
        if pts is None:
            continue

        residual, jacobian = _notch_residual(design, pts, vals, w)
        q0 = np.array([c_start[0], c_start[1], theta0, math.log(shape0[design]), 0.0])
        try:
            from scipy.optimize import least_squares   # here, not at the top: 0.5 s of a start-up

            fit = least_squares(residual, q0, jac=jacobian, method="lm", x_scale=np.array([1, 1, 0.1, 0.1, 0.1]),
                                xtol=1e-7, ftol=1e-9, max_nfev=300)
        except (ValueError, np.linalg.LinAlgError):
            continue
        q = fit.x
        lo, hi = _NOTCH_SHAPE_LIMITS[design](size)
        credible = (np.hypot(*(q[:2] - c_start)) <= 0.4 * size and abs(math.remainder(q[2] - theta0, 2 * math.pi)) <= 0.6
                    and lo <= math.exp(q[3]) <= hi and 0.1 <= math.exp(q[4]) <= 0.6 * size)
        if not credible:
            continue
        m = notch_coverage(design, pts - q[:2], q[2], math.exp(q[3]), math.exp(q[4]))
        r, ab = _linear_residual(m, vals, w)
        cost = _unexplained(r, vals, w)
        if best is None or cost < best[0]:
            best = (cost, design, fit, r, ab, vals, w)
    if best is None:
        raise MarkFitError("no notch model fits the window")
    cost, design, fit, r, ab, vals, w = best
    if abs(ab[1]) < 1e-9:
        raise MarkFitError("notch fit is flat (no contrast)")
    s2 = float((r ** 2).sum() / max(1.0, float((w > 0).sum()) - 7))
    try:
        cov = s2 * np.linalg.inv(fit.jac.T @ fit.jac)[:2, :2]
        sigma = float(math.sqrt(max(0.0, 0.5 * (cov[0, 0] + cov[1, 1]))))
    except np.linalg.LinAlgError:
        sigma = float("inf")
    score = math.sqrt(max(0.0, 1.0 - cost))
    loc = MarkLocation(float(fit.x[0]), float(fit.x[1]), score, float(ab[1]), sigma, f"notch-{design}")
    return loc, NotchShape(design, float(math.exp(fit.x[3])), float(fit.x[2]), float(math.exp(fit.x[4])))


def _notch_residual(design: str, pts: np.ndarray, vals: np.ndarray, w: np.ndarray):
    """The residual of :func:`refine_notch`'s fit and its Jacobian, both functions of
    ``q = (col, row, theta, log shape, log blur)``.

    The residual is the weighted misfit of ``vals = a + b C(q)`` at the least-squares
    ``(a, b)`` (a variable projection: ``r = P y`` with ``P`` the projector off the columns
    ``A = w [1, C]``). Its Jacobian is exact (Golub and Pereyra):
    ``dr/dq_k = -P dA_k ab - A+^T dA_k^T r``, with ``dA_k = w [0, dC/dq_k]`` from
    :func:`notch_coverage_jacobian`; five finite differences per step cost five times the
    model, and the model (Owen's T) is most of the fit's time.
    """
    memo: dict = {}

    def model(q):
        key = q.tobytes()
        if memo.get("key") != key:
            m = notch_coverage(design, pts - q[:2], q[2], math.exp(q[3]), math.exp(q[4]))
            r, ab = _linear_residual(m, vals, w)
            memo.update(key=key, m=m, r=r, ab=ab)
        return memo["m"], memo["r"], memo["ab"]

    def residual(q):
        return model(q)[1]

    def jacobian(q):
        m, r, ab = model(q)
        V = notch_coverage_jacobian(design, pts - q[:2], q[2], math.exp(q[3]), math.exp(q[4])) * w[:, None]
        A = np.column_stack([w, w * m])
        pinv = np.linalg.pinv(A)                           # (2, N): A+ = (A^T A)^-1 A^T
        proj = V - A @ (pinv @ V)                          # P dC_k, column by column
        return -ab[1] * proj - np.outer(pinv[1], r @ V)

    return residual, jacobian


_NOTCH_SHAPE_LIMITS = {"V": lambda size: (math.radians(5), math.radians(70)),   # half angle
                       "U": lambda size: (0.05 * size, 0.6 * size)}             # radius of the bottom


def _disc_samples(img: np.ndarray, centre: np.ndarray, radius: float, valid: np.ndarray | None = None):
    """Pixel positions, values and tapered weights (square roots) of the disc about ``centre``
    (only ``valid`` pixels, where given; None when the disc is not inside the window)."""
    H, W = img.shape
    R = int(math.ceil(radius)) + 1
    ic, ir = int(round(centre[0])), int(round(centre[1]))
    if not (R <= ic < W - R and R <= ir < H - R):
        return None, None, None
    rr, cc = np.mgrid[ir - R:ir + R + 1, ic - R:ic + R + 1]
    pts = np.column_stack([cc.ravel(), rr.ravel()]).astype(float)
    keep = np.hypot(*(pts - centre).T) < radius
    if valid is not None:
        keep &= valid[rr.ravel(), cc.ravel()]
    if keep.sum() < 12:
        return None, None, None
    pts = pts[keep]
    return pts, img[rr.ravel()[keep], cc.ravel()[keep]], np.sqrt(_taper(pts - centre, radius))


def _linear_residual(m: np.ndarray, vals: np.ndarray, w: np.ndarray):
    """Weighted residual of ``vals = a + b m`` at the least-squares ``(a, b)``, and ``(a, b)``."""
    A = np.column_stack([np.ones_like(m), m]) * w[:, None]
    ab, *_ = np.linalg.lstsq(A, vals * w, rcond=None)
    return vals * w - A @ ab, ab


def _notch_cost(img, centre, radius, design, theta, shape_param, sigma, valid=None) -> float:
    pts, vals, w = _disc_samples(img, centre, radius, valid)
    if pts is None:
        return float("nan")
    r, _ = _linear_residual(notch_coverage(design, pts - centre, theta, shape_param, sigma), vals, w)
    return _unexplained(r, vals, w)


def _unexplained(r: np.ndarray, vals: np.ndarray, w: np.ndarray) -> float:
    """The fraction of the window's (weighted) variance a fit leaves: comparable between
    places and designs, where the bare residual would favour a flat place."""
    wts = w ** 2
    mean = float((wts * vals).sum() / wts.sum())
    sst = float((wts * (vals - mean) ** 2).sum())
    return float((r ** 2).sum()) / sst if sst > 0 else float("inf")


# ------------------------------------------------------------------ window-level locator
def locate_mark(window: np.ndarray, shape: str | np.ndarray | None = None,
                size_px: float | None = None,
                outward: tuple[float, float] = (0.0, -1.0)) -> MarkLocation:
    """Find one fiducial mark in a window and fix its centre to a fraction of a pixel.

    Parameters
    ----------
    window : ndarray, shape (H, W) or (H, W, 3)
        The window (any numeric type; colour is reduced to luminance).
    shape : str, ndarray or None
        A shape hint (see :func:`render_mark`), a template image (its central
        pixel is the reference point), or None: then the mark is taken to be the
        window's dominant mirror-symmetric structure (see Notes).
    size_px : float, optional
        The mark's size for a shape hint; default a third of the window's shorter side.
    outward : (dcol, drow)
        For notches: direction to the film edge (see :func:`render_mark`).

    Returns
    -------
    MarkLocation
        In the window's pixel coordinates.

    Notes
    -----
    With ``shape=None`` the centre lies on the window's mirror axis (sub-pixel, by
    normalised mirror correlation; across the window's long side, or the stronger
    of the vertical and the horizontal one in a square window), at the mean
    position along that axis of the rows that are mirror-symmetric about it,
    weighted by their symmetry and contrast. Every step commutes with turning the
    window by 180 degrees, so the same mark is found whichever way it is read.
    """
    win = np.asarray(window, dtype=np.float32)
    if win.ndim == 3:
        win = win[:, :, :3] @ np.array([0.299, 0.587, 0.114], np.float32)
    win = _fill_nan(win)
    if shape is None:
        return _locate_by_mirror(win)
    if isinstance(shape, np.ndarray):
        tpl = np.asarray(shape, dtype=np.float32)
        if tpl.ndim == 3:
            tpl = tpl[:, :, :3] @ np.array([0.299, 0.587, 0.114], np.float32)
        if tpl.shape[0] % 2 == 0 or tpl.shape[1] != tpl.shape[0]:
            n = max(tpl.shape) | 1
            pad = np.full((n, n), float(np.median(tpl)), np.float32)
            pad[:tpl.shape[0], :tpl.shape[1]] = tpl
            tpl = pad
        kind = None
    else:
        size = size_px if size_px is not None else min(win.shape) / 3.0
        tpl = render_mark(shape, size, outward=outward)
        kind = shape
    score = match_template(win, tpl)
    col, row, _ = subpixel_peak(score)
    if kind in POINT_SYMMETRIC:
        radius = 0.5 * (tpl.shape[0] - 1) * 0.95
        return refine_point_symmetry(win, (col, row), radius)
    if kind == "notch":
        return refine_notch(win, (col, row), outward, size)[0]
    return refine_template(win, tpl, (col, row))


def _mirror_profile(win: np.ndarray, axis: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised correlation of the window with its mirror image about every axis position.

    Returns the axis positions (in half pixels: ``t = 2 * a``) and the scores, for
    mirror axes parallel to ``axis`` 0 (a vertical axis at column ``a``) or 1.
    """
    img = win if axis == 0 else win.T
    n = img.shape[1]
    # Row-wise autoconvolution, summed over rows: S(t) = sum I(c) I(t - c).
    nfft = next_fast_len(2 * n - 1, real=True)
    fa = rfft(img, nfft, axis=1)
    s = irfft(fa * fa, nfft, axis=1).sum(axis=0)[:2 * n - 1]
    sq = irfft(rfft(img ** 2, nfft, axis=1) * rfft(np.ones_like(img), nfft, axis=1),
               nfft, axis=1).sum(axis=0)[:2 * n - 1]
    t = np.arange(2 * n - 1)
    # A mirror axis near the window's edge compares too few columns to mean anything.
    overlap = np.minimum(t + 1, 2 * n - 1 - t)
    ok = overlap >= 0.4 * n
    score = np.where(ok, s / np.maximum(sq, 1e-12), -1.0)
    return t, score


def _locate_by_mirror(win: np.ndarray) -> MarkLocation:
    # Edges, not grey levels: a flat area is mirror-symmetric about any axis.
    sigma = max(1.0, min(win.shape) / 150.0)
    edges = ndimage.gaussian_gradient_magnitude(win.astype(np.float64), sigma)
    best = []
    for axis in (0, 1):
        t, sc = _mirror_profile(edges, axis)
        i = int(np.argmax(sc))
        dt = parabolic_peak_offset(sc[i - 1], sc[i], sc[i + 1]) if 0 < i < len(sc) - 1 else 0.0
        best.append(((t[i] + dt) / 2.0, float(sc[i])))
    (a_col, s_col), (a_row, s_row) = best
    H, W = win.shape
    # A side mark's window is long along the side; its mirror axis runs across it.
    if W > 1.3 * H:
        vertical = True
    elif H > 1.3 * W:
        vertical = False
    else:
        vertical = s_col >= s_row
    if vertical:
        col, row, score = a_col, _along_axis(win, a_col), s_col
    else:
        row, col, score = a_row, _along_axis(win.T, a_row), s_row
    lo, hi = np.percentile(win, [5, 95])
    return MarkLocation(float(col), float(row), score, float(hi - lo), float("nan"), "mirror-symmetry")


def _along_axis(img: np.ndarray, a: float) -> float:
    """Where along a vertical mirror axis at column ``a`` the mirror-symmetric structure lies.

    Each row is weighted by how mirror-symmetric it is about ``a`` (correlation of its
    two halves) times its contrast; the weighted mean row is returned. Scene rows are
    not symmetric, flat rows have no contrast: the mark's rows carry the weight.
    """
    n = img.shape[1]
    D = int(min(a, n - 1 - a))
    if D < 2:
        return float((img.shape[0] - 1) / 2)
    d = np.arange(1, D + 1, dtype=float)
    rows = np.arange(img.shape[0], dtype=float)
    src = img.astype(np.float64)
    R = len(rows)
    right = ndimage.map_coordinates(src, [np.repeat(rows, D), np.tile(a + d, R)], order=1).reshape(R, D)
    left = ndimage.map_coordinates(src, [np.repeat(rows, D), np.tile(a - d, R)], order=1).reshape(R, D)
    both = np.concatenate([left, right], axis=1)
    mu = both.mean(axis=1, keepdims=True)
    l, r = left - mu, right - mu
    den = np.sqrt((l * l).sum(axis=1) * (r * r).sum(axis=1))
    sym = np.where(den > 0, (l * r).sum(axis=1) / np.maximum(den, 1e-12), 0.0)
    w = np.clip(sym, 0.0, None) ** 2 * both.std(axis=1)
    if w.sum() <= 0:
        return float((img.shape[0] - 1) / 2)
    return float((rows * w).sum() / w.sum())


# ------------------------------------------------------------------ appearance consensus
def _dihedral(w: np.ndarray) -> np.ndarray:
    """The 8 turns and mirrorings of square windows ``(..., n, n)``, shape ``(..., 8, n, n)``."""
    out = []
    for k in range(4):
        for f in (0, 1):
            out.append(np.rot90(w[..., :, ::-1] if f else w, k, axes=(-2, -1)))
    return np.stack(out, axis=-3)


def dihedral_correlation(windows, others=None, highpass_px: float | None = None) -> np.ndarray:
    """Normalised correlation of square windows with each other, the best over turns and mirrorings.

    The marks of one camera are copies of one or two designs, each turned to its place
    (a notch points outwards, diagonal arms point at their corner): two windows
    centred on two marks correlate highly under one of the 8 turns and mirrorings.

    Parameters
    ----------
    windows : sequence of ndarray, shape (n, n)
        Equal-sized windows centred on the candidates (odd ``n``).
    others : sequence of ndarray, shape (n, n), optional
        Compare ``windows`` with these instead of with each other.
    highpass_px : float, optional
        Gaussian sigma of a high-pass applied first (an exposure gradient does not count).

    Returns
    -------
    ndarray, shape (len(windows), len(others or windows))
        -1..1; with ``others`` None the diagonal is -1 (a window is not its own look-alike).
    """
    def prepare(ws):
        # all windows at once: zero mean and unit norm over the inscribed disc, zero outside it
        w = np.array([highpass(np.asarray(x, np.float32), highpass_px) if highpass_px is not None
                      else np.asarray(x, np.float32) for x in ws], np.float64)
        n = w.shape[-1]
        yy, xx = np.mgrid[0:n, 0:n] - (n - 1) / 2.0
        disc = np.hypot(xx, yy) <= (n - 1) / 2.0
        mean = w[:, disc].mean(axis=1)
        v = np.where(disc, w - mean[:, None, None], 0.0)
        nrm = np.sqrt((v ** 2).sum(axis=(1, 2)))
        return v / np.where(nrm > 0, nrm, 1.0)[:, None, None]

    a = prepare(windows)
    b = a if others is None else prepare(others)
    flat = _dihedral(b).reshape(len(b), 8, -1)
    corr = np.einsum("id,jvd->ijv", a.reshape(len(a), -1), flat).max(axis=2)
    if others is None:
        np.fill_diagonal(corr, -1.0)
    return corr
