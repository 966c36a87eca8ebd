"""The global search: the marks of every design at every plausible scale, the design chosen."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.stages.marks import match_template
from pipeline.types import FiducialMark

from . import frame
from .coarse import CoarseSolution, _coarse, _mark_size_mm, _prefetch, _max_px_per_mm, _overview, _overview_level
from .designs import DESIGN, Design, _highpass_px, _render, _template_symmetry, hinted_designs, no_hint_designs, symmetric_no_hint
from .fine import _fine, _missing
from .lookalike import _look_alike, _mark_windows
from .verdict import Refusal, _distinct, notch_consensus_rule, orientation_rule, turned_solution
from .params import PARAMS


class Quality(NamedTuple):
    """How good a set of marks found at full resolution is (compared in this order)."""

    distinct: int          # marks found that have a look-alike
    found: int             # marks found
    margin: float          # their mean look-alike margin over the scene


@dataclass(frozen=True, eq=False)
class DesignResult:
    """One design's marks, measured at full resolution (:func:`_best_design`)."""

    quality: Quality               # higher wins
    solution: CoarseSolution       # the coarse consensus (its design, scale, orientation)
    marks: list                    # FiducialMark per certificate mark
    look_alike: dict               # mark id -> (best correlation with another mark, with the scene)
    predicted: dict                # mark id -> where the consensus put it (full-resolution px)
    warnings: list
    mark_mm: float                 # the mark size searched ...
    level: int                     # ... on the overview of this level
    overview: np.ndarray


# ------------------------------------------------------------------ detection
def _detect(scan: Scan, camera: Camera, area: frame.PictureArea | None = None, cache: dict | None = None,
            slack: float = PARAMS.frame_scale_slack, window_mm: float = PARAMS.frame_window_mm):
    """The global search: the marks of every design at every plausible scale; with ``area``
    (the pattern's centre and scale), at that scale within the factor ``slack`` and within
    ``window_mm`` of where it puts the marks. ``cache`` holds the scan's overviews and
    look-alike windows between the searches of one plan. Returns ``(marks, ctx)``, or the
    :class:`.verdict.Refusal` (no pattern found, or its marks tell a turned scan)."""
    ctx: dict = {"warnings": []}
    cache = {} if cache is None else cache
    mark_mm = _mark_size_mm(camera)
    if area is None:
        s_hi = _max_px_per_mm(scan, camera, mark_mm)
        s_lo = PARAMS.min_span_fraction * s_hi
        level = _overview_level(scan, mark_mm * s_lo)
    else:
        s_lo, s_hi = min(area.px_per_mm) / slack, max(area.px_per_mm) * slack
        level = _overview_level(scan, mark_mm * s_lo * PARAMS.area_mark_margin)
    ov = _overview(scan, level, cache)
    ctx.update(level=level, overview=ov)
    k = 2 ** level
    # the picture area's centre on the overview: the marks are searched where it puts them
    at_ov = None if area is None else ((np.asarray(area.centre_px) + 0.5) / k - 0.5, window_mm)
    if camera.mark_shape:
        designs = hinted_designs(camera.mark_shape)
    else:
        designs = [DESIGN["template"]] if camera.mark_template else list(no_hint_designs("first"))
    best, first_error, evaluated = _best_design(scan, camera, ov, designs, mark_mm, s_lo / k, s_hi / k, level,
                                                cache, at_ov)
    # Not every mark found and distinct: a hint narrows the search, it is not a condition (a
    # "cross" may be an X); the other designs are tried too, the costly ones last.
    n_enough = max(2, math.ceil(PARAMS.enough_distinct * len(camera.fiducial_ids)))
    hinted = bool(camera.mark_shape or camera.mark_template)
    for when in ("first", "fallback"):
        extra = no_hint_designs(when)
        more_designs = [sh for sh in extra if sh not in designs]
        enough = best is not None and best.quality.distinct >= n_enough
        # With no hint, marks taken for dots are tried as notches too: a dot fits any compact
        # blob, a U notch's body among them, and centres it on its middle, millimetres off the
        # apex and by the same amount at every mark, which the fit takes for scale (no residual
        # shows it). Only a second design that fits the marks too can tell (_design_doubts).
        # (Not for the other designs: a dark frame corner fits a notch too, next to the mark.)
        cross_check = enough and not hinted and when == "fallback" and best.solution.design.blob
        if not more_designs or (enough and not cross_check) or (best is None and first_error is not None):
            continue
        more, more_error, more_evaluated = _best_design(scan, camera, ov, more_designs, mark_mm,
                                                        s_lo / k, s_hi / k, level, cache, at_ov)
        evaluated += more_evaluated
        if more is not None and (best is None or more.quality > best.quality):
            best = more
        if not cross_check:   # a cross-check only doubts the marks found, it does not refuse the scan
            first_error = first_error or more_error
        designs = list(designs) + more_designs
    # The mark's size is not known without a hint: marks smaller than the default are searched
    # too where the default size gave no clear answer. A 1.5 mm ring was otherwise taken for a
    # notch beside it (2 mm off at every mark, so no residual showed it) with the verdict ok.
    if not camera.mark_size_mm and not camera.mark_template and _smaller_marks_needed(scan, best, camera, mark_mm):
        for factor in PARAMS.no_hint_size_factors:
            small_mm = mark_mm * factor
            lvl = _overview_level(scan, small_mm * s_lo * (1.0 if area is None else PARAMS.area_mark_margin))
            ov_small = _overview(scan, lvl, cache)
            at_small = None if area is None else ((np.asarray(area.centre_px) + 0.5) / 2 ** lvl - 0.5, window_mm)
            more, more_error, more_evaluated = _best_design(scan, camera, ov_small, symmetric_no_hint(), small_mm,
                                                            s_lo / 2 ** lvl, s_hi / 2 ** lvl, lvl, cache, at_small)
            evaluated += more_evaluated
            # A second chance, so only a whole answer replaces the first: every mark distinct,
            # at a scale that fits a whole frame (small craters lit by one sun look alike too).
            if more is not None and more.quality.distinct == len(camera.fiducial_ids) and _whole_frame(scan, camera, more.solution) \
                    and _affine_rms_mm(more.marks, camera) <= PARAMS.second_chance_max_rms_mm \
                    and (best is None or more.quality[:2] > best.quality[:2]):
                best = more
            if best is None:
                first_error = first_error or more_error
    if best is not None:
        best = _resolve_designs(best, evaluated, best.mark_mm * best.solution.px_per_mm)
        mark_mm, level, ov = best.mark_mm, best.level, best.overview
        ctx.update(level=level, overview=ov)
    if best is None and first_error is None:
        return Refusal(f"{scan.name}: no fiducial marks of camera {camera.name!r} found "
                            f"(no {len(camera.fiducial_ids)}-mark pattern of {'/'.join(d.name for d in designs)} "
                            "marks at any plausible scale): no marks in this scan, or the wrong camera file")
    # A design whose marks tell that the scan is turned or mirrored outweighs one that sees fewer.
    if first_error is not None and (best is None or first_error.n_marks >= len(best.solution.found)):
        return first_error
    sol, marks, look, predicted, warnings = best.solution, best.marks, best.look_alike, best.predicted, best.warnings
    ctx["warnings"] += warnings
    ctx["doubts"] = _design_doubts(marks, sol.design, evaluated, n_enough, mark_mm * sol.px_per_mm)
    ctx.update(coarse=sol, mark_px=mark_mm * sol.px_per_mm, predicted_px=predicted, look_alike=look)
    return marks, ctx


def _smaller_marks_needed(scan: Scan, best, camera: Camera, mark_mm: float) -> bool:
    """No design at the default size found every mark distinct; or the one that did is not
    point-symmetric (not the hint's either) and a smaller point-symmetric mark lies beside
    the marks it found (its centre then rests on the design being the marks')."""
    if best is None or best.quality.distinct < len(camera.fiducial_ids):
        return True
    design = best.solution.design
    if design.symmetric or (camera.mark_shape and design.hint == camera.mark_shape):
        return False
    return _small_marks_beside(scan, best.marks, mark_mm * best.solution.px_per_mm, _median_score(best.marks))


def _small_marks_beside(scan: Scan, marks: list[FiducialMark], size_px: float, score: float) -> bool:
    """Whether a point-symmetric design of a smaller size fits the window of most of the
    marks clearly better (PARAMS.design_score_margin) than their own design: cheap, on windows only."""
    ok = [m for m in marks if m.status == "ok"]
    better = 0
    for m in ok:
        r = int(math.ceil(1.5 * size_px))
        win = scan.read_window(int(round(m.row_px)) - r, int(round(m.col_px)) - r, 2 * r + 1, 2 * r + 1)
        fits = []
        for factor in PARAMS.no_hint_size_factors:
            small = factor * size_px
            for design in symmetric_no_hint():
                tpl = _render(design, small, None)
                fits.append(float(match_template(win, tpl, polarity=design.polarity,
                                                 highpass_px=_highpass_px(small, design)).max()))
        better += max(fits) >= score + PARAMS.design_score_margin
    return better >= max(2, math.ceil(PARAMS.enough_distinct * len(ok)))


def _whole_frame(scan: Scan, camera: Camera, sol: CoarseSolution) -> bool:
    """The scale of a coarse solution makes the scan a whole frame (as check_plausibility asks)."""
    extent = np.array(scan.shape[::-1], float) / sol.px_per_mm / np.asarray(camera.format_mm, float)
    return bool(np.all(extent <= PARAMS.max_extent_format) and np.all(extent >= PARAMS.min_extent_format))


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
    PARAMS.design_disagreement_px, within PARAMS.rival_reach mark sizes: further off, ``b`` found other things)."""
    apart, n = _apart_px(a, b)
    return (apart, n) if PARAMS.design_disagreement_px < apart <= PARAMS.rival_reach * mark_px else None


def _resolve_designs(best, evaluated, mark_px: float):
    """Between designs that find as many marks but centre them apart, the one whose template
    fits the marks clearly better (PARAMS.design_score_margin): a 3 mm notch beside a 1.5 mm ring
    fits it worse than a 1.5 mm ring does, a dot on a U notch worse than a notch."""
    if not best.solution.design.template_scored:
        return best
    rivals = [c for c in evaluated if c is not best and c.quality[:2] == best.quality[:2] and c.solution.design.template_scored
              and _rival(best.marks, c.marks, mark_px) is not None]
    if not rivals:
        return best
    top = max(rivals, key=lambda c: _median_score(c.marks))
    return top if _median_score(top.marks) >= _median_score(best.marks) + PARAMS.design_score_margin else best


def _design_doubts(marks: list[FiducialMark], design: Design, evaluated: list, n_enough: int,
                   mark_px: float) -> list[str]:
    """A doubt when another design fits the marks as well but centres them elsewhere.

    Both designs found enough distinct marks, so both are the camera's marks; their centres
    should agree to a fraction of a pixel for a point-symmetric mark. When they do not, the
    mark's reference point is uncertain (a U notch centred on its middle by a symmetric design,
    on its apex by the notch design): an offset common to every mark shows in no residual.
    """
    for cand in evaluated:
        key, other_design, other = cand.quality, cand.solution.design, cand.marks
        if other is marks or key.distinct < n_enough:
            continue
        if design.template_scored and other_design.template_scored and \
                _median_score(other) <= _median_score(marks) - PARAMS.design_score_margin:
            continue      # its template fits the marks clearly worse: not their design
        rival = _rival(marks, other, mark_px)
        if rival is not None and rival[1] >= n_enough:
            apart, n = rival
            return [f"the marks fit two designs, {design.name} and {other_design.name}, whose centres lie "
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
    if tpl is None or _template_symmetry(tpl)[0] < PARAMS.min_template_symmetry:
        return marks
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    out = []
    for m in marks:
        if m.status != "ok":
            again = _fine(scan, camera, sol, m.id, mm_of[m.id], mark_mm, predicted, learnt=tpl)
            m = again if again.status == "ok" else m
        out.append(m)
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


def _best_design(scan: Scan, camera: Camera, ov: np.ndarray, designs, mark_mm: float, s_lo: float,
                 s_hi: float, level: int, cache: dict | None = None, at_ov: tuple | None = None):
    """The coarse consensus of each design, measured at full resolution; the best one.

    Returns ``(best, first_error, evaluated)``: ``best`` is the best :class:`DesignResult`
    or None; ``first_error`` is the :class:`.verdict.Refusal`
    of the first design whose marks say the scan is turned or mirrored, or None;
    ``evaluated`` lists every design measured at full resolution (a DesignResult each).
    ``cache``: the scan's look-alike windows (:func:`_look_alike`); ``at_ov``: ``(the pattern's
    centre on the overview, window half size in mm)``, where the candidates are searched
    (:func:`_coarse`).
    """
    # 18n: every template design's correlations first, scale by scale (the designs of one scale
    # share the overview's window statistics); _coarse then finds them made
    _prefetch(ov, camera, designs, mark_mm, s_lo, s_hi, level, at_ov, cache)
    coarse = []
    for design in designs:
        sol, per_orientation = _coarse(ov, camera, design, mark_mm, s_lo, s_hi, level, at_ov, cache)
        if sol is not None:
            coarse.append((sol, per_orientation))
    if not coarse:
        return None, None, []
    # Each design's consensus is measured at full resolution; the one whose marks are found,
    # look alike and agree best wins (a dot template also fits a blob of the scene).
    coarse.sort(key=lambda c: (len(c[0].found), c[0].score), reverse=True)
    n_top = len(coarse[0][0].found)
    best, first_error, evaluated = None, None, []
    windows: dict = {}   # 18q: each full-resolution window's high-pass and spline, shared by the designs
    for sol, per_orientation in coarse:
        if len(sol.found) < n_top - 1:
            continue
        sol = turned_solution(sol, per_orientation)   # 18h: a turn the marks show is read with it
        orientation = orientation_rule(scan, camera, sol, per_orientation)
        if orientation.refusal is not None:
            first_error = first_error or Refusal(orientation.refusal, len(sol.found))
            continue
        warnings = list(orientation.notes)
        predicted: dict = {}
        notch_shapes: dict = {}
        marks = [_fine(scan, camera, sol, fid, mm_xy, mark_mm, predicted, notch_shapes=notch_shapes,
                       cache=windows)
                 for fid, mm_xy in zip(camera.fiducial_ids, camera.fiducials_mm)]
        unlike = notch_consensus_rule(marks, notch_shapes, mark_mm * sol.px_per_mm)
        marks = [_missing(m.id, unlike[m.id]) if m.id in unlike else m
                 for m in marks]
        look = _look_alike(scan, marks, mark_mm * sol.px_per_mm, cache)
        relearnt = _relearn_missing(scan, camera, sol, marks, look, mark_mm, predicted)
        if any(a is not b for a, b in zip(relearnt, marks)):   # 18j: only a mark found again changes it
            look = _look_alike(scan, relearnt, mark_mm * sol.px_per_mm, cache)
        marks = relearnt
        key = _fine_quality(marks, look)
        evaluated.append(DesignResult(key, sol, marks, look, predicted, warnings, mark_mm, level, ov))
        if best is None or key > best.quality:
            best = evaluated[-1]
    return best, first_error, evaluated


def _fine_quality(marks: list[FiducialMark], look: dict) -> Quality:
    """How good a set of marks found at full resolution is: marks found that have a
    look-alike, then marks found, then their mean look-alike correlation."""
    ok = [m.id for m in marks if m.status == "ok"]
    alike = [look.get(k, (0.0, 1.0)) for k in ok]
    margin = [a[0] - a[1] for a in alike]
    return Quality(sum(_distinct(a) for a in alike), len(ok), float(np.mean(margin)) if margin else 0.0)
