"""Drawing helpers shared by the stages' debug images (cv2, PNG).

Conventions: images are BGR uint8 (cv2's order); points are ``(col, row)`` in
the image drawn on, floats allowed (drawn with sub-pixel precision by cv2's
``shift``). Vectors and ellipses are drawn *exaggerated* by a stated factor, and
every picture that does so says the factor in its legend. Nothing here is called
unless a stage was given a ``debug_dir``.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

__all__ = [
    "COLOURS",
    "to_bgr",
    "save_png",
    "encode_png",
    "draw_cross",
    "draw_marker",
    "draw_markers",
    "draw_vector",
    "draw_ellipse",
    "draw_text",
    "draw_legend",
    "draw_scale_bar",
    "colour_map",
    "nice_number",
    "exaggeration_for",
]

COLOURS = {  # BGR
    "tie": (150, 150, 150),
    "control": (40, 40, 220),
    "check": (200, 120, 0),
    "ok": (60, 170, 60),
    "bad": (40, 40, 220),
    "warn": (0, 160, 230),
    "vector": (200, 0, 200),
    "ellipse": (0, 140, 255),
    "text": (20, 20, 20),
    "station": (0, 0, 0),
}

_SHIFT = 4                      # cv2 sub-pixel drawing: coordinates * 2**4
_ONE = 1 << _SHIFT


def _fx(v: float) -> int:
    return int(round(float(v) * _ONE))


def to_bgr(image: np.ndarray) -> np.ndarray:
    """Grey float/uint image to a BGR uint8 picture (percentile stretch for floats)."""
    from pipeline.scan import to_uint8

    if image.dtype != np.uint8:
        image = to_uint8(np.asarray(image, dtype=np.float32))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    return image.copy()


# zlib level 3, not libpng's usual 6: on the debug images of the nominal strip (photo
# overviews with marks drawn on them, and diagrams) level 6 cost 6.5 s of CPU and gave
# 32.2 MB, level 3 2.5 s and 31.5 MB (the photos compress better at 3 than at 6 with
# libpng's adaptive filters; the diagrams grow by about a third, a few tens of kB each).
# cv2.imwrite's own default (level 1, run-length strategy) is as fast but writes a
# photo overview twice as large. Measured in debug24 (README, *Reading the debug images*).
PNG_COMPRESSION = 3


def encode_png(image: np.ndarray, compression: int = PNG_COMPRESSION) -> bytes:
    """PNG bytes of a BGR (or grey) uint8 picture at zlib level ``compression`` (0-9)."""
    ok, buf = cv2.imencode(".png", image, [cv2.IMWRITE_PNG_COMPRESSION, int(compression)])
    if not ok:
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


def save_png(path: str | Path, image: np.ndarray) -> Path:
    """Write a PNG atomically (the folder is created)."""
    from pipeline.project import atomic_write_bytes

    return atomic_write_bytes(path, encode_png(image))


def draw_cross(img: np.ndarray, pt, size: float = 6, colour=COLOURS["ok"], thickness: int = 1) -> None:
    c, r = float(pt[0]), float(pt[1])
    cv2.line(img, (_fx(c - size), _fx(r)), (_fx(c + size), _fx(r)), colour, thickness, cv2.LINE_AA, _SHIFT)
    cv2.line(img, (_fx(c), _fx(r - size)), (_fx(c), _fx(r + size)), colour, thickness, cv2.LINE_AA, _SHIFT)


def draw_marker(img: np.ndarray, pt, kind: str = "dot", size: float = 4, colour=COLOURS["tie"],
                thickness: int = 1) -> None:
    """``kind``: 'dot' (filled circle), 'circle', 'triangle', 'square', 'cross'."""
    c, r = float(pt[0]), float(pt[1])
    if not (math.isfinite(c) and math.isfinite(r)):
        return
    if kind == "dot":
        cv2.circle(img, (_fx(c), _fx(r)), _fx(size), colour, -1, cv2.LINE_AA, _SHIFT)
    elif kind == "circle":
        cv2.circle(img, (_fx(c), _fx(r)), _fx(size), colour, thickness, cv2.LINE_AA, _SHIFT)
    elif kind == "triangle":
        pts = np.array([[c, r - size], [c - 0.87 * size, r + 0.5 * size], [c + 0.87 * size, r + 0.5 * size]])
        cv2.polylines(img, [np.round(pts * _ONE).astype(np.int32)], True, colour, thickness, cv2.LINE_AA, _SHIFT)
    elif kind == "square":
        cv2.rectangle(img, (_fx(c - size), _fx(r - size)), (_fx(c + size), _fx(r + size)), colour,
                      thickness, cv2.LINE_AA, _SHIFT)
    else:
        draw_cross(img, pt, size, colour, thickness)


def draw_markers(img: np.ndarray, pts, kind="dot", size: float = 4, colours=COLOURS["tie"],
                 thickness: int = 1) -> None:
    """:func:`draw_marker` for every point of ``pts`` (``(N, 2)``, col, row), in order: the
    same pixels, with the fixed-point coordinates computed on the whole array, not point
    by point (thousands of tie points a picture). ``kind``: one kind or one a point;
    ``colours``: one BGR colour or ``(N, 3)``. The kinds ``dot``, ``square`` and
    ``cross`` are drawn here; any other goes through :func:`draw_marker`."""
    pts = np.asarray(pts, dtype=float).reshape(-1, 2)
    n = len(pts)
    kinds = [kind] * n if isinstance(kind, str) else list(kind)
    if np.ndim(colours) == 1:
        cols = [tuple(int(v) for v in colours)] * n
    else:
        cols = [tuple(c) for c in np.asarray(colours).astype(int).tolist()]
    ok = np.isfinite(pts).all(axis=1)
    pts = np.where(ok[:, None], pts, 0.0)       # not drawn; kept out of the integer cast
    # np.rint rounds half to even like round() in _fx; * 2**_SHIFT is exact in floats.
    c, r = pts[:, 0], pts[:, 1]
    fx = lambda v: np.rint(v * _ONE).astype(np.int64).tolist()
    cc, rr, c0, c1, r0, r1 = fx(c), fx(r), fx(c - size), fx(c + size), fx(r - size), fx(r + size)
    rad = _fx(size)
    for i in np.flatnonzero(ok).tolist():
        col, k = cols[i], kinds[i]
        if k == "dot":
            cv2.circle(img, (cc[i], rr[i]), rad, col, -1, cv2.LINE_AA, _SHIFT)
        elif k == "square":
            cv2.rectangle(img, (c0[i], r0[i]), (c1[i], r1[i]), col, thickness, cv2.LINE_AA, _SHIFT)
        elif k == "cross":
            cv2.line(img, (c0[i], rr[i]), (c1[i], rr[i]), col, thickness, cv2.LINE_AA, _SHIFT)
            cv2.line(img, (cc[i], r0[i]), (cc[i], r1[i]), col, thickness, cv2.LINE_AA, _SHIFT)
        else:
            draw_marker(img, pts[i], k, size, col, thickness)


def draw_vector(img: np.ndarray, pt, vec, scale: float, colour=COLOURS["vector"], thickness: int = 1) -> None:
    """Arrow from ``pt`` along ``vec * scale`` (``vec`` in the picture's axes)."""
    c, r = float(pt[0]), float(pt[1])
    dc, dr = float(vec[0]) * scale, float(vec[1]) * scale
    if not all(map(math.isfinite, (c, r, dc, dr))):
        return
    length = math.hypot(dc, dr)
    if length <= 8:   # too short for a readable head (cv2 refuses a zero tip)
        cv2.line(img, (_fx(c), _fx(r)), (_fx(c + dc), _fx(r + dr)), colour, thickness, cv2.LINE_AA, _SHIFT)
        return
    cv2.arrowedLine(img, (_fx(c), _fx(r)), (_fx(c + dc), _fx(r + dr)), colour, thickness, cv2.LINE_AA,
                    _SHIFT, min(0.25, 10.0 / length) if length > 40 else 0.25)


def draw_ellipse(img: np.ndarray, pt, cov, scale: float, colour=COLOURS["ellipse"], thickness: int = 1) -> None:
    """Standard-error ellipse of the 2 x 2 covariance ``cov`` (in the picture's axes,
    squared units), its semi-axes multiplied by ``scale``."""
    cov = np.asarray(cov, dtype=float)
    if not np.all(np.isfinite(cov)):
        return
    w, v = np.linalg.eigh(0.5 * (cov + cov.T))
    w = np.sqrt(np.clip(w, 0.0, None)) * scale
    angle = math.degrees(math.atan2(v[1, 1], v[0, 1]))
    axes = (max(_fx(w[1]), 1), max(_fx(w[0]), 1))
    cv2.ellipse(img, (_fx(pt[0]), _fx(pt[1])), axes, angle, 0, 360, colour, thickness, cv2.LINE_AA, _SHIFT)


def _ascii(text: str) -> str:
    # cv2's Hershey fonts draw ASCII only; anything else would print as '?'s anyway.
    return "".join(ch if 32 <= ord(ch) < 127 else "?" for ch in str(text))


def draw_text(img: np.ndarray, pt, text: str, colour=COLOURS["text"], scale: float = 0.45,
              thickness: int = 1, background=(255, 255, 255)) -> None:
    """Text with its baseline-left at ``pt``, on a light box so it reads on any image."""
    text = _ascii(text)
    (w, h), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thickness)
    x, y = int(round(pt[0])), int(round(pt[1]))
    if background is not None:
        cv2.rectangle(img, (x - 1, y - h - 2), (x + w + 1, y + base), background, -1)
    cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, scale, colour, thickness, cv2.LINE_AA)


def draw_legend(img: np.ndarray, lines: list[tuple[str, tuple]], origin=(10, 20), scale: float = 0.45) -> None:
    """Lines of ``(text, colour)`` in the top-left corner."""
    x, y = origin
    step = int(22 * scale / 0.45)
    for text, colour in lines:
        cv2.rectangle(img, (x, y - 9), (x + 12, y + 1), colour, -1)
        draw_text(img, (x + 18, y), text, scale=scale)
        y += step


def nice_number(x: float) -> float:
    """1, 2 or 5 times a power of ten, not above ``x`` (for scale bars)."""
    if not (x > 0 and math.isfinite(x)):
        return 1.0
    e = math.floor(math.log10(x))
    for m in (5, 2, 1):
        if m * 10 ** e <= x:
            return m * 10 ** e
    return 10 ** e


def exaggeration_for(lengths: np.ndarray, target_px: float, picture_per_unit: float) -> float:
    """A round exaggeration factor that draws the median of ``lengths`` (in ground or
    photo units) about ``target_px`` long, given ``picture_per_unit`` px per unit."""
    lengths = np.asarray(lengths, dtype=float)
    lengths = lengths[np.isfinite(lengths) & (lengths > 0)]
    if lengths.size == 0 or picture_per_unit <= 0:
        return 1.0
    raw = target_px / (float(np.median(lengths)) * picture_per_unit)
    return max(nice_number(raw), 1.0) if raw >= 1 else nice_number(raw)


def draw_scale_bar(img: np.ndarray, px_per_unit: float, unit: str, origin=None, max_px: float = 200) -> None:
    """A bar of a round length in ``unit`` at the bottom left."""
    if not (px_per_unit > 0):
        return
    length = nice_number(max_px / px_per_unit)
    bar = length * px_per_unit
    x, y = origin if origin is not None else (15, img.shape[0] - 20)
    cv2.rectangle(img, (int(x), int(y) - 4), (int(x + bar), int(y)), COLOURS["text"], -1)
    label = f"{length:g} {unit}"
    draw_text(img, (x, y - 8), label)


def colour_map(values: np.ndarray, vmin: float | None = None, vmax: float | None = None,
               cmap: int = cv2.COLORMAP_VIRIDIS) -> np.ndarray:
    """BGR colours ``(N, 3)`` uint8 for values (non-finite ones grey)."""
    v = np.asarray(values, dtype=float).ravel()
    ok = np.isfinite(v)
    out = np.full((v.size, 3), 128, np.uint8)
    if not ok.any():
        return out
    lo = np.nanmin(v[ok]) if vmin is None else vmin
    hi = np.nanmax(v[ok]) if vmax is None else vmax
    t = np.clip((v[ok] - lo) / max(hi - lo, 1e-12), 0, 1)
    lut = cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cmap).reshape(256, 3)
    out[ok] = lut[np.round(t * 255).astype(int)]
    return out
