#!/usr/bin/env python
"""Relative rotation of every pair of a rendered strip: this pipeline vs OpenCV.

For each consecutive pair of a rendered case it prints the error of the relative
rotation against the renderer's truth (rad, the angle of ``R_est^T R_true``) for

* ``ours/ties``: :func:`pipeline.stages.parallax.relative_orientation` on tie
  points: with ``--ties matcher`` those of ``pipeline.stages.tiepoints.match_pair``
  (the tie-point stage, at full resolution), otherwise a grid of ground points
  projected by the truth with ``--noise-px`` Gaussian noise (the tie-point
  stage's precision);
* ``ours/sift``: the same function on the full-resolution SIFT matches below;
* ``opencv``: ``cv2.findEssentialMat(..., cv2.USAC_ACCURATE)`` + ``cv2.recoverPose``
  on full-resolution SIFT matches (ratio test 0.8), in normalised ideal photo
  coordinates (the same interior orientation and distortion correction as ours).

and the mean over the pairs. Usage::

    python scripts/bench_relative_orientation.py --case nominal --seed 0
    python scripts/bench_relative_orientation.py --case-dir .radtri-cache/nominal-<digest>
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.camera import load_camera  # noqa: E402
from pipeline.geometry import apply_homogeneous, rotation_matrix  # noqa: E402
from pipeline.stages.parallax import relative_orientation  # noqa: E402
from pipeline.stages.photo import photo_coordinates  # noqa: E402
from pipeline.types import InteriorOrientation, Observations  # noqa: E402


def rotation_error(R_est, R_true) -> float:
    dR = R_est.T @ R_true
    return float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))


def load_case(args) -> Path:
    if args.case_dir:
        return Path(args.case_dir)
    from pipeline.synth import render_case

    out = ROOT / ".radtri-cache" / f"bench-{args.case}-{args.seed}"
    if not (out / "truth.json").is_file():
        out.mkdir(parents=True, exist_ok=True)
        t = time.time()
        render_case(args.case, out, seed=args.seed)
        print(f"rendered {args.case} seed {args.seed} in {time.time() - t:.0f} s -> {out}")
    return out


def read_grey8(path: Path) -> np.ndarray:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise ValueError(f"{path}: cannot be read")
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if img.dtype != np.uint8:
        img = cv2.normalize(img.astype(np.float32), None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return img


def sift_matches(a, b, ratio=0.8):
    import cv2

    sift = cv2.SIFT_create()
    ka, da = sift.detectAndCompute(a, None)
    kb, db = sift.detectAndCompute(b, None)
    good = [m[0] for m in cv2.BFMatcher().knnMatch(da, db, k=2)
            if len(m) == 2 and m[0].distance < ratio * m[1].distance]
    return (np.array([ka[g.queryIdx].pt for g in good]), np.array([kb[g.trainIdx].pt for g in good]))


def pair_observations(names, pa, pb, sigma_px):
    n = len(pa)
    ids = np.array([f"s{i}" for i in range(n)])
    return Observations(tuple(names), np.r_[ids, ids], np.r_[np.zeros(n, int), np.ones(n, int)],
                        np.r_[pa, pb], np.tile(np.eye(2) * sigma_px ** 2, (2 * n, 1, 1)))


def truth_ties(truth, k, n_grid, noise_px, rng):
    half = 0.5 * float(truth.camera.format_mm[0]) - 3.0
    g = np.linspace(-half, half, n_grid)
    film = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    P = truth.pixel_to_ground(k, apply_homogeneous(truth.film_to_pixel[k], film))
    pa, pb = truth.project(k, P), truth.project(k + 1, P)
    ok = np.isfinite(pa).all(1) & np.isfinite(pb).all(1)
    return (pa[ok] + rng.normal(0, noise_px, pa[ok].shape), pb[ok] + rng.normal(0, noise_px, pb[ok].shape))


def opencv_rotation(xl_mm, xr_mm, f_mm, thresh_px, px_mm):
    """findEssentialMat (USAC_ACCURATE) + recoverPose on normalised coordinates.

    OpenCV's camera looks along +z with y down; ours along -z with y up:
    ``v_cv = D v`` with ``D = diag(1, -1, -1)``. OpenCV's ``R`` takes camera-1
    coordinates into camera 2, so our right-to-left rotation is ``D R^T D``.
    """
    import cv2

    D = np.diag([1.0, -1.0, -1.0])
    n1 = np.column_stack([xl_mm[:, 0], -xl_mm[:, 1]]) / f_mm
    n2 = np.column_stack([xr_mm[:, 0], -xr_mm[:, 1]]) / f_mm
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(n1, n2, np.eye(3), method=cv2.USAC_ACCURATE, prob=0.9999,
                                   threshold=thresh_px * px_mm / f_mm)
    _, R, t, mask2 = cv2.recoverPose(E, n1, n2, np.eye(3), mask=mask)
    return D @ R.T @ D, int(mask2.astype(bool).sum())


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--case", default="nominal")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--case-dir", default=None, help="an already rendered case folder")
    ap.add_argument("--ties", choices=["truth", "matcher"], default="truth")
    ap.add_argument("--n-grid", type=int, default=60, help="truth ties: grid over the format")
    ap.add_argument("--noise-px", type=float, default=0.09)
    ap.add_argument("--ransac-px", type=float, default=1.0)
    ap.add_argument("--strip", action="store_true",
                    help="also orient the whole strip (truth ties + the case's control "
                         "measurements) and print each photo's phi/omega/kappa error and sigma")
    ap.add_argument("--no-opencv", action="store_true", help="skip the SIFT/OpenCV columns")
    args = ap.parse_args(argv)
    from pipeline.synth import load_truth

    case = load_case(args)
    truth = load_truth(case)
    scans = case / "scans"
    camera = load_camera(scans / "camera.json")
    f = camera.focal_mm
    ios = [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
           for i, im in enumerate(truth.images)]
    px_mm = float(np.sqrt(abs(np.linalg.det(truth.pixel_to_film[0][:2, :2]))))
    rng = np.random.default_rng(args.seed)
    R = [rotation_matrix(p.omega_rad, p.phi_rad, p.kappa_rad) for p in truth.photos]
    rows = []
    print(f"case {case.name}: {len(truth.images)} scans, pixel {1e3 * px_mm:.1f} um, f {f} mm")
    print(f"{'pair':<18}{'ours/ties':>12}{'n':>7}{'ours/sift':>12}{'opencv':>12}{'n_sift':>8}{'inl_cv':>8}")
    for k in range(len(truth.images) - 1):
        names = truth.images[k:k + 2]
        R_true = R[k].T @ R[k + 1]
        sub = [ios[k], ios[k + 1]]
        if args.ties == "matcher":
            from pipeline.scan import open_scan
            from pipeline.stages.tiepoints import match_pair

            pm = match_pair(open_scan(scans / names[0]), open_scan(scans / names[1]), sub[0], sub[1],
                            camera, seed=args.seed)
            obs = pair_observations(names, pm.px_left, pm.px_right, 0.0)
            obs = Observations(obs.images, obs.point_id, obs.image_index, obs.px,
                               np.concatenate([pm.cov_left_px, pm.cov_right_px]))
        else:
            pa, pb = truth_ties(truth, k, args.n_grid, args.noise_px, rng)
            obs = pair_observations(names, pa, pb, args.noise_px)
        co = photo_coordinates(obs, sub, camera)
        ro_t = relative_orientation(co, 0, 1)
        if args.no_opencv:
            e = rotation_error(ro_t.rotation, R_true)
            rows.append((e, np.nan, np.nan))
            print(f"{names[0] + '/' + names[1]:<18}{e:>12.2e}{len(ro_t.point_id):>7}")
            continue
        a, b = read_grey8(scans / names[0]), read_grey8(scans / names[1])
        sa, sb = sift_matches(a, b)
        co_s = photo_coordinates(pair_observations(names, sa, sb, 0.3), sub, camera)
        ro_s = relative_orientation(co_s, 0, 1)
        m = co_s.image_index == 0
        R_cv, n_in = opencv_rotation(co_s.xy_mm[m], co_s.xy_mm[~m], f, args.ransac_px, px_mm)
        e = (rotation_error(ro_t.rotation, R_true), rotation_error(ro_s.rotation, R_true),
             rotation_error(R_cv, R_true))
        rows.append(e)
        print(f"{names[0] + '/' + names[1]:<18}{e[0]:>12.2e}{len(ro_t.point_id):>7}{e[1]:>12.2e}"
              f"{e[2]:>12.2e}{len(sa):>8}{n_in:>8}")
    mean = np.mean(rows, axis=0)
    print(f"{'mean':<18}{mean[0]:>12.2e}{'':>7}{mean[1]:>12.2e}{mean[2]:>12.2e}")
    if args.strip:
        strip_figures(case, truth, camera, ios, args)
    return 0


def strip_figures(case, truth, camera, ios, args) -> None:
    """The whole strip: truth ties on every scan (tracks through the triple overlaps),
    the case's control measurements, :func:`orient_strip`; errors against truth."""
    from pipeline.project import measurements_to_observations, read_control, read_measurements
    from pipeline.stages.parallax import orient_strip

    scans = case / "scans"
    control, _ = read_control(scans / "control.csv")
    meas, _ = read_measurements(scans / "measurements.csv", scans, truth.images)
    rng = np.random.default_rng(args.seed + 1)
    half = 0.5 * float(truth.camera.format_mm[0]) - 3.0
    g = np.linspace(-half, half, args.n_grid)
    film = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    P = np.concatenate([truth.pixel_to_ground(k, apply_homogeneous(truth.film_to_pixel[k], film))
                        for k in range(len(truth.images) - 1)])
    ids_all = np.array([f"t{i}" for i in range(len(P))])
    parts = []
    for k in range(len(truth.images)):
        px = truth.project(k, P)
        ok = np.isfinite(px).all(1)
        parts.append(Observations(truth.images, ids_all[ok], np.full(ok.sum(), k),
                                  px[ok] + rng.normal(0, args.noise_px, (ok.sum(), 2)),
                                  np.tile(np.eye(2) * args.noise_px ** 2, (ok.sum(), 1, 1))))
    parts.append(measurements_to_observations(meas, truth.images))
    co = photo_coordinates(Observations.concatenate(parts), ios, camera)
    t0 = time.time()
    ros = [relative_orientation(co, k, k + 1) for k in range(len(truth.images) - 1)]
    so = orient_strip(co, ros, control)
    dt = time.time() - t0
    print(f"strip: levelling {so.levelling}, sigma0 {so.sigma0:.3f}, {so.extra['n_points']} points, "
          f"{so.extra['n_observations']} observations, {dt:.1f} s for all pairs and the strip")
    print(f"{'photo':<10}{'d_omega':>11}{'s_omega':>10}{'d_phi':>11}{'s_phi':>10}{'d_kappa':>11}{'s_kappa':>10}")
    for p, t in zip(so.photos, truth.photos):
        print(f"{p.image:<10}{p.omega_rad - t.omega_rad:>+11.2e}{p.sigma_omega_rad:>10.1e}"
              f"{p.phi_rad - t.phi_rad:>+11.2e}{p.sigma_phi_rad:>10.1e}"
              f"{p.kappa_rad - t.kappa_rad:>+11.2e}{p.sigma_kappa_rad:>10.1e}")
    for ro in ros:
        print(f"{ro.left}/{ro.right}: y-parallax RMS before {np.sqrt(np.mean(ro.y_parallax_before_um ** 2)):.1f} um, "
              f"after {ro.y_parallax_rms_um:.2f} um, sigma0 {ro.sigma0:.3f}, rejected {int((~ro.inlier).sum())}, "
              f"von Gruber - least squares {ro.von_gruber['difference_to_least_squares_rad']:.1e} rad")


if __name__ == "__main__":
    raise SystemExit(main())
