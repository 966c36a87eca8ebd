"""The search plan: the searches of one scan, cheapest first, until the verdict is clear."""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import fit_transform
from pipeline.scan import Scan
from pipeline.types import FiducialMark, InteriorOrientation

from . import faint, frame, pinhole
from .coarse import _mark_size_mm, _max_px_per_mm, _overview, _overview_level
from .fit import fit_marks
from .lookalike import _look_alike
from .search import _detect, _rival
from .errors import FiducialError
from .verdict import Refusal, plausibility, refuse
from .params import PARAMS


def _verdict(scan: Scan, camera: Camera, marks: list[FiducialMark], ctx: dict,
             model: str) -> InteriorOrientation | Refusal:
    """The verdict step: fit the marks found (:func:`.fit.fit_marks`), add the search's own
    evidence (its warnings and design doubts), and judge the fit (:func:`.verdict.plausibility`);
    the fit, or the first refusal of the rules."""
    io = fit_marks(scan.name, marks, camera, model=model)
    if isinstance(io, Refusal):
        return io
    design_doubts = tuple(ctx.get("doubts", ()))
    io = dataclasses.replace(io, warnings=tuple(ctx.get("warnings", ())) + design_doubts + io.warnings,
                             doubts=design_doubts + io.doubts)
    io, refusal = plausibility(scan, camera, io, ctx.get("look_alike", {}), picture_seen=ctx.get("picture_seen", False),
                               area=ctx.get("picture_area"), areas=ctx.get("picture_areas", ()))
    return io if refusal is None else refusal


def _detect_in_frame(scan: Scan, camera: Camera, areas: list | None = None,
                     cache: dict | None = None, skew: np.ndarray | None = None
                     ) -> tuple[list[FiducialMark], dict] | Refusal:
    """The marks where the picture area's border predicts them (:mod:`.frame`): each
    hypothesis of the picture area (``areas``, found when None) and turn of an asymmetric
    layout in turn, until one gives enough marks; a :class:`.verdict.Refusal` when none does,
    or when the marks say the scan is turned. ``cache``: the plan's overviews and look-alike
    windows; ``skew``: the layout turned by a print's few degrees askew (:mod:`.skew`)."""
    n_needed = max(2, math.ceil(PARAMS.min_found_fraction * len(camera.fiducial_ids)))
    areas = frame.picture_areas(scan, camera) if areas is None else areas
    best = None
    for area in areas:
        for turn_name, turn in frame._turns(camera):
            turn = turn if skew is None else skew @ turn      # 18k: a print askew
            marks, predicted = frame.marks_in_frame(scan, camera, area, turn)
            # 18s: marks of a design of their own count only from n_needed, and more than the best so far
            useful = min(len(camera.fiducial_ids), max(n_needed, 0 if best is None else best[0] + 1))
            marks, predicted, design = _designs_or(scan, camera, area, turn, marks, predicted,   # 18e hook
                                                   at_least=useful)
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
               "picture_seen": True,
               "picture_area": area}     # 18r: the area the marks were found in (verdict.unchecked_fit_rule)
        if tab:
            ctx["tab_design"] = design.name      # 18o: the design identified (see _global_at_marks_of)
            ctx["warnings"].append(f"marks found as the design '{design.name}' where the picture area's "
                                   "border puts them")
        # 18h: a turn every mark shows is read with it (turn.orient says so); with a mark missing
        # a mirrored scan can fit a turn too: the global search (which sees mirrorings) decides
        if turn_name != "nominal" and best[0] < len(camera.fiducial_ids):
            return Refusal(f"{scan.name}: the scan is {turn_name}: {best[0]} marks of camera "
                                f"{camera.name!r} lie where the picture area puts them that way")
        ctx["turn_name"] = turn_name
        return marks, ctx
    return Refusal(f"{scan.name}: no fiducial marks of camera {camera.name!r} where the picture area's "
                        f"border ({len(areas)} hypotheses) puts them")


def _designs_or(scan: Scan, camera: Camera, area, turn, marks: list[FiducialMark], predicted: dict,
                at_least: int = 0):
    """The frame search's marks, or those of a design of their own where the point symmetry
    leaves marks unfound: ``(marks, predicted, design)``, the design None for the former.

    ``at_least`` (18s): the caller uses faint crosses only where they are this many; fewer
    are not looked for to the end (:func:`.faint.marks_by_design`), and the frame search's
    marks are returned instead, as they are where the crosses are not more.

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
        crosses = faint.marks_by_design(scan, camera, area, turn, at_least=max(at_least, n_ok(marks) + 1))
        if crosses is not None and n_ok(crosses[0]) > n_ok(marks):
            return crosses
    return marks, predicted, None


@dataclass(frozen=True)
class SearchStep:
    """One search of the plan: ``run(scan, camera, shared)`` returns ``(marks, ctx)`` or a
    :class:`.verdict.Refusal`; ``shared`` holds what the searches of one scan share (overviews, the picture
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


def _frame_search_askew(scan: Scan, camera: Camera, shared: dict):
    """18k: the frame search on a print lying a few degrees askew (:mod:`.skew`)."""
    from .skew import frame_search_askew
    return frame_search_askew(scan, camera, shared)


def _frame_search_askew_if_short(scan: Scan, camera: Camera, shared: dict):
    """18k: where the frame search left marks unfound, the frame search askew (:mod:`.skew`):
    a print 1-2 degrees askew puts a corner mark at the edge of its window; its marks replace
    the frame search's only where it finds more."""
    marks = shared["accepted"]["frame search"][0]
    n_ok = sum(m.status == "ok" for m in marks)
    if n_ok == len(marks):
        return Refusal(f"{scan.name}: the frame search found every mark")
    found = _frame_search_askew(scan, camera, shared)
    if isinstance(found, Refusal) or sum(m.status == "ok" for m in found[0]) <= n_ok:
        return Refusal(f"{scan.name}: the frame search askew finds no more marks")
    return found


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
    marks, found_ctx, _ = shared["accepted"][after]
    if found_ctx.get("tab_design"):
        # 18o: pinholes found in tabs of their design are identified and centred by it; the global
        # search has no such design and would only put marks elsewhere (0b4cb981 as JPEG q20: three
        # notches 36-40 px off the pinholes, an exact fit of three, replaced them)
        return Refusal(f"{scan.name}: the marks were found as the design '{found_ctx['tab_design']}': "
                       "the global search has no such design to measure them by")
    area = _area_of_marks(marks, camera)
    result = _detect(scan, camera, area=area, cache=shared, slack=PARAMS.frame_scale_slack,
                     window_mm=PARAMS.frame_window_mm)
    if isinstance(result, Refusal):
        return result
    found, ctx = result
    ctx["doubts"] = list(ctx.get("doubts", ())) + _frame_disagreement(marks, found, ctx)
    ctx["picture_area"] = found_ctx.get("picture_area")     # 18r: its marks lie in that area (verdict.unchecked_fit_rule)
    return found, ctx


def _global_everywhere(scan: Scan, camera: Camera, shared: dict):
    """The global search at every plausible scale, over the whole overview."""
    found = _detect(scan, camera, cache=shared)
    if not isinstance(found, Refusal):   # 18r: the picture areas the plan saw (verdict.unchecked_fit_rule)
        found[1]["picture_areas"] = [a for a in shared.get("areas", ()) if frame.border_is_real(a)]
    return found


# The search plan: cheapest first; it stops as soon as the verdict accepts a search's marks.
# The frame's own evidence first: the picture area's border predicts the marks and point
# symmetry finds them (cheap: windows only), but it does not know their design. So the global
# search then runs at those marks' scale and places only, and identifies the design; when it
# is refused there, the frame search's marks stand (unverified: design not identified). No
# picture area, or nothing found in it (crops, windows, notched frames whose border is the
# film's edge): the global search everywhere, whose refusal is the scan's.
PLAN = (SearchStep("frame search", _frame_search),
        SearchStep("frame search askew, marks unfound", _frame_search_askew_if_short, after="frame search"),
        SearchStep("global search at the frame search's marks", _global_at_marks("frame search"),
                   after="frame search"),
        SearchStep("frame search askew", _frame_search_askew),          # 18k: a print a few degrees askew
        SearchStep("global search at the askew frame search's marks", _global_at_marks("frame search askew"),
                   after="frame search askew"),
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

    Returns ``(marks, ctx, io, refusal)``: with ``io`` None, every search was refused and
    ``marks, ctx`` are those of the search whose refusal is the scan's (when it found
    marks; a search that found none leaves them empty), ``refusal`` that
    :class:`.verdict.Refusal`. Nothing is raised here: the entry points raise the refusal.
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
            found = step.run(scan, camera, shared)
        except FiducialError as exc:    # the camera file's template image cannot be read
            found = Refusal(str(exc))
        if not isinstance(found, Refusal):
            marks, ctx = found
            found = _verdict(scan, camera, marks, ctx, model)
        seconds[step.name] = time.perf_counter() - t0
        if isinstance(found, Refusal):
            error = found
            if step.refusal or refused is None:
                refused = (marks, ctx, found)
            continue
        io = found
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
    if sol is None or not sol.design.symmetric:
        return []
    # further apart than PARAMS.rival_reach mark sizes the frame search had found other things (dust,
    # scene spots): the global search's marks stand on their own verdict, as everywhere
    rival = _rival(frame_marks, marks, ctx["mark_px"])
    if rival is not None:
        return [f"the frame search and the global search ({sol.design.name}) centre the marks {rival[0]:.1f} px apart "
                f"(median of {rival[1]}): the marks' reference point is uncertain"]
    return []


def _picture_areas(scan: Scan, camera: Camera, shared: dict) -> list:
    """The picture areas (:func:`.frame.picture_areas`), found once per plan."""
    if "areas" not in shared:
        level = scan.level_for(frame.PARAMS.overview_side_px)
        # the global search everywhere needs a finer level on big scans: made first, so that
        # the scan is decoded once and this level averaged from it
        mark_mm = _mark_size_mm(camera)
        finest = _overview_level(scan, mark_mm * PARAMS.min_span_fraction * _max_px_per_mm(scan, camera, mark_mm))
        if 0 < finest < level:
            _overview(scan, finest, shared)
        shared["areas"] = frame.picture_areas(scan, camera, overview=_overview(scan, level, shared))
    return shared["areas"]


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
    refuse(error)
