"""Stage 3 on the real Apollo 15 Metric Camera pair (skipped when ../shared/realdata is absent).

Real film grain and real lunar relief: after the relative orientation the residual
y-parallax must be a small fraction of a pixel (< 0.3 px RMS). The interior
orientation is a plain scale about the image centre (114.3 mm over the scan's
width; f = 76.080 mm; no distortion table), which is all a relative orientation
needs from it.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.camera import camera_from_dict
from pipeline.stages.parallax import relative_orientation
from pipeline.stages.photo import photo_coordinates
from pipeline.types import InteriorOrientation, Observations

pytestmark = pytest.mark.realdata

FORMAT_MM = 114.3
FOCAL_MM = 76.080
APOLLO = {"name": "Apollo 15 Metric Camera", "focal_length_mm": FOCAL_MM,
          "principal_point_mm": [0.0, 0.0], "format_mm": [FORMAT_MM, FORMAT_MM],
          "fiducials_mm": {"L": [-57.15, 0.0], "R": [57.15, 0.0], "T": [0.0, 57.15], "B": [0.0, -57.15]}}


def _io(name: str, shape) -> InteriorOrientation:
    s = FORMAT_MM / shape[1]
    M = np.array([[s, 0.0, -s * (shape[1] - 1) / 2], [0.0, -s, s * (shape[0] - 1) / 2], [0, 0, 1]])
    return InteriorOrientation(name, "similarity", M, (), 0.0, 0.0, (1e3 * s, 1e3 * s))


def _sift_pairs(a, b):
    """OpenCV SIFT, ratio test, a MAGSAC fundamental-matrix consensus (seeded)."""
    import cv2

    cv2.setRNGSeed(0)
    sift = cv2.SIFT_create(nfeatures=4000, contrastThreshold=0.01)
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    good = [m[0] for m in cv2.BFMatcher().knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    pa = np.array([ka[g.queryIdx].pt for g in good])
    pb = np.array([kb[g.trainIdx].pt for g in good])
    _, mask = cv2.findFundamentalMat(pa, pb, cv2.USAC_MAGSAC, 1.0, 0.999, 10000)
    mask = mask.ravel().astype(bool)
    return pa[mask], pb[mask]


def _ncc_refine(a, b, pa, pb, half=7, search=3, min_corr=0.7):
    """Sub-pixel refinement of SIFT's positions in ``b``: normalised cross-correlation of a
    15 x 15 patch of ``a``, parabolic peak. Translation only (the pair is nearly in the
    same scale and rotation)."""
    import cv2

    af, bf = a.astype(np.float32), b.astype(np.float32)
    out, keep = pb.copy(), np.zeros(len(pa), bool)
    for n, ((xa, ya), (xb, yb)) in enumerate(zip(pa, pb)):
        tpl = cv2.getRectSubPix(af, (2 * half + 1,) * 2, (float(xa), float(ya)))
        win = cv2.getRectSubPix(bf, (2 * (half + search) + 1,) * 2, (float(xb), float(yb)))
        r = cv2.matchTemplate(win, tpl, cv2.TM_CCOEFF_NORMED)
        _, mx, _, (j, i) = cv2.minMaxLoc(r)
        if mx < min_corr or not (0 < i < r.shape[0] - 1 and 0 < j < r.shape[1] - 1):
            continue
        dx = 0.5 * (r[i, j - 1] - r[i, j + 1]) / (r[i, j - 1] - 2 * r[i, j] + r[i, j + 1])
        dy = 0.5 * (r[i - 1, j] - r[i + 1, j]) / (r[i - 1, j] - 2 * r[i, j] + r[i + 1, j])
        out[n] = (xb + j - search + dx, yb + i - search + dy)
        keep[n] = True
    return out, keep


def _observations(names, pa, pb, sigma_px, cov_a=None, cov_b=None):
    n = len(pa)
    ids = np.array([f"t{i}" for i in range(n)])
    if cov_a is None:
        cov = np.tile(np.eye(2) * sigma_px ** 2, (2 * n, 1, 1))
    else:
        cov = np.concatenate([cov_a, cov_b])
    return Observations(tuple(names), np.r_[ids, ids], np.r_[np.zeros(n, int), np.ones(n, int)],
                        np.r_[pa, pb], cov)


def _matcher_pairs(d, names, ios, camera):
    """The tie-point stage's matches (``match_pair``), or None while that stage is absent."""
    try:
        from pipeline.stages.tiepoints import match_pair
    except ImportError:
        return None
    from pipeline.scan import open_scan

    pm = match_pair(open_scan(d / names[0]), open_scan(d / names[1]), ios[0], ios[1], camera, seed=0)
    return pm.px_left, pm.px_right, pm.cov_left_px, pm.cov_right_px


def test_apollo15_pair_y_parallax_before_and_after(realdata, tmp_path):
    import cv2

    d = realdata / "apollo15-metric"
    a = cv2.imread(str(d / "AS15-M-0114.png"), cv2.IMREAD_GRAYSCALE)
    b = cv2.imread(str(d / "AS15-M-0115.png"), cv2.IMREAD_GRAYSCALE)
    if a is None or b is None:
        pytest.skip("the Apollo 15 pair is not readable")
    names = ("AS15-M-0114.png", "AS15-M-0115.png")
    camera = camera_from_dict(APOLLO)
    ios = [_io(names[0], a.shape), _io(names[1], b.shape)]
    px_mm = FORMAT_MM / a.shape[1]
    pa, pb = _sift_pairs(a, b)
    pb_ref, keep = _ncc_refine(a, b, pa, pb)
    assert keep.sum() >= 200
    runs = {"sift": (pa, pb, 0.3, None, None), "sift+ncc": (pa[keep], pb_ref[keep], 0.2, None, None)}
    matched = _matcher_pairs(d, names, ios, camera)
    if matched is not None:
        runs["tiepoints.match_pair"] = (matched[0], matched[1], None, matched[2], matched[3])
    figures = {}
    for label, (qa, qb, s, ca, cb) in runs.items():
        coords = photo_coordinates(_observations(names, qa, qb, s, ca, cb), ios, camera)
        ro = relative_orientation(coords, 0, 1, debug_dir=tmp_path / label)
        before = float(np.sqrt(np.mean(ro.y_parallax_before_um ** 2))) * 1e-3 / px_mm
        after = ro.y_parallax_rms_um * 1e-3 / px_mm
        figures[label] = (len(ro.point_id), int((~ro.inlier).sum()), before, after, ro.sigma0)
        print(f"Apollo 15 {label}: {len(ro.point_id)} points, {int((~ro.inlier).sum())} rejected, "
              f"y-parallax RMS before {before:.3f} px, after {after:.3f} px, sigma0 {ro.sigma0:.2f}, "
              f"von Gruber vs least squares {ro.von_gruber['difference_to_least_squares_rad']:.1e} rad")
        assert after < before / 3, (label, before, after)
    # with sub-pixel tie points the residual y-parallax is a small fraction of a pixel
    assert figures["sift+ncc"][3] < 0.3
    if "tiepoints.match_pair" in figures:
        assert figures["tiepoints.match_pair"][0] >= 200
        assert figures["tiepoints.match_pair"][3] < 0.3
    assert (tmp_path / "sift+ncc" / "parallax_AS15-M-0114_AS15-M-0115.png").is_file()
