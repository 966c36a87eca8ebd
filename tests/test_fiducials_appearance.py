"""Real cameras' mark appearances, rendered with known truth, found with no shape hint.

Each case is one 2,000 px scan (131 um per pixel, marks of 3 mm = 23 px) rendered by
``pipeline.synth`` with one of the looks of real survey cameras' frames; camera.json
has no ``fiducial_mark`` (the user gave no hint). Every mark must be found, under its
own id, its centre within 0.05 px RMS of the renderer's true centre, and the verdict
must be ``ok``.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import camera_from_dict, load_camera
from pipeline.scan import open_scan
from pipeline.stages.fiducials import FiducialError, interior_orientation
from pipeline.synth import load_truth

# The scanner bed shows around the film (262 mm scanned, film 246 mm wide), the data
# strip (text, dials, blocks) lies left of the format: on by default.
BASE = dict(n_photos=1, scan_size_px=2000, scan_film_mm=262.0, grain_dn=3.0)

APPEARANCES = {
    # Wild RC10-like: bright ring with diagonal arms on the black, unexposed frame corner.
    "rc10-bright-diagonal-dark-corner": dict(seed=21, mark_shape="circle_cross", mark_arms_deg=45.0,
                                             corner_chamfer_mm=30.0),
    # Wild RC20-like: faint rings with diagonal arms (about 20 grey levels above the black)
    # in dark corners; rings with upright arms inside dark half-disc bulges at the sides.
    "rc20-faint-dark-corners-side-bulges": dict(seed=22, mark_shape="circle_cross", mark_layout="corner+side",
                                                mark_arms_deg=45.0, side_arms_deg=0.0, mark_contrast=0.1,
                                                corner_chamfer_mm=30.0, side_bulge_mm=9.0),
    # A film positive: dark crosses on clear pads.
    "dark-crosses-on-clear": dict(seed=23, mark_shape="cross", mark_polarity="dark"),
    # Diagonal crosses (an X), dots at the sides: the no-hint search must try both designs.
    "diagonal-crosses": dict(seed=24, mark_shape="cross", mark_arms_deg=45.0, mark_layout="corner+side"),
    # Dark rings on clear pads, faint, with dust and scratches.
    "faint-dark-rings-dust": dict(seed=25, mark_shape="ring", mark_polarity="dark", mark_contrast=0.3,
                                  dust=60, scratches=6),
    # Wild RC10 as scanned: the RC10 marks, a second data strip printed upside down below the
    # format (its text near the bottom corner marks), the film shifted 10 mm on the scanner so
    # that the white bed shows at two edges (left and bottom) and the film is cut at the others.
    "rc10-upside-down-bottom-strip-bed-two-edges": dict(seed=27, mark_shape="circle_cross", mark_arms_deg=45.0,
                                                        corner_chamfer_mm=30.0, data_strip_bottom=True,
                                                        scan_shift_mm=(10.0, 10.0)),
}

# U notches (a half-round bottom, as on some Zeiss and Fairchild cameras) at the four sides.
U_NOTCHES = dict(seed=28, mark_shape="notch", mark_layout="side", mark_size_mm=4.0, notch_round_mm=1.0)
# V notches at the four sides, the top one's base merging into the frame's edge.
V_NOTCHES = dict(seed=28, mark_shape="notch", mark_layout="side", mark_size_mm=4.0)

# A notch's reference point is defined by its edges, and the scanner's tone curve moves an
# edge's half level: the renderer's DN = T ** (1 / 0.9) moves each side by about 0.03 px and
# so a V's apex by 0.03 / sin(26.6 deg) = 0.06 px outwards (the same renders with DN linear in
# T: -0.03 px). Point-symmetric marks are immune; notches are held to 0.1 px RMS.
NOTCH_RMS_PX = 0.1


def _no_hint(camera):
    d = camera.to_dict()
    d.pop("fiducial_mark", None)
    return camera_from_dict(d)


def _errors_px(io, truth_px: dict) -> np.ndarray:
    return np.array([np.hypot(m.col_px - truth_px[m.id][0], m.row_px - truth_px[m.id][1])
                     for m in io.marks if m.status == "ok" and m.id in truth_px])


@pytest.mark.slow
@pytest.mark.parametrize("name", list(APPEARANCES))
def test_every_mark_found_without_a_hint(render, name, tmp_path):
    case = render("nominal", **BASE, **APPEARANCES[name])
    truth = load_truth(case)
    camera = _no_hint(load_camera(case / "scans" / "camera.json"))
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
    the scanner turned by 180 degrees is refused, and the reason names the turn."""
    case = render("nominal", **BASE, seed=26, mark_shape="circle_cross", mark_arms_deg=45.0,
                  corner_chamfer_mm=30.0, mark_layout="corner+side", turn_180=True,
                  occluded_marks=((0, "6"), (0, "7"), (0, "8")))
    truth = load_truth(case)
    cam = _no_hint(load_camera(case / "scans" / "camera.json")).to_dict()
    cam["fiducials_mm"] = {k: v for k, v in cam["fiducials_mm"].items() if k in ("1", "2", "3", "4", "5")}
    camera = camera_from_dict(cam)
    with pytest.raises(FiducialError, match="turned 180 degrees"):
        interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)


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


def test_u_notches_found_without_a_hint_or_not_ok(render):
    """U notches with no hint: every mark within 0.05 px RMS under its id, or a verdict that is not
    ``ok`` with its reason. A common radial offset of all marks is a scale the fit absorbs (no
    residual), so only the mark's design can tell where its reference point is: a point-symmetric
    design centres a U on its middle (about 2 mm off its bottom), the notch design at its bottom.
    The notch template fits these marks clearly better than the dot's (median correlation 0.69
    against 0.37), so the notch is kept; were the two as good, the scan would be unverified."""
    case = render("nominal", **BASE, **U_NOTCHES)
    truth = load_truth(case)
    camera = _no_hint(load_camera(case / "scans" / "camera.json"))
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    errs = _errors_px(io, truth.fiducials_px[0])
    if io.status != "ok":
        assert any("two designs" in d for d in io.doubts), io.doubts
        return
    assert {m.id for m in io.marks if m.status == "ok"} == set(truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05, errs


@pytest.mark.slow
@pytest.mark.parametrize("look, hint", [("V", None), ("V", "notch"), ("U", "notch")])
def test_notches_found_under_their_ids(render, look, hint):
    """V notches with no hint, and V and U notches with the hint ``notch``: every mark under its
    id, within NOTCH_RMS_PX of the true apex (the U's innermost point), verdict ok. The notch
    is located by its own edge model, which tells a V from a U: the V template had centred a U
    about 1.1 px off its bottom, with the verdict ok."""
    case = render("nominal", **BASE, **(V_NOTCHES if look == "V" else U_NOTCHES))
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
    camera = _no_hint(load_camera(case / "scans" / "camera.json"))
    io = interior_orientation(open_scan(case / "scans" / truth.images[0]), camera)
    errs = _errors_px(io, truth.fiducials_px[0])
    assert len(errs) == len(truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= 0.05, errs
    assert errs.max() <= 0.15
    assert io.status == "ok", io.doubts
