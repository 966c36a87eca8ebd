"""A wrong focal length told from a right one (issue 20, 20i).

With a wrong focal length in camera.json the check points stay fine (the radial
triangulation uses directions only) while phi and omega are 10-100 times their
standard errors off; the levelling step now estimates the focal length the height
control implies (``parallax.focal_check``) and names a camera that is off by more
than 0.5 % and 3 sigma. Against the renderer's truth, on cases rendered without
their scans (:mod:`focal_cases`: exact geometry, observations cast from the truth):
a wrong focal length is named and its true value found, the right one is not named
over several draws, and without height control or on flat terrain the check says
it cannot be made. The end-to-end run of the nominal strip says it checked.
"""

from __future__ import annotations

import dataclasses

import pytest

from focal_cases import geometry_case, scaled, stages_3_to_5, truth_ios

BLOCK = dict(n_strips=2, n_photos=3, n_control=20, n_check=6, scan_size_px=1000)


@pytest.fixture(scope="module")
def work(tmp_path_factory):
    return tmp_path_factory.mktemp("focal-cases")


def _check(d, factor: float, noise_seed: int = 3, no_height: bool = False, io_error_um: float = 0.0):
    """Stage 3 on observations cast from the truth of case folder ``d`` with the
    focal length changed by ``factor`` (a block: its last strip's camera only);
    returns the truth, the check and the strip orientation."""
    from block_runs import truth_observations
    from pipeline.project import load_block, load_project
    from pipeline.synth import load_truth

    truth = load_truth(d)
    project = load_block(d / "block") if (d / "block").is_dir() else load_project(d / "scans")
    if no_height:
        project = dataclasses.replace(project, control=[dataclasses.replace(c, Z_m=None) for c in project.control])
    obs = truth_observations(truth, project, n_grid=16, seed=noise_seed)
    if project.is_block:
        last = project.strips[-1]
        cams = [scaled(project.camera_of(n), factor) if n in last else project.camera_of(n) for n in truth.images]
    else:
        cams = scaled(project.camera, factor)
    ios = truth_ios(truth, io_error_um, seed=noise_seed)
    _, so, _ = stages_3_to_5(truth, project, obs, ios, cams, ground=False)
    return truth, so.extra["focal_check"], so


@pytest.mark.parametrize("factor", [-0.05, 0.40])
def test_a_wrong_focal_length_is_named_and_the_true_one_found(work, factor):
    """The nominal strip with its focal length 5 % short and 40 % long (the 20e case's
    153 mm for 214 mm): named off, and the implied focal length is the true one within
    3.5 of its standard errors (measured: 153.09 +- 0.13 mm for every stated one;
    the tilts are 1.3e-3 / 1.1e-2 rad off, 35-47 sigma, the check points 0.05-0.7 GSD)."""
    truth, fc, so = _check(geometry_case(work, "nominal", 0), factor)
    (c,) = fc["cameras"]
    assert fc["status"] == "off" and c["off"], fc["text"]
    assert fc["text"].startswith("FOCAL LENGTH OFF")
    assert c["focal_mm"] == pytest.approx(153.012 * (1 + factor), abs=1e-3)
    assert abs(c["estimate_mm"] - truth.camera.focal_mm) < 3.5 * c["sigma_mm"], c
    assert c["sigma_mm"] < 0.002 * truth.camera.focal_mm
    assert c["tilt_shift_rad"] > 1e-3          # what the wrong one costs: phi/omega moved this much
    assert any("FOCAL LENGTH OFF" in n for n in so.notes)


@pytest.mark.parametrize("case,seed,noise", [("nominal", 0, 3), ("nominal", 0, 4), ("nominal", 1, 5),
                                             ("hard", 0, 3), ("hard", 2, 4)])
def test_the_right_focal_length_is_not_named(work, case, seed, noise):
    """The right camera over several renders and noise draws, nominal and hard:
    checked and ``ok`` (within 3 sigma and the tolerance), never named."""
    truth, fc, _ = _check(geometry_case(work, case, seed), 0.0, noise_seed=noise)
    (c,) = fc["cameras"]
    assert fc["status"] == "ok" and not c["off"] and c["determined"], fc["text"]
    assert abs(c["estimate_mm"] - truth.camera.focal_mm) < 3.0 * c["sigma_mm"], c
    assert fc["text"].startswith("focal length checked")


@pytest.mark.parametrize("noise", [3, 4, 5])
def test_interior_orientations_a_few_micrometres_off_are_no_false_alarm(work, noise):
    """Each photo's interior orientation off by a random affinity of 8 um (what a
    fiducial fit leaves, and says so: its marks and sigma0 go into the check as an
    affine correction per photo with that weight): the right camera is not named, and
    the correction does not absorb a 5 % wrong focal length of the nominal strip. (The
    2 x 3 block's pipeline run, whose interior orientations are off by up to 8 um in
    shift and 10 um at 115 mm, read 165.2 +- 1.2 mm, 10 sigma, for its right
    153.012 mm before the correction: ``test_block_small``; random affinities of this
    size do not move the estimate that far.)"""
    d = geometry_case(work, "block", 0, **BLOCK)
    _, fc, _ = _check(d, 0.0, noise_seed=noise, io_error_um=8.0)
    assert not any(c["off"] for c in fc["cameras"]) and fc["status"] != "off", fc["text"]
    assert all(abs(c["z"]) < 3.0 for c in fc["cameras"]), fc["text"]
    _, wrong, _ = _check(geometry_case(work, "nominal", 0), 0.05, noise_seed=noise, io_error_um=8.0)
    assert wrong["status"] == "off", wrong["text"]


def test_a_blocks_wrong_strip_camera_is_named_and_the_right_one_not(work):
    """A 2 x 3 block whose second strip's camera states a 5 % longer focal length:
    that camera (its strip's images) is named off, the first strip's is not; with
    both right neither is."""
    d = geometry_case(work, "block", 0, **BLOCK)
    truth, fc, _ = _check(d, 0.05)
    assert fc["status"] == "off", fc["text"]
    by_strip = {c["images"][0].split("/")[0]: c for c in fc["cameras"]}
    assert set(by_strip) == {"s1", "s2"} and all(n.startswith("s2/") for n in by_strip["s2"]["images"])
    assert by_strip["s2"]["off"] and not by_strip["s1"]["off"], fc["text"]
    assert abs(by_strip["s2"]["estimate_mm"] - truth.camera.focal_mm) < 3.5 * by_strip["s2"]["sigma_mm"]
    _, right, _ = _check(d, 0.0)
    assert right["status"] in ("ok", "cannot be checked") and not any(c["off"] for c in right["cameras"]), \
        right["text"]


def test_without_height_control_or_on_flat_terrain_it_cannot_be_checked(work):
    """No heights in control.csv: levelled on the terrain's plane, and the check says it
    cannot be made, even for a 40 % wrong focal length (it cannot tell). Terrain of 2 m
    relief with the right camera: the focal length is not fixed to the tolerance, and
    the check says so, naming the relief (not ``ok``, not ``off``)."""
    _, fc, so = _check(geometry_case(work, "nominal", 0), 0.40, no_height=True)
    assert so.levelling == "terrain-plane"
    assert fc["status"] == "cannot be checked" and "no height control" in fc["text"], fc["text"]
    assert not any(c.get("off") for c in fc["cameras"])
    _, flat, _ = _check(geometry_case(work, "nominal", 0, relief_m=2.0), 0.0)
    assert flat["status"] == "cannot be checked", flat["text"]
    assert flat["text"].startswith("focal length cannot be checked") and "m peak to peak" in flat["text"]
    assert flat["relief_m"][0] < 3.0


def test_the_report_names_the_camera_and_the_strip(work):
    """report.json's ``focal_length_check``, the warning and the page: the wrong
    camera named with its strip, the stated and implied focal lengths."""
    from types import SimpleNamespace

    from pipeline import report
    from pipeline.project import load_block

    d = geometry_case(work, "block", 0, **BLOCK)
    _, fc, so = _check(d, 0.05)
    project = load_block(d / "block")
    entry = report._focal_entry(SimpleNamespace(strip=so, project=project))
    assert entry["status"] == "off" and {tuple(c["strips"]) for c in entry["cameras"]} == {("s1",), ("s2",)}
    (w,) = report.focal_warnings(entry)
    assert w.startswith(f"camera {project.camera.name} (strip s2): the height control implies a focal length of")
    assert f"not the {153.012 * 1.05:g} mm of camera.json" in w and "0.5 %" in w
    html = report.render_html({"focal_length_check": entry, "warnings": [w], "status": "ok"}, work, None)
    assert 'id="focal-check"' in html and "FOCAL LENGTH OFF" in html and '<tr class="failed">' in html
    view = report._focal_view(entry)
    assert view["estimated"] and [r[1] for r in view["rows"]] == ["s1", "s2"], view
    assert view["rows"][1][8] == "off" and view["rows"][0][8] in ("ok", "not determined"), view


def test_an_adjustment_that_does_not_settle_is_a_warning_not_silence():
    """Where the focal lengths set free do not settle with the height control (20e's
    2 x 3 block through the matcher with strip 2's 21 cm cone stated as 15 cm did, in
    30 steps, heading for 136 and 173 mm, until 20k left out the points with one ray:
    it now settles, test_focal_status), the check gives no verdict from half way, and
    the report warns, naming the camera."""
    from pipeline import report

    fc = {"status": "cannot be checked", "settled": False, "tolerance_rel": 0.005, "k_sigma": 3.0,
          "reason": "the adjustment with free focal lengths did not converge (not settled after 30 steps)",
          "cameras": [{"images": ["s1/001.tif"], "focal_mm": 153.012, "camera": ["RC10 15/4"]},
                      {"images": ["s2/001.tif"], "focal_mm": 153.012, "camera": ["RC10 15/4"]}]}
    (w,) = report.focal_warnings(fc)
    assert w.startswith("camera RC10 15/4: its focal length could not be checked") and "did not converge" in w
    assert report.focal_warnings({**fc, "settled": None}) == []


def test_the_nominal_run_says_it_checked_the_focal_length(nominal_run):
    """End to end (the session's run of the rendered nominal strip, right camera):
    checked and ``ok`` in report.json, the summary and report.html; no warning."""
    rep = nominal_run.report
    fc = rep["focal_length_check"]
    assert fc["status"] == "ok", fc["text"]
    (c,) = fc["cameras"]
    assert abs(c["estimate_mm"] - 153.012) < 3.5 * c["sigma_mm"] and c["camera"] == [rep["camera"]["name"]]
    assert not any("focal length" in w for w in rep["warnings"])
    assert "focal     focal length checked" in nominal_run.stdout
    html = (nominal_run.out / "report.html").read_text()
    assert 'id="focal-check"' in html and "Focal length against the height control" in html
    print(f"\nnominal run: {c['estimate_mm']:.3f} +- {c['sigma_mm']:.3f} mm ({c['z']:+.2f} sigma)")
