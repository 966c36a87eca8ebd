"""A block whose strips were flown with different cameras (issue 20: "one camera per
block" was left undone): a strip folder's own camera.json applies to that strip's
scans, the top-level one to the others, through every stage.

Against truth: a rendered 2 x 3 block whose second strip was flown with a 213.74 mm
cone (another principal point, distortion table and fiducial certificate) beside
the block's 153.012 mm one; its check points and tilts are compared with the
render's truth: end to end with the right cameras, and on observations cast from
the truth with the right cameras and with the top-level camera for both strips
(measurably worse: the test can fail).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from pipeline.synth.cases import RC10_DR_UM

# strip 2's camera: a 21 cm cone of the same make (its own certificate), flown higher
# so that the photo scale stays the block's (pipeline.synth.block.BlockCase.strip_cameras)
OTHER_CAMERA = {"camera_name": "RC10 21/4 NAg synthetic", "focal_mm": 213.74, "principal_point_mm": (-0.015, 0.012),
                "distortion_dr_um": tuple(round(-0.6 * v, 3) for v in RC10_DR_UM)}
CASE = dict(n_strips=2, n_photos=3, n_control=20, n_check=8, scan_size_px=1000, measurement_noise_px=0.05,
            strip_cameras=({}, OTHER_CAMERA))

CAMERA = {"name": "block camera", "focal_length_mm": 153.0, "principal_point_mm": [0.0, 0.0],
          "format_mm": [230.0, 230.0],
          "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0], "3": [-106.0, 106.0], "4": [106.0, -106.0]}}


def _block(tmp_path, cameras: dict, top: dict | None = CAMERA, strips=("s1", "s2", "s3")):
    """A block folder of strips of two (empty) scans; ``cameras``: strip folder -> the
    text of its own camera.json."""
    block = tmp_path / "block"
    for s in strips:
        (block / s).mkdir(parents=True)
        for k in (1, 2):
            (block / s / f"{k:03d}.tif").write_bytes(b"")
    if top is not None:
        (block / "camera.json").write_text(json.dumps(top))
    for s, text in cameras.items():
        (block / s / "camera.json").write_text(text)
    return block


# ------------------------------------------------------------------ reading
def test_a_strip_folders_camera_applies_to_its_strip_the_top_level_one_to_the_others(tmp_path):
    from pipeline.project import load_block

    own = dict(CAMERA, name="strip 2 camera", focal_length_mm=210.0, principal_point_mm=[0.01, -0.02])
    same = dict(CAMERA)                     # a copy of the block's camera is no camera of its own
    p = load_block(_block(tmp_path, {"s2": json.dumps(own), "s3": json.dumps(same)}))
    assert p.camera.name == "block camera" and set(p.strip_cameras) == {"s2"}
    assert p.camera_of("s1/001.tif") is p.camera and p.camera_of("s3/002.tif") is p.camera
    assert p.camera_of("s2/001.tif").focal_mm == 210.0 and p.camera_of("s2/002.tif").name == "strip 2 camera"
    assert [(c.name, names) for c, names in p.cameras()] == [
        ("block camera", ("s1/001.tif", "s1/002.tif", "s3/001.tif", "s3/002.tif")),
        ("strip 2 camera", ("s2/001.tif", "s2/002.tif"))]
    assert not p.problems
    # the cache keys: a scan's interior orientation depends on its own camera, a pair's on both
    from pipeline.batch import _camera_digest, _camera_of
    from pipeline.project import digest

    block_digest = digest(p.camera.to_dict())
    assert _camera_digest(p, "s1/001.tif") == _camera_digest(p, "s3/001.tif") == block_digest
    assert _camera_digest(p, "s2/001.tif") == digest(p.camera_of("s2/001.tif").to_dict()) != block_digest
    assert _camera_digest(p, "s1/001.tif", "s3/002.tif") == block_digest
    assert _camera_digest(p, "s1/001.tif", "s2/002.tif") == [block_digest, _camera_digest(p, "s2/001.tif")]
    pair = _camera_of(p, "s1/001.tif", "s2/002.tif")
    assert pair[0] is p.camera and pair[1] is p.camera_of("s2/002.tif") and _camera_of(p, "s1/001.tif") is p.camera


def test_a_strip_camera_that_cannot_be_read_is_that_strips_named_error(tmp_path):
    """The strip is left out, named with its file and what is wrong; the rest is the block."""
    from pipeline.project import ProjectError, load_block

    bad = {"s2": '{"name": "broken", ', "s3": json.dumps(dict(CAMERA, focal_length_mm=-1))}
    block = _block(tmp_path, bad, strips=("s1", "s2", "s3", "s4"))
    p = load_block(block)
    assert [s[0] for s in p.strips] == ["s1/001.tif", "s4/001.tif"]
    why = {q.item: q.reason for q in p.problems}
    assert set(why) == {"s2", "s3"}
    assert why["s2"].startswith(str(block / "s2" / "camera.json")) and "left out of the block" in why["s2"]
    assert why["s3"].startswith(str(block / "s3" / "camera.json")) and "focal_length_mm" in why["s3"]
    # fewer than two strips left: the block's error, which still names each strip's file
    with pytest.raises(ProjectError, match=r"1 strip folder.*left out: s2: .*s2/camera\.json.*s3: .*s3/camera\.json"):
        load_block(_block(tmp_path / "b", bad))


def test_a_strip_camera_left_out_keeps_the_rest_of_the_block(tmp_path):
    from pipeline.project import ProjectError, load_block

    p = load_block(_block(tmp_path, {"s3": "not json"}))
    assert [s[0] for s in p.strips] == ["s1/001.tif", "s2/001.tif"]
    assert [(q.stage, q.item) for q in p.problems] == [("input", "s3")]
    # two strips of three unreadable: fewer than two left is the block's error
    with pytest.raises(ProjectError, match="1 strip folder"):
        load_block(_block(tmp_path / "b", {"s2": "not json", "s3": "not json"}))


def test_no_top_level_camera_the_first_strip_folders_is_the_blocks(tmp_path):
    """Without a top-level camera.json the first strip folder's camera.json is the
    block's camera: strips without their own take it, and a warning says so."""
    from pipeline.project import load_block

    own = json.dumps(dict(CAMERA, name="strip 2 camera", focal_length_mm=210.0))
    p = load_block(_block(tmp_path, {"s1": json.dumps(CAMERA), "s2": own}, top=None))
    assert p.camera.name == "block camera" and p.camera_of("s2/001.tif").focal_mm == 210.0
    assert p.camera_of("s3/001.tif") is p.camera and set(p.strip_cameras) == {"s2"} and not p.problems
    assert len(p.warnings) == 1 and "s3" in p.warnings[0] and "'block camera'" in p.warnings[0]


def test_a_strip_camera_of_a_library_model_works_as_for_strips(tmp_path):
    """A strip camera without fiducials_mm but with a library model: the model's nominal
    layout, said so in its layout, as a strip's camera.json would."""
    from pipeline.project import load_block

    own = json.dumps({"model": "Wild RC10 corners", "focal_length_mm": 213.5})
    p = load_block(_block(tmp_path, {"s2": own}))
    cam = p.camera_of("s2/001.tif")
    assert cam.model == "Wild RC10 corners" and cam.layout == "nominal" and cam.focal_mm == 213.5
    assert len(cam.fiducials_mm) == 4 and np.allclose(np.abs(cam.fiducials_mm), 106.0, atol=0.1)
    assert p.camera_of("s1/001.tif").focal_mm == 153.0


# ------------------------------------------------------------------ side pairs of same-named scans
# ------------------------------------------------------------------ the rendered block against truth
@pytest.fixture(scope="module")
def two_camera_case():
    from conftest import render_block_cached

    return render_block_cached("block-2cams", **CASE)


def _stages_3_to_5(truth, project, obs, cameras):
    """Photo coordinates through ``cameras`` (one per image, or one for all), the
    relative orientation of every forward and side pair, the block's orientation,
    tilts and direction network (the stages' functions, as the orchestrator calls them)."""
    from pipeline.stages import adjustment, tilt
    from pipeline.stages.parallax import orient_block, relative_orientation
    from pipeline.stages.photo import photo_coordinates
    from pipeline.types import InteriorOrientation

    ios = [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
           for i, im in enumerate(truth.images)]
    coords = photo_coordinates(obs, ios, cameras)
    n, strip = len(truth.images), [project.strip_of(im) for im in truth.images]
    forward = [(i, i + 1) for i in range(n - 1) if strip[i] == strip[i + 1]]
    X = np.array([p.center_m[0] for p in truth.photos])
    side = [(i, j) for i in range(n) for j in range(n) if strip[j] == strip[i] + 1 and abs(X[i] - X[j]) < 300]
    ros = [relative_orientation(coords, i, j) for i, j in forward + side]
    so = orient_block(coords, ros, list(project.control), control_sigma_m=0.02)
    vertical = tilt.correct_tilts(coords, so.photos, cameras, pairs=forward)
    return coords, so, adjustment.triangulate_block(vertical, list(project.control), so, control_sigma_m=0.02)


def test_stages_3_to_5_with_each_photos_camera_against_truth(two_camera_case):
    """The block's stages 3-5 on observations cast from the truth, each photo through its
    own camera: phi and omega within 6e-5 rad (and 3.5 sigma), check points within
    0.1 GSD. The same observations through the top-level camera for both strips (a
    40 % wrong focal length, another principal point and distortion for strip 2): the
    block's bundle fails, or its tilts are more than 10 times as far off (measured:
    2.7e-3 / 6.6e-3 rad, 50-85 sigma, against 4.4e-5; the check points stay as good,
    0.03 GSD: the radial triangulation uses only directions about the nadir points,
    which the wrong tilts of a wrong focal length nearly keep)."""
    from block_runs import truth_observations
    from pipeline.project import load_block
    from pipeline.synth import load_truth

    truth, project = load_truth(two_camera_case), load_block(two_camera_case / "block")
    obs = truth_observations(truth, project, n_grid=20)
    cams = [project.camera_of(im) for im in truth.images]
    assert [c.focal_mm for c in cams] == [153.012] * 3 + [213.74] * 3
    coords, so, adj = _stages_3_to_5(truth, project, obs, cams)
    assert coords.focal_of(4) == 213.74 and coords.focal_of(0) == 153.012
    err = np.array([[o.phi_rad - t.phi_rad, o.omega_rad - t.omega_rad] for o, t in zip(so.photos, truth.photos)])
    sig = np.array([[o.sigma_phi_rad, o.sigma_omega_rad] for o in so.photos])
    assert np.all(np.abs(err) < 6e-5), np.abs(err).max(0)
    assert np.all(np.abs(err) < 3.5 * sig), (np.abs(err) / sig).max(0)
    d = np.hypot(*adj.check_difference_m.T)
    assert len(d) == 8 and np.all(d < 0.1 * truth.gsd_m), d / truth.gsd_m

    try:
        _, wso, wadj = _stages_3_to_5(truth, project, obs, project.camera)
    except ValueError as exc:             # the block's bundle cannot fit photos of the wrong camera
        assert "orient_block" in str(exc) or "relative_orientation" in str(exc), exc
        return
    werr = np.array([[o.phi_rad - t.phi_rad, o.omega_rad - t.omega_rad] for o, t in zip(wso.photos, truth.photos)])
    wd = np.hypot(*wadj.check_difference_m.T) / truth.gsd_m
    assert np.abs(werr).max() > 10 * np.abs(err).max(), (np.abs(werr).max(), np.abs(err).max(), wd)


@pytest.mark.slow
def test_a_block_of_two_cameras_end_to_end_against_truth(two_camera_case, tmp_path_factory):
    """``radtri run --block`` on the 2 x 3 block of 1,000 px scans whose strip 2 has its
    own 213.74 mm camera (s2/camera.json): exit 0, every check point within 0.3 GSD,
    phi and omega within 2.5e-4 rad and 4 sigma (the block's common levelling error:
    20 control points measured at 0.05 px, 12.5 um at 1,000 px; 1.2e-4 is shown on
    the truth's observations above), each image's camera named in report.json and
    report.html, and the COLMAP export with one camera each."""
    from block_runs import angle_errors, check_errors_m, run_block
    from pipeline.synth import load_truth

    truth = load_truth(two_camera_case)
    assert truth.camera_of(3).focal_mm == 213.74 and truth.camera_of(0).focal_mm == 153.012
    run = run_block(two_camera_case, tmp_path_factory.mktemp("block-2cams"), "--export", "colmap")
    rep = run.report
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    assert [im["camera"] for im in rep["images"]] == ["RC10 15/4 UAG synthetic"] * 3 + ["RC10 21/4 NAg synthetic"] * 3
    assert [im["camera_index"] for im in rep["images"]] == [0, 0, 0, 1, 1, 1]
    assert [c["focal_length_mm"] for c in rep["cameras"]] == [153.012, 213.74]
    assert rep["cameras"][1]["images"] == ["s2/001.tif", "s2/002.tif", "s2/003.tif"]
    html = (run.out / "report.html").read_text()
    assert "RC10 21/4 NAg synthetic" in html and "213.74" in html
    # adjusted on control: the page does not say it was not (it said "No ground control: ... in a
    # local datum, ground control (20 points)" whenever the datum had a text)
    assert "No ground control" not in html and rep["adjustment"]["datum"].startswith("ground control")
    colmap = run.out / "export" / "colmap"
    cams = [line.split() for line in (colmap / "cameras.txt").read_text().splitlines() if not line.startswith("#")]
    assert [c[0] for c in cams] == ["1", "2"] and float(cams[1][4]) / float(cams[0][4]) == pytest.approx(213.74 / 153.012)
    images = [line.split() for line in (colmap / "images.txt").read_text().splitlines()
              if line and not line.startswith("#") and len(line.split()) == 10]
    assert [r[8] for r in images] == ["1", "1", "1", "2", "2", "2"]

    err = check_errors_m(rep)
    e = np.array(list(angle_errors(rep, truth).values()))
    print(f"\ncheck points: max {max(err.values()) / truth.gsd_m:.3f} GSD ({len(err)}); "
          f"phi/omega: max {np.abs(e[:, :2]).max():.2e} rad, max/sigma {(np.abs(e[:, :2]) / e[:, 2:]).max():.2f}")
    assert len(err) == 8 and len(e) == 6
    assert max(err.values()) < 0.3 * truth.gsd_m, {k: v / truth.gsd_m for k, v in err.items()}
    assert np.all(np.abs(e[:, :2]) < 2.5e-4), np.abs(e[:, :2]).max(0)
    assert np.all(np.abs(e[:, :2]) < 4.0 * e[:, 2:]), (np.abs(e[:, :2]) / e[:, 2:]).max(0)
