"""Stage 3: y-parallax, relative orientation and the strip's tilts, against known truth.

The strips here are simulated analytically (cameras of known rotation over a height
field, points projected with the certificate's distortion and a per-scan interior
orientation, Gaussian noise added), so every figure is compared with the true
geometry, never with the code's own earlier output. The rendered strips of the
renderer are used in the ``test_rendered_*`` tests below.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry import rot_z, rotation_angles, rotation_matrix
from pipeline.stages.parallax import (orient_strip, relative_orientation, y_parallax_mm)
from pipeline.stages.photo import photo_coordinates
from pipeline.types import ControlPoint
from helpers import PIXEL_UM, SimStrip, orient_rendered, truth_rotation, truth_strip


def rotation_error_rad(R_est, R_true):
    dR = R_est.T @ R_true
    return float(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1.0, 1.0)))


def relative_truth(sim, k):
    return sim.rotation(k).T @ sim.rotation(k + 1)


def small_angles(R):
    """(rx, ry, rz) of a small rotation, rad."""
    return np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]]) / 2


@pytest.fixture(scope="module")
def nominal():
    sim = SimStrip(seed=1)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(len(sim.photos) - 1)]
    return sim, coords, ros


# ---------------------------------------------------------------- the y-parallax itself
def test_y_parallax_gradient_matches_numerical_differentiation():
    rng = np.random.default_rng(3)
    xl, xr = rng.uniform(-100, 100, (20, 2)), rng.uniform(-100, 100, (20, 2))
    R = rotation_matrix(0.02, -0.03, 0.05)
    b = np.array([0.99, 0.05, -0.03])
    _, G = y_parallax_mm(xl, xr, R, b, 153.0, grad=True)
    h = 1e-5
    for j in range(4):
        d = np.zeros((20, 4))
        d[:, j] = h
        num = (y_parallax_mm(xl + d[:, :2], xr + d[:, 2:], R, b, 153.0)
               - y_parallax_mm(xl - d[:, :2], xr - d[:, 2:], R, b, 153.0)) / (2 * h)
        np.testing.assert_allclose(G[:, j], num, rtol=1e-6, atol=1e-9)


def test_y_parallax_vanishes_exactly_on_coplanar_rays_and_only_there():
    sim = SimStrip(n_photos=2, n_per_pair=300, noise_px=0.0, seed=4)
    P = np.array([sim.points[k] for k in sim.points if k.startswith("t")])
    xl, xr = sim.ideal(0, P), sim.ideal(1, P)
    R = relative_truth(sim, 0)
    b = sim.rotation(0).T @ (sim.photos[1][3] - sim.photos[0][3])
    assert np.max(np.abs(y_parallax_mm(xl, xr, R, b, 153.0))) < 1e-10
    # a wrong rotation of 1e-4 rad about the base leaves ~ f * 1e-4 = 15 um of y-parallax
    Rw = R @ rotation_matrix(1e-4, 0, 0)
    assert np.sqrt(np.mean(y_parallax_mm(xl, xr, Rw, b, 153.0) ** 2)) > 10e-3


# ---------------------------------------------------------------- one pair
def test_relative_orientation_is_exact_without_noise():
    sim = SimStrip(n_photos=2, n_per_pair=400, noise_px=0.0, ctrl_noise_px=0.0, tilt_deg=3.0, seed=5)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ro = relative_orientation(coords, 0, 1)
    assert rotation_error_rad(ro.rotation, relative_truth(sim, 0)) < 1e-9
    b_true = sim.rotation(0).T @ (sim.photos[1][3] - sim.photos[0][3])
    np.testing.assert_allclose(ro.base_unit, b_true / np.linalg.norm(b_true), atol=1e-9)
    assert ro.y_parallax_rms_um < 1e-6
    # the iterated six-point von Gruber solution is exact on exact data, too
    assert ro.von_gruber["difference_to_least_squares_rad"] < 1e-8


def test_nominal_pairs_relative_rotation_and_precision(nominal):
    sim, coords, ros = nominal
    sigma_mm = 0.09 * PIXEL_UM * 1e-3
    for k, ro in enumerate(ros):
        dR = ro.rotation.T @ relative_truth(sim, k)
        err = small_angles(dR)
        assert np.linalg.norm(err) < 5e-5, (k, err)
        # the rotation error is consistent with the reported standard errors
        sd = np.sqrt(np.diag(ro.covariance))[2:]
        assert np.all(np.abs(err) < 3.5 * sd + 1e-7), (k, err, sd)
        # the residual y-parallax is what two points measured at sigma_mm each predict
        assert 0.9 < ro.sigma0 < 1.1
        expected_um = 1e3 * np.sqrt(2) * sigma_mm
        assert abs(ro.y_parallax_rms_um / expected_um - 1) < 0.1, ro.y_parallax_rms_um
        # before the orientation the y-parallax is far larger (tilts of ~1 degree)
        assert np.sqrt(np.mean(ro.y_parallax_before_um ** 2)) > 50 * ro.y_parallax_rms_um
        assert ro.parameters == ("by", "bz", "omega", "phi", "kappa")
        assert ro.covariance.shape == (5, 5) and len(ro.values) == 5
        # the von Gruber cross-check agrees to what six points can give
        assert ro.von_gruber["difference_to_least_squares_rad"] < 5e-4
        assert len(ro.von_gruber["point_id"]) == 6


def test_relative_orientation_standard_errors_by_monte_carlo():
    """The reported standard errors match the scatter over independent noise draws."""
    errs, sds = [], []
    for seed in range(12):
        sim = SimStrip(n_photos=2, n_per_pair=600, seed=100 + seed)
        coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
        ro = relative_orientation(coords, 0, 1)
        errs.append(small_angles(ro.rotation.T @ relative_truth(sim, 0)))
        sds.append(np.sqrt(np.diag(ro.covariance))[2:])
    z = np.array(errs) / np.array(sds)
    # chi-square of 36 normalised errors: 36 +- 8.5; a wrong scale of 1.5 would give 81
    assert 15 < float(np.sum(z ** 2)) < 62, z


def test_blunders_are_removed_and_reported():
    sim = SimStrip(n_photos=2, n_per_pair=1500, blunder_frac=0.03, seed=7)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ro = relative_orientation(coords, 0, 1)
    bad_ids = set(sim.obs.point_id[sim.blunder])
    is_bad = np.isin(ro.point_id, list(bad_ids))
    # blunders that show as y-parallax (>= 4 sigma of it) are found; few good points are lost
    big = is_bad & (np.abs(ro.y_parallax_after_um) > 4 * 1e3 * np.sqrt(2) * 0.09 * PIXEL_UM * 1e-3)
    assert np.all(~ro.inlier[big])
    assert np.count_nonzero(~ro.inlier & ~is_bad) <= 3
    assert rotation_error_rad(ro.rotation, relative_truth(sim, 0)) < 5e-5
    assert 0.9 < ro.sigma0 < 1.1


def test_pair_with_too_few_points_raises_naming_the_pair():
    sim = SimStrip(n_photos=2, n_per_pair=5, seed=8)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    with pytest.raises(ValueError, match="001.tif / 002.tif"):
        relative_orientation(coords, 0, 1)


def test_debug_images_are_written(tmp_path):
    sim = SimStrip(n_photos=2, n_per_pair=300, seed=9)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    relative_orientation(coords, 0, 1, debug_dir=tmp_path)
    assert (tmp_path / "parallax_001_002.png").stat().st_size > 1000
    assert (tmp_path / "residuals_001_002.png").stat().st_size > 500


# ---------------------------------------------------------------- the strip
def _check_strip(sim, so, tol_rad, n_sigma=3.0):
    for k, p in enumerate(so.photos):
        w, ph, kap, _ = sim.photos[k]
        dw, dp = p.omega_rad - w, p.phi_rad - ph
        assert abs(dw) < tol_rad and abs(dp) < tol_rad, (p.image, dw, dp)
        assert abs(dw) < n_sigma * p.sigma_omega_rad, (p.image, dw, p.sigma_omega_rad)
        assert abs(dp) < n_sigma * p.sigma_phi_rad, (p.image, dp, p.sigma_phi_rad)
        assert abs(p.kappa_rad - kap) < max(tol_rad, n_sigma * p.sigma_kappa_rad)


def test_nominal_strip_tilts_with_height_control(nominal, tmp_path):
    sim, coords, ros = nominal
    so = orient_strip(coords, ros, sim.control, debug_dir=tmp_path)
    assert so.levelling == "control"
    assert all(p.levelling == "control" for p in so.photos)
    assert any("3D similarity" in n for n in so.notes)
    _check_strip(sim, so, 3e-4)
    assert 0.9 < so.sigma0 < 1.1
    # centres in ground metres
    C_true = np.array([p[3] for p in sim.photos])
    assert np.max(np.abs(so.centers - C_true)) < 1.0
    assert (tmp_path / "strip_model.png").is_file()


def test_hard_strip_three_degree_tilts_strong_relief():
    sim = SimStrip(n_photos=4, tilt_deg=3.0, relief_m=250.0, seed=11)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(3)]
    for k, ro in enumerate(ros):
        assert rotation_error_rad(ro.rotation, relative_truth(sim, k)) < 5e-5
    so = orient_strip(coords, ros, sim.control)
    _check_strip(sim, so, 4e-4)


def test_terrain_plane_levelling_without_height_control():
    sim = SimStrip(n_photos=4, relief_m=4.0, with_z=False, seed=12)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(3)]
    so = orient_strip(coords, ros, sim.control)
    assert so.levelling == "terrain-plane"
    assert any("best-fitting plane of the terrain" in n for n in so.notes)
    assert any("relative to the strip's first photo" in n for n in so.notes)
    # kappa is relative to the first photo: compare in that azimuth
    Raz = rot_z(-sim.photos[0][2])
    for k, p in enumerate(so.photos):
        w, ph, kap = rotation_angles(Raz @ sim.rotation(k))
        assert abs(p.omega_rad - w) < 1e-3 and abs(p.phi_rad - ph) < 1e-3, (k, p.omega_rad - w, p.phi_rad - ph)
        assert abs(p.kappa_rad - kap) < 1e-3
    assert so.photos[0].kappa_rad == pytest.approx(0.0, abs=1e-12)


@pytest.mark.parametrize("kappa0_deg", [90.0, 180.0])
def test_strip_flown_across_or_against_the_camera_axes(kappa0_deg):
    # the camera turned by 90 or 180 degrees to the flight: the base is along y or -x
    sim = SimStrip(n_photos=3, n_per_pair=800, kappa0_deg=kappa0_deg, seed=13)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(2)]
    for k, ro in enumerate(ros):
        assert rotation_error_rad(ro.rotation, relative_truth(sim, k)) < 5e-5
    so = orient_strip(coords, ros, sim.control)
    for k, p in enumerate(so.photos):
        assert rotation_error_rad(p.rotation(), sim.rotation(k)) < 3e-4


def test_two_photo_strip_and_collinear_control():
    sim = SimStrip(n_photos=2, n_per_pair=800, seed=3)
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, 0, 1)]
    so = orient_strip(coords, ros, sim.control)
    assert so.levelling == "control"
    _check_strip(sim, so, 3e-4)
    # three control points on one line (tie points along the strip's axis used as control)
    tie = [i for i in sim.points if i.startswith("t")]
    P = np.array([sim.points[i] for i in tie])
    line = np.argsort(np.abs(P[:, 1] - np.median(P[:, 1])))[:200]
    pick = [tie[j] for j in line[np.argsort(P[line, 0])][[0, 100, 199]]]
    ctrl = [ControlPoint(i, *sim.points[i], "control") for i in pick]
    so = orient_strip(coords, ros, ctrl)
    assert so.levelling == "terrain-plane"
    assert any("nearly on a line" in n for n in so.notes)


def test_control_precision_enters_the_standard_errors():
    # control coordinates off by 0.5 m (a map-derived control): with their sigma given,
    # the errors of phi/omega stay within 3 reported sigmas; held as exact, the notes say
    # they disagree with the images
    sim = SimStrip(n_photos=3, n_per_pair=800, seed=41)
    rng = np.random.default_rng(1)
    ctrl = [ControlPoint(c.id, c.X_m + rng.normal(0, .5), c.Y_m + rng.normal(0, .5),
                         c.Z_m + rng.normal(0, .5), c.role) for c in sim.control]
    coords = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(2)]
    so = orient_strip(coords, ros, ctrl, control_sigma_m=0.5)
    _check_strip(sim, so, 3e-3)
    so0 = orient_strip(coords, ros, ctrl, control_sigma_m=0.0)
    assert any("disagree with the images" in n for n in so0.notes)
    assert so0.photos[0].sigma_omega_rad < so.photos[0].sigma_omega_rad / 3


def test_strip_rejects_mismatched_relative_orientations(nominal):
    sim, coords, ros = nominal
    with pytest.raises(ValueError, match="relative orientation"):
        orient_strip(coords, ros[::-1], sim.control)


# ================================================================ rendered strips (renderer's truth)


@pytest.fixture(scope="module")
def rendered_nominal(render):
    return orient_rendered(render("nominal"), n_grid=70)


def test_rendered_nominal_strip(rendered_nominal):
    truth, coords, ros, so, _ = rendered_nominal
    px_mm = float(np.sqrt(abs(np.linalg.det(truth.pixel_to_film[0][:2, :2]))))
    for k, ro in enumerate(ros):
        err = rotation_error_rad(ro.rotation, truth_rotation(truth, k).T @ truth_rotation(truth, k + 1))
        assert err < 5e-5, (k, err)
        assert len(ro.point_id) > 2000
        # residual y-parallax as the tie points' precision predicts (two points of 0.09 px)
        assert abs(ro.y_parallax_rms_um / (1e3 * np.sqrt(2) * 0.09 * px_mm) - 1) < 0.1
        assert 0.9 < ro.sigma0 < 1.1
    assert so.levelling == "control"
    for k, p in enumerate(so.photos):
        t = truth.photos[k]
        for est, true, sd in ((p.omega_rad, t.omega_rad, p.sigma_omega_rad),
                              (p.phi_rad, t.phi_rad, p.sigma_phi_rad)):
            assert abs(est - true) < 3e-4, (p.image, est - true)
            assert abs(est - true) < 3 * sd, (p.image, est - true, sd)
        assert abs(p.kappa_rad - t.kappa_rad) < 3 * p.sigma_kappa_rad + 1e-6


def test_rendered_hard_strip(render):
    truth, coords, ros, so, _ = orient_rendered(render("hard"))
    assert max(max(abs(p.omega_rad), abs(p.phi_rad)) for p in truth.photos) > 0.03
    for k, p in enumerate(so.photos):
        t = truth.photos[k]
        assert abs(p.omega_rad - t.omega_rad) < 4e-4 and abs(p.phi_rad - t.phi_rad) < 4e-4, \
            (p.image, p.omega_rad - t.omega_rad, p.phi_rad - t.phi_rad)


def test_rendered_flat_strip_terrain_plane_levelling(render, tmp_path):
    # a small, nearly flat rendered strip; its heights are withheld from the pipeline
    case = render("nominal", n_photos=3, scan_size_px=500, relief_m=3.0, n_control=4, n_check=2)
    truth, obs, ios, camera, control = truth_strip(case, n_grid=50)
    control = [ControlPoint(c.id, c.X_m, c.Y_m, None, c.role) for c in control]
    coords = photo_coordinates(obs, ios, camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(2)]
    so = orient_strip(coords, ros, control)
    assert so.levelling == "terrain-plane"
    assert any("best-fitting plane of the terrain" in n for n in so.notes)
    Raz = rot_z(-truth.photos[0].kappa_rad)
    for k, p in enumerate(so.photos):
        w, ph, _ = rotation_angles(Raz @ truth_rotation(truth, k))
        assert abs(p.omega_rad - w) < 1e-3 and abs(p.phi_rad - ph) < 1e-3, (k, p.omega_rad - w, p.phi_rad - ph)


def test_strip_bundle_standard_errors_by_monte_carlo():
    """40 noisy copies of a 3-photo strip (fresh image and control noise), each
    oriented and levelled on its control: the scatter of every photo's omega, phi and
    kappa agrees with the standard errors the bundle (through the least-squares
    engine) reports."""
    from pipeline.types import Observations

    sim = SimStrip(n_photos=3, n_per_pair=150, noise_px=0.09, ctrl_noise_px=0.1, seed=7)
    rng = np.random.default_rng(3)
    sig = np.sqrt(sim.obs.cov_px[:, 0, 0])
    est, rep = [], []
    for _ in range(40):
        px = sim.px_true + rng.normal(size=sim.px_true.shape) * sig[:, None]
        obs = Observations(sim.obs.images, sim.obs.point_id, sim.obs.image_index, px, sim.obs.cov_px)
        ctrl = [ControlPoint(c.id, c.X_m + rng.normal(0, 0.05), c.Y_m + rng.normal(0, 0.05),
                             None if c.Z_m is None else c.Z_m + rng.normal(0, 0.05), c.role)
                for c in sim.control]
        coords = photo_coordinates(obs, sim.ios, sim.camera)
        so = orient_strip(coords, [relative_orientation(coords, k, k + 1) for k in range(2)], ctrl)
        assert so.levelling == "control"
        est.append([[p.omega_rad, p.phi_rad, p.kappa_rad] for p in so.photos])
        rep.append([[p.sigma_omega_rad, p.sigma_phi_rad, p.sigma_kappa_rad] for p in so.photos])
    ratio = np.std(est, axis=0, ddof=1) / np.mean(rep, axis=0)
    print(f"\nbundle Monte Carlo: empirical / reported standard errors {ratio.min():.2f} .. {ratio.max():.2f}")
    assert np.all((ratio > 0.65) & (ratio < 1.45)), ratio
