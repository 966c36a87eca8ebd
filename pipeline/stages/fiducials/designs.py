"""The mark designs as data: one row of :data:`DESIGNS` per design, and their templates.

A row says how the design looks (its shape for :func:`pipeline.stages.marks.render_mark`,
the turn of its arms, its polarity), whether it is point-symmetric or oriented (a notch
points outwards), how its candidates are found and scored (template correlation, or the
depth profile of the frame's edge), how its centre is refined (point symmetry, the notch's
edge model, a template fit, the edge profile), and when it is searched without a hint
(first, or as a fallback). The search reads these fields; it parses no names.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import cv2
import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import parabolic_peak_offset
from pipeline.stages.marks import render_mark

from .errors import FiducialError


@dataclass(frozen=True)
class Design:
    """One mark design: how it looks, is searched, scored and centred."""

    name: str                   # in messages: "cross@45" is a cross with its arms turned by 45 degrees
    mark: str                   # render_mark's shape; "template": the camera file's template image
    hint: str | None = None     # the camera file's shape hint it answers (fiducial_mark.shape)
    arms_deg: float = 0.0       # its arms turned by this (an X is a cross at 45 degrees)
    polarity: str = "both"      # bright or dark: match_template's polarity ("both": either)
    symmetric: bool = True      # unchanged by a half turn: centred by point symmetry
    oriented: bool = False      # points outwards (a notch): one template per direction, checked by it
    candidates: str = "template"   # "template": correlation peaks; "edge profile": bumps of the frame's edge
    refine: str = "symmetry"    # "symmetry", "notch" (its edge model), "template" (a fit) or "edge profile"
    solid: bool = False         # one solid shape: only the background far larger than it is high-passed away
    no_hint: str | None = None  # searched without a hint: "first", or as a "fallback" when those leave marks unfound
    blob: bool = False          # fits any compact blob (a U notch's body): cross-checked as a notch
    also: str | None = None     # with this design's hint, that design is searched too

    @property
    def template_scored(self) -> bool:
        """Its marks' score is a template correlation (an edge notch's is the depth of its bump
        in the frame's edge, which no template's correlation can be weighed against)."""
        return self.candidates == "template"


# Without a shape hint: the point-symmetric designs, arms upright and diagonal (either polarity),
# and notches cut into the frame's edge, first; notches inside the format (slower: 8 directions)
# when those leave marks unfound. The order is the search's (a tie between designs keeps it).
DESIGNS = (
    Design("cross", "cross", hint="cross", no_hint="first"),
    Design("cross@45", "cross", hint="cross", arms_deg=45.0, no_hint="first"),
    Design("dot", "dot", hint="dot", no_hint="first", blob=True),
    Design("ring", "ring", hint="ring", no_hint="first"),
    Design("circle_cross", "circle_cross", hint="circle_cross", no_hint="first"),
    Design("circle_cross@45", "circle_cross", hint="circle_cross", arms_deg=45.0, no_hint="first"),
    Design("notch_edge", "notch", hint="notch", symmetric=False, oriented=True, candidates="edge profile",
           refine="edge profile", solid=True, no_hint="first"),
    Design("notch", "notch", hint="notch", symmetric=False, oriented=True, refine="notch", solid=True,
           no_hint="fallback", also="notch_edge"),
    Design("template", "template", symmetric=False, refine="template", solid=True),
)
"""Every design the global search knows, in its order."""

DESIGN = {d.name: d for d in DESIGNS}
"""The designs by name; a camera file's shape hint is the name of its upright design."""


def no_hint_designs(when: str = "first") -> tuple[Design, ...]:
    """The designs searched without a hint: ``'first'`` or as a ``'fallback'``."""
    return tuple(d for d in DESIGNS if d.no_hint == when)


def hinted_designs(shape: str) -> list[Design]:
    """The designs a camera file's shape hint names: its own, and the one it brings along (a
    notch inside the format, or cut into the film's edge)."""
    d = DESIGN[shape]
    return [d] + ([DESIGN[d.also]] if d.also else [])


def symmetric_no_hint() -> tuple[Design, ...]:
    """The point-symmetric designs searched without a hint (the smaller-size search's)."""
    return tuple(d for d in no_hint_designs() if d.symmetric)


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
    conv = _autoconvolution(a) / e                    # lag (0, 0) at index (n - 1, m - 1)
    n, m = a.shape
    reach = max(2, min(n, m) // 3)
    sub = conv[n - 1 - reach:n + reach, m - 1 - reach:m + reach]
    r, c = np.unravel_index(int(np.argmax(sub)), sub.shape)
    dr = _parabola(*sub[r - 1:r + 2, c]) if 0 < r < sub.shape[0] - 1 else 0.0
    dc = _parabola(*sub[r, c - 1:c + 2]) if 0 < c < sub.shape[1] - 1 else 0.0
    return float(sub[r, c]), (0.5 * (c + dc - reach), 0.5 * (r + dr - reach))


def _autoconvolution(a: np.ndarray) -> np.ndarray:
    """``scipy.signal.fftconvolve(a, a, mode="full")`` of a real 2-D array, by its own steps
    (padded to the next fast lengths, ``rfftn``, the product, ``irfftn``, cut to the full
    size): the same numbers without importing scipy.signal, which pulls in scipy.stats
    (0.4 s of a process's first scan at load 5)."""
    from scipy import fft as sp_fft
    shape = [2 * d - 1 for d in a.shape]
    fshape = [sp_fft.next_fast_len(d, True) for d in shape]
    sp = sp_fft.rfftn(a, fshape, axes=(0, 1))
    return sp_fft.irfftn(sp * sp, fshape, axes=(0, 1))[:shape[0], :shape[1]].copy()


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


def _coarse_templates(design: Design, camera: Camera, size_px: float):
    """(template, outward direction or None) for the coarse search."""
    if design.oriented:
        # Notches point outwards: along the axes at the sides, the diagonals at the corners.
        xy = camera.fiducials_mm
        q = np.column_stack([xy[:, 0], -xy[:, 1]])
        steps = {int(round(math.degrees(math.atan2(p[1], p[0])) / 45.0)) % 8
                 for G in _DIHEDRAL.values() for p in q @ G.T}
        dirs = [(math.cos(math.radians(45 * k)), math.sin(math.radians(45 * k))) for k in sorted(steps)]
        return [(_render(design, size_px, o), o) for o in dirs]
    if design.mark == "template":
        return [(_template_image(camera, size_px), None)]
    return [(_render(design, size_px, None), None)]   # cached: every scan of a batch asks the same sizes


def _template_image(camera: Camera, size_px: float) -> np.ndarray:
    """The certificate's template image, scaled so that its width is the mark size and margins."""
    img = cv2.imread(str(camera.mark_template), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FiducialError(f"template {camera.mark_template} cannot be read")
    n = int(round(size_px * 1.7)) | 1
    t = cv2.resize(img.astype(np.float32), (n, n), interpolation=cv2.INTER_AREA)
    return (t - t.min()) / max(float(np.ptp(t)), 1e-6)


def _highpass_px(size_px: float, design: Design | None = None) -> float:
    """High-pass scale for correlation: keeps a mark's lines, drops the scene behind it.

    A notch is one solid wedge: only the background far larger than it is removed.
    """
    if design is not None and design.solid:
        return max(3.0, 2.0 * size_px)
    return max(1.5, 0.25 * size_px)


def _render(design: Design, size_px: float, outward):
    """The template of a mark at full scale (read-only, kept: a scan's marks share one size,
    and rendering a big mark's supersampled template costs more than matching it)."""
    # only a notch has a direction (render_mark reads ``outward`` for notches alone)
    key = None if outward is None or design.mark != "notch" else tuple(float(v) for v in outward)
    signs = () if key is None else tuple(math.copysign(1.0, v) for v in key)    # -0.0 is its own key
    return _rendered(design.mark, design.arms_deg, float(size_px), key, signs)


@functools.lru_cache(maxsize=128)
def _rendered(mark: str, arms_deg: float, size_px: float, outward, signs) -> np.ndarray:
    tpl = render_mark(mark, size_px, outward=outward, angle_deg=arms_deg)
    tpl.flags.writeable = False
    return tpl


def _parabola(a: float, b: float, c: float) -> float:
    """The sub-pixel offset of a peak from three samples (the project's one helper)."""
    return parabolic_peak_offset(a, b, c)

