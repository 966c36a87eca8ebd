"""The debug image of stage 1: the overview with every mark, a chip of each, the verdict."""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import apply_homogeneous
from pipeline.scan import Scan, to_uint8
from pipeline.types import FiducialMark, InteriorOrientation

from .coarse import CoarseSolution
from .verdict import _distinct


# ------------------------------------------------------------------ debug image
def _debug_overview(scan: Scan) -> np.ndarray:
    level = scan.level_for(1024)
    return scan.overview(level) if level > 0 else scan.read_window(0, 0, scan.shape[0], scan.shape[1])


_VERDICT_COLOURS = {"ok": (0, 200, 0), "unverified": (0, 190, 255), "failed": (0, 0, 255)}


def _draw_debug(out_dir: Path, scan: Scan, camera: Camera, marks: list[FiducialMark],
                io: InteriorOrientation | None, ctx: dict, verdict: tuple[str, list] = ("ok", [])) -> Path:
    """Overview with every mark (id, status) beside a chip of each mark with its residual vector;
    a banner on top gives the verdict (green ok, amber unverified, red failed) and its reasons."""
    out_dir.mkdir(parents=True, exist_ok=True)
    ov = ctx["overview"]
    k = 2 ** ctx.get("level", round(math.log2(max(1.0, scan.shape[0] / ov.shape[0]))))
    view_scale = min(1.0, 900.0 / max(ov.shape))
    ov8 = cv2.resize(to_uint8(ov), None, fx=view_scale, fy=view_scale, interpolation=cv2.INTER_AREA)
    canvas = cv2.cvtColor(ov8, cv2.COLOR_GRAY2BGR)
    colours = {"ok": (0, 200, 0), "rejected": (0, 140, 255), "missing": (0, 0, 255)}
    sol: CoarseSolution | None = ctx.get("coarse")
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    f = view_scale / k
    for m in marks:
        if m.status == "missing":
            if sol is None:
                continue
            c = (apply_homogeneous(sol.mm_to_overview, mm_of[m.id][None])[0] + 0.5) * k - 0.5
        else:
            c = np.array([m.col_px, m.row_px])
        p = (int(round(c[0] * f)), int(round(c[1] * f)))
        cv2.circle(canvas, p, 12, colours[m.status], 2, cv2.LINE_AA)
        label = f"{m.id} {m.status}"
        x = p[0] + 14 if p[0] < canvas.shape[1] - 110 else p[0] - 14 - 9 * len(label)
        y = p[1] - 6 if p[1] > 30 else p[1] + 24
        cv2.putText(canvas, label, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colours[m.status], 1, cv2.LINE_AA)
    title = f"{scan.name}  " + (f"{io.model} rms {io.rms_um:.1f} um  pixel {io.pixel_size_um[0]:.2f}x"
                                f"{io.pixel_size_um[1]:.2f} um  rot {io.rotation_deg:+.3f} deg"
                                if io is not None else "no fit")
    cv2.putText(canvas, title, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 0), 1, cv2.LINE_AA)
    gain = _residual_gain(marks, io, ctx)
    chips = [_chip(scan, m, io, ctx, colours, gain) for m in marks]
    chips = [c for c in chips if c is not None]
    if chips:
        per_col = max(1, canvas.shape[0] // chips[0].shape[0])
        cols = [np.vstack(chips[i:i + per_col] + [np.zeros_like(chips[0])] * (per_col - len(chips[i:i + per_col])))
                for i in range(0, len(chips), per_col)]
        strip = np.hstack(cols)
        h = max(canvas.shape[0], strip.shape[0])
        pad = lambda im: np.vstack([im, np.zeros((h - im.shape[0], im.shape[1], 3), np.uint8)])
        canvas = np.hstack([pad(canvas), pad(strip)])
    canvas = np.vstack([_verdict_banner(canvas.shape[1], *verdict), canvas])
    from pipeline.debug import save_png

    # The project's PNG level (cv2.imwrite's default wrote the overview twice as large).
    return save_png(out_dir / f"{Path(scan.name).stem}_fiducials.png", canvas)


def _verdict_banner(width: int, status: str, reasons: list) -> np.ndarray:
    """The verdict in its colour, then one line per reason (wrapped to the image's width)."""
    width = max(width, 400)
    per_line = max(20, (width - 16) // 7)
    lines = []
    for r in reasons:
        r = str(r)
        lines += [r[i:i + per_line] for i in range(0, len(r), per_line)] or [""]
    lines = lines[:12]
    banner = np.full((34 + 16 * len(lines), width, 3), 30, np.uint8)
    colour = _VERDICT_COLOURS.get(status, (255, 255, 255))
    word = {"ok": "VERIFIED (ok)", "unverified": "UNVERIFIED", "failed": "REFUSED (failed)"}.get(status, status)
    cv2.rectangle(banner, (0, 0), (width - 1, 27), colour, -1)
    cv2.putText(banner, f"interior orientation: {word}", (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.6,
                (0, 0, 0), 2, cv2.LINE_AA)
    for i, line in enumerate(lines):
        cv2.putText(banner, line, (8, 44 + 16 * i), cv2.FONT_HERSHEY_SIMPLEX, 0.4, colour, 1, cv2.LINE_AA)
    return banner


def _residual_gain(marks, io, ctx, side: int = 220) -> float:
    """One magnification (a power of ten) for every residual vector of the scan."""
    if io is None:
        return 1.0
    pix = float(np.mean(io.pixel_size_um))
    r = [np.hypot(*m.residual_um) / pix for m in marks if m.status == "ok" and np.all(np.isfinite(m.residual_um))]
    half = int(max(8, round(ctx.get("mark_px", 20.0))))
    z = side / (2 * half + 1)
    biggest = max(r, default=0.0) * z
    return 10 ** math.floor(math.log10(max(0.35 * side / max(biggest, 1e-9), 1.0)))


def _chip(scan, m, io, ctx, colours, gain: float, side: int = 220):
    """A zoomed window of one mark: the fitted centre and the residual vector (exaggerated)."""
    size_px = ctx.get("mark_px", 20.0)
    if m.status == "missing":
        c = ctx.get("predicted_px", {}).get(m.id)
        if c is None:
            return None
        c = np.array(c)
    else:
        c = np.array([m.col_px, m.row_px])
    half = int(max(8, round(1.0 * size_px)))
    win = scan.read_window(int(round(c[1])) - half, int(round(c[0])) - half, 2 * half + 1, 2 * half + 1)
    z = side / (2 * half + 1)
    chip = cv2.cvtColor(cv2.resize(to_uint8(win), (side, side), interpolation=cv2.INTER_NEAREST),
                        cv2.COLOR_GRAY2BGR)
    col = colours[m.status]
    centre = ((c - np.round(c) + half + 0.5) * z)
    p = (int(round(centre[0])), int(round(centre[1])))
    cv2.drawMarker(chip, p, col, cv2.MARKER_CROSS, 16, 1, cv2.LINE_AA)
    label = f"{m.id} {m.status}"
    if io is not None and m.status != "missing" and np.all(np.isfinite(m.residual_um)):
        # Residual vector (photo x right, y up) drawn in the chip's pixel frame, exaggerated.
        r_um = np.array(m.residual_um)
        pix = float(np.mean(io.pixel_size_um))
        r_px = np.array([r_um[0], -r_um[1]]) / pix
        tip = (int(round(centre[0] + r_px[0] * z * gain)), int(round(centre[1] + r_px[1] * z * gain)))
        cv2.arrowedLine(chip, p, tip, (255, 0, 255), 2, cv2.LINE_AA, tipLength=0.2)
        label += f" {np.hypot(*r_um):.1f}um x{gain:g}"
    cv2.putText(chip, label, (4, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, col, 1, cv2.LINE_AA)
    look = ctx.get("look_alike", {}).get(m.id)
    if look is not None:
        # Appearance consensus: like the other marks (high) and not like the scene (lower).
        cv2.putText(chip, f"like marks {look[0]:.2f} scene {look[1]:.2f}", (4, 30), cv2.FONT_HERSHEY_SIMPLEX,
                    0.38, (0, 200, 0) if _distinct(look) else (0, 0, 255), 1, cv2.LINE_AA)
    if m.reason:
        cv2.putText(chip, m.reason[:34], (4, side - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.32, col, 1, cv2.LINE_AA)
    return chip
