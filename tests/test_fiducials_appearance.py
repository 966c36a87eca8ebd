"""Real cameras' mark appearances, rendered with known truth, found with no shape hint.

Each case is one 2,000 px scan (131 um per pixel, marks of 3 mm = 23 px) rendered by
``pipeline.synth`` with one of the looks of real survey cameras' frames (the table is
:mod:`pipeline.synth.looks`, shared with ``scripts/fiducial_looks.py``), each look under
three seeds (:func:`~pipeline.synth.looks.seeded`: terrain, flight, the film's affinity on
the scanner and the grain differ); camera.json has no ``fiducial_mark`` (the user gave no
hint). Every mark must be found, under its own id, its centre within 0.05 px RMS of the
renderer's true centre (notches: ``NOTCH_RMS_PX``), and the verdict must be ``ok``.
A seed today's detection misses is a strict xfail with the measured error (see
/work/notes/seed-failures.md), never a looser threshold.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import camera_from_dict, load_camera
from pipeline.scan import open_scan
from pipeline.stages.fiducials import interior_orientation
from pipeline.synth import load_truth
from pipeline.synth.looks import APPEARANCES, BASE, NOTCH_RMS_PX, U_NOTCHES, V_NOTCHES, no_hint, seeded

# Seeds today's detection gets wrong, measured on 2026-12-21 (base fca4b46): (look, seed) -> why.
KNOWN_FAILURES = {
    ("rc20-faint-dark-corners-side-bulges", 122):
        "faint RC20 rings, seed 122: all 8 marks found, verdict ok, but 0.0529 px RMS (max 0.101 px) "
        "against the 0.05 px RMS asserted (seeds 22 and 222: 0.044 and 0.035 px)",
    ("rmk-pinholes-in-w-tabs", 129):
        "RMK pinholes in W tabs, seed 129 (issue18e, 2026-12-21): all 4 found but 0.067 px RMS (max 0.082) against "
        "0.05, and unverified: the left tab lies on a dark field that hides its outline (found from the other 3 "
        "dots), so its window looks like the others (0.38) hardly more than like the scene (0.35); seeds 29 "
        "and 229: 0.030 and 0.018 px RMS, ok",
}


def _seeded(name: str, look: dict, first_fast: bool = False) -> list:
    """pytest params ``(name, overrides)`` of a look under its seeds; the known failures as
    strict xfails; with ``first_fast`` the seeds after the first are marked slow."""
    out = []
    for k, overrides in enumerate(seeded(look)):
        marks = [pytest.mark.slow] if first_fast and k else []
        why = KNOWN_FAILURES.get((name, overrides["seed"]))
        if why:
            marks.append(pytest.mark.xfail(strict=True, reason=why))
        out.append(pytest.param(name, overrides, marks=marks, id=f"{name}-seed{overrides['seed']}"))
    return out


def _errors_px(io, truth_px: dict) -> np.ndarray:
    return np.array([np.hypot(m.col_px - truth_px[m.id][0], m.row_px - truth_px[m.id][1])
                     for m in io.marks if m.status == "ok" and m.id in truth_px])


@pytest.mark.slow
@pytest.mark.parametrize("name, overrides", [p for n, look in APPEARANCES.items() for p in _seeded(n, look)])
def test_every_mark_found_without_a_hint(render, name, overrides, tmp_path):
    case = render("nominal", **BASE, **overrides)
    truth = load_truth(case)
    camera = no_hint(load_camera(case / "scans" / "camera.json"))
    assert camera.mark_shape is None and camera.mark_template is None
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera, debug_dir=tmp_path)
    marks = {m.id: m for m in io.marks}
    assert all(m.status == "ok" for m in marks.values()), [(m.id, m.reason) for m in io.marks]
    assert set(marks) == set(truth.fiducials_px[0])
    errs = _errors_px(io, truth.fiducials_px[0])      # ids right: each against its own true centre
    assert len(errs) == len(truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05, errs
    assert errs.max() <= 0.15
    assert io.status == "ok", io.doubts
    assert (tmp_path / "001_fiducials.png").is_file()


@pytest.mark.slow
def test_frame_turned_by_180_degrees_is_named(render):
    """A pattern that tells a half turn (the corners and the left side mark only): a film laid on
    the scanner turned by 180 degrees is read turned (issue 18h), the warnings name the turn; a
    mirrored scan would look the same (mark 5 on the x axis): unverified."""
    case = render("nominal", **BASE, seed=26, mark_shape="circle_cross", mark_arms_deg=45.0,
                  corner_chamfer_mm=30.0, mark_layout="corner+side", turn_180=True,
                  occluded_marks=((0, "6"), (0, "7"), (0, "8")))
    truth = load_truth(case)
    cam = no_hint(load_camera(case / "scans" / "camera.json")).to_dict()
    cam["fiducials_mm"] = {k: v for k, v in cam["fiducials_mm"].items() if k in ("1", "2", "3", "4", "5")}
    camera = camera_from_dict(cam)
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    assert io.turn_deg == 180 and any("the scan is turned 180 degrees" in w for w in io.warnings)
    assert io.status == "unverified"
    errs = _errors_px(io, {k: v for k, v in truth.fiducials_px[0].items() if k in "12345"})
    assert len(errs) == 5 and errs.max() <= 0.15, errs


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rc10-bright-diagonal-dark-corner", "diagonal-crosses"])
def test_a_hint_of_the_wrong_design_does_not_hide_the_marks(render, name):
    """camera.json says ``circle_cross`` or ``cross`` (arms upright) while the marks have diagonal
    arms (the RC10 case: with that hint no mark was found). The hint narrows the search first;
    when it leaves marks unfound, the other designs are tried too."""
    case = render("nominal", **BASE, **APPEARANCES[name])
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    assert camera.mark_shape in ("circle_cross", "cross")
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    errs = _errors_px(io, truth.fiducials_px[0])
    assert len(errs) == len(truth.fiducials_px[0]) and io.status == "ok"
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05


@pytest.mark.parametrize("name, overrides", _seeded("u-notches", U_NOTCHES, first_fast=True))
def test_u_notches_found_without_a_hint(render, name, overrides):
    """U notches with no hint: every mark found under its id, within NOTCH_RMS_PX RMS of the
    true innermost point of the U, verdict ok. A common radial offset of all marks is a scale the
    fit absorbs (no residual), so only the mark's design can tell where its reference point is: a
    point-symmetric design centres a U on its middle (about 2 mm off its bottom), the notch design
    at its bottom; the notch template fits these marks clearly better than the dot's, so the notch
    is kept (were the two as good, the scan would be unverified, and this test would fail)."""
    case = render("nominal", **BASE, **overrides)
    truth = load_truth(case)
    camera = no_hint(load_camera(case / "scans" / "camera.json"))
    assert camera.mark_shape is None and camera.mark_template is None
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    assert {m.id for m in io.marks if m.status == "ok"} == set(truth.fiducials_px[0]), \
        [(m.id, m.status, m.reason) for m in io.marks]
    errs = _errors_px(io, truth.fiducials_px[0])
    assert len(errs) == len(truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= NOTCH_RMS_PX, errs
    assert errs.max() <= 1.5 * NOTCH_RMS_PX
    assert io.status == "ok", io.doubts


@pytest.mark.slow
@pytest.mark.parametrize("look, hint, overrides",
                         [pytest.param("V", None, o, id=f"V-no-hint-seed{o['seed']}") for o in seeded(V_NOTCHES)]
                         + [pytest.param("V", "notch", V_NOTCHES, id="V-notch"),
                            pytest.param("U", "notch", U_NOTCHES, id="U-notch")])
def test_notches_found_under_their_ids(render, look, hint, overrides):
    """V notches with no hint (over the look's seeds), and V and U notches with the hint
    ``notch``: every mark under its id, within NOTCH_RMS_PX of the true apex (the U's innermost
    point), verdict ok. The notch is located by its own edge model, which tells a V from a U:
    the V template had centred a U about 1.1 px off its bottom, with the verdict ok."""
    case = render("nominal", **BASE, **overrides)
    truth = load_truth(case)
    d = load_camera(case / "scans" / "camera.json").to_dict()
    d.pop("fiducial_mark", None)
    if hint:
        d["fiducial_mark"] = {"shape": hint, "size_mm": 4.0}
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera_from_dict(d))
    assert {m.id for m in io.marks if m.status == "ok"} == set(truth.fiducials_px[0])
    errs = _errors_px(io, truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= NOTCH_RMS_PX, errs
    assert errs.max() <= 1.5 * NOTCH_RMS_PX
    assert io.status == "ok", io.doubts


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rc10-bright-diagonal-dark-corner", "dark-crosses-on-clear"])
def test_marks_half_the_default_size_found_without_a_hint(render, name):
    """1.5 mm marks, half the size the search assumes with no hint (3 mm on a 230 mm format).
    They were taken for notches or scene detail beside them, 2-3.6 mm off at every mark (15.7
    and 27 px), which the fit takes for scale: no residual showed it and the verdict was ok.
    Now smaller point-symmetric marks are searched too when the default size gives no clear
    answer, and of two designs that centre the marks apart the one that fits them clearly
    better is kept: every mark under its id within 0.05 px RMS, verdict ok."""
    case = render("nominal", **BASE, **{**APPEARANCES[name], "mark_size_mm": 1.5})
    truth = load_truth(case)
    camera = no_hint(load_camera(case / "scans" / "camera.json"))
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    errs = _errors_px(io, truth.fiducials_px[0])
    assert len(errs) == len(truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05, errs
    assert errs.max() <= 0.15
    assert io.status == "ok", io.doubts
