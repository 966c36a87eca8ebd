"""Stage 1: fiducial marks and the interior orientation of one scan.

Three steps, each a function:

1. :func:`detect_fiducials` finds every mark of the certificate in a scan.
   *Coarse*, on an overview (:meth:`Scan.overview`): candidates by normalised
   correlation with a template built from the shape hint, at the scales the scan
   can have (the resolution is unknown: the certificate's mark pattern must fit
   inside the scan, and is assumed to span at least half of it); then the marks
   are identified by a consensus of their geometry with the certificate (every
   pair of candidates against every pair of marks proposes a similarity, the one
   that brings most marks onto candidates wins), not by the best score. The same
   consensus under the seven other turns and mirrorings of the pattern tells a
   scan that is turned by 90 degrees or mirrored.
   *Fine*, at full resolution in small windows (:meth:`Scan.read_window` only):
   integer position by correlation, then the sub-pixel centre by point symmetry
   (cross, dot, ring, circle with cross) or a least-squares template fit (notch,
   template image), see :mod:`pipeline.stages.marks`.
   Both run in a search plan (:data:`PLAN`, :data:`PLAN_HINTED`, :class:`SearchStep`):
   without a hint the frame search (:mod:`.frame`) first, then the global search at the
   scale and places of its marks (it identifies their design), then the global search
   above everywhere; the plan stops at the first search the verdict accepts.
2. :func:`fit_interior_orientation` fits pixels to photo millimetres
   (similarity, affine or projective), excludes a mark that disagrees with the
   others, and refuses a fit that is not credible.
3. :func:`interior_orientation` does both for the batch and draws the debug image.

Conventions: pixels ``(col, row)`` with the top-left pixel centre at ``(0, 0)``;
photo mm ``x`` right, ``y`` up (so ``y`` runs against ``row``). Residuals are
*fitted minus certificate*, in photo micrometres ``(x, y)``. The scan's rotation
``rotation_deg`` is the angle ``theta`` of ``mm -> px = c + diag(1, -1) R(theta) D / pixel``
with ``R(theta)`` counter-clockwise in the photo frame (``D`` the film's
deformation, upper triangular).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import cv2
import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from pipeline.camera import Camera
from pipeline.geometry import (PLANE_MODELS, apply_homogeneous, fit_transform,
                               parabolic_peak_offset, subpixel_peak)
from pipeline.scan import Scan, to_uint8
from pipeline.stages.marks import (POINT_SYMMETRIC, MarkFitError, dihedral_correlation, highpass, mark_support,
                                   match_template, refine_notch, refine_point_symmetry, refine_template,
                                   render_mark)
from pipeline.types import FiducialMark, InteriorOrientation

from . import faint, frame, pinhole
from . import turn as _turn   # 18h: turned scans

__all__ = ["FiducialError", "interior_orientation", "detect_fiducials",
           "fit_interior_orientation", "check_plausibility", "file_pixel_size_um", "CoarseSolution"]

# Detection settings (scan-independent; in overview pixels, mm or fractions).
MIN_SPAN_FRACTION = 0.5        # the mark pattern spans at least this much of the scan
MAX_ROTATION_DEG = 12.0        # nominal orientation +- 10 degrees, with a margin
SCALE_STEP = 1.2               # ratio between template scales at the coarse level
AREA_MARK_MARGIN = 0.6         # at a known scale, the overview level as for marks this much smaller (>= 10 px)
FRAME_SCALE_SLACK = 1.03       # at the frame search's marks: their scale is known to this factor ...
FRAME_WINDOW_MM = 3.0          # ... and the marks lie within this of them (a U notch's apex 2 mm off its body)
MIN_COARSE_SCORE = 0.35        # correlation of a candidate
MAX_CANDIDATES = 120           # per pattern search, after non-maximum suppression
PER_MARK_CANDIDATES = 12       # per mark and scale, where that mark can lie
MIN_CANDIDATE_SYMMETRY = 0.3   # point-symmetric marks: a frame corner or an edge is not one
MIN_FINE_SCORE = 0.5           # correlation of a mark at full resolution
MIN_FINE_SCORE_IDENTIFIED = 0.3  # ... where the consensus has placed a candidate already
MIN_SYMMETRY = 0.5             # point-symmetry score of a fitted mark
MAX_RMS_PX = 3.0               # residuals above this (and MAX_RMS_UM) make a fit not credible
MAX_RMS_UM = 1500.0            # nominal certificate positions: the renderer scatters them N(0, 0.5 mm)
TOLERANCES_MM = (0.7, 2.0)     # how far a mark may lie from where the certificate puts it:
                               # calibrated positions first, then nominal ones (off by up to ~0.5 mm)
NOMINAL_TOLERANCE_MM = TOLERANCES_MM[-1]
MIN_FOUND_FRACTION = 0.6       # fewer marks found than this: wrong camera file, or no marks
WARN_RMS_PX = 1.0
MAX_PIXEL_ANISOTROPY = 0.03    # |size_col / size_row - 1| of a credible scan
MAX_EXTENT_FORMAT = 1.5        # a whole-frame scan is at most this much larger than the format ...
MIN_EXTENT_FORMAT = 0.9        # ... and covers at least this much of it
FORMAT_SLACK = 0.03            # the format's corners may lie this far (of the format) off the scan
MAX_TAG_DISAGREEMENT = 0.03    # pixel size from the marks vs. the file's resolution tag
MIN_LOOK_ALIKE = 0.5           # correlation of a mark's window with its best look-alike
MIN_DISTINCT = 0.1             # ... and by how much more than with the scene's best window
N_SCENE_WINDOWS = 64           # places of the scan a mark's window is compared with
LOOK_ALIKE_MARK_PX = 24.0      # big marks are compared on a pyramid level where they span this (or up to 2x)
MIN_TEMPLATE_SYMMETRY = 0.8    # a template this point-symmetric is centred by symmetry
REJECT_PX = 3.0                # a mark predicted worse than this by the others is rejected
# Without a shape hint: the point-symmetric designs, arms upright and diagonal (either polarity),
# and notches cut into the frame's edge.
NO_HINT_SHAPES = ("cross", "cross@45", "dot", "ring", "circle_cross", "circle_cross@45", "notch_edge")
NO_HINT_FALLBACK = ("notch",)  # searched too when those leave marks unfound (slower: 8 directions)
ENOUGH_DISTINCT = 0.75         # fewer distinct marks than this fraction: other designs are tried too
BLOB_DESIGNS = ("dot",)        # designs that fit any compact blob: cross-checked as notches
SYMMETRIC_NO_HINT = tuple(sh for sh in NO_HINT_SHAPES if sh.split("@")[0] in POINT_SYMMETRIC)
NO_HINT_SIZE_FACTORS = (0.5,)  # marks this much smaller than the default searched too (no clear answer)
DESIGN_SCORE_MARGIN = 0.1      # a design's template fits the marks this much better: it is theirs
SECOND_CHANCE_MAX_RMS_MM = 0.1  # marks of the smaller-size search fit the certificate this well (affine)
RIVAL_REACH = 2.0              # designs whose marks lie further apart (mark sizes) found different things
MIN_NOTCH_FIT = 0.9             # correlation of a notch's edge model with its window, to trust it
NOTCH_SHAPE_TOLERANCE = 0.15   # a notch's half angle or radius this far off the others': not one of them
NOTCH_SHAPE_TOLERANCE_PX = 2.0  # ... or, for small notches, this many px over their size
NOTCH_BLUR_RATIO = 1.5         # ... its edges' blur this many times the others' (or less)
NOTCH_TURN_TOLERANCE_DEG = 3.0  # ... or it points this far off the others' common turn
DESIGN_DISAGREEMENT_PX = 1.0   # two designs that both fit the marks centre them this far apart: a doubt


class FiducialError(ValueError):
    """The interior orientation of a scan cannot be fixed; the message names the scan."""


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


@dataclass(frozen=True)
class CoarseSolution:
    """The marks identified on an overview.

    ``mm_to_overview`` is the similarity (3 x 3) from certificate mm to overview
    pixels fitted on the identified candidates; ``found`` maps mark ids to their
    candidate's overview position ``(col, row)``.
    """

    level: int
    shape: str | None
    mm_to_overview: np.ndarray
    found: dict
    n_candidates: int
    orientation: str = "nominal"
    score: float = 0.0          # summed correlation of the identified candidates
    tolerance_mm: float = NOMINAL_TOLERANCE_MM   # of the consensus: certificate vs. scan

    @property
    def px_per_mm(self) -> float:
        """Full-resolution scale implied by the similarity."""
        return float(math.hypot(*self.mm_to_overview[:2, 0])) * 2 ** self.level


# ------------------------------------------------------------------ public API
def interior_orientation(scan: Scan, camera: Camera, model: str = "affine",
                         debug_dir: Path | None = None) -> InteriorOrientation:
    """Find the fiducial marks of ``scan`` and fit its interior orientation.

    Parameters
    ----------
    scan : Scan
        An opened scan (:func:`pipeline.scan.open_scan`).
    camera : Camera
        The calibration certificate.
    model : {'affine', 'similarity', 'projective'}
        The pixel to mm transformation (affine by default; fewer marks than the
        model needs fall back to the next simpler model, with a warning).
    debug_dir : Path, optional
        When given, ``<scan stem>_fiducials.png`` is written there: the overview
        with every mark, its id and status, and a chip of each mark with the
        fitted centre and the residual vector drawn to scale.

    Returns
    -------
    InteriorOrientation

    Raises
    ------
    FiducialError
        Naming the scan, when the marks cannot be found or identified, the scan is
        turned or mirrored, or the fit is not credible.
    """
    marks, ctx, io, error = _run_plan(scan, camera, model)
    if io is None:
        if debug_dir is not None:
            ctx = ctx if "overview" in ctx else {"overview": _debug_overview(scan)}
            _draw_debug(Path(debug_dir), scan, camera, marks, None, ctx, verdict=("failed", [str(error)]))
        raise error
    io = _turn.orient(scan, camera, io, ctx)   # 18h hook: the turn (marks, data strip), or nominal said so
    if debug_dir is not None:
        _draw_debug(Path(debug_dir), scan, camera, list(io.marks), io, ctx,
                    verdict=(io.status, list(io.doubts)))
    return io


def _verdict(scan: Scan, camera: Camera, marks: list[FiducialMark], ctx: dict, model: str) -> InteriorOrientation:
    """Fit the marks found and judge the fit (raises FiducialError when refused)."""
    io = fit_interior_orientation(scan.name, marks, camera, model=model)
    design_doubts = tuple(ctx.get("doubts", ()))
    io = dataclasses.replace(io, warnings=tuple(ctx.get("warnings", ())) + design_doubts + io.warnings,
                             doubts=design_doubts + io.doubts)
    return check_plausibility(scan, camera, io, ctx.get("look_alike", {}), picture_seen=ctx.get("picture_seen", False))


def _detect_in_frame(scan: Scan, camera: Camera, areas: list | None = None,
                     cache: dict | None = None) -> tuple[list[FiducialMark], dict]:
    """The marks where the picture area's border predicts them (:mod:`.frame`): each
    hypothesis of the picture area (``areas``, found when None) and turn of an asymmetric
    layout in turn, until one gives enough marks; FiducialError when none does. ``cache``:
    the plan's overviews and look-alike windows."""
    n_needed = max(2, math.ceil(MIN_FOUND_FRACTION * len(camera.fiducial_ids)))
    areas = frame.picture_areas(scan, camera) if areas is None else areas
    best = None
    for area in areas:
        for turn_name, turn in frame._turns(camera):
            marks, predicted = frame.marks_in_frame(scan, camera, area, turn)
            marks, predicted, design = _designs_or(scan, camera, area, turn, marks, predicted)   # 18e hook
            n_found = sum(m.status == "ok" for m in marks)
            if n_found >= n_needed and (best is None or n_found > best[0]):
                best = (n_found, area, turn_name, marks, predicted, design)
            if n_found == len(marks):
                break
        if best is not None and best[0] == len(camera.fiducial_ids):
            break
    if best is not None:
        _, area, turn_name, marks, predicted, design = best
        tab = isinstance(design, pinhole.TabDesign)
        size_px = (design.look_mm if tab else 2.0 * frame.PARAMS.alike_mm) * float(np.mean(area.px_per_mm))
        level = scan.level_for(1024)
        ctx = {"warnings": [], "overview": _overview(scan, level, cache), "level": level, "mark_px": size_px,
               "predicted_px": predicted,
               "look_alike": (faint.look_alike(scan, marks, design, float(np.mean(area.px_per_mm)))
                              if design and not tab else _look_alike(scan, marks, size_px, cache)),
               "doubts": [] if tab else
                         [f"faint marks matched by the design '{design}' where the picture area's border puts "
                          "them (each the best match in its window of the other marks' mean): too faint to "
                          "identify their design for sure"] if design else
                         ["marks found by the frame search (point symmetry where the picture area's border "
                          "puts them), their design not identified: a point of every mark that is symmetric "
                          "but not its centre (a U notch's body, where a ring meets an arm) would fit as well"],
               "picture_seen": True}
        if tab:
            ctx["warnings"].append(f"marks found as the design '{design.name}' where the picture area's "
                                   "border puts them")
        # 18h: a turn every mark shows is read with it (turn.orient says so); with a mark missing
        # a mirrored scan can fit a turn too: the global search (which sees mirrorings) decides
        if turn_name != "nominal" and best[0] < len(camera.fiducial_ids):
            raise FiducialError(f"{scan.name}: the scan is {turn_name}: {best[0]} marks of camera "
                                f"{camera.name!r} lie where the picture area puts them that way")
        ctx["turn_name"] = turn_name
        return marks, ctx
    raise FiducialError(f"{scan.name}: no fiducial marks of camera {camera.name!r} where the picture area's "
                        f"border ({len(areas)} hypotheses) puts them")


def _designs_or(scan: Scan, camera: Camera, area, turn, marks: list[FiducialMark], predicted: dict):
    """The frame search's marks, or those of a design of their own where the point symmetry
    leaves marks unfound: ``(marks, predicted, design)``, the design None for the former.

    The pinholes of the oriented tab design (:mod:`.pinhole`, a ``pinhole.TabDesign``)
    where they are at least as many, for a camera whose design is not given or is a dot;
    else faint crosses matched by a design (:mod:`.faint`, its name) where they are more,
    for a camera whose design is not given or is a cross.
    """
    n_ok = lambda ms: sum(m.status == "ok" for m in ms)
    if n_ok(marks) == len(marks) or camera.mark_template is not None:
        return marks, predicted, None
    if camera.mark_shape in (None, "dot"):
        tabs = pinhole.marks_in_tabs(scan, camera, area, turn)
        if tabs is not None and n_ok(tabs[0]) >= n_ok(marks):
            return tabs[0], tabs[1], pinhole.W_TAB
    if camera.mark_shape in (None, "cross"):
        crosses = faint.marks_by_design(scan, camera, area, turn)
        if crosses is not None and n_ok(crosses[0]) > n_ok(marks):
            return crosses
    return marks, predicted, None


@dataclass(frozen=True)
class SearchStep:
    """One search of the plan: ``run(scan, camera, shared)`` returns ``(marks, ctx)`` or raises
    FiducialError; ``shared`` holds what the searches of one scan share (overviews, the picture
    areas, look-alike windows, the marks each search had accepted).

    ``after``: the step runs only when the step of that name was accepted, and then its
    marks, when accepted, replace that step's (it measures them better); a step without
    ``after`` runs only while nothing has been accepted.
    """

    name: str
    run: Callable
    after: str | None = None
    refusal: bool = False       # its refusal (and its marks) are the scan's when nothing is accepted


def _frame_search(scan: Scan, camera: Camera, shared: dict):
    """The frame search (:func:`_detect_in_frame`) on the plan's picture areas."""
    return _detect_in_frame(scan, camera, _picture_areas(scan, camera, shared), shared)


def _global_at_marks(after: str) -> Callable:
    """The search that runs the global search at the scale of step ``after``'s marks and where
    they lie."""
    return functools.partial(_global_at_marks_of, after=after)


def _global_at_marks_of(scan: Scan, camera: Camera, shared: dict, after: str):
    """The global search at the scale of the marks step ``after`` accepted and where they lie:
    it identifies their design (every design's templates, the consensus, the full-resolution
    centres, the look-alike and design checks, as everywhere) at the scale they show (a
    picture area's scale may be the film edge's, 7 % off the format's: a template 7 % too
    large fits a ring worse than a dot does)."""
    marks, _, _ = shared["accepted"][after]
    area = _area_of_marks(marks, camera)
    found, ctx = _detect(scan, camera, area=area, cache=shared, slack=FRAME_SCALE_SLACK,
                         window_mm=FRAME_WINDOW_MM)
    ctx["doubts"] = list(ctx.get("doubts", ())) + _frame_disagreement(marks, found, ctx)
    return found, ctx


def _global_everywhere(scan: Scan, camera: Camera, shared: dict):
    """The global search at every plausible scale, over the whole overview."""
    return _detect(scan, camera, cache=shared)


# The search plan: cheapest first; it stops as soon as the verdict accepts a search's marks.
# The frame's own evidence first: the picture area's border predicts the marks and point
# symmetry finds them (cheap: windows only), but it does not know their design. So the global
# search then runs at those marks' scale and places only, and identifies the design; when it
# is refused there, the frame search's marks stand (unverified: design not identified). No
# picture area, or nothing found in it (crops, windows, notched frames whose border is the
# film's edge): the global search everywhere, whose refusal is the scan's.
PLAN = (SearchStep("frame search", _frame_search),
        SearchStep("global search at the frame search's marks", _global_at_marks("frame search"),
                   after="frame search"),
        SearchStep("global search at every scale", _global_everywhere, refusal=True))
# With a hint (the mark's design, or a template) the global search everywhere searches one
# design and is cheaper than the frame search; it runs first, the frame search after it.
PLAN_HINTED = (SearchStep("global search at every scale", _global_everywhere, refusal=True),
               SearchStep("frame search", _frame_search),
               SearchStep("global search at the frame search's marks", _global_at_marks("frame search"),
                          after="frame search"))


def _plan_for(camera: Camera) -> tuple:
    """The search plan for a camera file: :data:`PLAN_HINTED` with a hint, else :data:`PLAN`."""
    return PLAN_HINTED if (camera.mark_shape or camera.mark_template) else PLAN


def _run_plan(scan: Scan, camera: Camera, model: str, plan=None):
    """Run the searches of ``plan`` (see :class:`SearchStep`; :func:`_plan_for` the camera
    when None) until the verdict is clear.

    Returns ``(marks, ctx, io, error)``: with ``io`` None, every search was refused and
    ``marks, ctx`` are those of the search whose refusal is the scan's (when it found
    marks), ``error`` that refusal.
    """
    plan = _plan_for(camera) if plan is None else plan
    shared: dict = {"accepted": {}}
    kept = None
    marks, ctx, error = [], {}, None
    refused = None
    seconds: dict = {}
    for step in plan:
        if (step.after is None and kept is not None) or (step.after is not None and step.after not in
                                                          shared["accepted"]):
            continue
        marks, ctx = [], {}
        t0 = time.perf_counter()
        try:
            marks, ctx = step.run(scan, camera, shared)
            io = _verdict(scan, camera, marks, ctx, model)
        except FiducialError as exc:
            error = exc
            if step.refusal or refused is None:
                refused = (marks, ctx, exc)
            continue
        finally:
            seconds[step.name] = time.perf_counter() - t0
        ctx["search"] = step.name
        shared["accepted"][step.name] = (marks, ctx, io)
        kept = step.name
    if kept is not None:
        marks, ctx, io = shared["accepted"][kept]
    elif refused is not None:
        marks, ctx, error = refused
    ctx["seconds"] = seconds      # per search that ran (the benchmark prints them)
    return marks, ctx, (io if kept is not None else None), (None if kept is not None else error)


def _area_of_marks(marks: list[FiducialMark], camera: Camera) -> frame.PictureArea:
    """The place and scale (per axis) of the certificate's pattern as the marks found show it."""
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    ok = [m for m in marks if m.status == "ok" and m.id in mm_of]
    px = np.array([[m.col_px, m.row_px] for m in ok])
    mm = np.array([mm_of[m.id] for m in ok], float)
    fit = fit_transform(mm, px, "affine" if len(ok) >= 3 else "similarity")
    J = fit.jacobian_xy(np.zeros((1, 2)))[0]          # d(col, row) / d(x, y)
    centre = fit.apply(np.zeros((1, 2)))[0]
    return frame.PictureArea((float(centre[0]), float(centre[1])),
                             (float(np.hypot(*J[:, 0])), float(np.hypot(*J[:, 1]))), 1.0)


def _frame_disagreement(frame_marks: list[FiducialMark], marks: list[FiducialMark], ctx: dict) -> list[str]:
    """A doubt when the global search centres point-symmetric marks away from the frame
    search's centres of symmetry (both found the same marks: their centres should agree)."""
    sol = ctx.get("coarse")
    if sol is None or _base(sol.shape) not in POINT_SYMMETRIC:
        return []
    # further apart than RIVAL_REACH mark sizes the frame search had found other things (dust,
    # scene spots): the global search's marks stand on their own verdict, as everywhere
    rival = _rival(frame_marks, marks, ctx["mark_px"])
    if rival is not None:
        return [f"the frame search and the global search ({sol.shape}) centre the marks {rival[0]:.1f} px apart "
                f"(median of {rival[1]}): the marks' reference point is uncertain"]
    return []


def _picture_areas(scan: Scan, camera: Camera, shared: dict) -> list:
    """The picture areas (:func:`.frame.picture_areas`), found once per plan."""
    if "areas" not in shared:
        level = scan.level_for(frame.PARAMS.overview_side_px)
        # the global search everywhere needs a finer level on big scans: made first, so that
        # the scan is decoded once and this level averaged from it
        mark_mm = _mark_size_mm(camera)
        finest = _overview_level(scan, mark_mm * MIN_SPAN_FRACTION * _max_px_per_mm(scan, camera, mark_mm))
        if 0 < finest < level:
            _overview(scan, finest, shared)
        shared["areas"] = frame.picture_areas(scan, camera, overview=_overview(scan, level, shared))
    return shared["areas"]


def _overview(scan: Scan, level: int, cache: dict | None = None) -> np.ndarray:
    """The scan's overview at ``level`` (the whole scan at level 0); with ``cache``, each
    level is made once per plan, a coarser one from a finer one already made."""
    key = ("overview", level)
    if cache is not None and key in cache:
        return cache[key]
    finer = [key[1] for key in (cache or {}) if isinstance(key, tuple) and key[0] == "overview" and key[1] < level]
    if level == 0:
        ov = scan.read_window(0, 0, scan.shape[0], scan.shape[1])
    elif finer:
        base = cache[("overview", max(finer))]
        f = 2 ** (level - max(finer))
        rows, cols = scan.shape[0] // 2 ** level, scan.shape[1] // 2 ** level
        ov = base[:rows * f, :cols * f].reshape(rows, f, cols, f).mean(axis=(1, 3), dtype=np.float64) \
            .astype(np.float32)
    else:
        ov = scan.overview(level, band_rows=max(2 ** level, 512))
    if cache is not None:
        cache[key] = ov
    return ov


def detect_fiducials(scan: Scan, camera: Camera, debug_dir: Path | None = None) -> list[FiducialMark]:
    """Find and identify every fiducial mark of the certificate in ``scan``.

    Parameters
    ----------
    scan : Scan
    camera : Camera
    debug_dir : Path, optional
        When given, the debug image (without the fit) is written there.

    Returns
    -------
    list of FiducialMark
        One per certificate mark, in the certificate's order, with status
        ``'ok'`` (found) or ``'missing'`` (with the reason); full-resolution pixels.

    Raises
    ------
    FiducialError
        When no consistent set of marks is found, or the scan is turned by 90
        degrees or mirrored against the certificate.
    """
    marks, ctx = _detect_in_plan(scan, camera)
    if debug_dir is not None:
        _draw_debug(Path(debug_dir), scan, camera, marks, None, ctx)
    return marks


def _detect_in_plan(scan: Scan, camera: Camera) -> tuple[list[FiducialMark], dict]:
    """The marks by interior_orientation's search plan, for detect_fiducials (no fit is returned).

    The marks of the first search whose (affine) verdict accepts them; else the last
    search's (the global search everywhere) marks as they are (a layout off the nominal
    one, for ``radtri camera``, is for the caller to judge), or its refusal.
    """
    marks, ctx, io, error = _run_plan(scan, camera, "affine")
    if io is not None:   # the frame search's marks as the verdict has them (as before the plan)
        return (list(io.marks) if ctx["search"] == "frame search" else marks), ctx
    if marks:
        return marks, ctx
    raise error
def fit_interior_orientation(image_name: str, marks: list[FiducialMark], camera: Camera,
                             model: str = "affine") -> InteriorOrientation:
    """Fit scan pixels to photo mm on the found marks; exclude a mark the others contradict.

    Parameters
    ----------
    image_name : str
        The scan's name, for messages.
    marks : list of FiducialMark
        From :func:`detect_fiducials`; only marks with status ``'ok'`` are used.
    camera : Camera
    model : {'affine', 'similarity', 'projective'}

    Returns
    -------
    InteriorOrientation
        Residuals (fitted minus certificate, micrometres) on every found mark,
        RMS and sigma0 of the marks used, pixel sizes, rotation.

    Raises
    ------
    FiducialError
        With fewer than two marks, a mirrored or strongly anisotropic
        transformation, or residuals that are not credible.
    """
    if model not in PLANE_MODELS:
        raise FiducialError(f"{image_name}: unknown interior orientation model {model!r}; "
                            f"use one of {', '.join(sorted(PLANE_MODELS))}")
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    unknown = [m.id for m in marks if m.id not in mm_of]
    if unknown:
        raise FiducialError(f"{image_name}: marks {unknown} are not in the certificate {camera.name!r}")
    marks = list(marks)
    warnings: list[str] = []
    ok = [i for i, m in enumerate(marks) if m.status == "ok"]
    if len(ok) < 2:
        missing = [m.id for m in marks if m.status != "ok"]
        raise FiducialError(f"{image_name}: only {len(ok)} fiducial mark(s) found "
                            f"(missing or rejected: {', '.join(missing) or '-'}); at least two are needed")
    n_needed = max(2, math.ceil(MIN_FOUND_FRACTION * len(marks)))
    if len(ok) < n_needed:
        missing = [m.id for m in marks if m.status != "ok"]
        raise FiducialError(f"{image_name}: only {len(ok)} of {len(marks)} fiducial marks of camera "
                            f"{camera.name!r} found (missing: {', '.join(missing)}): wrong camera file, "
                            "or the marks are not visible")
    doubts: list[str] = []
    used_model = _usable_model(model, len(ok))
    if used_model != model:
        warnings.append(f"{model} needs {PLANE_MODELS[model]} marks, {len(ok)} found: fitted {used_model}")
    px = np.array([[m.col_px, m.row_px] for m in marks])
    mm = np.array([mm_of[m.id] for m in marks])
    # Leave-one-out: a mark the others predict badly is excluded (needs redundancy left).
    while len(ok) - 1 > PLANE_MODELS[used_model]:
        H = _fit(image_name, px[ok], mm[ok], used_model)
        pix_um = _pixel_sizes_um(H, px[ok].mean(axis=0))
        loo = []
        for k in ok:
            rest = [j for j in ok if j != k]
            Hk = _fit(image_name, px[rest], mm[rest], used_model)
            err_um = 1e3 * np.hypot(*(apply_homogeneous(Hk, px[k:k + 1])[0] - mm[k]))
            loo.append(err_um / np.mean(pix_um))
        worst = int(np.argmax(loo))
        others = np.delete(np.array(loo), worst)
        if loo[worst] > REJECT_PX and loo[worst] > 4.0 * max(np.median(others), 0.25):
            k = ok[worst]
            marks[k] = dataclasses.replace(
                marks[k], status="rejected",
                reason=f"{loo[worst]:.1f} px from where the other marks put it")
            ok.remove(k)
        else:
            break
    H = _fit(image_name, px[ok], mm[ok], used_model)
    res_mm = apply_homogeneous(H, px) - mm
    for i, m in enumerate(marks):
        if m.status in ("ok", "rejected"):
            marks[i] = dataclasses.replace(m, residual_um=(float(1e3 * res_mm[i, 0]), float(1e3 * res_mm[i, 1])))
    r_ok = 1e3 * res_mm[ok]
    rms_um = float(np.sqrt((r_ok ** 2).sum(axis=1).mean()))
    redundancy = 2 * len(ok) - 2 * PLANE_MODELS[used_model]
    if redundancy > 0:
        sigma0_um = float(np.sqrt((r_ok ** 2).sum() / redundancy))
    else:
        sigma0_um = float("nan")
        doubts.append(f"{len(ok)} marks for a {used_model} fit: no redundancy, the marks cannot "
                      "check each other (sigma0 undefined)")
    centre = px[ok].mean(axis=0)
    pix_um = _pixel_sizes_um(H, centre)
    J = _linear_part(H, centre)
    if np.linalg.det(J) > 0:
        raise FiducialError(f"{image_name}: the marks found fit only a mirrored transformation "
                            f"(photo y runs with the rows): the scan is mirrored")
    rms_px = rms_um / float(np.mean(pix_um))
    if rms_px > MAX_RMS_PX and rms_um > MAX_RMS_UM:
        raise FiducialError(f"{image_name}: interior orientation not credible: RMS residual "
                            f"{rms_um:.0f} um ({rms_px:.1f} px) on marks {[marks[k].id for k in ok]} "
                            f"of camera {camera.name!r} (wrong camera file?)")
    aniso = pix_um[0] / pix_um[1] - 1.0
    if abs(aniso) > MAX_PIXEL_ANISOTROPY:
        raise FiducialError(f"{image_name}: pixel sizes {pix_um[0]:.2f} x {pix_um[1]:.2f} um differ by "
                            f"{100 * aniso:+.1f} %: not a credible scan of camera {camera.name!r} "
                            "(wrong camera file?)")
    # issue 19: the layout's own standard errors (an estimated or nominal layout) are part of
    # the residuals; only what goes beyond them is a doubt
    layout_um = _layout_rms_um(camera, [marks[k].id for k in ok], redundancy)
    if math.sqrt(max(rms_um ** 2 - layout_um ** 2, 0.0)) / float(np.mean(pix_um)) > WARN_RMS_PX:
        doubts.append(f"RMS residual {rms_um:.1f} um ({rms_px:.2f} px) is large: the certificate's "
                      "mark positions may be nominal only, or marks are damaged or not marks"
                      + (f" (the layout's own standard errors account for {layout_um:.1f} um)"
                         if layout_um > 0 else ""))
    if camera.layout != "certificate":
        warnings.append(camera.layout_note())
    for m in marks:
        if m.status != "ok":
            doubts.append(f"mark {m.id} {m.status}: {m.reason}")
    warnings += doubts
    # Rotation of the film in the scan: mm -> px is diag(1,-1) R(theta) D / pixel.
    A = np.linalg.inv(J)
    M = np.diag([1.0, -1.0]) @ A
    rotation_deg = float(np.degrees(np.arctan2(M[1, 0], M[0, 0])))
    return InteriorOrientation(
        image=image_name, model=used_model, pixel_to_mm=H, marks=tuple(marks), rms_um=rms_um,
        sigma0_um=sigma0_um, pixel_size_um=(float(pix_um[0]), float(pix_um[1])),
        rotation_deg=rotation_deg, warnings=tuple(warnings), redundancy=redundancy,
        doubts=tuple(doubts))


def _layout_rms_um(camera: Camera, ids: list[str], redundancy: int) -> float:
    """The RMS residual (um) the layout's own standard errors alone leave in a fit of
    ``redundancy`` over ``len(ids)`` marks (0 for a layout without standard errors)."""
    sigma = getattr(camera, "fiducial_sigma_mm", None)
    if sigma is None or redundancy <= 0 or not ids:
        return 0.0
    sd = dict(zip(camera.fiducial_ids, sigma))
    var_mm2 = np.mean([np.sum(np.square(sd[i])) for i in ids])   # per mark, x and y together
    return float(1e3 * np.sqrt(var_mm2 * redundancy / (2 * len(ids))))


def _usable_model(model: str, n: int) -> str:
    for m in (model, "affine", "similarity"):
        if PLANE_MODELS[m] <= n and PLANE_MODELS[m] <= PLANE_MODELS[model]:
            return m
    return "similarity"


def _fit(image_name: str, px: np.ndarray, mm: np.ndarray, model: str) -> np.ndarray:
    try:
        if model == "similarity":
            # A similarity cannot flip; photo y runs against the rows, so fit on (col, -row).
            F = np.diag([1.0, -1.0, 1.0])
            return fit_transform(px * [1.0, -1.0], mm, model).matrix @ F
        return fit_transform(px, mm, model).matrix
    except ValueError as exc:
        raise FiducialError(f"{image_name}: {exc}") from None


def _linear_part(H: np.ndarray, at_px: np.ndarray) -> np.ndarray:
    """d(x, y)/d(col, row) of ``H`` at one pixel (exact for affine)."""
    uvw = H @ np.array([at_px[0], at_px[1], 1.0])
    xy = uvw[:2] / uvw[2]
    return (H[:2, :2] - np.outer(xy, H[2, :2])) / uvw[2]


def _pixel_sizes_um(H: np.ndarray, at_px: np.ndarray) -> np.ndarray:
    J = _linear_part(H, at_px)
    return 1e3 * np.hypot(J[0], J[1])


# ------------------------------------------------------------------ plausibility (the verdict)
def check_plausibility(scan: Scan, camera: Camera, io: InteriorOrientation,
                       look_alike: dict | None = None, picture_seen: bool = False) -> InteriorOrientation:
    """The verdict on a fitted interior orientation: refuse it, doubt it, or let it stand.

    A fit on the wrong points (scene detail taken for marks, the wrong camera file)
    can have small residuals; what it cannot fake is the physical size of the scan
    and the appearance of the marks. So:

    * the scan shows the whole frame (the contract): the extent implied by the
      pixel size must hold the format and not be absurdly larger
      (:data:`MAX_EXTENT_FORMAT` times the format: refused); the format's corners
      must lie on the scan (else a doubt);
    * a resolution tag in the file (TIFF XResolution, JPEG JFIF density, PNG pHYs)
      must agree with the pixel size within :data:`MAX_TAG_DISAGREEMENT`
      (else a doubt; the common 72 and 96 dpi software defaults are ignored);
    * the marks of one camera look alike: every mark used must have a look-alike
      among the others (``look_alike``: mark id -> best correlation of its window
      with another's, turned or mirrored, :func:`_look_alike`); when fewer than half
      of them have one, the scan is refused.

    With ``picture_seen`` (the marks were found where the picture area's own border, at
    the marks' scale, puts them: :mod:`.frame`), a scan larger than
    :data:`MAX_EXTENT_FORMAT` times the format is a print on a scanner bed, not a
    misread scale: a note, not a refusal.

    Returns ``io`` with more ``doubts`` (and ``warnings``); raises
    :class:`FiducialError` with the reason when the scan is refused.
    """
    doubts, notes = [], []
    pix = np.asarray(io.pixel_size_um, float)
    rows, cols = scan.shape
    extent_mm = np.array([cols * pix[0], rows * pix[1]]) * 1e-3
    fmt = np.asarray(camera.format_mm, float)
    if extent_mm.max() > MAX_EXTENT_FORMAT * fmt.max() and picture_seen:
        notes.append(f"the scan is {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm: the frame lies on a larger "
                     "scanner bed (its picture area seen at the marks' scale)")
    elif extent_mm.max() > MAX_EXTENT_FORMAT * fmt.max():
        raise FiducialError(
            f"{scan.name}: refused: the marks imply {pix[0]:.1f} x {pix[1]:.1f} um pixels, so the scan of "
            f"{cols} x {rows} px would be {extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm for a format of "
            f"{fmt[0]:.0f} x {fmt[1]:.0f} mm: the points found are not the marks of camera {camera.name!r} "
            "(scene detail, or the wrong camera file)")
    if extent_mm.min() < MIN_EXTENT_FORMAT * fmt.min():
        raise FiducialError(
            f"{scan.name}: refused: at {pix[0]:.1f} x {pix[1]:.1f} um per pixel the scan covers only "
            f"{extent_mm[0]:.0f} x {extent_mm[1]:.0f} mm of a {fmt[0]:.0f} x {fmt[1]:.0f} mm format: not a "
            "whole frame, or the points found are not the marks (wrong camera file?)")
    half = 0.5 * fmt
    corners_px = io.mm_to_px(np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half)
    slack = FORMAT_SLACK * fmt.max() * 1e3 / pix.mean()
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
        elif np.abs(dev).max() > MAX_TAG_DISAGREEMENT:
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
                f"{best:.2f}, with the scene {scene:.2f}; {MIN_LOOK_ALIKE} and a margin of {MIN_DISTINCT} "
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
    return look[0] >= MIN_LOOK_ALIKE and look[0] >= look[1] + MIN_DISTINCT


_DEFAULT_DPI = (72.0, 96.0)


def file_pixel_size_um(path: Path) -> tuple[tuple[float, float], str] | None:
    """The pixel size a scan file declares, ``((um_col, um_row), description)``, or None.

    TIFF ``XResolution``/``YResolution`` with ``ResolutionUnit`` inch or cm; JPEG
    JFIF density (units dots per inch or cm); PNG ``pHYs`` (pixels per metre). Tags
    that give an aspect ratio only are None; 72 and 96 dpi, which software writes
    when it knows nothing, are returned with ``'(a software default)'`` in the text.
    """
    path = Path(path)
    try:
        suffix = path.suffix.lower()
        if suffix in (".tif", ".tiff"):
            per_unit, unit = _tiff_resolution(path)
        elif suffix in (".jpg", ".jpeg"):
            per_unit, unit = _jfif_density(path)
        elif suffix == ".png":
            per_unit, unit = _png_phys(path)
        else:
            return None
    except (OSError, ValueError, KeyError, IndexError):
        return None
    if per_unit is None or unit not in ("inch", "cm", "m") or min(per_unit) <= 0:
        return None
    mm = {"inch": 25.4, "cm": 10.0, "m": 1000.0}[unit]
    um = (1e3 * mm / per_unit[0], 1e3 * mm / per_unit[1])
    dpi = [25.4 / (u * 1e-3) for u in um]
    text = f"{per_unit[0]:g} x {per_unit[1]:g} per {unit}"
    if all(any(abs(d - k) < 0.5 for k in _DEFAULT_DPI) for d in dpi):
        text += " (a software default)"
    return um, text


def _tiff_resolution(path: Path):
    import tifffile
    with tifffile.TiffFile(path) as tif:
        tags = tif.pages[0].tags
        if "XResolution" not in tags or "YResolution" not in tags:
            return None, None
        def value(tag):
            v = tags[tag].value
            return v[0] / v[1] if isinstance(v, tuple) else float(v)
        unit = int(tags["ResolutionUnit"].value) if "ResolutionUnit" in tags else 2
        return (value("XResolution"), value("YResolution")), {2: "inch", 3: "cm"}.get(unit)


def _jfif_density(path: Path):
    with open(path, "rb") as fh:
        head = fh.read(64 * 1024)
    at = head.find(b"JFIF\x00")
    if head[:2] != b"\xff\xd8" or at < 0 or at + 12 > len(head):
        return None, None
    unit = head[at + 7]
    x = int.from_bytes(head[at + 8:at + 10], "big")
    y = int.from_bytes(head[at + 10:at + 12], "big")
    return (float(x), float(y)), {1: "inch", 2: "cm"}.get(unit)


def _png_phys(path: Path):
    with open(path, "rb") as fh:
        if fh.read(8) != b"\x89PNG\r\n\x1a\n":
            return None, None
        while True:
            head = fh.read(8)
            if len(head) < 8:
                return None, None
            n, kind = int.from_bytes(head[:4], "big"), head[4:]
            if kind == b"pHYs":
                d = fh.read(9)
                return (float(int.from_bytes(d[:4], "big")), float(int.from_bytes(d[4:8], "big"))), \
                    ("m" if d[8] == 1 else None)
            if kind in (b"IDAT", b"IEND"):
                return None, None
            fh.seek(n + 4, 1)


def _look_alike(scan: Scan, marks: list[FiducialMark], size_px: float, cache: dict | None = None) -> dict:
    """Per found mark, how much its window looks like another mark's, and like the scene.

    The windows (about 1.5 mark sizes, centred on the fitted centres, high-passed so
    that an exposure gradient does not count) are compared with every other one and
    its seven turns and mirrorings: the marks of one camera are copies of one or two
    designs, each turned to its own place (a notch points outwards, diagonal arms
    point at the corner). Scene detail can look like other scene detail (craters lit
    from one side, trees): so each mark is also compared with windows at
    :data:`N_SCENE_WINDOWS` fixed (seeded) places of the scan. A mark must look more
    like the other marks than like the scene.

    Big marks are compared on a pyramid level where they span about
    :data:`LOOK_ALIKE_MARK_PX` pixels (a mark of 150 px at full resolution is the same
    design at 37 px; its full-resolution windows and their high-pass cost seconds).
    ``cache`` (a dict the caller keeps for one scan) holds the scene's windows, which
    are the same for every design of one size.

    Returns ``{id: (best correlation with another mark, best with the scene)}``.
    """
    found = [m for m in marks if m.status == "ok" and math.isfinite(m.col_px)]
    if len(found) < 2:
        return {}
    factor = _look_alike_factor(size_px)
    size = size_px / factor
    half = int(math.ceil(0.75 * size)) + 2
    hp = max(1.5, 0.5 * size)
    # Windows twice as large, high-passed, then their middle: no border effects of the filter.
    inner = lambda ws: [highpass(w, hp)[half:3 * half + 1, half:3 * half + 1] for w in ws]
    wins = inner(_mark_windows(scan, found, 2 * half, factor))
    key = ("scene", half, factor)
    if cache is None or key not in cache:
        rows, cols = scan.shape
        rng = np.random.default_rng(20261215)
        lo = 4 * half * factor
        places = [FiducialMark(id="", col_px=float(c), row_px=float(r), status="ok")
                  for c, r in zip(rng.uniform(lo, max(lo + 1, cols - 1 - lo), N_SCENE_WINDOWS),
                                  rng.uniform(lo, max(lo + 1, rows - 1 - lo), N_SCENE_WINDOWS))]
        scene = inner(_mark_windows(scan, places, 2 * half, factor))
        if cache is not None:
            cache[key] = scene
    else:
        scene = cache[key]
    marks_vs = dihedral_correlation(wins)
    scene_vs = dihedral_correlation(wins, scene).max(axis=1)
    return {m.id: (float(marks_vs[i].max()), float(scene_vs[i])) for i, m in enumerate(found)}


def _look_alike_factor(size_px: float) -> int:
    """The reduction (a power of two) at which a mark of ``size_px`` spans at least
    :data:`LOOK_ALIKE_MARK_PX` pixels (1 for marks up to twice that)."""
    return 2 ** max(0, int(math.floor(math.log2(max(size_px / LOOK_ALIKE_MARK_PX, 1.0)))))


# ------------------------------------------------------------------ detection
def _detect(scan: Scan, camera: Camera, area: frame.PictureArea | None = None, cache: dict | None = None,
            slack: float = FRAME_SCALE_SLACK, window_mm: float = FRAME_WINDOW_MM) -> tuple[list[FiducialMark], dict]:
    """The global search: the marks of every design at every plausible scale; with ``area``
    (the pattern's centre and scale), at that scale within the factor ``slack`` and within
    ``window_mm`` of where it puts the marks. ``cache`` holds the scan's overviews and
    look-alike windows between the searches of one plan."""
    ctx: dict = {"warnings": []}
    cache = {} if cache is None else cache
    mark_mm = _mark_size_mm(camera)
    if area is None:
        s_hi = _max_px_per_mm(scan, camera, mark_mm)
        s_lo = MIN_SPAN_FRACTION * s_hi
        level = _overview_level(scan, mark_mm * s_lo)
    else:
        s_lo, s_hi = min(area.px_per_mm) / slack, max(area.px_per_mm) * slack
        level = _overview_level(scan, mark_mm * s_lo * AREA_MARK_MARGIN)
    ov = _overview(scan, level, cache)
    ctx.update(level=level, overview=ov)
    k = 2 ** level
    # the picture area's centre on the overview: the marks are searched where it puts them
    at_ov = None if area is None else ((np.asarray(area.centre_px) + 0.5) / k - 0.5, window_mm)
    if camera.mark_shape == "notch":
        shapes = ["notch", "notch_edge"]   # inside the format, or cut into the film's edge
    elif camera.mark_shape:
        shapes = [camera.mark_shape]
    else:
        shapes = ["template"] if camera.mark_template else list(NO_HINT_SHAPES)
    best, first_error, evaluated = _best_design(scan, camera, ov, shapes, mark_mm, s_lo / k, s_hi / k, level,
                                                cache, at_ov)
    size_of = {id(c): (mark_mm, level, ov) for c in evaluated}   # the mark size and overview of each
    # Not every mark found and distinct: a hint narrows the search, it is not a condition (a
    # "cross" may be an X); the other designs are tried too, the costly ones last.
    n_enough = max(2, math.ceil(ENOUGH_DISTINCT * len(camera.fiducial_ids)))
    hinted = bool(camera.mark_shape or camera.mark_template)
    for extra in (NO_HINT_SHAPES, NO_HINT_FALLBACK):
        more_shapes = [sh for sh in extra if sh not in shapes]
        enough = best is not None and best[0][0] >= n_enough
        # With no hint, marks taken for dots are tried as notches too: a dot fits any compact
        # blob, a U notch's body among them, and centres it on its middle, millimetres off the
        # apex and by the same amount at every mark, which the fit takes for scale (no residual
        # shows it). Only a second design that fits the marks too can tell (_design_doubts).
        # (Not for the other designs: a dark frame corner fits a notch too, next to the mark.)
        cross_check = enough and not hinted and extra is NO_HINT_FALLBACK and best[1].shape in BLOB_DESIGNS
        if not more_shapes or (enough and not cross_check) or (best is None and first_error is not None):
            continue
        more, more_error, more_evaluated = _best_design(scan, camera, ov, more_shapes, mark_mm,
                                                        s_lo / k, s_hi / k, level, cache, at_ov)
        evaluated += more_evaluated
        size_of.update({id(c): (mark_mm, level, ov) for c in more_evaluated})
        if more is not None and (best is None or more[0] > best[0]):
            best = more
        if not cross_check:   # a cross-check only doubts the marks found, it does not refuse the scan
            first_error = first_error or more_error
        shapes = list(shapes) + more_shapes
    # The mark's size is not known without a hint: marks smaller than the default are searched
    # too where the default size gave no clear answer. A 1.5 mm ring was otherwise taken for a
    # notch beside it (2 mm off at every mark, so no residual showed it) with the verdict ok.
    if not camera.mark_size_mm and not camera.mark_template and _smaller_marks_needed(scan, best, camera, mark_mm):
        for factor in NO_HINT_SIZE_FACTORS:
            small_mm = mark_mm * factor
            lvl = _overview_level(scan, small_mm * s_lo * (1.0 if area is None else AREA_MARK_MARGIN))
            ov_small = _overview(scan, lvl, cache)
            at_small = None if area is None else ((np.asarray(area.centre_px) + 0.5) / 2 ** lvl - 0.5, window_mm)
            more, more_error, more_evaluated = _best_design(scan, camera, ov_small, SYMMETRIC_NO_HINT, small_mm,
                                                            s_lo / 2 ** lvl, s_hi / 2 ** lvl, lvl, cache, at_small)
            evaluated += more_evaluated
            size_of.update({id(c): (small_mm, lvl, ov_small) for c in more_evaluated})
            # A second chance, so only a whole answer replaces the first: every mark distinct,
            # at a scale that fits a whole frame (small craters lit by one sun look alike too).
            if more is not None and more[0][0] == len(camera.fiducial_ids) and _whole_frame(scan, camera, more[1]) \
                    and _affine_rms_mm(more[2], camera) <= SECOND_CHANCE_MAX_RMS_MM \
                    and (best is None or more[0][:2] > best[0][:2]):
                best = more
            if best is None:
                first_error = first_error or more_error
    if best is not None:
        best = _resolve_designs(best, evaluated, size_of[id(best)][0] * best[1].px_per_mm)
        mark_mm, level, ov = size_of[id(best)]
        ctx.update(level=level, overview=ov)
    if best is None and first_error is None:
        raise FiducialError(f"{scan.name}: no fiducial marks of camera {camera.name!r} found "
                            f"(no {len(camera.fiducial_ids)}-mark pattern of {'/'.join(map(str, shapes))} "
                            "marks at any plausible scale): no marks in this scan, or the wrong camera file")
    # A design whose marks tell that the scan is turned or mirrored outweighs one that sees fewer.
    if first_error is not None and (best is None or first_error[1] >= len(best[1].found)):
        raise first_error[0]
    _, sol, marks, look, predicted, warnings = best
    ctx["warnings"] += warnings
    ctx["doubts"] = _design_doubts(marks, sol.shape, evaluated, n_enough, mark_mm * sol.px_per_mm)
    ctx.update(coarse=sol, mark_px=mark_mm * sol.px_per_mm, predicted_px=predicted, look_alike=look)
    return marks, ctx


def _smaller_marks_needed(scan: Scan, best, camera: Camera, mark_mm: float) -> bool:
    """No design at the default size found every mark distinct; or the one that did is not
    point-symmetric (not the hint's either) and a smaller point-symmetric mark lies beside
    the marks it found (its centre then rests on the design being the marks')."""
    if best is None or best[0][0] < len(camera.fiducial_ids):
        return True
    shape = best[1].shape
    if _base(shape) in POINT_SYMMETRIC or (camera.mark_shape and shape.startswith(camera.mark_shape)):
        return False
    return _small_marks_beside(scan, best[2], mark_mm * best[1].px_per_mm, _median_score(best[2]))


def _small_marks_beside(scan: Scan, marks: list[FiducialMark], size_px: float, score: float) -> bool:
    """Whether a point-symmetric design of a smaller size fits the window of most of the
    marks clearly better (DESIGN_SCORE_MARGIN) than their own design: cheap, on windows only."""
    ok = [m for m in marks if m.status == "ok"]
    better = 0
    for m in ok:
        r = int(math.ceil(1.5 * size_px))
        win = scan.read_window(int(round(m.row_px)) - r, int(round(m.col_px)) - r, 2 * r + 1, 2 * r + 1)
        fits = []
        for factor in NO_HINT_SIZE_FACTORS:
            small = factor * size_px
            for shape in SYMMETRIC_NO_HINT:
                tpl = _render(shape, small, None)
                fits.append(float(match_template(win, tpl, highpass_px=_highpass_px(small, shape)).max()))
        better += max(fits) >= score + DESIGN_SCORE_MARGIN
    return better >= max(2, math.ceil(ENOUGH_DISTINCT * len(ok)))


def _whole_frame(scan: Scan, camera: Camera, sol: CoarseSolution) -> bool:
    """The scale of a coarse solution makes the scan a whole frame (as check_plausibility asks)."""
    extent = np.array(scan.shape[::-1], float) / sol.px_per_mm / np.asarray(camera.format_mm, float)
    return bool(np.all(extent <= MAX_EXTENT_FORMAT) and np.all(extent >= MIN_EXTENT_FORMAT))


def _affine_rms_mm(marks: list[FiducialMark], camera: Camera) -> float:
    """RMS residual (mm, on the film) of an affine from the marks found to the certificate;
    infinite with fewer than four (no redundancy)."""
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    ok = [m for m in marks if m.status == "ok" and m.id in mm_of]
    if len(ok) < 4:
        return float("inf")
    px = np.array([[m.col_px, m.row_px, 1.0] for m in ok])
    mm = np.array([mm_of[m.id] for m in ok], float)
    coef, *_ = np.linalg.lstsq(px, mm, rcond=None)
    r = px @ coef - mm
    return float(np.sqrt((r ** 2).sum() / max(1, 2 * len(ok) - 6)))


def _median_score(marks: list[FiducialMark]) -> float:
    """Median full-resolution correlation of the marks found with their design's template."""
    scores = [m.score for m in marks if m.status == "ok" and np.isfinite(m.score)]
    return float(np.median(scores)) if scores else 0.0


def _apart_px(a: list[FiducialMark], b: list[FiducialMark]) -> tuple[float, int]:
    """Median distance between the centres two designs give the same marks, and how many."""
    at = {m.id: (m.col_px, m.row_px) for m in a if m.status == "ok"}
    d = [math.hypot(m.col_px - at[m.id][0], m.row_px - at[m.id][1]) for m in b if m.status == "ok" and m.id in at]
    return (float(np.median(d)) if d else 0.0), len(d)


def _rival(a: list[FiducialMark], b: list[FiducialMark], mark_px: float) -> tuple[float, int] | None:
    """``(median distance, n)`` when designs ``a`` and ``b`` put the same marks apart (more than
    DESIGN_DISAGREEMENT_PX, within RIVAL_REACH mark sizes: further off, ``b`` found other things)."""
    apart, n = _apart_px(a, b)
    return (apart, n) if DESIGN_DISAGREEMENT_PX < apart <= RIVAL_REACH * mark_px else None


def _template_scored(shape: str | None) -> bool:
    """A design whose marks' ``score`` is a template correlation (an edge notch's is the depth
    of its bump in the frame's edge, which no template's correlation can be weighed against)."""
    return shape != "notch_edge"


def _resolve_designs(best, evaluated, mark_px: float):
    """Between designs that find as many marks but centre them apart, the one whose template
    fits the marks clearly better (DESIGN_SCORE_MARGIN): a 3 mm notch beside a 1.5 mm ring
    fits it worse than a 1.5 mm ring does, a dot on a U notch worse than a notch."""
    if not _template_scored(best[1].shape):
        return best
    rivals = [c for c in evaluated if c is not best and c[0][:2] == best[0][:2] and _template_scored(c[1].shape)
              and _rival(best[2], c[2], mark_px) is not None]
    if not rivals:
        return best
    top = max(rivals, key=lambda c: _median_score(c[2]))
    return top if _median_score(top[2]) >= _median_score(best[2]) + DESIGN_SCORE_MARGIN else best


def _design_doubts(marks: list[FiducialMark], shape: str | None, evaluated: list, n_enough: int,
                   mark_px: float) -> list[str]:
    """A doubt when another design fits the marks as well but centres them elsewhere.

    Both designs found enough distinct marks, so both are the camera's marks; their centres
    should agree to a fraction of a pixel for a point-symmetric mark. When they do not, the
    mark's reference point is uncertain (a U notch centred on its middle by a symmetric design,
    on its apex by the notch design): an offset common to every mark shows in no residual.
    """
    for cand in evaluated:
        key, other_shape, other = cand[0], cand[1].shape, cand[2]
        if other is marks or key[0] < n_enough:
            continue
        if _template_scored(shape) and _template_scored(other_shape) and \
                _median_score(other) <= _median_score(marks) - DESIGN_SCORE_MARGIN:
            continue      # its template fits the marks clearly worse: not their design
        rival = _rival(marks, other, mark_px)
        if rival is not None and rival[1] >= n_enough:
            apart, n = rival
            return [f"the marks fit two designs, {shape} and {other_shape}, whose centres lie "
                    f"{apart:.1f} px apart (median of {n} marks): the marks' "
                    "reference point is uncertain (a notch centred on its middle, not its apex?); give "
                    "camera.json a fiducial_mark hint or a template"]
    return []


def _relearn_missing(scan: Scan, camera: Camera, sol: CoarseSolution, marks: list[FiducialMark],
                     look: dict, mark_mm: float, predicted: dict) -> list[FiducialMark]:
    """Marks not found with the shape's template, searched again with a template learnt from
    the marks that were found and look alike (the marks of one camera are copies of one design)."""
    if all(m.status == "ok" for m in marks):
        return marks
    size_px = mark_mm * sol.px_per_mm
    tpl = _learnt_template(scan, [m for m in marks if m.status == "ok" and _distinct(look.get(m.id, (0.0, 1.0)))],
                           size_px)
    # Only a point-symmetric design is the same at every place: the marks of an oriented one
    # (notches pointing outwards) would average into no mark at all.
    if tpl is None or _template_symmetry(tpl)[0] < MIN_TEMPLATE_SYMMETRY:
        return marks
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    out = []
    for m in marks:
        if m.status != "ok":
            again = _fine(scan, camera, sol, m.id, mm_of[m.id], mark_mm, predicted, learnt=tpl)
            m = again if again.status == "ok" else m
        out.append(m)
    return out


def _mark_windows(scan: Scan, marks: list[FiducialMark], half: int, factor: int = 1) -> list[np.ndarray]:
    """Windows of ``2 half + 1`` pixels centred (sub-pixel) on each mark's fitted centre;
    with ``factor`` > 1 on the pyramid level reduced by it (area averaging, as an overview)."""
    out = []
    f = int(factor)
    reach = 2 * half * f + f      # full-resolution pixels read on each side of the mark
    for m in marks:
        c, r = int(round(m.col_px)), int(round(m.row_px))
        big = scan.read_window(r - reach, c - reach, 2 * reach + f, 2 * reach + f).astype(np.float32) if f > 1 \
            else scan.read_window(r - 2 * half, c - 2 * half, 4 * half + 1, 4 * half + 1).astype(np.float32)
        big = frame.fill_nan_median(big)
        if f > 1:
            n = big.shape[0] // f
            big = big[:n * f, :n * f].reshape(n, f, n, f).mean(axis=(1, 3))
            # the mark's centre in the reduced window's pixels; the window's middle pixel is ``mid``
            mid = (n - 1) // 2
            du = (m.col_px - (c - reach) + 0.5) / f - 0.5 - mid
            dv = (m.row_px - (r - reach) + 0.5) / f - 0.5 - mid
            lo = mid - 2 * half
        else:
            du, dv, lo = m.col_px - c, m.row_px - r, 0
        shift = np.float32([[1, 0, -du], [0, 1, -dv]])
        big = cv2.warpAffine(big, shift, big.shape[::-1], flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
        big = big[lo:lo + 4 * half + 1, lo:lo + 4 * half + 1]
        out.append(big[half:3 * half + 1, half:3 * half + 1])
    return out


def _learnt_template(scan: Scan, marks: list[FiducialMark], size_px: float) -> np.ndarray | None:
    """The mean of the found marks' windows (each scaled to 0..1, the mark's polarity kept),
    about 1.7 mark sizes wide like a rendered template; None with fewer than two marks."""
    if len(marks) < 2:
        return None
    half = int(math.ceil(0.85 * size_px)) + 1
    wins = []
    for w in _mark_windows(scan, marks, half):
        lo, hi = np.percentile(w, [2, 98])
        if hi <= lo:
            continue
        wins.append(np.clip((w - lo) / (hi - lo), 0, 1))
    if len(wins) < 2:
        return None
    return np.mean(wins, axis=0).astype(np.float32)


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


def _best_design(scan: Scan, camera: Camera, ov: np.ndarray, shapes, mark_mm: float, s_lo: float,
                 s_hi: float, level: int, cache: dict | None = None, at_ov: tuple | None = None):
    """The coarse consensus of each design, measured at full resolution; the best one.

    Returns ``(best, first_error, evaluated)``: ``best`` is ``(quality, solution, marks,
    look_alike, predicted, warnings)`` or None; ``first_error`` is ``(FiducialError, n marks)``
    of the first design whose marks say the scan is turned or mirrored, or None;
    ``evaluated`` lists every design measured at full resolution, in the form of ``best``.
    ``cache``: the scan's look-alike windows (:func:`_look_alike`); ``at_ov``: ``(the pattern's
    centre on the overview, window half size in mm)``, where the candidates are searched
    (:func:`_coarse`).
    """
    coarse = []
    for shape in shapes:
        sol, per_orientation = _coarse(ov, camera, shape, mark_mm, s_lo, s_hi, level, at_ov)
        if sol is not None:
            coarse.append((sol, per_orientation))
    if not coarse:
        return None, None, []
    # Each design's consensus is measured at full resolution; the one whose marks are found,
    # look alike and agree best wins (a dot template also fits a blob of the scene).
    coarse.sort(key=lambda c: (len(c[0].found), c[0].score), reverse=True)
    n_top = len(coarse[0][0].found)
    best, first_error, evaluated = None, None, []
    for sol, per_orientation in coarse:
        if len(sol.found) < n_top - 1:
            continue
        try:
            sol, warnings = _check_orientation(scan, camera, sol, per_orientation)
        except FiducialError as exc:
            first_error = first_error or (exc, len(sol.found))
            continue
        predicted: dict = {}
        notch_shapes: dict = {}
        marks = [_fine(scan, camera, sol, fid, mm_xy, mark_mm, predicted, notch_shapes=notch_shapes)
                 for fid, mm_xy in zip(camera.fiducial_ids, camera.fiducials_mm)]
        marks = _notch_consensus(marks, notch_shapes, mark_mm * sol.px_per_mm)
        look = _look_alike(scan, marks, mark_mm * sol.px_per_mm, cache)
        marks = _relearn_missing(scan, camera, sol, marks, look, mark_mm, predicted)
        look = _look_alike(scan, marks, mark_mm * sol.px_per_mm, cache)
        key = _fine_quality(marks, look)
        evaluated.append((key, sol, marks, look, predicted, warnings))
        if best is None or key > best[0]:
            best = evaluated[-1]
    return best, first_error, evaluated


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
    tolerance = max(NOTCH_SHAPE_TOLERANCE, NOTCH_SHAPE_TOLERANCE_PX / max(1.0, size_px))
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
    if not 1 / NOTCH_BLUR_RATIO <= sh.blur_px / blur <= NOTCH_BLUR_RATIO:
        return f"its edges are blurred {sh.blur_px:.2f} px, the others' {blur:.2f} px"
    if abs(turn_deg) > NOTCH_TURN_TOLERANCE_DEG:
        return f"it opens {turn_deg:+.1f} deg further off the pattern's direction than the others"
    return None


def _fine_quality(marks: list[FiducialMark], look: dict) -> tuple:
    """How good a set of marks found at full resolution is: marks found that have a
    look-alike, then marks found, then their mean look-alike correlation."""
    ok = [m.id for m in marks if m.status == "ok"]
    alike = [look.get(k, (0.0, 1.0)) for k in ok]
    margin = [a[0] - a[1] for a in alike]
    return (sum(_distinct(a) for a in alike), len(ok), float(np.mean(margin)) if margin else 0.0)


def _check_orientation(scan: Scan, camera: Camera, best: CoarseSolution,
                       best_orient: dict) -> tuple[CoarseSolution, list[str]]:
    """The solution in the orientation the pattern tells: a turned scan is read turned (one
    turn fits more marks than the nominal orientation: :mod:`.turn` says so); a mirrored
    one is refused, naming the mirroring. Returns ``(solution, warnings)``."""
    n_nominal = len(best.found)
    rival = [(name, len(s.found)) for name, s in best_orient.items()
             if name != "nominal" and s is not None and len(s.found) > n_nominal]
    if rival:
        n = max(r[1] for r in rival)
        # A pattern with a mirror symmetry cannot tell some turns from mirrorings: name them all.
        names = " or ".join(name for name, k in rival if k == n)
        turned = [name for name, k in rival if k == n and name in _turn.TURN_NAMES]
        if len(turned) != 1:
            raise FiducialError(f"{scan.name}: the scan is {names}: {n} marks of camera {camera.name!r} "
                                f"agree with the certificate that way, {n_nominal} in the nominal orientation")
        best = best_orient[turned[0]]     # 18h: read turned (a tie with a mirroring is turn.orient's doubt)
    if best.orientation not in _turn.TURN_NAMES:
        raise FiducialError(f"{scan.name}: the scan is {best.orientation}")
    min_found = min(3, len(camera.fiducial_ids))
    if len(best.found) < min_found:
        raise FiducialError(f"{scan.name}: only {len(best.found)} of {len(camera.fiducial_ids)} marks of "
                            f"camera {camera.name!r} agree with the certificate (wrong camera file, "
                            "or marks not visible)")
    symmetric = [name for name, s in best_orient.items()
                 if name != "nominal" and s is not None and len(s.found) == n_nominal]
    if symmetric and best.orientation == "nominal":
        return best, [f"the mark pattern looks the same turned or mirrored {len(symmetric)} ways: "
                      "a turned or mirrored scan cannot be told; nominal orientation assumed"]
    return best, []


def _better(a: CoarseSolution, b: CoarseSolution) -> bool:
    """More marks identified wins; on a tie the higher summed score (correlation, or an
    edge notch's relative depth)."""
    return (len(a.found), a.score) > (len(b.found), b.score)


def _mark_size_mm(camera: Camera) -> float:
    if camera.mark_size_mm:
        return float(camera.mark_size_mm)
    return 0.013 * float(max(camera.format_mm))   # 3 mm on a 230 mm format


def _max_px_per_mm(scan: Scan, camera: Camera, mark_mm: float) -> float:
    """The largest scale at which the certificate's marks (turned by up to 12 degrees) fit the scan."""
    xy = camera.fiducials_mm
    best = 0.0
    for deg in (-MAX_ROTATION_DEG, 0.0, MAX_ROTATION_DEG):
        a = math.radians(deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        q = xy @ R.T
        span = np.ptp(q, axis=0) + mark_mm
        best = max(best, min(scan.shape[1] / max(span[0], mark_mm), scan.shape[0] / max(span[1], mark_mm)))
    return best


def _overview_level(scan: Scan, mark_px_min: float) -> int:
    """The coarsest overview where the smallest possible mark still spans about 6 pixels."""
    level = 0
    while mark_px_min / 2 ** (level + 1) >= 6.0 and max(scan.shape) / 2 ** (level + 1) >= 256:
        level += 1
    return level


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


def _candidates(ov_hp: np.ndarray, tpl: np.ndarray, hp_px: float) -> np.ndarray:
    """Local maxima of the correlation: rows of (col, row, score), best first."""
    score = match_template(ov_hp, highpass(tpl, hp_px))
    size = max(3, tpl.shape[0] // 2) | 1
    peak = (score >= cv2.dilate(score, np.ones((size, size), np.uint8))) & (score >= MIN_COARSE_SCORE)
    r, c = np.nonzero(peak)
    s = score[r, c]
    order = np.argsort(-s)[:4 * MAX_CANDIDATES]   # scene detail can outscore a faint mark
    return np.column_stack([c[order], r[order], s[order]]).astype(float)


def _window_candidates(windows, tpl: np.ndarray, hp_px: float) -> np.ndarray:
    """:func:`_candidates` in each window ``((col0, row0), high-passed image, region)``, in
    overview pixels; a window's candidates only inside its region (its margin holds the
    filters' reach, where a window's border would make peaks of its own)."""
    out = []
    for (c0, r0), img, region in windows:
        if img.shape[0] < tpl.shape[0] or img.shape[1] < tpl.shape[1]:
            continue
        c = _candidates(img, tpl, hp_px)
        c[:, 0] += c0
        c[:, 1] += r0
        if region is not None:
            (a0, a1), (b0, b1) = region
            c = c[(c[:, 0] >= a0) & (c[:, 0] <= a1) & (c[:, 1] >= b0) & (c[:, 1] <= b1)]
        out.append(c)
    c = np.vstack(out) if out else np.zeros((0, 3))
    return c[np.argsort(-c[:, 2], kind="stable")]


def _first_of_clusters(points: np.ndarray, reach: float) -> np.ndarray:
    """Indices of points, each farther than ``reach`` from every earlier one kept."""
    keep: list[int] = []
    for i, p in enumerate(points):
        if all(np.hypot(*(p - points[j])) > reach for j in keep):
            keep.append(i)
    return np.array(keep, int)


def _area_windows(ov: np.ndarray, q: np.ndarray, at_ov: np.ndarray, scales: tuple[float, float], size_px: float,
                  hp_px: float, window_mm: float):
    """Per place ``q`` (mm, pixel frame) a mark can have about the pattern's centre ``at_ov``
    at a scale within ``scales`` (overview px per mm): ``((col0, row0), high-passed window,
    region)``. The region reaches ``window_mm`` and the scales' spread about the place; the
    window adds the template's and the high-pass's reach."""
    s_lo, s_hi = scales
    s = math.sqrt(s_lo * s_hi)
    margin = int(math.ceil(0.9 * size_px + 3 * hp_px)) + 2
    H, W = ov.shape
    out = []
    for p in q:
        reach = window_mm * s + (math.sqrt(s_hi / s_lo) - 1.0) * s * float(np.hypot(*p))
        cc, rr = at_ov + s * p
        region = ((cc - reach, cc + reach), (rr - reach, rr + reach))
        c0, c1 = max(0, int(math.floor(cc - reach)) - margin), min(W, int(math.ceil(cc + reach)) + margin + 1)
        r0, r1 = max(0, int(math.floor(rr - reach)) - margin), min(H, int(math.ceil(rr + reach)) + margin + 1)
        if c1 - c0 < 8 or r1 - r0 < 8:
            out.append(((c0, r0), np.zeros((0, 0), np.float32), None))
            continue
        out.append(((c0, r0), highpass(ov[r0:r1, c0:c1], hp_px), region))
    return out


def _coarse(ov: np.ndarray, camera: Camera, shape: str, mark_mm: float, s_lo: float, s_hi: float,
            level: int, at_ov: tuple | None = None):
    """Candidates at every plausible scale, then the consensus with the certificate.

    With ``at_ov`` (``(the pattern's centre on the overview, window half size in mm)``;
    ``s_lo..s_hi`` its scale) the candidates are searched only in windows about the places
    the marks have about that centre, nominal, turned or mirrored (:func:`_area_windows`).

    Returns the nominal-orientation solution (or None) and the best solution per
    orientation (for the turned/mirrored check).
    """
    n_scales = max(1, int(math.ceil(math.log(s_hi / s_lo) / math.log(SCALE_STEP))) + 1)
    scales = np.geomspace(s_lo, s_hi, n_scales)
    hp_px = _highpass_px(mark_mm * math.sqrt(s_lo * s_hi), shape)
    xy = camera.fiducials_mm
    q0 = np.column_stack([xy[:, 0], -xy[:, 1]])
    # Where the marks can lie if the scan is as it should be, or turned or mirrored.
    q = np.unique(np.round(np.vstack([q0 @ G.T for G in _DIHEDRAL.values()]), 6), axis=0)
    if at_ov is not None:   # one window for places within a millimetre (certificates scatter about nominal)
        q = q[_first_of_clusters(q, 1.0)]
    pool = []
    if shape == "notch_edge":
        cand = _edge_notch_candidates(ov, mark_mm * s_lo, mark_mm * s_hi)
        if len(cand) < 2:
            return None, {n: None for n in _DIHEDRAL}
        return _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, shape)
    if at_ov is None:
        ov_hp = highpass(ov, hp_px)
        windows = [((0, 0), ov_hp, None)]
    else:
        windows = _area_windows(ov, q, at_ov[0], (s_lo, s_hi), mark_mm * s_hi, hp_px, at_ov[1])
    for s in scales:
        size_px = mark_mm * s
        found = []
        for tpl, outward in _coarse_templates(shape, camera, size_px, None):
            c = _window_candidates(windows, tpl, hp_px)
            angle = math.atan2(outward[1], outward[0]) if outward is not None else np.nan
            found.append(np.column_stack([c, np.full(len(c), s), np.full(len(c), angle)]))
        c = _nms(np.vstack(found), radius=0.4 * size_px)   # per orientation
        if _base(shape) in POINT_SYMMETRIC:
            sym = _patch_symmetries(ov, c[:, 0], c[:, 1], 0.55 * size_px)
            c = c[sym >= MIN_CANDIDATE_SYMMETRY] if len(c) else c
        # The best few where each mark can lie at this scale (the whole pattern inside the scan).
        regions = _mark_regions(q, s, ov.shape, size_px, NOMINAL_TOLERANCE_MM * s + 3) if at_ov is None else \
            [w[2] for w in windows]
        for k, region in enumerate(regions):
            if region is None:
                continue
            (c0, c1), (r0, r1) = region
            sel = (c[:, 0] >= c0) & (c[:, 0] <= c1) & (c[:, 1] >= r0) & (c[:, 1] <= r1)
            if shape in ("notch", "notch_edge"):
                mark_angle = math.atan2(q[k, 1], q[k, 0])
                sel &= np.abs(np.angle(np.exp(1j * (c[:, 4] - mark_angle)))) <= math.radians(30.0)
            pool.append(c[sel][:PER_MARK_CANDIDATES])
    pool = [p for p in pool if len(p)]
    if not pool:
        return None, {name: None for name in _DIHEDRAL}
    cand = _nms(np.vstack(pool), radius=0.3 * mark_mm * s_lo)[:MAX_CANDIDATES]
    return _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, shape)


def _consensus_all(cand, camera, s_lo, s_hi, mark_mm, level, shape):
    """The consensus in every orientation, with the tight tolerance unless the loose one finds more."""
    best = None
    xy = camera.fiducials_mm
    q = np.column_stack([xy[:, 0], -xy[:, 1]])
    def maps_onto_itself(G):   # within a millimetre: certificates scatter about the nominal pattern
        d = np.abs((q @ G.T)[:, None, :] - q[None, :, :]).max(axis=2)
        return bool(np.all(d.min(axis=1) < 1.0))

    for tol_mm in TOLERANCES_MM:
        per = {"nominal": _consensus(cand, camera, _DIHEDRAL["nominal"], s_lo, s_hi, mark_mm, level,
                                     shape, "nominal", tol_mm)}
        for name, G in _DIHEDRAL.items():
            if name == "nominal":
                continue
            # A turn or mirroring that maps the pattern onto itself finds what the nominal one does.
            per[name] = per["nominal"] if maps_onto_itself(G) else \
                _consensus(cand, camera, G, s_lo, s_hi, mark_mm, level, shape, name, tol_mm)
        n = len(per["nominal"].found) if per["nominal"] is not None else 0
        if best is None or n > best[0]:
            best = (n, per)
        if n == len(camera.fiducial_ids):
            break
    return best[1]["nominal"], best[1]


def _mark_regions(q: np.ndarray, s: float, shape: tuple[int, int], size_px: float, margin: float):
    """Per mark, the rectangle ``((col0, col1), (row0, row1))`` where it can lie at scale ``s``.

    The whole pattern (``q``: certificate positions in the pixel frame, mm), turned
    by up to the largest rotation, must lie inside the image; None where it cannot.
    """
    out = []
    H, W = shape
    boxes = [[] for _ in range(len(q))]
    for deg in (-MAX_ROTATION_DEG, 0.0, MAX_ROTATION_DEG):
        a = math.radians(deg)
        R = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        P = s * q @ R.T
        lo, hi = P.min(axis=0) - size_px / 2, P.max(axis=0) + size_px / 2
        c_lo, c_hi = -lo, np.array([W - 1.0, H - 1.0]) - hi   # range of the pattern's origin
        if np.any(c_lo > c_hi + 2 * margin):
            continue
        for k in range(len(q)):
            boxes[k].append((c_lo + P[k] - margin, c_hi + P[k] + margin))
    for b in boxes:
        if not b:
            out.append(None)
            continue
        lo = np.min([v[0] for v in b], axis=0)
        hi = np.max([v[1] for v in b], axis=0)
        out.append(((lo[0], hi[0]), (lo[1], hi[1])))
    return out


def _patch_symmetries(ov: np.ndarray, cols: np.ndarray, rows: np.ndarray, radius: float) -> np.ndarray:
    """Correlation of each candidate's patch with itself turned by 180 degrees (1 for a
    cross, -1 for an edge), the best of the centres within half a pixel of ``(col, row)``
    (a turn about a pixel or about a pixel corner: a candidate's integer position may be half
    a pixel off, a whole line width for the thin lines of a small mark); 0 off the overview
    or beside NaN. One array pass: the coarse search asks it of thousands of candidates."""
    out = np.zeros(len(cols))
    h = max(2, int(round(radius)))
    c = np.round(np.asarray(cols, float)).astype(int)
    r = np.round(np.asarray(rows, float)).astype(int)
    inside = (r - h - 1 >= 0) & (c - h - 1 >= 0) & (r + h + 1 < ov.shape[0]) & (c + h + 1 < ov.shape[1])
    if not inside.any():
        return out
    off = np.arange(-h - 1, h + 2)
    for idx in np.array_split(np.nonzero(inside)[0], max(1, int(inside.sum()) // 128)):
        out[idx] = _symmetry_block(ov, r[idx], c[idx], off, h)
    return out


def _symmetry_block(ov, r, c, off, h) -> np.ndarray:
    """The symmetry scores of candidates at integer ``(r, c)``, all inside ``ov``."""
    big = ov[(r[:, None, None] + off[None, :, None]), (c[:, None, None] + off[None, None, :])].astype(np.float64)
    finite = np.isfinite(big).all(axis=(1, 2))
    n = 2 * h + 1
    best = np.full(len(r), -1.0)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r0, c0 = 1 + min(dr, 0), 1 + min(dc, 0)
            p = big[:, r0:r0 + n + abs(dr), c0:c0 + n + abs(dc)]
            a = p - p.mean(axis=(1, 2), keepdims=True)
            b = a[:, ::-1, ::-1]
            den = np.sqrt((a * a).sum(axis=(1, 2)) * (b * b).sum(axis=(1, 2)))
            with np.errstate(invalid="ignore", divide="ignore"):
                v = np.where(den > 0, (a * b).sum(axis=(1, 2)) / np.where(den > 0, den, 1.0), -1.0)
            best = np.maximum(best, v)
    return np.where(finite & (best > -1.0), best, 0.0)


def _nms(c: np.ndarray, radius: float) -> np.ndarray:
    """Keep the best candidate within ``radius`` of each other (rows sorted by score).

    Oriented candidates (column 4, notches) only suppress others of their orientation.
    Greedy in the order of the scores, the neighbours from a k-d tree: a candidate is
    dropped when a better one that was kept lies within ``radius``.
    """
    if len(c) == 0:
        return c
    c = c[np.argsort(-c[:, 2], kind="stable")]
    angle = np.nan_to_num(c[:, 4], nan=99.0) if c.shape[1] > 4 else np.zeros(len(c))
    keep = np.zeros(len(c), bool)
    for a in np.unique(angle):
        idx = np.nonzero(angle == a)[0]          # ascending: best first
        pairs = cKDTree(c[idx, :2]).query_pairs(radius, output_type="ndarray")
        gone = np.zeros(len(idx), bool)
        if len(pairs):
            pairs = np.sort(pairs, axis=1)
            pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
            starts = np.searchsorted(pairs[:, 0], np.arange(len(idx) + 1))
            for i in range(len(idx)):
                if not gone[i]:
                    gone[pairs[starts[i]:starts[i + 1], 1]] = True
        keep[idx[~gone]] = True
    return c[keep]


def _consensus(cand: np.ndarray, camera: Camera, G: np.ndarray, s_lo: float, s_hi: float,
               mark_mm: float, level: int, shape: str, name: str,
               tol_mm: float = NOMINAL_TOLERANCE_MM) -> CoarseSolution | None:
    """Similarity hypotheses from pairs of candidates and pairs of marks; the best-supported wins.

    Complex numbers stand for 2-D points: ``z_px = m * q + t`` with ``q`` the
    certificate position in the pixel frame (``x``, ``-y``), turned by ``G``.
    """
    if len(cand) < 2:
        return None
    xy = camera.fiducials_mm
    qv = np.column_stack([xy[:, 0], -xy[:, 1]]) @ G.T
    q = qv[:, 0] + 1j * qv[:, 1]
    z = cand[:, 0] + 1j * cand[:, 1]
    M, K = len(q), len(z)
    a, b = np.nonzero(~np.eye(M, dtype=bool))
    i, j = np.nonzero(~np.eye(K, dtype=bool))
    # All (mark pair) x (candidate pair) hypotheses.
    dq = (q[b] - q[a])[:, None]
    m = (z[j] - z[i])[None, :] / dq
    mag = np.abs(m)
    ang = np.degrees(np.abs(np.angle(m)))
    # Candidates found with a template much smaller or larger than the hypothesis' scale are unlikely.
    ratio = np.nan_to_num(np.maximum(cand[i, 3], cand[j, 3]) / np.minimum(cand[i, 3], cand[j, 3]), nan=1.0)[None, :]
    # ... and so is a candidate found at a scale far from the hypothesis' own.
    with np.errstate(invalid="ignore"):
        near = ((np.abs(np.log(mag / cand[i, 3][None, :])) <= math.log(1.45)) | np.isnan(cand[i, 3])[None, :]) & \
            ((np.abs(np.log(mag / cand[j, 3][None, :])) <= math.log(1.45)) | np.isnan(cand[j, 3])[None, :])
    ok = (mag >= s_lo / 1.1) & (mag <= s_hi * 1.1) & (ang <= MAX_ROTATION_DEG) & (ratio <= 1.6) & near
    ha, hc = np.nonzero(ok)
    if len(ha) == 0:
        return None
    mm_ = m[ha, hc]
    t = z[i[hc]] - mm_ * q[a[ha]]
    # Tolerance: nominal positions (0.6 mm), film shrinkage and scan scale differences, 3 px.
    tol = np.maximum(3.0, np.abs(mm_) * (tol_mm + 0.004 * np.abs(q).max()))
    # Oriented marks (notches): a candidate found pointing one way cannot be a mark pointing another.
    mark_angle = np.angle(q)
    diff = np.abs(np.angle(np.exp(1j * (mark_angle[:, None] - cand[None, :, 4]))))
    incompatible = np.where(np.isnan(cand[None, :, 4]), False, diff > math.radians(30.0))
    best = None
    # Unoriented candidates: the nearest one to each predicted mark from a k-d tree; oriented
    # ones (notches) through the whole (H, M, K) distance array, masked by orientation.
    tree = cKDTree(cand[:, :2]) if not incompatible.any() else None
    chunk = 1024 if tree is None else 16384   # hypotheses at a time: bounds the arrays
    for s0 in range(0, len(mm_), chunk):
        sl = slice(s0, s0 + chunk)
        pred = mm_[sl, None] * q[None, :] + t[sl, None]            # (H, M)
        if tree is None:
            d = np.abs(pred[:, :, None] - z[None, None, :])         # (H, M, K)
            d[:, incompatible] = np.inf
            nearest = d.argmin(axis=2)
            dmin = np.take_along_axis(d, nearest[:, :, None], axis=2)[:, :, 0]
        else:
            dmin, nearest = tree.query(np.column_stack([pred.real.ravel(), pred.imag.ravel()]))
            dmin, nearest = dmin.reshape(pred.shape), nearest.reshape(pred.shape)
        inl = dmin <= tol[sl, None]
        n_in = inl.sum(axis=1)
        # Rank: most marks found, then closest fit (relative to the tolerance), then scores.
        n_safe = np.maximum(n_in, 1)
        quality = n_in - 0.5 * np.where(inl, dmin / tol[sl, None], 0).sum(axis=1) / n_safe \
            + np.where(inl, cand[nearest, 2], 0).sum(axis=1) / n_safe
        h = int(np.argmax(quality))
        if best is None or quality[h] > best[0]:
            best = (float(quality[h]), s0 + h, nearest[h], inl[h])
    _, h, nearest, inl = best
    if inl.sum() < 2:
        return None
    # Each candidate may stand for one mark only.
    used = nearest[inl]
    if len(set(used.tolist())) < len(used):
        inl = inl.copy()
        seen = set()
        for k in np.nonzero(inl)[0]:
            if nearest[k] in seen:
                inl[k] = False
            seen.add(nearest[k])
    ids = [camera.fiducial_ids[k] for k in np.nonzero(inl)[0]]
    src = qv[inl]
    dst = cand[nearest[inl], :2]
    H = fit_transform(src, dst, "similarity").matrix if len(ids) >= 2 else None
    # Express as mm -> overview px (undo the pixel-frame flip and G).
    T = np.eye(3)
    T[:2, :2] = G @ np.diag([1.0, -1.0])
    Hmm = H @ T
    found = {fid: (float(dst[n, 0]), float(dst[n, 1])) for n, fid in enumerate(ids)}
    return CoarseSolution(level=level, shape=shape, mm_to_overview=Hmm, found=found,
                          n_candidates=len(cand), orientation=name,
                          score=float(cand[nearest[inl], 2].sum()), tolerance_mm=tol_mm)


# ------------------------------------------------------------------ fine
def _fine(scan: Scan, camera: Camera, sol: CoarseSolution, fid: str, xy_mm: np.ndarray,
          mark_mm: float, predicted: dict, learnt: np.ndarray | None = None,
          notch_shapes: dict | None = None) -> FiducialMark:
    """One mark at full resolution, in a window around its coarse position.

    ``learnt``: a template of the mark learnt from this scan's other marks
    (:func:`_learnt_template`), used instead of the shape's. ``notch_shapes``: where a
    notch's fitted :class:`NotchShape` is put, by mark id."""
    k = 2 ** sol.level
    s_full = sol.px_per_mm
    size_px = mark_mm * s_full
    A_full = sol.mm_to_overview[:2, :2] * k
    if fid in sol.found:
        c_ov = np.array(sol.found[fid])
        search = 2.0 * k + 3.0
        how = "identified on the overview"
    else:
        c_ov = apply_homogeneous(sol.mm_to_overview, xy_mm[None])[0]
        search = sol.tolerance_mm * s_full + 6.0 * k    # certificate errors, deformation, coarse error
        how = "predicted from the other marks"
    start = (c_ov + 0.5) * k - 0.5
    predicted[fid] = (float(start[0]), float(start[1]))
    shape = sol.shape
    outward = _outward_px(xy_mm, A_full)
    if shape == "notch_edge" and learnt is None:
        return _fine_edge_notch(scan, fid, start, outward, size_px, search, how)
    symmetric = _base(shape) in POINT_SYMMETRIC
    if learnt is not None or shape == "template":
        if learnt is not None:
            tpl, how = learnt, how + " (template learnt from the other marks)"
        else:
            tpl = _template_image(camera, size_px)
        # A point-symmetric template: the centre by symmetry, not where the template was cut.
        sym, offset = _template_symmetry(tpl)
        symmetric = sym >= MIN_TEMPLATE_SYMMETRY
        if symmetric:
            tpl = _centred(tpl, offset)
    else:
        tpl = _render(shape, size_px, outward)
    half = tpl.shape[0] // 2
    r_win = int(math.ceil(half + search + 3))
    row0, col0 = int(round(start[1])) - r_win, int(round(start[0])) - r_win
    win = scan.read_window(row0, col0, 2 * r_win + 1, 2 * r_win + 1)
    if np.isnan(win).mean() > 0.6:
        return _missing(fid, start, f"{how}: the mark's window lies outside the scan")
    score_map = match_template(win, tpl, highpass_px=_highpass_px(size_px, shape))
    yy, xx = np.mgrid[0:win.shape[0], 0:win.shape[1]]
    score_map[np.hypot(xx - r_win, yy - r_win) > search] = 0.0
    col, row, score = _peak(score_map)
    if score < (MIN_FINE_SCORE_IDENTIFIED if fid in sol.found else MIN_FINE_SCORE):
        return _missing(fid, start, f"{how}: no mark there (correlation {score:.2f})")
    try:
        if symmetric:
            radius = 0.5 * size_px * 1.15 + 2.0
            cover = tpl if _base(shape) in POINT_SYMMETRIC and learnt is None else _template_cover(tpl)
            support = mark_support(cover, max(2.0, 0.08 * size_px))
            loc = refine_point_symmetry(win, (col, row), radius, support=support, coverage=cover)
            quality = loc.score
            if quality < MIN_SYMMETRY:
                return _missing(fid, start, f"{how}: the mark is not symmetric (score {quality:.2f}): damaged?")
        elif _base(shape) == "notch" and learnt is None:
            # The notch's own edge model, V or U: the V template's best fit on a U is a pixel off.
            loc, notch = refine_notch(win, (col, row), outward, size_px)
            if notch_shapes is not None:   # with the direction the pattern says it opens in
                notch_shapes[fid] = (notch, math.atan2(outward[1], outward[0]))
        else:
            loc = refine_template(win, tpl, (col, row))
    except MarkFitError as exc:
        return _missing(fid, start, f"{how}: sub-pixel fit failed ({exc})")
    moved = math.hypot(loc.col_px - col, loc.row_px - row)
    # The notch model searches its axis itself: the template's peak on a notch whose base
    # merges into the frame's edge can lie a third of the notch off.
    notch_fit = loc.method.startswith("notch-") and loc.score >= MIN_NOTCH_FIT
    if moved > max(2.0, 0.25 * size_px) and not notch_fit:
        if symmetric:
            return _missing(fid, start, f"{how}: sub-pixel fit moved {moved:.1f} px")
        # The mark is not quite the template's shape: keep the correlation peak.
        col, row, _ = subpixel_peak(score_map)
        loc = dataclasses.replace(loc, col_px=col, row_px=row, sigma_px=0.5, method="correlation-peak")
    return FiducialMark(id=fid, col_px=col0 + loc.col_px, row_px=row0 + loc.row_px, status="ok",
                        score=float(score), contrast=float(loc.contrast), sigma_px=float(loc.sigma_px))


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


# ------------------------------------------------------------------ notches cut into the frame's edge
_SIDES = {"top": (0.0, -1.0), "bottom": (0.0, 1.0), "left": (-1.0, 0.0), "right": (1.0, 0.0)}


def _to_side(img: np.ndarray, side: str) -> np.ndarray:
    """The image turned so that ``side`` is on top (rows go inwards, columns along the side)."""
    return {"top": img, "bottom": img[::-1], "left": img.T, "right": img.T[::-1]}[side]


def _from_side(t: float, depth: float, side: str, shape: tuple[int, int]) -> tuple[float, float]:
    """(col, row) of the point ``t`` along ``side`` and ``depth`` inwards from it."""
    H, W = shape
    return {"top": (t, depth), "bottom": (t, H - 1 - depth), "left": (depth, t),
            "right": (W - 1 - depth, t)}[side]


def _edge_depths(img: np.ndarray, max_depth: int) -> tuple[np.ndarray, float]:
    """How far the dark outside reaches inwards from the top edge, per column (sub-pixel)."""
    band = np.nan_to_num(img[:max_depth].astype(np.float64), nan=0.0)
    dark_level = float(np.percentile(band[:2], 5)) if band.shape[0] >= 2 else 0.0
    inside_level = float(np.nanmedian(img[max_depth:3 * max_depth])) if img.shape[0] > max_depth else 255.0
    thr = 0.5 * (dark_level + inside_level)
    dark = band < thr
    first_light = np.where(dark.all(axis=0), max_depth, np.argmax(~dark, axis=0))
    # Sub-pixel: the threshold crossing between the last dark and the first light pixel.
    cols = np.arange(band.shape[1])
    r1 = np.clip(first_light, 1, max_depth - 1)
    a, b = band[r1 - 1, cols], band[r1, cols]
    frac = np.clip((thr - a) / np.where(b != a, b - a, 1.0), 0.0, 1.0)
    depth = np.where(first_light == 0, 0.0, r1 - 1 + frac + 0.5)
    return depth, inside_level - dark_level


def _edge_notch_candidates(ov: np.ndarray, size_lo: float, size_hi: float,
                           max_depth: int | None = None) -> np.ndarray:
    """Notches cut into the frame's edge: bumps of the dark outside reaching inwards.

    Rows of (col, row, score, nan, outward angle) at each notch's apex. The
    score is the bump's depth against the edge's running median, relative to a
    notch as deep as it is wide (1 at the smallest plausible size).
    """
    out = []
    for side, o in _SIDES.items():
        img = _to_side(ov, side)
        if max_depth is None:
            reach = int(min(img.shape[0] // 4, 3 * size_hi + 0.05 * img.shape[0])) + 2
        else:
            reach = min(max_depth, img.shape[0] // 2)
        depth, contrast = _edge_depths(img, reach)
        if contrast <= 0:
            continue
        win = min(int(6 * size_hi), len(depth)) | 1
        base = ndimage.median_filter(depth, size=win, mode="nearest")
        bump = depth - base
        peak = (bump == ndimage.maximum_filter(bump, size=max(3, int(size_lo)) | 1)) & \
            (bump >= 0.4 * size_lo) & (bump <= 2.5 * size_hi)
        for t in np.nonzero(peak)[0]:
            # The notch's width at half its depth must be that of a notch (not a dark area).
            half = bump > 0.5 * bump[t]
            lo, hi = t, t
            while lo > 0 and half[lo - 1]:
                lo -= 1
            while hi < len(half) - 1 and half[hi + 1]:
                hi += 1
            width = hi - lo + 1
            if not (0.2 * size_lo <= width <= 1.5 * size_hi):
                continue
            tops = np.nonzero(depth[lo:hi + 1] >= depth[t] - 0.5)[0] + lo
            col, row = _from_side(float(tops.mean()), float(depth[t]) - 0.5, side, ov.shape)
            out.append((col, row, min(1.0, bump[t] / size_lo), np.nan, math.atan2(o[1], o[0])))
    return np.array(out, dtype=float).reshape(-1, 5)


def _fine_edge_notch(scan: Scan, fid: str, start: np.ndarray, outward, size_px: float,
                     search: float, how: str) -> FiducialMark:
    """A notch in the frame's edge at full resolution: its apex from the edge's depth profile."""
    side = max(_SIDES, key=lambda k: _SIDES[k][0] * outward[0] + _SIDES[k][1] * outward[1])
    H, W = scan.shape
    reach = int(math.ceil(search + 2 * size_px)) + 2
    if side in ("top", "bottom"):
        depth_px = int(min(H, (start[1] if side == "top" else H - 1 - start[1]) + 2 * size_px + search + 3))
        row0 = 0 if side == "top" else H - depth_px
        col0 = int(round(start[0])) - reach
        win = scan.read_window(row0, col0, depth_px, 2 * reach + 1)
    else:
        depth_px = int(min(W, (start[0] if side == "left" else W - 1 - start[0]) + 2 * size_px + search + 3))
        col0 = 0 if side == "left" else W - depth_px
        row0 = int(round(start[1])) - reach
        win = scan.read_window(row0, col0, 2 * reach + 1, depth_px)
    cand = [c for c in _edge_notch_candidates(win, 0.7 * size_px, 1.4 * size_px,
                                              max_depth=int(depth_px - size_px))
            if abs(c[4] - math.atan2(*_SIDES[side][::-1])) < 1e-6]
    if not cand:
        return _missing(fid, start, f"{how}: no notch in the frame's edge there")
    c = min(cand, key=lambda c: math.hypot(c[0] + col0 - start[0], c[1] + row0 - start[1]))
    col, row = c[0] + col0, c[1] + row0
    if math.hypot(col - start[0], row - start[1]) > search + 2:
        return _missing(fid, start, f"{how}: the nearest notch is {math.hypot(col - start[0], row - start[1]):.0f} px away")
    return FiducialMark(id=fid, col_px=float(col), row_px=float(row), status="ok", score=float(c[2]),
                        contrast=float("nan"), sigma_px=0.5)


def _parabola(a: float, b: float, c: float) -> float:
    """The sub-pixel offset of a peak from three samples (the project's one helper)."""
    return parabolic_peak_offset(a, b, c)


def _peak(score: np.ndarray) -> tuple[float, float, float]:
    r, c = np.unravel_index(int(np.argmax(score)), score.shape)
    return float(c), float(r), float(score[r, c])


def _missing(fid: str, at_px: np.ndarray, reason: str) -> FiducialMark:
    del at_px  # the prediction is kept in the detection context for the debug image
    return FiducialMark(id=fid, col_px=float("nan"), row_px=float("nan"), status="missing", reason=reason)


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
    path = out_dir / f"{Path(scan.name).stem}_fiducials.png"
    cv2.imwrite(str(path), canvas)
    return path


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

