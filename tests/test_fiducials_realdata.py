"""Fiducial detection on real film scans (skipped when ../shared/realdata is absent).

* Apollo 15 Metric Camera, frames AS15-M-0114/0115, strongly downsampled
  (543 x 532 px): four small dark triangular notches at the middle of the sides.
  The camera dict below has only approximate mark positions (read off the image
  at about 0.21 mm per pixel, rounded to whole mm): the test is that all four are
  found, identified and give a credible, consistent transformation.
* NAGAP / EarthExplorer side-mark windows (arc, block, curve, notch, triangle):
  each mark is located without a shape hint, and again in the window turned by
  180 degrees; both centres must agree within 0.2 px.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from pipeline.camera import camera_from_dict
from pipeline.scan import open_scan
from pipeline.stages.fiducials import interior_orientation
from pipeline.stages.marks import locate_mark

pytestmark = pytest.mark.realdata

APOLLO_CAMERA = {
    "name": "Apollo 15 Metric Camera (approximate marks)",
    "focal_length_mm": 76.080,
    "principal_point_mm": [0.0, 0.0],
    "format_mm": [114.3, 114.3],
    # left, right, top, bottom: middle of the sides, near the frame edge
    "fiducials_mm": {"L": [-55.0, 0.0], "R": [55.0, 0.0], "T": [0.0, 55.0], "B": [0.0, -55.0]},
    "fiducial_mark": {"shape": "notch", "size_mm": 2.0},
}


@pytest.mark.parametrize("frame", ["AS15-M-0114.png", "AS15-M-0115.png"])
def test_apollo15_four_side_notches(realdata, frame, tmp_path):
    scan = open_scan(realdata / "apollo15-metric" / frame)
    camera = camera_from_dict(APOLLO_CAMERA)
    io = interior_orientation(scan, camera, debug_dir=tmp_path)
    marks = {m.id: m for m in io.marks}
    assert all(m.status == "ok" for m in marks.values()), [m.reason for m in marks.values()]
    rows, cols = scan.shape
    # Where the notches are: at the middle of each side, at the image edge.
    assert marks["T"].row_px < 20 and marks["B"].row_px > rows - 20
    assert marks["L"].col_px < 30 and marks["R"].col_px > cols - 30
    for k in ("T", "B"):
        assert abs(marks[k].col_px - cols / 2) < 25
    for k in ("L", "R"):
        assert abs(marks[k].row_px - rows / 2) < 25
    # About 114 mm over about 540 px, square pixels, a nearly unrotated scan.
    assert 180 < io.pixel_size_um[0] < 240
    assert io.pixel_size_um[0] / io.pixel_size_um[1] == pytest.approx(1.0, abs=0.02)
    assert abs(io.rotation_deg) < 2.0
    assert (tmp_path / f"{frame[:-4]}_fiducials.png").is_file()


def _windows(realdata):
    root = realdata / "nagap-fiducial-crops"
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in (".jpg", ".tif", ".png"))


def _grey(path):
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    assert img is not None, path
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    return img.astype(np.float32)


def test_nagap_side_marks_stable_when_turned(realdata):
    """Each window, located without a hint and again turned by 180 degrees: the same centre (0.2 px).

    For the mirror-symmetric styles (EarthExplorer block and notch, NAGAP block) the
    centre must also lie on the mark's axis, which these windows have in their middle
    (within 5 % of the window's length along the side).
    """
    windows = _windows(realdata)
    assert len(windows) == 28
    for path in windows:
        win = _grey(path)
        h, w = win.shape
        a = locate_mark(win)
        b = locate_mark(win[::-1, ::-1].copy())
        # Back to the first window's frame: (col, row) -> (w - 1 - col, h - 1 - row).
        d = math.hypot(a.col_px - (w - 1 - b.col_px), a.row_px - (h - 1 - b.row_px))
        assert d < 0.2, f"{path}: {d:.3f} px"
        assert 0 <= a.col_px <= w - 1 and 0 <= a.row_px <= h - 1
        style = f"{path.parent.parent.name}/{path.parent.name}"
        if style in ("ee/block", "ee/notch", "nagap/block"):
            along = a.col_px / (w - 1) if w > h else a.row_px / (h - 1)
            assert abs(along - 0.5) < 0.05, f"{path}: centre at {along:.2f} of the side"


def _at_their_sides(marks, rows, cols):
    """Found marks lie at the middle of their side, at the image edge (as the Apollo notches do)."""
    where = {"T": lambda m: m.row_px < 20 and abs(m.col_px - cols / 2) < 25,
             "B": lambda m: m.row_px > rows - 20 and abs(m.col_px - cols / 2) < 25,
             "L": lambda m: m.col_px < 30 and abs(m.row_px - rows / 2) < 25,
             "R": lambda m: m.col_px > cols - 30 and abs(m.row_px - rows / 2) < 25}
    return all(where[m.id](m) for m in marks if m.status == "ok")


@pytest.mark.parametrize("frame", ["AS15-M-0114.png", "AS15-M-0115.png"])
def test_apollo15_without_a_hint_is_never_a_wrong_ok(realdata, frame):
    """No shape hint: the notches cut into the frame's edge are searched as well as the
    point-symmetric designs; the craters (which look alike: one sun) are not taken for marks.
    The certificate's positions are approximate (about 1 mm), so the verdict may be unverified,
    but never a wrong pixel size or a mark away from its side."""
    scan = open_scan(realdata / "apollo15-metric" / frame)
    camera = camera_from_dict({k: v for k, v in APOLLO_CAMERA.items() if k != "fiducial_mark"})
    io = interior_orientation(scan, camera)
    rows, cols = scan.shape
    found = [m for m in io.marks if m.status == "ok"]
    assert len(found) >= 3 and _at_their_sides(io.marks, rows, cols), [(m.id, m.col_px, m.row_px) for m in found]
    assert 200 < io.pixel_size_um[0] < 225 and 200 < io.pixel_size_um[1] < 225
    if len(found) < 4:
        assert io.status == "unverified" and any("missing" in d for d in io.doubts)


@pytest.mark.parametrize("frame", ["AS15-M-0114.png", "AS15-M-0115.png"])
def test_apollo15_verdict_with_the_hint(realdata, frame):
    """With the hint all four notches are found; the verdict is ok or unverified with its reasons."""
    scan = open_scan(realdata / "apollo15-metric" / frame)
    io = interior_orientation(scan, camera_from_dict(APOLLO_CAMERA))
    assert io.status in ("ok", "unverified")
    assert (io.status == "ok") == (io.doubts == ())


def test_nagap_side_marks_look_alike_and_not_like_a_scene(realdata):
    """Appearance consensus on real marks: the four side marks of one frame (EarthExplorer block
    and notch, NAGAP block), each window centred by :func:`locate_mark` and compared under the
    8 turns and mirrorings, have look-alikes among each other (>= 0.55 for three of four at
    least), and look much less like windows of a real scene (the Apollo frame: < 0.45)."""
    from pipeline.stages.marks import dihedral_correlation
    root = realdata / "nagap-fiducial-crops"
    scene_img = _grey(realdata / "apollo15-metric" / "AS15-M-0114.png")
    rng = np.random.default_rng(0)
    scene = [cv2.getRectSubPix(scene_img, (81, 81), (float(c), float(r))) for c, r in rng.uniform(60, 480, (64, 2))]
    for style in ("ee/block", "ee/notch", "nagap/block"):
        imgs = [_grey(next((root / style).glob(f"{side}.*"))) for side in "TBLR"]
        n = int(0.9 * min(min(im.shape) for im in imgs)) // 2 * 2 + 1   # one pixel size: one frame
        wins = []
        for im in imgs:
            loc = locate_mark(im)
            win = cv2.getRectSubPix(im, (n, n), (loc.col_px, loc.row_px))
            wins.append(cv2.resize(win, (81, 81), interpolation=cv2.INTER_AREA))
        alike = dihedral_correlation(wins, highpass_px=8).max(axis=1)
        assert (alike >= 0.55).sum() >= 3, (style, alike)
        like_scene = dihedral_correlation(wins, scene, highpass_px=8).max(axis=1)
        assert like_scene.max() < 0.45, (style, like_scene)
        assert np.median(alike) > like_scene.max() + 0.2
