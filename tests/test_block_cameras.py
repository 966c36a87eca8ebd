"""A block whose strips were flown with different cameras (issue 20: "one camera per
block" was left undone): a strip folder's own camera.json applies to that strip's
scans, the top-level one to the others, through every stage.

Against truth: a rendered 2 x 3 block whose second strip was flown with a 213.74 mm
cone (another principal point, distortion table and fiducial certificate) beside
the block's 153.012 mm one; its check points and tilts are compared with the
render's truth, with the right cameras and with the top-level camera for both
strips (measurably worse: the test can fail).
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil

import numpy as np
import pytest

from pipeline.synth.cases import RC10_DR_UM

# strip 2's camera: a 21 cm cone of the same make (its own certificate), flown higher
# so that the photo scale stays the block's (pipeline.synth.block.BlockCase.strip_cameras)
OTHER_CAMERA = {"camera_name": "RC10 21/4 NAg synthetic", "focal_mm": 213.74, "principal_point_mm": (-0.015, 0.012),
                "distortion_dr_um": tuple(round(-0.6 * v, 3) for v in RC10_DR_UM)}
CASE = dict(n_strips=2, n_photos=3, n_control=10, n_check=8, scan_size_px=1000, strip_cameras=({}, OTHER_CAMERA))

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
def test_side_pair_of_scans_of_the_same_file_name_keeps_each_scans_ids():
    """s1/002.tif and s2/002.tif are both 002.tif in the pair's cached matches: a point
    takes the block name of the scan that defines it (``reference``), not of the file
    name. (Before, every id took the right scan's name: the left scan's points joined
    the wrong tracks and the pair's relative orientation broke down, sigma0 300 on the
    2 x 3 block below; that was the "mostly wrong matches" of s1/002-s2/002 in 20d's
    800 px block.)"""
    from pipeline.batch import _renamed

    @dataclasses.dataclass(frozen=True)
    class Stats:
        left: str
        right: str
        principal_point_transfer_px: dict

    @dataclasses.dataclass(frozen=True)
    class Pair:
        left: str
        right: str
        stats: Stats
        point_id: np.ndarray
        reference: np.ndarray

    pm = Pair("002.tif", "002.tif", Stats("002.tif", "002.tif", {}),
              np.array(["002.tif:r01c02", "002.tif:r03c04", "pp:002.tif", "pp:002.tif"]), np.array([0, 1, 0, 1]))
    out = _renamed(pm, "s1/002.tif", "s2/002.tif")
    assert out.point_id.tolist() == ["s1/002.tif:r01c02", "s2/002.tif:r03c04", "pp:s1/002.tif", "pp:s2/002.tif"]
    assert (out.left, out.right, out.stats.left) == ("s1/002.tif", "s2/002.tif", "s1/002.tif")


# ------------------------------------------------------------------ the rendered block against truth
def _link_block(src, dst, drop=()):
    shutil.copytree(src, dst, copy_function=os.link)
    for rel in drop:
        (dst / rel).unlink()
    return dst


@pytest.mark.slow
def test_a_block_of_two_cameras_adjusts_against_truth_and_the_wrong_camera_is_worse(tmp_path_factory):
    """2 strips x 3 scans of 1,000 px; strip 2 flown with its own 213.74 mm camera
    (s2/camera.json). With the right cameras: every check point within 0.3 GSD, phi
    and omega within 1.2e-4 rad, each image's camera named in report.json and
    report.html, the COLMAP export with one camera each. With the top-level camera
    for both strips (s2/camera.json removed): the check points and the tilts of
    strip 2 measurably worse."""
    from block_runs import angle_errors, check_errors_m, run_block
    from conftest import render_block_cached
    from pipeline.synth import load_truth

    case = render_block_cached("block-2cams", **CASE)
    truth = load_truth(case)
    assert truth.camera_of(3).focal_mm == 213.74 and truth.camera_of(0).focal_mm == 153.012
    work = tmp_path_factory.mktemp("block-2cams")
    run = run_block(case, work / "right", "--export", "colmap")
    rep = run.report
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    assert [im["camera"] for im in rep["images"]] == ["RC10 15/4 UAG synthetic"] * 3 + ["RC10 21/4 NAg synthetic"] * 3
    assert [c["focal_length_mm"] for c in rep["cameras"]] == [153.012, 213.74]
    assert rep["cameras"][1]["images"] == ["s2/001.tif", "s2/002.tif", "s2/003.tif"]
    html = (run.out / "report.html").read_text()
    assert "RC10 21/4 NAg synthetic" in html and "213.74" in html
    cams = (run.out / "export" / "colmap" / "cameras.txt").read_text().splitlines()
    assert [line.split()[0] for line in cams if not line.startswith("#")] == ["1", "2"]
    images = [line.split() for line in (run.out / "export" / "colmap" / "images.txt").read_text().splitlines()
              if line and not line.startswith("#")][::2]
    assert [r[8] for r in images] == ["1", "1", "1", "2", "2", "2"]

    err = check_errors_m(rep)
    e = np.array(list(angle_errors(rep, truth).values()))
    assert len(err) == 8 and len(e) == 6
    assert max(err.values()) < 0.3 * truth.gsd_m, {k: v / truth.gsd_m for k, v in err.items()}
    assert np.all(np.abs(e[:, :2]) < 1.2e-4), np.abs(e[:, :2]).max(0)

    # the top-level camera for both strips: the same scans, s2/camera.json left out
    wrong_block = _link_block(run.block, work / "wrong-block", drop=["s2/camera.json"])
    wrong = run_block(case, work / "wrong", block=wrong_block, cache_from=run.out)
    wrep = wrong.report
    assert {im["camera"] for im in wrep["images"]} == {"RC10 15/4 UAG synthetic"}
    werr = check_errors_m(wrep)
    we = np.array(list(angle_errors(wrep, truth).values()))
    rms = lambda v: float(np.sqrt(np.mean(np.square(v))))  # noqa: E731
    print(f"\ncheck points RMS: right cameras {rms(list(err.values())) / truth.gsd_m:.3f} GSD, "
          f"top-level camera for both {rms(list(werr.values())) / truth.gsd_m:.3f} GSD "
          f"({len(werr)} points); phi/omega RMS {rms(e[:, :2]):.2e} / {rms(we[:, :2]) if len(we) else float('nan'):.2e} rad")
    # measurably worse: the check points at least twice the error, or the tilts, or the run fails
    worse = (wrong.rc != 0 or len(werr) < len(err) or rms(list(werr.values())) > 2.0 * rms(list(err.values()))
             or rms(we[:, :2]) > 2.0 * rms(e[:, :2]))
    assert worse, (werr, we[:, :2])
