"""Scans turned by 90, 180 or 270 degrees: the turn found, and the interior orientation with it.

Archives lay prints and film on the scanner either way. Three things can tell the turn:

1. **The marks**, where the layout is not symmetric under the turn (a side mark on one
   side only, marks off the axes): the frame search and the global search then find the
   marks where the layout turned puts them, with the camera's ids, and the fitted
   ``pixel_to_mm`` includes the turn. :func:`orient` records it (``turn_deg``) and
   says so in the warnings. A layout whose mirror image is the same as one of its turns
   cannot tell that turn from a mirrored scan: the turn is taken (the contract's scans
   are turned, never mirrored) and the scan is ``unverified``, naming both. A scan the
   marks show mirrored stays a named refusal.
2. **The data strip** (:func:`find_data_strip`), where the layout is symmetric (four
   corner marks look the same turned four ways): the camera prints its clock, altimeter,
   level and text in a band beside one side of the format, outside the picture. The side
   where the scan shows such a band, against the side the camera file says
   (``camera.data_strip``, in the photo frame), gives the turn; the marks are then
   re-identified (:func:`reidentify`).
3. **The neighbouring scans** of a strip (:func:`strip_turns`): consecutive photos of a
   strip are turned alike on the ground, so the coarse matching between two scans
   (:func:`pipeline.stages.tiepoints.coarse_rotation_deg`) shows a scan whose interior
   orientation is turned by a quarter against its neighbours'.

Where nothing shows the turn, the nominal orientation is assumed and the warnings say
so. A turn chosen from weak evidence (a data strip hardly denser than the other sides,
two scans that disagree with no third to tell which) is a doubt (``unverified``).

Conventions: ``k`` counts quarter turns counter-clockwise on the screen (``numpy.rot90``);
the photo frame turns with the film, so a scan turned by ``k`` has
``mm_read = R(90 k) mm_true`` when it is read in the nominal orientation (``R``
counter-clockwise in the photo frame, y up).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from scipy import ndimage

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.types import InteriorOrientation

__all__ = ["TURN_NAMES", "DataStrip", "find_data_strip", "orient", "reidentify", "self_turns",
           "mirror_ties", "strip_turns", "anchored", "turn_text", "with_doubts"]

# The turns of _DIHEDRAL and frame._turns by their quarter turns counter-clockwise on the screen.
TURN_NAMES = {"nominal": 0, "turned 90 degrees counter-clockwise": 1, "turned 180 degrees": 2,
              "turned 90 degrees clockwise": 3}
_MIRRORS = {"mirrored left-right": np.array([[-1, 0], [0, 1]]), "mirrored top-bottom": np.array([[1, 0], [0, -1]]),
            "mirrored about the main diagonal": np.array([[0, 1], [1, 0]]),
            "mirrored about the anti-diagonal": np.array([[0, -1], [-1, 0]])}
# The sides of the photo frame (x right, y up) and their outward directions.
_SIDE_DIRECTIONS = {"left": (-1.0, 0.0), "right": (1.0, 0.0), "top": (0.0, 1.0), "bottom": (0.0, -1.0)}
SAME_PLACE_MM = 1.0          # two marks this close are one place (certificates scatter about nominal)


@dataclass(frozen=True)
class StripParams:
    """Where a data strip is looked for, and how clear it must be (film mm, ratios)."""

    start_mm: float = 1.5         # the band begins this far outside the format (a print's picture pokes out ~1 mm)
    end_mm: float = 14.0          # ... and ends this far out (RC5-RC10 strips: 5-12 mm wide)
    along_fraction: float = 0.8   # of the side's half length, about its middle (corners: marks, rounding)
    bin_mm: float = 10.0          # along the band: a film edge a few degrees oblique stays straight in a bin
    min_depth_mm: float = 2.0     # of a band on the scan (prints are cut 5-10 mm outside the format), for it to count
    found_ratio: float = 1.6      # the densest side over the next: a data strip
    clear_ratio: float = 2.5      # ... and clear enough to decide a turn without a doubt


STRIP = StripParams()


@dataclass(frozen=True)
class DataStrip:
    """The data strip as the scan shows it.

    ``side``: the side of the photo frame *as the interior orientation reads it* beside
    which the densest band lies (None: no side stands out, or too few are on the scan);
    ``screen_side``: the same side on the screen; ``ratio``: its density over the next
    densest side's; ``density``: per photo-frame side (None where it is not on the scan).
    """

    side: str | None
    screen_side: str | None
    ratio: float
    density: dict
    clear: bool = False


# ------------------------------------------------------------------ the layout
def _rot(k: int) -> np.ndarray:
    """A turn by ``k`` quarters counter-clockwise in the photo frame (y up)."""
    c, s = [(1, 0), (0, 1), (-1, 0), (0, -1)][k % 4]
    return np.array([[c, -s], [s, c]], float)


def _maps_onto(xy: np.ndarray, G: np.ndarray) -> bool:
    d = np.abs((xy @ G.T)[:, None, :] - xy[None, :, :]).max(axis=2)
    return bool(np.all(d.min(axis=1) < SAME_PLACE_MM))


def self_turns(camera: Camera) -> list[int]:
    """The quarter turns (1-3) that map the layout onto itself: turns its marks cannot tell."""
    xy = np.asarray(camera.fiducials_mm, float)
    return [k for k in (1, 2, 3) if _maps_onto(xy, _rot(k))]


def mirror_ties(camera: Camera, k: int) -> list[str]:
    """The mirrorings that put the marks where the turn ``k`` puts them (the marks cannot
    tell that turn from those mirrored scans)."""
    xy = np.asarray(camera.fiducials_mm, float)
    turned = xy @ _rot(k).T
    return [name for name, M in _MIRRORS.items()
            if np.all(np.abs((xy @ M.T)[:, None, :] - turned[None, :, :]).max(axis=2).min(axis=1) < SAME_PLACE_MM)]


def turn_text(k: int) -> str:
    return {1: "turned 90 degrees counter-clockwise", 2: "turned 180 degrees",
            3: "turned 90 degrees clockwise"}.get(k % 4, "in the nominal orientation")


# ------------------------------------------------------------------ the data strip
def find_data_strip(scan: Scan, camera: Camera, io: InteriorOrientation, overview: np.ndarray | None = None,
                    level: int | None = None, params: StripParams = STRIP) -> DataStrip:
    """The side beside which the scan shows a data strip: a band outside the format dense
    with instrument images and text.

    Each side's band (``params.start_mm`` to ``end_mm`` outside the format, along the
    middle ``along_fraction`` of the side, placed by ``io``) is sampled on an overview;
    in bins along it the median of each line parallel to the side is taken out (the film's
    and the print's straight edges, the surround's tone), and what remains is the band's
    density: the median over its bins of the mean absolute remainder. A data strip fills
    most bins (text, dials, blocks); a lens plate or a frame number fills one or two,
    a scanner bed none. ``overview``/``level``: the scan's overview when the caller has it.
    """
    if overview is None or level is None:
        level = scan.level_for(1024)
        overview = scan.overview(level, band_rows=max(2 ** level, 512)) if level else \
            scan.read_window(0, 0, *scan.shape)
    ov = np.asarray(overview, np.float32)
    if ov.ndim == 3:
        ov = ov.mean(axis=2)
    k = 2 ** level
    step_mm = max(0.1, 1e-3 * float(np.mean(io.pixel_size_um)) * k)     # one overview pixel
    half = 0.5 * np.asarray(camera.format_mm, float)
    density = {}
    for side, (dx, dy) in _SIDE_DIRECTIONS.items():
        across_half, along_half = (half[0], half[1]) if dx else (half[1], half[0])
        across = across_half + np.arange(params.start_mm, params.end_mm, step_mm)
        along = np.arange(-params.along_fraction * along_half, params.along_fraction * along_half, step_mm)
        A, L = np.meshgrid(across, along, indexing="ij")          # (n_across, n_along)
        xy = np.column_stack([(A * dx).ravel(), L.ravel()]) if dx else np.column_stack([L.ravel(), (A * dy).ravel()])
        px = io.mm_to_px(xy)
        ovp = (px + 0.5) / k - 0.5
        inside = (ovp[:, 0] >= 0) & (ovp[:, 0] <= ov.shape[1] - 1) & (ovp[:, 1] >= 0) & (ovp[:, 1] <= ov.shape[0] - 1)
        band = ndimage.map_coordinates(ov, [ovp[:, 1], ovp[:, 0]], order=1, mode="nearest").reshape(A.shape)
        band[~inside.reshape(A.shape)] = np.nan
        density[side] = _density(band, params, step_mm)
    known = {s: d for s, d in density.items() if d is not None}
    if len(known) < 3:
        return DataStrip(None, None, float("nan"), density)
    order = sorted(known, key=known.get, reverse=True)
    best, second = known[order[0]], known[order[1]]
    ratio = best / max(second, 1e-9)
    if ratio < params.found_ratio:
        return DataStrip(None, None, float(ratio), density)
    return DataStrip(order[0], _screen_side(io, order[0]), float(ratio), density, ratio >= params.clear_ratio)


def _density(band: np.ndarray, params: StripParams, step_mm: float) -> float | None:
    """The band's density (see :func:`find_data_strip`); None where too little of it is on the scan."""
    rows = np.isfinite(band).mean(axis=1) >= 0.5         # lines along the side that are on the scan
    if rows.sum() * step_mm < params.min_depth_mm:
        return None
    band = band[rows]
    n_bin = max(4, int(round(params.bin_mm / step_mm)))
    n = band.shape[1] // n_bin
    if n == 0:
        return None
    bins = band[:, :n * n_bin].reshape(band.shape[0], n, n_bin)        # (line, bin, along)
    # Lines off the scan are all NaN. They are left out by hand rather than by silencing
    # nanmedian's warning: warnings.catch_warnings is not thread-safe, and the graph of tasks
    # runs this beside other threads. The numbers are nanmedian's and nanmean's exactly.
    on_scan = np.isfinite(bins).any(axis=2, keepdims=True)
    med = np.full(bins.shape[:2] + (1,), np.nan, dtype=bins.dtype)
    if on_scan.any():
        med[on_scan[:, :, 0]] = np.nanmedian(bins[on_scan[:, :, 0]], axis=1, keepdims=True)
    dev = np.abs(bins - med)
    finite = np.isfinite(dev)
    per_bin = np.sum(np.where(finite, dev, dev.dtype.type(0)), axis=(0, 2))
    with np.errstate(invalid="ignore", divide="ignore"):          # a bin with no line on the scan: NaN
        np.true_divide(per_bin, finite.sum(axis=(0, 2)), out=per_bin, casting="unsafe")
    values = per_bin[np.isfinite(per_bin) & (np.isfinite(med[:, :, 0]).sum(axis=0) >= 3)]
    return float(np.median(values)) if values.size else None


def _screen_side(io: InteriorOrientation, side: str) -> str:
    """The screen side (left/right/top/bottom of the scan) the photo frame's ``side`` faces."""
    d = np.asarray(_SIDE_DIRECTIONS[side], float)
    p0, p1 = io.mm_to_px(np.array([[0.0, 0.0], d * 100.0]))
    v = p1 - p0
    if abs(v[0]) >= abs(v[1]):
        return "right" if v[0] > 0 else "left"
    return "bottom" if v[1] > 0 else "top"


def _quarters_between(seen: str, camera_side: str) -> int:
    """The quarter turns ``k`` with ``R(90 k)`` taking the camera's side onto the side seen."""
    a = math.atan2(*_SIDE_DIRECTIONS[seen][::-1])
    b = math.atan2(*_SIDE_DIRECTIONS[camera_side][::-1])
    return int(round((a - b) / (math.pi / 2))) % 4


# ------------------------------------------------------------------ re-identification
def reidentify(io: InteriorOrientation, camera: Camera, k: int, why: str) -> InteriorOrientation | None:
    """``io`` read again with the film turned ``k`` more quarter turns (counter-clockwise on
    the screen) than it was read: every mark takes the id of the mark the turn puts at
    its place, the fit is made again (``pixel_to_mm`` includes the turn) and ``why`` is
    added to the warnings. None when the turn does not map the layout onto itself (some
    mark would have no id)."""
    from pipeline.stages.fiducials import FiducialError, fit_interior_orientation

    k %= 4
    if k == 0:
        return io
    ids = list(camera.fiducial_ids)
    xy = np.asarray(camera.fiducials_mm, float)
    true_of = xy @ _rot(-k).T           # where each mark, as read, truly lies
    d = np.abs(true_of[:, None, :] - xy[None, :, :]).max(axis=2)
    j = d.argmin(axis=1)
    if np.any(d[np.arange(len(ids)), j] >= SAME_PLACE_MM) or len(set(j.tolist())) < len(ids):
        return None
    new_id = {ids[i]: ids[j[i]] for i in range(len(ids))}
    marks = [dataclasses.replace(m, id=new_id[m.id]) for m in io.marks]
    marks.sort(key=lambda m: ids.index(m.id))
    try:
        old = fit_interior_orientation(io.image, list(io.marks), camera, model=io.model)
        new = fit_interior_orientation(io.image, marks, camera, model=io.model)
    except FiducialError:
        return None
    # what the verdict added beyond the fit (plausibility, the design) stands as it was
    extra_w = tuple(w for w in io.warnings if w not in old.warnings and "nominal orientation assumed" not in w)
    extra_d = tuple(w for w in io.doubts if w not in old.doubts)
    side = io.data_strip_side       # the same side of the film, in the frame as now read
    if side is not None:
        d = _rot(-k) @ np.asarray(_SIDE_DIRECTIONS[side])
        side = next(s for s, v in _SIDE_DIRECTIONS.items() if np.allclose(v, d))
    return dataclasses.replace(new, warnings=new.warnings + extra_w + (why,), doubts=new.doubts + extra_d,
                               turn_deg=(io.turn_deg + 90 * k) % 360, data_strip_side=side)


def with_doubts(io: InteriorOrientation, doubts=(), notes=()) -> InteriorOrientation:
    """``io`` with more doubts (also among its warnings) and notes (warnings only)."""
    return dataclasses.replace(io, warnings=io.warnings + tuple(notes) + tuple(doubts),
                               doubts=io.doubts + tuple(doubts))


# ------------------------------------------------------------------ one scan
def marks_turn(ctx: dict) -> int:
    """The turn the accepted search's marks were found under (0 when they were nominal)."""
    if "turn_name" in ctx:
        return TURN_NAMES.get(ctx["turn_name"], 0)
    sol = ctx.get("coarse")
    return TURN_NAMES.get(getattr(sol, "orientation", "nominal"), 0)


def orient(scan: Scan, camera: Camera, io: InteriorOrientation, ctx: dict) -> InteriorOrientation:
    """Stage 1's last step: the turn of the film on the scanner, from the marks where the
    layout tells it, else from the data strip where the camera file says where it is,
    else nominal with a warning (see the module's docstring)."""
    k_marks = marks_turn(ctx)
    io = dataclasses.replace(io, turn_deg=90 * k_marks)
    free = self_turns(camera)
    if k_marks:
        ties = mirror_ties(camera, k_marks)
        io = with_doubts(io, notes=[f"the scan is {turn_text(k_marks)} (the marks' layout tells it): the interior "
                              "orientation includes the turn"],
                   doubts=[f"the marks lie where the layout {turn_text(k_marks)} puts them, and where it "
                           f"{' or '.join(ties)} puts them: turned assumed (a scan is never mirrored by the "
                           "contract), not verified"] if ties else [])
    if len(free) == 0 and camera.data_strip is None:
        return io
    strip = find_data_strip(scan, camera, io, ctx.get("overview"), ctx.get("level"), params=STRIP)
    if strip.clear:
        io = dataclasses.replace(io, data_strip_side=strip.side)
    if not free:      # the marks told the turn; the data strip can only confirm it
        if strip.side is not None and strip.clear and strip.side != camera.data_strip:
            return with_doubts(io, doubts=[f"the data strip lies beside the scan's {strip.screen_side} side, where "
                                     f"the marks' turn puts the photo's {strip.side} side; the camera prints it "
                                     f"beside the {camera.data_strip} side: the turn is in doubt"])
        return io
    io = dataclasses.replace(io, warnings=tuple(w for w in io.warnings if "nominal orientation assumed" not in w))
    allowed = {0, *free}
    assumed = "the mark pattern looks the same turned " + ", ".join(f"{90 * k}" for k in free) + " degrees"
    if camera.data_strip is None:
        seen = f" (a dense band, a data strip, lies beside its {strip.screen_side} side)" if strip.side else ""
        return with_doubts(io, notes=[f"{assumed} and the camera file does not say where its data strip is"
                                f"{seen}: a turned scan cannot be told; nominal orientation assumed"])
    if strip.side is None:
        n_seen = sum(d is not None for d in strip.density.values())
        why = (f"only {n_seen} side(s) of the format have a band outside it on the scan" if n_seen < 3 else
               f"no data strip stands out beside any side of the format (densest over the next {strip.ratio:.2f})")
        return with_doubts(io, notes=[f"{assumed} and {why}: a turned scan cannot be told; nominal orientation "
                                      "assumed"])
    k = _quarters_between(strip.side, camera.data_strip)
    evidence = (f"the data strip lies beside the scan's {strip.screen_side} side (its band {strip.ratio:.1f} "
                f"times as dense as the next side's), the camera prints it beside the {camera.data_strip} side")
    weak = [] if strip.clear else [f"{evidence}: a weak sign ({STRIP.clear_ratio} needed to be sure); "
                                   "the turn it gives is not verified"]
    if k not in allowed:
        return with_doubts(io, doubts=[f"{evidence}, which no turn of the marks allows: the orientation is in doubt"])
    if k == 0:
        return with_doubts(io, notes=[f"{evidence}: nominal orientation"])
    turned = reidentify(io, camera, k, f"the scan is {turn_text(k_marks + k)}: {evidence}; the marks are "
                                       "re-identified and the interior orientation includes the turn")
    if turned is None:
        return with_doubts(io, doubts=[f"{evidence}, but the marks could not be read that way: the orientation is "
                                 "in doubt"])
    return with_doubts(turned, doubts=weak)


# ------------------------------------------------------------------ a strip
def strip_turns(names: list[str], rotations: dict, ios: dict, camera: Camera,
                tolerance_deg: float = 20.0) -> dict:
    """Scans of a strip read turned by quarters against their neighbours.

    ``rotations``: ``{(left, right): degrees}`` between consecutive scans' photo frames as
    read (``mm_right = R(degrees) mm_left``: :func:`pipeline.stages.tiepoints.coarse_rotation_deg`),
    None where the coarse matching found none. Each run of
    scans joined by rotations is put in one frame: each scan's quarter turn against the
    run's first, then the turn most scans share is taken as right and the others are
    re-identified, where their layout allows that turn and their marks did not tell theirs
    (a turn the marks or a clear data strip told is not overruled). A run of two whose scans
    disagree, with nothing to tell which is right: the later one is turned, in doubt.

    Returns ``{name: (k, doubt or None)}`` for the scans to re-identify by ``k`` quarter
    turns, and ``{name: (0, doubt)}`` for scans that disagree but cannot be turned.
    """
    free = set(self_turns(camera))
    out: dict = {}
    runs, run = [], [names[0]] if names else []
    rel = {names[0]: 0} if names else {}
    for a, b in zip(names[:-1], names[1:]):
        r = rotations.get((a, b))
        q = None if r is None else int(round(r / 90.0)) % 4
        if r is None or abs(math.remainder(r, 90.0)) > tolerance_deg:
            runs.append(run)
            run, rel[b] = [b], 0
            continue
        # rotation of b's frame against a's as read: mm_b = R(r) mm_a; b read turned by -q more
        rel[b] = (rel[a] - q) % 4
        run.append(b)
    if run:
        runs.append(run)
    for run in runs:
        if len(run) < 2:
            continue
        counts = {t: sum(rel[n] == t for n in run) for t in set(rel[n] for n in run)}
        if len(counts) == 1:
            continue
        top = max(counts.values())
        best = [t for t, c in counts.items() if c == top]
        anchors = {rel[n] for n in run if anchored(ios.get(n))}
        ref = (anchors & set(best)) or set(best)
        doubt = None
        if len(ref) > 1 or (len(best) > 1 and not anchors):
            doubt = ("scans of this strip are turned against each other by a quarter and nothing tells which "
                     "are right (as many each way)")
        t_ref = (sorted(anchors & set(best)) or [rel[run[0]]])[0]
        for n in run:
            k = (t_ref - rel[n]) % 4
            if k == 0:
                continue
            if anchored(ios.get(n)) or k not in free:
                out[n] = (0, f"the coarse matching with its neighbours shows this scan {turn_text(-k)} against "
                             "them, which its marks do not allow: its orientation or its neighbours' is in doubt")
            else:
                out[n] = (k, doubt)
    return out


def anchored(io: InteriorOrientation | None) -> bool:
    """The scan's turn was told by its marks or a clear data strip (not assumed)."""
    if io is None:
        return False
    if any("the marks' layout tells it" in w for w in io.warnings):
        return True
    return any("data strip lies beside" in w for w in io.warnings) and \
        not any("data strip" in d for d in io.doubts)
