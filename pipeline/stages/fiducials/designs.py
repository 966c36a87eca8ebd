"""The mark designs: their templates, turns and mirrorings."""

from __future__ import annotations

import math

import cv2
import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import parabolic_peak_offset
from pipeline.stages.marks import POINT_SYMMETRIC, render_mark

from .verdict import FiducialError


# The eight turns and mirrorings of the mark pattern, as seen on the screen
# (col right, row down), acting on pixel-frame vectors.
_DIHEDRAL = {
    "nominal": np.array([[1, 0], [0, 1]]),
    "turned 90 degrees clockwise": np.array([[0, -1], [1, 0]]),
    "turned 180 degrees": np.array([[-1, 0], [0, -1]]),
    "turned 90 degrees counter-clockwise": np.array([[0, 1], [-1, 0]]),
    "mirrored left-right": np.array([[-1, 0], [0, 1]]),
    "mirrored top-bottom": np.array([[1, 0], [0, -1]]),
    "mirrored about the main diagonal": np.array([[0, 1], [1, 0]]),
    "mirrored about the anti-diagonal": np.array([[0, -1], [-1, 0]]),
}


def _template_symmetry(tpl: np.ndarray) -> tuple[float, tuple[float, float]]:
    """How point-symmetric a template is, and about which point.

    The autoconvolution of the zero-mean template peaks at twice the offset of its
    centre of symmetry from the central pixel; its value there (normalised) is 1 for a
    perfectly symmetric mark. Returns ``(score, (dcol, drow))``.
    """
    a = np.asarray(tpl, np.float64)
    a = a - a.mean()
    e = float((a * a).sum())
    if e <= 0:
        return 0.0, (0.0, 0.0)
    from scipy.signal import fftconvolve
    conv = fftconvolve(a, a, mode="full") / e        # lag (0, 0) at index (n - 1, m - 1)
    n, m = a.shape
    reach = max(2, min(n, m) // 3)
    sub = conv[n - 1 - reach:n + reach, m - 1 - reach:m + reach]
    r, c = np.unravel_index(int(np.argmax(sub)), sub.shape)
    dr = _parabola(*sub[r - 1:r + 2, c]) if 0 < r < sub.shape[0] - 1 else 0.0
    dc = _parabola(*sub[r, c - 1:c + 2]) if 0 < c < sub.shape[1] - 1 else 0.0
    return float(sub[r, c]), (0.5 * (c + dc - reach), 0.5 * (r + dr - reach))


def _centred(tpl: np.ndarray, offset: tuple[float, float]) -> np.ndarray:
    """The template moved so that its centre of symmetry is its central pixel."""
    shift = np.float32([[1, 0, -offset[0]], [0, 1, -offset[1]]])
    return cv2.warpAffine(np.asarray(tpl, np.float32), shift, tpl.shape[::-1], flags=cv2.INTER_CUBIC,
                          borderMode=cv2.BORDER_REPLICATE)


def _template_cover(tpl: np.ndarray) -> np.ndarray:
    """Where a template image shows the mark (0..1): far from its background level, either polarity."""
    t = np.asarray(tpl, np.float32)
    bg = float(np.median(t))
    dev = np.abs(t - bg)
    return np.clip(dev / max(float(np.percentile(dev, 99)), 1e-6) * 2.0 - 0.5, 0, 1).astype(np.float32)


def _outward_px(xy_mm: np.ndarray, A_px_per_mm: np.ndarray) -> tuple[float, float]:
    """Direction from the format centre to a mark, in the scan's pixel frame."""
    v = A_px_per_mm @ np.asarray(xy_mm, float)
    n = np.hypot(*v)
    return (0.0, -1.0) if n == 0 else (float(v[0] / n), float(v[1] / n))


def _coarse_templates(shape: str, camera: Camera, size_px: float, line_px: float | None):
    """(template, outward direction or None) for the coarse search."""
    if shape == "notch":
        # Notches point outwards: along the axes at the sides, the diagonals at the corners.
        xy = camera.fiducials_mm
        q = np.column_stack([xy[:, 0], -xy[:, 1]])
        steps = {int(round(math.degrees(math.atan2(p[1], p[0])) / 45.0)) % 8
                 for G in _DIHEDRAL.values() for p in q @ G.T}
        dirs = [(math.cos(math.radians(45 * k)), math.sin(math.radians(45 * k))) for k in sorted(steps)]
        return [(_render(shape, size_px, o), o) for o in dirs]
    if shape == "template":
        return [(_template_image(camera, size_px), None)]
    return [(render_mark(_base(shape), size_px, line_px=line_px, angle_deg=_arms_deg(shape)), None)]


def _template_image(camera: Camera, size_px: float) -> np.ndarray:
    """The certificate's template image, scaled so that its width is the mark size and margins."""
    img = cv2.imread(str(camera.mark_template), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FiducialError(f"template {camera.mark_template} cannot be read")
    n = int(round(size_px * 1.7)) | 1
    t = cv2.resize(img.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    return (t - t.min()) / max(float(np.ptp(t)), 1e-6)


def _highpass_px(size_px: float, shape: str | None = None) -> float:
    """High-pass scale for correlation: keeps a mark's lines, drops the scene behind it.

    A notch is one solid wedge: only the background far larger than it is removed.
    """
    if shape in ("notch", "notch_edge", "template"):
        return max(3.0, 2.0 * size_px)
    return max(1.5, 0.25 * size_px)


def _render(shape: str, size_px: float, outward):
    """The template of a mark at full scale."""
    return render_mark(_base(shape), size_px, outward=outward, angle_deg=_arms_deg(shape))


def _base(shape: str | None) -> str | None:
    """``'cross@45'`` (a cross turned by 45 degrees) -> ``'cross'``."""
    return shape.split("@")[0] if shape else shape


def _arms_deg(shape: str | None) -> float:
    return float(shape.split("@")[1]) if shape and "@" in shape else 0.0


def _parabola(a: float, b: float, c: float) -> float:
    """The sub-pixel offset of a peak from three samples (the project's one helper)."""
    return parabolic_peak_offset(a, b, c)


# Without a shape hint: the point-symmetric designs, arms upright and diagonal (either polarity),
# and notches cut into the frame's edge.
NO_HINT_SHAPES = ("cross", "cross@45", "dot", "ring", "circle_cross", "circle_cross@45", "notch_edge")
NO_HINT_FALLBACK = ("notch",)  # searched too when those leave marks unfound (slower: 8 directions)
BLOB_DESIGNS = ("dot",)        # designs that fit any compact blob: cross-checked as notches
SYMMETRIC_NO_HINT = tuple(sh for sh in NO_HINT_SHAPES if sh.split("@")[0] in POINT_SYMMETRIC)
