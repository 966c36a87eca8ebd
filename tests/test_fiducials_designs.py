"""The frame search's designs of their own, against the renderer's truth (no hint).

Where point symmetry does not read the marks, the frame search tries designs of its
own in the windows the picture area's border predicts (``fiducials/__init__.py``
``_designs_or``): the Zeiss RMK's pinhole in an oriented W tab (:mod:`.pinhole`) and
faint crosses matched by a design (:mod:`.faint`). Each is tested here on its look of
:mod:`pipeline.synth.looks`, under three seeds, directly on the picture-area
hypotheses (the whole plan runs the slow global search first: the RMK look's whole run
is in tests/test_fiducials_appearance.py, the real frames in
tests/test_fiducials_canberra.py). Every mark must be found under its own id, within
the tolerance against its true centre.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np
import pytest

from pipeline.camera import load_camera
from pipeline.scan import open_scan
from pipeline.stages.fiducials import faint, frame, pinhole
from pipeline.synth import load_truth
from pipeline.synth.looks import APPEARANCES, BASE, FAINT_CROSSES, no_hint, seeded

FAINT_RMS_PX = 0.15    # faint crosses (~14 DN over 3 DN grain): point symmetry at the noise
FAINT_MAX_PX = 0.3     # the tolerance of the real frames (tests/test_fiducials_canberra.py)


def _case(render, overrides):
    case = render("nominal", **{**BASE, **overrides})
    truth = load_truth(case)
    camera = no_hint(load_camera(case / "scans" / "camera.json"))
    return truth, camera, open_scan(case / "scans" / truth.images[0])


def _best(results):
    """The hypothesis' result with the most marks found (as the frame search keeps it)."""
    results = [r for r in results if r is not None]
    assert results, "no picture-area hypothesis gave marks"
    return max(results, key=lambda r: sum(m.status == "ok" for m in r[0]))


def _errors(marks, truth_px):
    assert all(m.status == "ok" for m in marks), [(m.id, m.reason) for m in marks]
    assert {m.id for m in marks} == set(truth_px)
    return np.array([np.hypot(m.col_px - truth_px[m.id][0], m.row_px - truth_px[m.id][1]) for m in marks])


@pytest.mark.parametrize("overrides", seeded(FAINT_CROSSES), ids=lambda o: f"seed{o['seed']}")
def test_faint_crosses_found_by_their_design(render, overrides):
    truth, camera, scan = _case(render, overrides)
    marks, _, name = _best([faint.marks_by_design(scan, camera, a, np.eye(2))
                            for a in frame.picture_areas(scan, camera)])
    errs = _errors(marks, truth.fiducials_px[0])
    assert name.startswith("bright cross@45"), name
    assert np.sqrt(np.mean(errs ** 2)) <= FAINT_RMS_PX, errs
    assert errs.max() <= FAINT_MAX_PX, errs


@pytest.mark.parametrize("overrides", seeded(APPEARANCES["rmk-pinholes-in-w-tabs"]),
                         ids=lambda o: f"seed{o['seed']}")
def test_rmk_pinholes_found_in_their_tabs(render, overrides):
    truth, camera, scan = _case(render, overrides)
    marks, _ = _best([pinhole.marks_in_tabs(scan, camera, a, np.eye(2)) for a in frame.picture_areas(scan, camera)])
    errs = _errors(marks, truth.fiducials_px[0])
    assert np.sqrt(np.mean(errs ** 2)) <= 0.07, errs     # 1.5 px dots at half contrast: measured 0.018-0.067
    assert errs.max() <= 0.15, errs


def test_a_scan_of_crosses_has_no_tabs_and_one_of_tabs_no_faint_crosses(render):
    """Each design finds nothing on the other's look: the RMK look has no crosses, the
    crosses' look no tabs (its corner marks are no mid-side tabs at all)."""
    truth, camera, scan = _case(render, seeded(FAINT_CROSSES)[0])
    assert all(pinhole.marks_in_tabs(scan, camera, a, np.eye(2)) is None for a in frame.picture_areas(scan, camera))
    truth, camera, scan = _case(render, seeded(APPEARANCES["rmk-pinholes-in-w-tabs"])[0])
    got = [faint.marks_by_design(scan, camera, a, np.eye(2)) for a in frame.picture_areas(scan, camera)]
    assert all(r is None for r in got), [[(m.id, m.status) for m in r[0]] for r in got if r]


def test_local_maxima_are_scipy_find_peaks():
    """frame._local_maxima (the border's sides without importing scipy.signal, issue 18i) is
    find_peaks' peaks, with and without its distance of 2, plateaus and ties included."""
    from scipy.signal import find_peaks
    rng = np.random.default_rng(7)
    for n in (0, 1, 2, 3, 5, 50, 1024):
        for values in (rng.normal(size=n), rng.integers(0, 4, n).astype(float)):
            want = find_peaks(values)[0]
            np.testing.assert_array_equal(frame._local_maxima(values), want)
            np.testing.assert_array_equal(find_peaks(values, distance=2)[0], want)


def test_scene_edges_are_no_picture_border(render, tmp_path, monkeypatch):
    """The picture area's hypotheses inside a picture (a crop of a rendered look's scene,
    no film border in it) are scene edges: their border support is below
    FrameParams.min_border_support, and the design searches are not run there; the whole
    scan's picture area has a real border (measured: crops 0.31-0.44, borders >= 0.55 but one
    0.48 among the renders' weaker hypotheses); nor point symmetry (issue 18m)."""
    import tifffile
    truth, camera, scan = _case(render, seeded(APPEARANCES["rc10-bright-diagonal-dark-corner"])[0])
    assert frame.border_is_real(frame.picture_areas(scan, camera)[0])
    a = scan.read_window(0, 0, *scan.shape)
    r0, c0 = int(0.15 * a.shape[0]), int(0.15 * a.shape[1])
    path = tmp_path / "crop.tif"
    tifffile.imwrite(path, np.round(a[r0:-r0, c0:-c0]).astype(scan.dtype))
    crop = open_scan(path)
    areas = frame.picture_areas(crop, camera)
    assert areas, "the crop gives hypotheses (scene edges): the test needs some"
    assert all(not frame.border_is_real(x) for x in areas), [x.support for x in areas]
    assert all(faint.marks_by_design(crop, camera, x, np.eye(2)) is None and
               pinhole.marks_in_tabs(crop, camera, x, np.eye(2)) is None for x in areas)
    # nor point symmetry (issue 18m): every mark missing, saying why, and no window searched
    searched = []
    monkeypatch.setattr(frame, "window_candidates", lambda *a, **k: searched.append(a) or [])
    for x in areas:
        marks, predicted = frame.marks_in_frame(crop, camera, x, np.eye(2))
        assert [m.id for m in marks] == list(camera.fiducial_ids) and set(predicted) == set(camera.fiducial_ids)
        assert all(m.status == "missing" and "border is not real" in m.reason for m in marks), marks
    assert not searched
    frame.marks_in_frame(scan, camera, frame.picture_areas(scan, camera)[0], np.eye(2))
    assert len(searched) == len(camera.fiducial_ids), "a real border's windows are searched"


def test_faint_search_level():
    """The faint search's level (issue 18i): level 0 up to 16 px per mm (the prints and 63 um
    scans it was made on keep their numbers), above it 7-10.5 px per mm."""
    assert [faint._level_factor(s) for s in (7.8, 12.2, 15.7)] == [1, 1, 1]
    for s in np.linspace(16.0, 120.0, 500):
        k = faint._level_factor(s)
        assert k > 1 and 7.0 <= s / k <= faint.FAINT_PARAMS.level_px_per_mm, (s, k)


CANBERRA = Path(__file__).resolve().parent.parent.parent / "shared" / "realdata" / "canberra"
FRAMES = Path(os.environ.get("RADTRI_REALFRAMES", "/tmp/radtri-realframes")) / "canberra"


@pytest.mark.realdata
def test_faint_crosses_of_a_real_frame_upscaled_found_on_the_level(tmp_path):
    """The RC8 frame 0fe0563c (faint light crosses, 200 dpi) upscaled 4x (32 px per mm, as a
    fine scan of the film): the faint search runs on its level (3 x 3 or 4 x 4 block means,
    8-10.5 px per mm) and centres at full resolution: every labelled mark within the labels' 0.3 px (of the
    frame's own pixels; measured 0.07-0.17, as at full resolution before issue 18i)."""
    import cv2
    import tifffile
    from pipeline.camera import camera_from_dict
    lab_path = CANBERRA / "0fe0563c.json"
    if not lab_path.is_file() or not (FRAMES / json.loads(lab_path.read_text())["frame"]).is_file():
        pytest.skip(f"real frame 0fe0563c absent ({FRAMES}; ../shared/tools/realframes.py extracts it)")
    lab = json.loads(lab_path.read_text())
    grey = cv2.imread(str(FRAMES / lab["frame"]), cv2.IMREAD_GRAYSCALE)
    f = 4
    tifffile.imwrite(tmp_path / "up.tif", cv2.resize(grey, None, fx=f, fy=f, interpolation=cv2.INTER_CUBIC))
    scan, camera = open_scan(tmp_path / "up.tif"), camera_from_dict(lab["camera"])
    areas = frame.picture_areas(scan, camera)
    assert all(faint._level_factor(0.5 * sum(a.px_per_mm)) in (3, 4) for a in areas[:2])
    marks, _, name = _best([faint.marks_by_design(scan, camera, a, np.eye(2)) for a in areas])
    got = {m.id: m for m in marks if m.status == "ok"}
    assert set(got) == set(lab["marks"]), [(m.id, m.reason) for m in marks]
    errs = [math.hypot(got[k].col_px - ((c + 0.5) * f - 0.5), got[k].row_px - ((r + 0.5) * f - 0.5)) / f
            for k, (c, r) in lab["marks"].items()]
    assert max(errs) <= 0.3, errs


def test_faint_search_bounded_by_at_least_gives_the_same_answers(render):
    """18s: the faint search told how many marks its caller needs (``at_least``) gives, on every
    picture-area hypothesis, the answer it gives unbounded wherever that has so many marks, and
    none with so many where it has not; more marks than the camera's: none."""
    truth, camera, scan = _case(render, seeded(FAINT_CROSSES)[0])
    n_ok = lambda r: 0 if r is None else sum(m.status == "ok" for m in r[0])
    areas = frame.picture_areas(scan, camera)
    whole = 0
    for a in areas:
        free = faint.marks_by_design(scan, camera, a, np.eye(2))
        for k in (3, 4):
            bound = faint.marks_by_design(scan, camera, a, np.eye(2), at_least=k)
            if n_ok(free) >= k:
                assert bound is not None and bound[2] == free[2] and bound[1] == free[1]
                assert [(m.id, m.status, m.col_px, m.row_px) for m in bound[0]] == \
                    [(m.id, m.status, m.col_px, m.row_px) for m in free[0]]
            else:
                assert n_ok(bound) < k
        whole += n_ok(free) == len(camera.fiducial_ids)
        assert faint.marks_by_design(scan, camera, a, np.eye(2), at_least=len(camera.fiducial_ids) + 1) is None
    assert whole >= 1       # the marks were there to be found
