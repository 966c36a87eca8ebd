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
