"""The verdict as its own step: the rules that judge what a search found.

Each rule is a small function over the evidence (the fit, the scan, the marks' windows)
that returns a :class:`Finding`: its doubts, its notes, or the reason it refuses the scan.
Nothing is raised while the rules run; the verdict (:func:`check_plausibility`, and in the
search plan :func:`plausibility`) collects every finding in the order of the rules, and a
refusal, the first one, is raised once, at the end (:func:`refuse`). The rules:

* extent (:func:`extent_rule`): the scan shows the whole frame;
* the format's corners on the scan (:func:`corners_rule`);
* file resolution (:func:`resolution_rule`): the file's resolution tag agrees;
* polarity (:func:`polarity_rule`): the marks of one camera are all bright or all dark;
* look-alike (:func:`look_alike_rule`): the marks look like each other more than like the scene;
* orientation (:func:`orientation_rule`): a scan turned or mirrored against the certificate;
* notch consensus (:func:`notch_consensus_rule`): notches unlike the others are not marks;
* an unchecked fit (:func:`unchecked_fit_rule`): marks that only just determine the fit
  (three for an affine) have the shape film and prints have, and a scale the file and the
  picture area's border do not both contradict;
* the fit's own (:mod:`.fit`): too few marks, a mirrored or anisotropic fit, the RMS.

Designs that disagree are :func:`.search._design_doubts` (it compares the designs the search
evaluated).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import PLANE_MODELS
from pipeline.scan import Scan
from pipeline.types import FiducialMark, InteriorOrientation

from .coarse import CoarseSolution
from .errors import FiducialError
from .params import PARAMS


@dataclass(frozen=True)
class Finding:
    """What one rule found: doubts (the scan is ``unverified``), notes (warnings only), or
    the reason it refuses the scan (the message names the scan)."""

    doubts: tuple[str, ...] = ()
    notes: tuple[str, ...] = ()
    refusal: str | None = None


@dataclass(frozen=True)
class Refusal:
    """A search or verdict that refuses the scan: ``reason`` names the scan; ``n_marks``, how
    many marks say so (a design whose marks tell a turn outweighs one that sees fewer)."""

    reason: str
    n_marks: int = 0

    def error(self) -> FiducialError:
        return FiducialError(self.reason)


def first_refusal(findings) -> Refusal | None:
    """The first refusal among the findings, in the order of the rules (None when none refuses)."""
    return next((Refusal(f.refusal) for f in findings if f.refusal is not None), None)


def refuse(refusal: Refusal | None) -> None:
    """The one place the verdict raises: :class:`FiducialError` with the refusal's reason."""
    if refusal is not None:
        raise refusal.error()


def check_plausibility(scan: Scan, camera: Camera, io: InteriorOrientation,
                       look_alike: dict | None = None, picture_seen: bool = False,
                       area=None, areas=()) -> InteriorOrientation:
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
    * the marks of one camera are of one polarity, and look alike: every mark used must
      have a look-alike among the others (``look_alike``: mark id -> best correlation of
      its window with another's, turned or mirrored, :func:`.lookalike._look_alike`);
      when fewer than half of them have one, the scan is refused.

    With ``picture_seen`` (the marks were found where the picture area's own border, at
    the marks' scale, puts them: :mod:`.frame`), a scan larger than
    :attr:`Params.max_extent_format` times the format is a print on a scanner bed, not a
    misread scale: a note, not a refusal. ``area`` (a :class:`.frame.PictureArea`, where the
    marks were found in one) is the border's own scale, for :func:`unchecked_fit_rule`; ``areas``
    the picture areas whose border the scan shows, where the marks were not searched in one.

    Returns ``io`` with more ``doubts`` (and ``warnings``); raises
    :class:`FiducialError` with the reason when the scan is refused.
    """
    io, refusal = plausibility(scan, camera, io, look_alike, picture_seen, area, areas)
    refuse(refusal)
    return io


def plausibility(scan: Scan, camera: Camera, io: InteriorOrientation, look_alike: dict | None = None,
                 picture_seen: bool = False, area=None, areas=()) -> tuple[InteriorOrientation, Refusal | None]:
    """:func:`check_plausibility` without the raise: ``(io with the doubts, the refusal or None)``."""
    pix = np.asarray(io.pixel_size_um, float)
    findings = [extent_rule(scan, camera, pix, picture_seen), corners_rule(scan, camera, io, pix),
                resolution_rule(scan, pix), polarity_rule(scan, camera, io),
                look_alike_rule(scan, camera, io, look_alike), unchecked_fit_rule(scan, io, area, areas)]
    doubts = tuple(d for f in findings for d in f.doubts)
    notes = tuple(n for f in findings for n in f.notes)
    io = dataclasses.replace(io, doubts=io.doubts + doubts, warnings=io.warnings + doubts + notes)
    return io, first_refusal(findings)


def _extent_mm(scan: Scan, pix: np.ndarray) -> np.ndarray:
    rows, cols = scan.shape
    return np.array([cols * pix[0], rows * pix[1]]) * 1e-3


def extent_rule(scan: Scan, camera: Camera, pix: np.ndarray, picture_seen: bool) -> Finding:
    """The scan shows the whole frame: the extent the pixel size implies holds the format and
    is not absurdly larger (a print on a scanner bed is, where its picture area was seen)."""
    rows, cols = scan.shape
    extent_mm = _extent_mm(scan, pix)
    fmt = np.asarray(camera.format_mm, float)
    notes = ()
    if extent_mm.max() > PARAMS.max_extent_format * fmt.max() and picture_seen:
        notes = (f"the scan is {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm: the frame lies on a larger "
                 "scanner bed (its picture area seen at the marks' scale)",)
    elif extent_mm.max() > PARAMS.max_extent_format * fmt.max():
        return Finding(refusal=(
            f"{scan.name}: refused: the marks imply {pix[0]:.1f} x {pix[1]:.1f} um pixels, so the scan of "
            f"{cols} x {rows} px would be {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm for a format of "
            f"{fmt[0]:.0f} x {fmt[1]:.0f} mm: the points found are not the marks of camera {camera.name!r} "
            "(scene detail, or the wrong camera file)"))
    if extent_mm.min() < PARAMS.min_extent_format * fmt.min():
        return Finding(notes=notes, refusal=(
            f"{scan.name}: refused: at {pix[0]:.1f} x {pix[1]:.1f} um per pixel the scan covers only "
            f"{extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm of a {fmt[0]:.0f} x {fmt[1]:.0f} mm format: not a "
            "whole frame, or the points found are not the marks (wrong camera file?)"))
    return Finding(notes=notes)


def corners_rule(scan: Scan, camera: Camera, io: InteriorOrientation, pix: np.ndarray) -> Finding:
    """The format's corners lie on the scan (within :attr:`Params.format_slack`), else a doubt."""
    rows, cols = scan.shape
    fmt = np.asarray(camera.format_mm, float)
    half = 0.5 * fmt
    corners_px = io.mm_to_px(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half)
    slack = PARAMS.format_slack * fmt.max() * 1e3 / pix.mean()
    outside = (corners_px < -slack).any(axis=1) | (corners_px[:, 0] > cols - 1 + slack) | \
        (corners_px[:, 1] > rows - 1 + slack)
    if outside.any():
        return Finding(doubts=(f"{int(outside.sum())} corner(s) of the {fmt[0]:.0f} x {fmt[1]:.0f} mm format fall "
                               "outside the scan: not the whole frame, or not the marks",))
    return Finding()


def resolution_rule(scan: Scan, pix: np.ndarray) -> Finding:
    """The file's resolution tag (read on opening, :mod:`pipeline.scan`) agrees with the pixel
    size within :attr:`Params.max_tag_disagreement`, else a doubt; software defaults are ignored."""
    tag = scan.file_pixel_size_um   # read on opening (pipeline.scan); no second decode
    if tag is None:
        return Finding()
    tag_um, what = tag
    dev = pix / np.asarray(tag_um) - 1.0
    if what.endswith("(a software default)"):
        return Finding(notes=(f"the file's resolution tag {what} is ignored",))
    if np.abs(dev).max() > PARAMS.max_tag_disagreement:
        return Finding(doubts=(f"the file says {tag_um[0]:.2f} x {tag_um[1]:.2f} um per pixel ({what}), the marks "
                               f"{pix[0]:.2f} x {pix[1]:.2f} um ({100 * dev[np.argmax(np.abs(dev))]:+.1f} %): "
                               "the file was resampled, or the points found are not the marks",))
    return Finding(notes=(f"pixel size agrees with the file's resolution tag {what} ({100 * np.abs(dev).max():.2f} %)",))


def fit_shape(io: InteriorOrientation) -> tuple[float, float]:
    """``(anisotropy, shear_deg)`` of a fit in the film's own axes: the film's mm per pixel along
    its x axis over that along its y axis, less 1 (as ``pixel_size_um[0] / pixel_size_um[1] - 1``
    on a scan that is not turned or askew), and how far (degrees) the film's x and y axes, as the
    fit puts them on the scan, are off square. Film and paper stretch along their own axes, so a
    print askew on the scanner is a turn times a stretch: its axes stay square at any angle."""
    used = [(m.col_px, m.row_px) for m in io.marks if m.status == "ok"]
    at_px = np.mean(used, axis=0) if used else np.zeros(2)
    L = np.linalg.inv(io.jacobian_mm_per_px(np.asarray(at_px, float)[None])[0])
    x_px, y_px = L[:, 0], L[:, 1]                  # the film's axes on the scan (px per mm, at the marks' mean)
    nx, ny = float(np.linalg.norm(x_px)), float(np.linalg.norm(y_px))
    cos = abs(float(x_px @ y_px)) / (nx * ny)
    return ny / nx - 1.0, math.degrees(math.asin(min(1.0, cos)))


def unchecked_fit_rule(scan: Scan, io: InteriorOrientation, area=None, areas=()) -> Finding:
    """Marks that only just determine the fit (three for an affine: no redundancy) cannot check
    each other, so the scan's own evidence must (18o: a 0.02 degree change of a print's angle made
    0fe0563c take three scene spots 41 px off, an exact fit, ``unverified``). Three witnesses, each
    of which can be wrong on its own, so two that contradict the fit refuse it:

    * the file's resolution tag: the fitted pixel size off it by more than
      :attr:`Params.max_tag_disagreement` (a tag may be wrong, or absent: no witness);
    * the picture area's border the marks were found in (``area``): off its scale by more than
      :attr:`Params.max_unchecked_area_disagreement` (a border may be the film's edge, not the
      format's); for marks not searched in one (the global search everywhere), the one of
      ``areas`` (whose border the scan shows) closest to the fit's scale;
    * the fit's shape: x and y scales apart by more than :attr:`Params.max_unchecked_anisotropy`,
      or the film's axes off square by more than :attr:`Params.max_unchecked_shear_deg`
      (:func:`fit_shape`; a print stretched more than most, or a nominal layout off the camera's:
      0cec8b13's three true crosses fit 2.4 % and 0.32 degrees).

    The refusal names the rule and every witness's figures.
    """
    if io.redundancy > 0:
        return Finding()
    pix = np.asarray(io.pixel_size_um, float)
    aniso, shear_deg = fit_shape(io)
    said = []                                   # (contradicts, what it says)
    tag = scan.file_pixel_size_um
    if tag is not None and not tag[1].endswith("(a software default)"):
        dev = pix / np.asarray(tag[0], float) - 1.0
        said.append((bool(np.abs(dev).max() > PARAMS.max_tag_disagreement),
                     f"the file's resolution tag {tag[1]} says {tag[0][0]:.2f} x {tag[0][1]:.2f} um "
                     f"({100 * dev[0]:+.1f} / {100 * dev[1]:+.1f} %, {100 * PARAMS.max_tag_disagreement:.0f} % allowed)"))
    where = "the picture area's border they were found in"
    if area is None and len(areas):
        area = min(areas, key=lambda a: float(np.abs(pix * np.asarray(a.px_per_mm, float) * 1e-3 - 1.0).max()))
        where = f"the closest of the {len(areas)} picture areas whose border the scan shows"
    if area is not None:
        dev = pix * np.asarray(area.px_per_mm, float) * 1e-3 - 1.0
        said.append((bool(np.abs(dev).max() > PARAMS.max_unchecked_area_disagreement),
                     f"{where} says {1e3 / area.px_per_mm[0]:.2f} x "
                     f"{1e3 / area.px_per_mm[1]:.2f} um ({100 * dev[0]:+.1f} / {100 * dev[1]:+.1f} %, "
                     f"{100 * PARAMS.max_unchecked_area_disagreement:.1f} % allowed)"))
    said.append((abs(aniso) > PARAMS.max_unchecked_anisotropy or shear_deg > PARAMS.max_unchecked_shear_deg,
                 f"their x and y scales differ by {100 * aniso:+.1f} % and the film's axes lie {shear_deg:.2f} degrees "
                 f"off square ({100 * PARAMS.max_unchecked_anisotropy:.0f} % and {PARAMS.max_unchecked_shear_deg} "
                 "degrees for film and prints)"))
    against = [what for no, what in said if no]
    if len(against) < 2:
        return Finding()
    n = sum(m.status == "ok" for m in io.marks)
    return Finding(refusal=(
        f"{scan.name}: refused by the unchecked-fit rule: {n} marks only just determine the {io.model} fit "
        f"(no redundancy) at {pix[0]:.2f} x {pix[1]:.2f} um, and {len(against)} of {len(said)} witnesses contradict "
        f"it: {'; '.join(against)}: not the marks (scene spots where the layout puts them)"))


def polarity_rule(scan: Scan, camera: Camera, io: InteriorOrientation) -> Finding:
    """The marks of one camera are all bright (a negative) or all dark (a positive): marks of
    both polarities in equal numbers are scene detail (dark and bright blobs), a single odd
    one is a doubt. Marks whose contrast is unknown (edge notches) do not count."""
    signed = [(m.id, m.contrast) for m in io.marks if m.status == "ok" and np.isfinite(m.contrast) and m.contrast]
    bright = [k for k, c in signed if c > 0]
    dark = [k for k, c in signed if c < 0]
    if not bright or not dark:
        return Finding()
    odd, usual = (bright, "dark") if len(bright) < len(dark) else (dark, "bright")
    if len(bright) == len(dark) or len(odd) > 1:
        return Finding(refusal=(
            f"{scan.name}: refused: the points found are of both polarities ({len(bright)} bright, "
            f"{len(dark)} dark): the marks of a camera are not; they are not the marks of camera "
            f"{camera.name!r} (scene detail, no marks on this scan, or the wrong camera file)"))
    return Finding(doubts=(f"mark {odd[0]} is {'dark' if usual == 'bright' else 'bright'} where the others are "
                           f"{usual}: damaged, or not a mark",))


def look_alike_rule(scan: Scan, camera: Camera, io: InteriorOrientation, look_alike: dict | None) -> Finding:
    """The marks of one camera look alike, and more so than like the scene: fewer than half of
    them with a look-alike refuses the scan, each other one without is a doubt."""
    if not look_alike:
        return Finding()
    used = [m.id for m in io.marks if m.status == "ok" and m.id in look_alike]
    # the quorum counts the marks alike only by a wide margin over the scene too (faint marks,
    # 18l); they are named in a doubt below all the same, so such a scan is never ok
    alike = [k for k in used if _distinct(look_alike[k]) or _alike_by_margin(look_alike[k])]
    if used and len(alike) < max(2, math.ceil(0.5 * len(used))):
        best = max(look_alike[k][0] for k in used)
        scene = max(look_alike[k][1] for k in used)
        return Finding(refusal=(
            f"{scan.name}: refused: the {len(used)} marks found do not look alike, or look as much like "
            f"the scene as like each other (best correlation of one mark's window with another's "
            f"{best:.2f}, with the scene {scene:.2f}; {PARAMS.min_look_alike} and a margin of {PARAMS.min_distinct}, "
            f"or {PARAMS.min_look_alike_weak} and a margin of {PARAMS.min_margin_weak}, needed): they are not "
            f"fiducial marks of camera {camera.name!r} (scene detail, no marks on this scan, or the wrong camera file)"))
    doubt = lambda k, how: (f"mark {k} {how} (correlation {look_alike[k][0]:.2f} with the marks, "
                            f"{look_alike[k][1]:.2f} with the scene): damaged, or not a mark")
    return Finding(doubts=tuple(
        doubt(k, "looks like the other marks only weakly, though far more than like the scene"
              if _alike_by_margin(look_alike[k]) else "does not look like any other mark more than like the scene")
        for k in used if not _distinct(look_alike[k])))


def _distinct(look: tuple[float, float]) -> bool:
    """A mark that looks like another mark, and more so than like the scene."""
    return look[0] >= PARAMS.min_look_alike and look[0] >= look[1] + PARAMS.min_distinct


def _alike_by_margin(look: tuple[float, float]) -> bool:
    """A mark that looks like the others only weakly (a faint cross, mostly noise over its
    window) but far more than the scene's best window does: it counts towards the quorum of
    :func:`look_alike_rule`, not as :func:`_distinct`."""
    return look[0] >= PARAMS.min_look_alike_weak and look[0] >= look[1] + PARAMS.min_margin_weak


def notch_consensus_rule(marks: list[FiducialMark], fits: dict, size_px: float) -> dict[str, str]:
    """Notches unlike the others are not the camera's: its notches are copies of one design,
    cut to point at the format's centre, and so agree in design, size and blur, and each opens
    where the pattern says it does, up to one common turn. Scene details taken for notches (a
    tree crown's edge fits a U) agree in none of these.

    ``fits``: mark id -> (NotchShape, the direction in which the pattern says it opens);
    ``size_px`` the notches' size: the shape's tolerance grows for small ones.

    Returns ``{mark id: why it is not one of them}`` (the search takes those marks as missing).
    """
    ok = {m.id for m in marks if m.status == "ok"}
    fits = {fid: f for fid, f in fits.items() if fid in ok}
    if len(fits) < 3:
        return {}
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
    why = {m.id: _unlike(fits[m.id][0], design, size, blur, turn.get(m.id, 0.0) - common, tolerance)
           for m in marks if m.id in fits}
    return {k: f"unlike the other notches: {w}" for k, w in why.items() if w}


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


def turned_solution(best: CoarseSolution, best_orient: dict) -> CoarseSolution:
    """The solution in the turn the pattern tells (18h): where one turn (not a mirroring)
    fits more marks than the nominal orientation and every other turn, the scan is read
    turned (:mod:`.turn` says so; a tie with a mirroring is its doubt); else ``best``."""
    from .turn import TURN_NAMES

    n_nominal = len(best.found)
    rival = [(name, len(s.found)) for name, s in best_orient.items()
             if name != "nominal" and s is not None and len(s.found) > n_nominal]
    if not rival:
        return best
    n = max(r[1] for r in rival)
    turned = [name for name, k in rival if k == n and name in TURN_NAMES]
    return best_orient[turned[0]] if len(turned) == 1 else best


def orientation_rule(scan: Scan, camera: Camera, best: CoarseSolution, best_orient: dict) -> Finding:
    """Refuse a scan that is mirrored (or turned ambiguously) when the pattern tells; notes
    otherwise (a pattern that looks the same turned cannot tell). ``best``: the solution
    in the turn :func:`turned_solution` chose."""
    from .turn import TURN_NAMES

    n_nominal = len(best.found)
    rival = [(name, len(s.found)) for name, s in best_orient.items()
             if name != "nominal" and s is not None and len(s.found) > n_nominal]
    if rival:
        n = max(r[1] for r in rival)
        # A pattern with a mirror symmetry cannot tell some turns from mirrorings: name them all.
        names = " or ".join(name for name, k in rival if k == n)
        return Finding(refusal=f"{scan.name}: the scan is {names}: {n} marks of camera {camera.name!r} "
                               f"agree with the certificate that way, {n_nominal} in the nominal orientation")
    if best.orientation not in TURN_NAMES:
        return Finding(refusal=f"{scan.name}: the scan is {best.orientation}")
    min_found = min(3, len(camera.fiducial_ids))
    if len(best.found) < min_found:
        return Finding(refusal=f"{scan.name}: only {len(best.found)} of {len(camera.fiducial_ids)} marks of "
                               f"camera {camera.name!r} agree with the certificate (wrong camera file, "
                               "or marks not visible)")
    symmetric = [name for name, s in best_orient.items()
                 if name != "nominal" and s is not None and len(s.found) == n_nominal]
    if symmetric and best.orientation == "nominal":
        return Finding(notes=(f"the mark pattern looks the same turned or mirrored {len(symmetric)} ways: "
                              "a turned or mirrored scan cannot be told; nominal orientation assumed",))
    return Finding()


# ------------------------------------------------------------------ the fit's rules (:mod:`.fit`)
def marks_rule(image_name: str, marks: list[FiducialMark], camera: Camera, model: str) -> Refusal | None:
    """A fit needs a known model, marks of the certificate, and enough of them found (at
    least two, and :attr:`Params.min_found_fraction` of the certificate's)."""
    if model not in PLANE_MODELS:
        return Refusal(f"{image_name}: unknown interior orientation model {model!r}; "
                       f"use one of {', '.join(sorted(PLANE_MODELS))}")
    unknown = [m.id for m in marks if m.id not in set(camera.fiducial_ids)]
    if unknown:
        return Refusal(f"{image_name}: marks {unknown} are not in the certificate {camera.name!r}")
    ok = [m for m in marks if m.status == "ok"]
    missing = [m.id for m in marks if m.status != "ok"]
    if len(ok) < 2:
        return Refusal(f"{image_name}: only {len(ok)} fiducial mark(s) found "
                       f"(missing or rejected: {', '.join(missing) or '-'}); at least two are needed")
    if len(ok) < max(2, math.ceil(PARAMS.min_found_fraction * len(marks))):
        return Refusal(f"{image_name}: only {len(ok)} of {len(marks)} fiducial marks of camera "
                       f"{camera.name!r} found (missing: {', '.join(missing)}): wrong camera file, "
                       "or the marks are not visible")
    return None


def redundancy_rule(n_marks: int, model: str, redundancy: int) -> Finding:
    """Marks that only just determine the model cannot check each other: a doubt."""
    if redundancy > 0:
        return Finding()
    return Finding(doubts=(f"{n_marks} marks for a {model} fit: no redundancy, the marks cannot "
                           "check each other (sigma0 undefined)",))


def mirror_rule(image_name: str, J: np.ndarray) -> Finding:
    """Photo y runs against the rows: a fit that keeps the orientation is a mirrored scan."""
    if np.linalg.det(J) > 0:
        return Finding(refusal=f"{image_name}: the marks found fit only a mirrored transformation "
                               f"(photo y runs with the rows): the scan is mirrored")
    return Finding()


def rms_rule(image_name: str, camera: Camera, rms_um: float, pix_um: np.ndarray, ids: list[str],
             layout_um: float) -> Finding:
    """Residuals above :attr:`Params.max_rms_px` and :attr:`Params.max_rms_um` are not credible
    (refused); beyond the layout's own standard errors (``layout_um``) by more than
    :attr:`Params.warn_rms_px`, a doubt."""
    rms_px = rms_um / float(np.mean(pix_um))
    if rms_px > PARAMS.max_rms_px and rms_um > PARAMS.max_rms_um:
        return Finding(refusal=f"{image_name}: interior orientation not credible: RMS residual "
                               f"{rms_um:.0f} um ({rms_px:.1f} px) on marks {ids} "
                               f"of camera {camera.name!r} (wrong camera file?)")
    if math.sqrt(max(rms_um ** 2 - layout_um ** 2, 0.0)) / float(np.mean(pix_um)) > PARAMS.warn_rms_px:
        return Finding(doubts=(f"RMS residual {rms_um:.1f} um ({rms_px:.2f} px) is large: the certificate's "
                               "mark positions may be nominal only, or marks are damaged or not marks"
                               + (f" (the layout's own standard errors account for {layout_um:.1f} um)"
                                  if layout_um > 0 else ""),))
    return Finding()


def anisotropy_rule(image_name: str, camera: Camera, pix_um: np.ndarray) -> Finding:
    """Pixel sizes that differ by more than :attr:`Params.max_pixel_anisotropy`: not a scan of
    this camera (the wrong camera file)."""
    aniso = pix_um[0] / pix_um[1] - 1.0
    if abs(aniso) > PARAMS.max_pixel_anisotropy:
        return Finding(refusal=f"{image_name}: pixel sizes {pix_um[0]:.2f} x {pix_um[1]:.2f} um differ by "
                               f"{100 * aniso:+.1f} %: not a credible scan of camera {camera.name!r} "
                               "(wrong camera file?)")
    return Finding()
