"""The verdict on a fitted interior orientation: refuse it, doubt it, or let it stand."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.types import FiducialMark, InteriorOrientation

from .coarse import CoarseSolution
from .errors import FiducialError
from .fine import _missing
from .params import PARAMS


# ------------------------------------------------------------------ plausibility (the verdict)
def check_plausibility(scan: Scan, camera: Camera, io: InteriorOrientation,
                       look_alike: dict | None = None, picture_seen: bool = False) -> InteriorOrientation:
    """The verdict on a fitted interior orientation: refuse it, doubt it, or let it stand.

    A fit on the wrong points (scene detail taken for marks, the wrong camera file)
    can have small residuals; what it cannot fake is the physical size of the scan
    and the appearance of the marks. So:

    * the scan shows the whole frame (the contract): the extent implied by the
      pixel size must hold the format and not be absurdly larger
      (:attr:`Params.max_extent_format` times the format: refused); the format's corners
      must lie on the scan (else a doubt);
    * a resolution tag in the file (TIFF XResolution, JPEG JFIF density, PNG pHYs)
      must agree with the pixel size within :attr:`Params.max_tag_disagreement`
      (else a doubt; the common 72 and 96 dpi software defaults are ignored);
    * the marks of one camera look alike: every mark used must have a look-alike
      among the others (``look_alike``: mark id -> best correlation of its window
      with another's, turned or mirrored, :func:`_look_alike`); when fewer than half
      of them have one, the scan is refused.

    With ``picture_seen`` (the marks were found where the picture area's own border, at
    the marks' scale, puts them: :mod:`.frame`), a scan larger than
    :attr:`Params.max_extent_format` times the format is a print on a scanner bed, not a
    misread scale: a note, not a refusal.

    Returns ``io`` with more ``doubts`` (and ``warnings``); raises
    :class:`FiducialError` with the reason when the scan is refused.
    """
    doubts, notes = [], []
    pix = np.asarray(io.pixel_size_um, float)
    rows, cols = scan.shape
    extent_mm = np.array([cols * pix[0], rows * pix[1]]) * 1e-3
    fmt = np.asarray(camera.format_mm, float)
    if extent_mm.max() > PARAMS.max_extent_format * fmt.max() and picture_seen:
        notes.append(f"the scan is {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm: the frame lies on a larger "
                     "scanner bed (its picture area seen at the marks' scale)")
    elif extent_mm.max() > PARAMS.max_extent_format * fmt.max():
        raise FiducialError(
            f"{scan.name}: refused: the marks imply {pix[0]:.1f} x {pix[1]:.1f} um pixels, so the scan of "
            f"{cols} x {rows} px would be {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm for a format of "
            f"{fmt[0]:.0f} x {fmt[1]:.0f} mm: the points found are not the marks of camera {camera.name!r} "
            "(scene detail, or the wrong camera file)")
    if extent_mm.min() < PARAMS.min_extent_format * fmt.min():
        raise FiducialError(
            f"{scan.name}: refused: at {pix[0]:.1f} x {pix[1]:.1f} um per pixel the scan covers only "
            f"{extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm of a {fmt[0]:.0f} x {fmt[1]:.0f} mm format: not a "
            "whole frame, or the points found are not the marks (wrong camera file?)")
    half = 0.5 * fmt
    corners_px = io.mm_to_px(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half)
    slack = PARAMS.format_slack * fmt.max() * 1e3 / pix.mean()
    outside = (corners_px < -slack).any(axis=1) | (corners_px[:, 0] > cols - 1 + slack) | \
        (corners_px[:, 1] > rows - 1 + slack)
    if outside.any():
        doubts.append(f"{int(outside.sum())} corner(s) of the {fmt[0]:.0f} x {fmt[1]:.0f} mm format fall "
                      "outside the scan: not the whole frame, or not the marks")
    tag = scan.file_pixel_size_um   # read on opening (pipeline.scan); no second decode
    if tag is not None:
        tag_um, what = tag
        dev = pix / np.asarray(tag_um) - 1.0
        if what.endswith("(a software default)"):
            notes.append(f"the file's resolution tag {what} is ignored")
        elif np.abs(dev).max() > PARAMS.max_tag_disagreement:
            doubts.append(f"the file says {tag_um[0]:.2f} x {tag_um[1]:.2f} um per pixel ({what}), the marks "
                          f"{pix[0]:.2f} x {pix[1]:.2f} um ({100 * dev[np.argmax(np.abs(dev))]:+.1f} %): "
                          "the file was resampled, or the points found are not the marks")
        else:
            notes.append(f"pixel size agrees with the file's resolution tag {what} ({100 * np.abs(dev).max():.2f} %)")
    doubts += _polarity_doubts(scan, camera, io)
    if look_alike:
        used = [m.id for m in io.marks if m.status == "ok" and m.id in look_alike]
        alike = [k for k in used if _distinct(look_alike[k])]
        if used and len(alike) < max(2, math.ceil(0.5 * len(used))):
            best = max(look_alike[k][0] for k in used)
            scene = max(look_alike[k][1] for k in used)
            raise FiducialError(
                f"{scan.name}: refused: the {len(used)} marks found do not look alike, or look as much like "
                f"the scene as like each other (best correlation of one mark's window with another's "
                f"{best:.2f}, with the scene {scene:.2f}; {PARAMS.min_look_alike} and a margin of {PARAMS.min_distinct} "
                f"needed): they are not fiducial marks of camera {camera.name!r} (scene detail, no marks "
                "on this scan, or the wrong camera file)")
        for k in used:
            if not _distinct(look_alike[k]):
                doubts.append(f"mark {k} does not look like any other mark more than like the scene "
                              f"(correlation {look_alike[k][0]:.2f} with the marks, {look_alike[k][1]:.2f} "
                              "with the scene): damaged, or not a mark")
    return dataclasses.replace(io, doubts=io.doubts + tuple(doubts),
                               warnings=io.warnings + tuple(doubts) + tuple(notes))


def _polarity_doubts(scan: Scan, camera: Camera, io: InteriorOrientation) -> list[str]:
    """The marks of one camera are all bright (a negative) or all dark (a positive): marks of
    both polarities in equal numbers are scene detail (dark and bright blobs), a single odd
    one is a doubt. Marks whose contrast is unknown (edge notches) do not count."""
    signed = [(m.id, m.contrast) for m in io.marks if m.status == "ok" and np.isfinite(m.contrast) and m.contrast]
    bright = [k for k, c in signed if c > 0]
    dark = [k for k, c in signed if c < 0]
    if not bright or not dark:
        return []
    odd, usual = (bright, "dark") if len(bright) < len(dark) else (dark, "bright")
    if len(bright) == len(dark) or len(odd) > 1:
        raise FiducialError(
            f"{scan.name}: refused: the points found are of both polarities ({len(bright)} bright, "
            f"{len(dark)} dark): the marks of a camera are not; they are not the marks of camera "
            f"{camera.name!r} (scene detail, no marks on this scan, or the wrong camera file)")
    return [f"mark {odd[0]} is {'dark' if usual == 'bright' else 'bright'} where the others are {usual}: "
            "damaged, or not a mark"]


def _distinct(look: tuple[float, float]) -> bool:
    """A mark that looks like another mark, and more so than like the scene."""
    return look[0] >= PARAMS.min_look_alike and look[0] >= look[1] + PARAMS.min_distinct


def _notch_consensus(marks: list[FiducialMark], fits: dict, size_px: float) -> list[FiducialMark]:
    """Notches unlike the others are not the camera's: its notches are copies of one design,
    cut to point at the format's centre, and so agree in design, size and blur, and each opens
    where the pattern says it does, up to one common turn. Scene details taken for notches (a
    tree crown's edge fits a U) agree in none of these.

    ``fits``: mark id -> (NotchShape, the direction in which the pattern says it opens);
    ``size_px`` the notches' size: the shape's tolerance grows for small ones.
    """
    ok = {m.id for m in marks if m.status == "ok"}
    fits = {fid: f for fid, f in fits.items() if fid in ok}
    if len(fits) < 3:
        return marks
    designs = [sh.design for sh, _ in fits.values()]
    design = max(sorted(set(designs)), key=designs.count)
    same = {fid: f for fid, f in fits.items() if f[0].design == design}
    size = float(np.median([sh.shape for sh, _ in same.values()]))
    blur = float(np.median([sh.blur_px for sh, _ in same.values()]))
    # How far each opens off where the pattern says (the scan's turn is in that already): 0 for
    # a symmetric notch, +-t for right-angled ones, which may be mirrored copies of each other.
    turn = {fid: abs(math.degrees(math.remainder(sh.theta_rad - expected, 2 * math.pi)))
            for fid, (sh, expected) in same.items()}
    common = float(np.median(list(turn.values())))
    tolerance = max(PARAMS.notch_shape_tolerance, PARAMS.notch_shape_tolerance_px / max(1.0, size_px))
    out = []
    for m in marks:
        why = _unlike(fits[m.id][0], design, size, blur, turn.get(m.id, 0.0) - common, tolerance) \
            if m.id in fits else None
        if why:
            m = _missing(m.id, np.array([m.col_px, m.row_px]), f"unlike the other notches: {why}")
        out.append(m)
    return out


def _unlike(sh, design: str, size: float, blur: float, turn_deg: float, tolerance: float) -> str | None:
    """Why a notch's fitted shape is not the others' (None when it is)."""
    if sh.design != design:
        return f"a {sh.design} notch where the others are {design}s"
    if abs(sh.shape / size - 1) > tolerance:
        if design == "V":
            return f"its half angle is {math.degrees(sh.shape):.1f} deg, the others' {math.degrees(size):.1f} deg"
        return f"its round's radius is {sh.shape:.1f} px, the others' {size:.1f} px"
    if not 1 / PARAMS.notch_blur_ratio <= sh.blur_px / blur <= PARAMS.notch_blur_ratio:
        return f"its edges are blurred {sh.blur_px:.2f} px, the others' {blur:.2f} px"
    if abs(turn_deg) > PARAMS.notch_turn_tolerance_deg:
        return f"it opens {turn_deg:+.1f} deg further off the pattern's direction than the others"
    return None


def _check_orientation(scan: Scan, camera: Camera, best: CoarseSolution, best_orient: dict) -> list[str]:
    """Refuse a scan that is turned or mirrored (when the pattern tells); warnings otherwise."""
    n_nominal = len(best.found)
    rival = [(name, len(s.found)) for name, s in best_orient.items()
             if name != "nominal" and s is not None and len(s.found) > n_nominal]
    if rival:
        n = max(r[1] for r in rival)
        # A pattern with a mirror symmetry cannot tell some turns from mirrorings: name them all.
        names = " or ".join(name for name, k in rival if k == n)
        raise FiducialError(f"{scan.name}: the scan is {names}: {n} marks of camera {camera.name!r} "
                            f"agree with the certificate that way, {n_nominal} in the nominal orientation")
    if best.orientation != "nominal":
        raise FiducialError(f"{scan.name}: the scan is {best.orientation}")
    min_found = min(3, len(camera.fiducial_ids))
    if len(best.found) < min_found:
        raise FiducialError(f"{scan.name}: only {len(best.found)} of {len(camera.fiducial_ids)} marks of "
                            f"camera {camera.name!r} agree with the certificate (wrong camera file, "
                            "or marks not visible)")
    symmetric = [name for name, s in best_orient.items()
                 if name != "nominal" and s is not None and len(s.found) == n_nominal]
    if symmetric:
        return [f"the mark pattern looks the same turned or mirrored {len(symmetric)} ways: "
                "a turned or mirrored scan cannot be told; nominal orientation assumed"]
    return []
