"""Stage 1 on the real development frames transformed with their truth, no hint.

The seven frames of ``tests/test_fiducials_canberra.py`` are one scan each; an archive
next door scans the same film turned, at another resolution, in colour or 16 bit, as
the negative, cut at the scanner's edge or on a wider bed. :mod:`pipeline.synth.realvariants`
makes each such variant with the labels moved exactly as the pixels move;
``scripts/real_frame_variants.py`` runs them all (the table in docs/fiducials.md). Here a
subset that covers every kind of transform and every mark design runs within the CI
budget (about 60 s on an idle machine; the variant files are cached under
``$RADTRI_TEST_CACHE``).

Asserted, per variant: never ``failed`` (while a redundant fit remains); every labelled
mark within 0.3 px of its moved label (0.5 px where the pixels were resampled); never
``ok`` with a mark more than 1 px off; a mark cut off the scan not ``ok`` and named in the
doubts (the scan ``unverified``); a turn the layout and the camera file cannot tell read
nominal with the warning, a turn the data strip tells read with the film's ids and the
turn (or nominal with the warning, where the strip is not seen). Variants that stage 1 does
not yet read are ``xfail(strict=True)`` with what fails.
"""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from pipeline.camera import camera_from_dict
from pipeline.scan import open_scan
from pipeline.stages.fiducials import FiducialError, interior_orientation
from pipeline.synth import realvariants as rv

# (frame, variant): every kind of transform, every design (rings 63-127 um, faint crosses,
# the pinhole in a W tab), the turns both told and untold.
CASES = [
    ("0b50b18e", "turn90"),          # 63 um, corner rings, turn untold: screen ids, warned
    ("08320661", "turn270+strip"),   # 127 um rings, the data strip tells the turn: film ids
    ("0b4cb981", "turn180+strip"),   # Zeiss pinholes, mid-side marks, told
    ("0b50b18e", "127um"),           # 63 um resampled to 200 dpi, tag right
    ("0ae1abdc", "127um-notag"),     # the 300 dpi print on a bed to 200 dpi, no tag
    ("5bdd5cf4", "margin30"),        # 30 mm of scanner bed all round
    ("5bdd5cf4", "cut-half"),        # askew 1 deg, the bottom edge through mark 2
    ("0b4cb981", "cut-off"),         # a mid-side mark cut off the scan
    ("0fe0563c", "negative"),        # faint crosses, inverted polarity
    ("0fe0563c", "grey-png"),        # faint crosses as 8-bit grey: mark 2 at 0.49 with the others, 0.18 with the scene
    ("0b4cb981", "negative16"),      # pinholes: a 16 bit negative
    ("0cec8b13", "tiff16-gamma"),    # faint crosses (one corner under handwriting), 16 bit, offset and gamma
    ("0cec8b13", "blur1"),           # faint crosses, blurred by 1 px
    ("5bdd5cf4", "skew2"),           # a print 2 degrees askew
    ("08320661", "sepia"),           # colour: sepia toned
    ("08320661", "noise4+blur0.7"),  # rings under noise and blur a human still reads through
]
# What stage 1 does not yet read (measured by scripts/real_frame_variants.py).
NOT_YET = {
    ("0cec8b13", "noise4+blur0.7"): "faint crosses under 4 DN of noise and a 0.7 px blur (plainly visible): the "
                                    "point symmetry at 0.75-1.25 mm finds no candidate at two of the three marks "
                                    "(the noise's blobs nearby are as symmetric), the faint design search none; "
                                    "the global search then reads scene spots at 178 um (112-407 px off: once "
                                    "unverified, since 18r refused by the unchecked-fit rule, tag and border +40 %). "
                                    "18p: the faint X finds marks 2 and 3 (the best in their windows), but mark 4 "
                                    "correlates 0.14-0.17 with it beside the handwriting '8617' at 0.25-0.31, and "
                                    "0.37 with the others' mean where the handwriting gives 0.34",
}
# 18o: prints askew and the Zeiss pinholes (skew.py, pinhole.py): each a case of a fix.
CASES += [
    ("0b4cb981", "skew5"),           # W tabs 5 deg askew: the tab templates turned by the print's angle
    ("0b4cb981", "skew-8"),          # ... and -8 deg (failed before: refused at 195 um)
    ("0ae1abdc", "skew2"),           # RC10 rings 2 deg askew: searched again about the marks first found
    ("0cec8b13", "skew5"),           # faint crosses 5 deg askew: frame._choose judges them upright (paper
                                     # stretch 2.4 %, seen from the turned layout a 0.53 deg shear; failed before)
]


def _param(stem, name):
    marks = [pytest.mark.xfail(strict=True, reason=NOT_YET[(stem, name)])] if (stem, name) in NOT_YET else []
    return pytest.param(stem, name, marks=marks, id=f"{stem}-{name}")


@pytest.fixture(scope="module")
def present():
    stems = rv.frame_stems()
    if not stems:
        pytest.skip(f"no development frames: labels in {rv.LABELS_DIR}, images in {rv.FRAMES_DIR} "
                    "(run ../shared/tools/realframes.py GIT_DIR, see issue 18)")
    return set(stems)


@pytest.mark.realdata
@pytest.mark.parametrize("stem,name", [_param(s, n) for s, n in CASES + sorted(NOT_YET)])
def test_variant_marks_within_moved_labels(stem, name, present):
    if stem not in present:
        pytest.skip(f"frame {stem} absent from {rv.FRAMES_DIR}")
    made = rv.make_variant(stem, name)
    camera = camera_from_dict(made.camera)
    assert camera.mark_shape is None and camera.mark_template is None    # no hint
    try:
        io, error = interior_orientation(open_scan(made.path), camera), None
    except FiducialError as exc:
        io, error = None, str(exc)
    j = rv.judge(made, io, error)
    assert j.verdict != "failed", error
    assert j.worst_px <= made.tolerance_px, (j.worst_px, j.problems)
    assert not (j.verdict == "ok" and j.worst_px > 1.0)
    assert j.problems == [], j.problems
    if made.cut:
        assert io.status == "unverified"
    if (stem, name) == ("0fe0563c", "grey-png"):
        # 18l: read by the look-alike rule's margin over the scene (refused, then failed before),
        # never ok. 18p: the look-alike windows centred sub-pixel, its marks now look alike plainly
        # (no weak mark named); still unverified: faint marks, their design not identified
        assert io.status == "unverified"
        assert any(d.startswith("faint marks matched by the design") for d in io.doubts), io.doubts


# ------------------------------------------------------------------ the transforms themselves
def _blobs(shape, pts, sigma=3.0):
    rows, cols = np.mgrid[0:shape[0], 0:shape[1]]
    img = np.zeros(shape, np.float32)
    for c, r in pts:
        img += 200 * np.exp(-((cols - c) ** 2 + (rows - r) ** 2) / (2 * sigma ** 2))
    return np.repeat(img[:, :, None], 3, axis=2)


def _centroid(img, p, half=12):
    c0, r0 = int(round(p[0])) - half, int(round(p[1])) - half
    win = img[r0:r0 + 2 * half + 1, c0:c0 + 2 * half + 1, 0].astype(float)
    rows, cols = np.mgrid[0:win.shape[0], 0:win.shape[1]]
    return (cols * win).sum() / win.sum() + c0, (rows * win).sum() / win.sum() + r0


@pytest.mark.parametrize("how", ["rot1", "rot2", "rot3", "down1.33", "up0.8", "skew2"])
def test_labels_move_exactly_with_the_pixels(how):
    """Gaussian blobs at sub-pixel places: after each transform, their centroids are where
    the transform puts the labels (a wrong half-pixel convention is 0.5 px off)."""
    pts = np.array([[100.3, 50.7], [300.8, 250.2], [40.1, 240.9]])
    img = _blobs((301, 411), pts)
    if how.startswith("rot"):
        out, moved = rv._rot90(img, pts, int(how[3:]))
        bound = 0.002
    elif how.startswith("skew"):
        out, moved = rv._skew(img, pts, float(how[4:]))
        out = out.astype(np.float32) - np.float32(0)    # the bed's white lies far from the blobs
        bound = 0.06                                     # bicubic resampling of a 3 px blob
    else:
        out, moved, _ = rv._resample(img, pts, float(how[len("down"):] if how.startswith("down") else how[2:]))
        bound = 0.03
    for p in moved:
        assert math.dist(_centroid(out, p), p) < bound, (how, p, _centroid(out, p))


def test_judge_refuses_what_breaks_the_rules():
    """The rules the variant tests assert hold in judge(): an ``ok`` 2 px off, a cut mark
    reported ok, a turned scan read nominal without the warning, a failed scan."""
    made = rv.Made("x", rv.BY_NAME["cut-half"], None, {"fiducials_mm": {}}, {"1": (10.0, 10.0), "3": (50.0, 10.0),
                   "4": (50.0, 50.0)}, {}, cut=("2",))

    def io(status, marks, doubts=(), warnings=(), turn_deg=0):
        return SimpleNamespace(status=status, doubts=list(doubts), warnings=list(warnings), turn_deg=turn_deg,
                               marks=[SimpleNamespace(id=k, status="ok", col_px=c, row_px=r) for k, (c, r) in
                                      marks.items()])

    good = io("unverified", {"1": (10.1, 10), "3": (50, 10), "4": (50, 50)}, doubts=["mark 2 missing: cut"])
    assert rv.judge(made, good).problems == []
    assert rv.judge(made, io("ok", {"1": (12, 10), "3": (50, 10), "4": (50, 50)})).problems
    assert any("cut off" in p for p in rv.judge(made, io("unverified", {"1": (10, 10), "3": (50, 10), "4": (50, 50),
                                                                      "2": (5, 60)})).problems)
    assert rv.judge(made, None, "refused").problems
    turned = rv.Made("x", rv.BY_NAME["turn90"], None, {"fiducials_mm": {}}, {"1": (10.0, 10.0)}, {"3": (10.0, 10.0)},
                     turn_k=1)
    assert rv.judge(turned, io("ok", {"1": (10, 10)})).problems                       # no warning
    assert rv.judge(turned, io("ok", {"1": (10, 10)}, warnings=["nominal orientation assumed"])).problems == []


def test_look_alike_rule_counts_a_wide_margin_over_the_scene():
    """18l: the look-alike rule's quorum on the scores measured (``(with the marks, with the scene)``):
    0fe0563c's faint crosses as 8-bit grey (one mark over 0.5, mark 2 at 0.49 but 0.31 over the
    scene) are read, the weak marks named; the scene points and crops refused by
    tests/test_fiducials_verdict.py stay refused (they look as much like the scene as like each other)."""
    from pipeline.stages.fiducials.verdict import look_alike_rule
    scan, camera = SimpleNamespace(name="s.png"), SimpleNamespace(name="cam")
    io = lambda look: SimpleNamespace(marks=[SimpleNamespace(id=k, status="ok") for k in look])
    grey = {"1": (0.403, 0.171), "2": (0.493, 0.179), "3": (0.448, 0.205), "4": (0.569, 0.178)}
    f = look_alike_rule(scan, camera, io(grey), grey)
    assert f.refusal is None
    assert [d.split(" (")[0] for d in f.doubts] == [
        "mark 1 does not look like any other mark more than like the scene",
        "mark 2 looks like the other marks only weakly, though far more than like the scene",
        "mark 3 does not look like any other mark more than like the scene"]
    refused = [{"1": (0.166, 0.42), "2": (0.165, 0.427), "3": (0.217, 0.301), "4": (0.217, 0.397)},   # scene points
               {"1": (0.58, 0.624), "2": (0.58, 0.668), "3": (0.609, 0.768), "4": (0.609, 0.737)},    # crop
               {"1": (0.506, 0.523), "3": (0.506, 0.483), "4": (0.312, 0.527)},                       # off centre
               {"1": (0.393, 0.466), "3": (0.412, 0.483), "4": (0.412, 0.434)},
               {"1": (0.516, 0.446), "2": (0.516, 0.519), "3": (-0.178, 0.475)},   # 0fe0563c cast: global search
               # only one mark over the scene by the margin: still too few
               {"1": (0.45, 0.17), "2": (0.30, 0.10), "3": (0.45, 0.30), "4": (0.45, 0.30)}]
    for look in refused:
        assert look_alike_rule(scan, camera, io(look), look).refusal, look


# ------------------------------------------------------------------ 18p: faint crosses, hard variants
# 0fe0563c's faint crosses (four corners, colour print, JPEG): read by the faint design search
# (faint.py) where it had failed: under noise and blur (the copies test per design, a left-out
# corner looked for within 1.4 mm), askew (the designs turned by skew.py's angle), and cut
# through mark 2 (the cross reaching beyond the scan's edge named missing; the look-alike
# windows centred sub-pixel, so the three left read 0.65-0.72 with each other, 0.16-0.20 with the
# scene, where 0.41-0.45 had refused them). Always unverified (faint marks, design not identified).
FAINT_CASES_18P = [
    ("0fe0563c", "noise4+blur0.7"),
    ("0fe0563c", "skew5"),
    ("0fe0563c", "skew-8"),
    ("0fe0563c", "cut-half"),
]


@pytest.mark.realdata
@pytest.mark.parametrize("stem,name", FAINT_CASES_18P, ids=[f"{s}-{n}" for s, n in FAINT_CASES_18P])
def test_faint_crosses_hard_variants(stem, name, present):
    if stem not in present:
        pytest.skip(f"frame {stem} absent from {rv.FRAMES_DIR}")
    made = rv.make_variant(stem, name)
    camera = camera_from_dict(made.camera)
    try:
        io, error = interior_orientation(open_scan(made.path), camera), None
    except FiducialError as exc:
        io, error = None, str(exc)
    j = rv.judge(made, io, error)
    assert j.verdict == "unverified", error or io.doubts
    assert j.found == j.labelled and j.worst_px <= made.tolerance_px, (j.found, j.worst_px)
    assert j.problems == [], j.problems
    assert any(d.startswith("faint marks matched by the design") for d in io.doubts), io.doubts
    if made.cut:                        # half a cross on the scan: missing (its copies test, or the edge's rule)
        by_id = {m.id: m for m in io.marks}
        assert all(by_id[k].status == "missing" for k in made.cut), [by_id[k] for k in made.cut]


@pytest.mark.realdata
def test_faint_flattening_keeps_a_cross_on_smooth_jpeg_blocks(present):
    """A low-quality JPEG's smooth blocks leave neighbour differences of 0 (the noise estimate
    0.001 DN), and a clip at 4 such sigmas had turned the window into the sign of its blocks'
    edges: on 0cec8b13 at JPEG quality 20 the 2.5 mm X correlated 0.85 with blocks 40 px off mark
    2 and 0.30 at it. With the sigma floored (18p) the window's best match is the mark."""
    from pipeline.stages.fiducials import faint

    if "0cec8b13" not in present:
        pytest.skip(f"frame 0cec8b13 absent from {rv.FRAMES_DIR}")
    made = rv.make_variant("0cec8b13", "jpeg-q20")
    scan = open_scan(made.path)
    px_per_mm = 7.8                     # 128 um pixels
    tpl = faint._template("cross", 45.0, 2.5, px_per_mm, faint.FAINT_PARAMS)
    c, r = made.marks["2"]
    score, c0, r0 = faint.design_scores(scan, (c + 10, r - 7), 6.0, px_per_mm, tpl)
    rr, cc = np.unravel_index(int(np.argmax(score)), score.shape)
    assert math.dist((c0 + cc, r0 + rr), (c, r)) <= 1.5, (c0 + cc - c, r0 + rr - r, float(score.max()))


# ------------------------------------------------------------------ 18o: prints askew, the Zeiss pinholes
@pytest.mark.realdata
def test_zeiss_pinholes_at_jpeg_q20_not_replaced_by_the_global_search(present):
    """JPEG q20 ruins one pinhole of 0b4cb981 (its spot 0.5 mm off its tab's axis: missing, named);
    the other three are the pinholes, within 1 px of their labels, never the three notches 36-40 px
    off that the global search at their places once put instead (an exact fit of three, unverified)."""
    if "0b4cb981" not in present:
        pytest.skip(f"frame 0b4cb981 absent from {rv.FRAMES_DIR}")
    made = rv.make_variant("0b4cb981", "jpeg-q20")
    io = interior_orientation(open_scan(made.path), camera_from_dict(made.camera))
    assert io.status == "unverified"
    ok = {m.id: m for m in io.marks if m.status == "ok"}
    assert len(ok) >= 3
    for k, m in ok.items():
        assert math.dist((m.col_px, m.row_px), made.marks[k]) < 1.0, (k, m)
    for m in io.marks:
        if m.status != "ok":
            assert any(d.startswith(f"mark {m.id} missing") for d in io.doubts), io.doubts


def test_split_turn_parts_a_quarter_turn_from_the_angle_askew():
    """skew.split_turn: every quarter turn (and a mirroring) composed with a print's angle
    askew comes apart into the two; skew.turned_px turns a scan direction as the print turns."""
    from pipeline.stages.fiducials.skew import split_turn, turned_px
    quarters = [np.array(q, float) for q in ([[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]],
                                             [[0, 1], [-1, 0]], [[1, 0], [0, -1]])]
    for deg in (-8.0, -0.3, 0.0, 2.0, 5.0, 10.0):
        t = math.radians(deg)
        R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
        for Q in quarters:
            q, skew_rad = split_turn(R @ Q)
            assert np.array_equal(q, Q) and abs(math.degrees(skew_rad) - deg) < 1e-9, (deg, Q, q, skew_rad)
    # the top side's outward direction (up the scan) of a print 5 degrees counter-clockwise askew
    t = math.radians(5.0)
    assert np.allclose(turned_px((0.0, -1.0), t), (-math.sin(t), -math.cos(t)))


def test_upright_judges_a_print_askew_in_the_films_own_frame():
    """skew.upright: paper stretched 2.8 % along the print's axes, the print 10 degrees askew.
    Seen from the turned layout, the stretch is a shear of 0.55 degrees and frame._consistent
    (x and y square within 0.5 degrees) refuses the true marks; upright, the affine is the
    film's own (the stretch along its axes) and they are consistent."""
    from pipeline.stages.fiducials import frame
    from pipeline.stages.fiducials.skew import upright
    t = math.radians(10.0)
    R = np.array([[math.cos(t), -math.sin(t)], [math.sin(t), math.cos(t)]])
    mm = np.array([[-106.0, 106.0], [106.0, 106.0], [106.0, -106.0], [-106.0, -106.0], [0.0, 113.0]])
    photo = (R @ np.diag([8.0 * 1.014, 8.0 / 1.014]) @ mm.T).T         # the print's pixels, y up
    px = np.column_stack([1200.0 + photo[:, 0], 1100.0 - photo[:, 1]])
    area = frame.PictureArea((1200.0, 1100.0), (8.0, 8.0), 1.0, 1.0)
    assert not frame._consistent(px, mm @ R.T, area, frame.PARAMS)
    assert frame._consistent(*upright(px, mm @ R.T, t), area, frame.PARAMS)
    p2, m2 = upright(px, mm @ R.T, t)
    assert np.allclose(m2, mm)


# ------------------------------------------------------------------ 18r: fits that cannot be checked
@pytest.mark.realdata
def test_three_scene_spots_of_an_unchecked_fit_refused(present):
    """18o's case: 0fe0563c under noise and blur, the print's angle read 0.98 degrees instead of 1.0.
    The frame search's point symmetry, in the picture area the askew search found there, takes three
    scene spots 41-42 px inside the marks: an exact affine fit of three, once ``unverified``. Its scale
    is +4.0 % on the file's tag and +3.6 % on that area's border: two witnesses, so the unchecked-fit
    rule refuses it, naming itself and the figures. The same spots with no picture area to compare
    (the tag alone; their shape is a print's) stand, unverified: a wrong tag must not refuse by itself."""
    from pipeline.stages.fiducials import frame, plan

    if "0fe0563c" not in present:
        pytest.skip(f"frame 0fe0563c absent from {rv.FRAMES_DIR}")
    made = rv.make_variant("0fe0563c", "noise4+blur0.7")
    camera = camera_from_dict(made.camera)
    scan = open_scan(made.path)
    t = math.radians(0.98)
    area = frame.PictureArea((1013.5, 929.5), (1e3 / 128.4916, 1e3 / 127.4945), 1.0, 0.8)
    marks, _ = frame.marks_in_frame(scan, camera, area, np.array([[math.cos(t), -math.sin(t)],
                                                                  [math.sin(t), math.cos(t)]]))
    ok = [m for m in marks if m.status == "ok"]
    assert len(ok) == 3
    assert all(math.dist((m.col_px, m.row_px), made.marks[m.id]) > 30 for m in ok)
    ctx = {"warnings": [], "doubts": [], "picture_seen": True, "picture_area": area,
           "look_alike": plan._look_alike(scan, marks, 2 * frame.PARAMS.alike_mm * 7.8, {})}
    refused = plan._verdict(scan, camera, marks, ctx, "affine")
    assert isinstance(refused, plan.Refusal), refused
    assert "unchecked-fit rule" in refused.reason and "2 of 3 witnesses" in refused.reason, refused.reason
    assert "+3.7 / +4.0 %" in refused.reason and "+2.5 / +3.6 %" in refused.reason, refused.reason
    io = plan._verdict(scan, camera, marks, dict(ctx, picture_area=None), "affine")
    assert io.status == "unverified" and any("the file says" in d for d in io.doubts)


@pytest.mark.realdata
def test_scene_spots_of_the_global_search_refused_not_unverified(present):
    """0cec8b13 under noise and blur (its strict xfail above): the global search everywhere read three
    scene spots at 178 um, 112-407 px off, as an ``unverified`` answer. Its scale is +40 % on the
    file's tag and on the closest picture area whose border the scan shows: the unchecked-fit rule
    refuses it. Whatever reads this scan, it never gives marks off their labels."""
    if "0cec8b13" not in present:
        pytest.skip(f"frame 0cec8b13 absent from {rv.FRAMES_DIR}")
    made = rv.make_variant("0cec8b13", "noise4+blur0.7")
    try:
        io, error = interior_orientation(open_scan(made.path), camera_from_dict(made.camera)), None
    except FiducialError as exc:
        io, error = None, str(exc)
    if io is None:
        assert "unchecked-fit rule" in error and "closest of the" in error, error
    else:
        j = rv.judge(made, io, error)
        assert j.worst_px <= made.tolerance_px, (j.worst_px, j.problems)
