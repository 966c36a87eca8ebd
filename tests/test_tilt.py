"""Stage 4: photo coordinates and the tilt correction, against known truth.

Uses the analytic strips of ``test_parallax`` (cameras of known rotation over a
height field). The central claim: after the correction the radial directions
from each nadir point to the control and check points agree with the true ground
azimuths within what the image precision (and the reported tilt precision)
predicts, for tilted photos; without the correction they do not.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.geometry import rot_z, rotation_matrix
from pipeline.stages.parallax import orient_strip, relative_orientation
from pipeline.stages.photo import photo_coordinates
from pipeline.stages.tilt import correct_tilts

from helpers import PIXEL_UM, SimStrip, true_photos


def true_vertical(sim, k, P, kappa):
    """Truth: coordinates of ground points P on the vertical photo at C_k with azimuth kappa."""
    q = (np.asarray(P) - sim.photos[k][3]) @ rot_z(kappa)
    return -sim.camera.focal_mm * q[:, :2] / q[:, 2:3]


def test_photo_coordinates_are_the_ideal_coordinates():
    sim = SimStrip(n_photos=2, n_per_pair=200, noise_px=0.0, ctrl_noise_px=0.0, seed=21)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    for k in range(2):
        m = pc.image_index == k
        P = np.array([sim.points[i] for i in pc.point_id[m]])
        np.testing.assert_allclose(pc.xy_mm[m], sim.ideal(k, P), atol=1e-9)
    # 0.09 px at 20 um is 1.8 um: the covariance carries the pixel size
    sd_um = 1e3 * np.sqrt(pc.cov_mm2[:, 0, 0])
    assert np.allclose(sd_um, 0.09 * PIXEL_UM, rtol=2e-3)


def test_photo_coordinates_name_the_missing_interior_orientation():
    sim = SimStrip(n_photos=2, n_per_pair=50, seed=22)
    with pytest.raises(ValueError, match="002.tif"):
        photo_coordinates(sim.obs, sim.ios[:1], sim.camera)


def test_correction_with_true_tilts_gives_the_true_vertical_photo():
    sim = SimStrip(n_photos=3, n_per_pair=300, tilt_deg=3.0, relief_m=200.0, noise_px=0.0,
                   ctrl_noise_px=0.0, seed=23)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    photos = true_photos(sim)
    v = correct_tilts(pc, photos, sim.camera)
    for k, p in enumerate(photos):
        m = (v.image_index == k) & ~np.char.startswith(v.point_id.astype(str), "nadir:")
        P = np.array([sim.points[i] for i in v.point_id[m]])
        np.testing.assert_allclose(v.xy_mm[m], true_vertical(sim, k, P, p.kappa_rad), atol=1e-9)
        # the nadir point in the scan is the image of the plumb line through the centre
        C = sim.photos[k][3]
        ideal = sim.ideal(k, (C - [0, 0, 1000.0])[None])
        px = sim.ios[k].mm_to_px(sim.camera.distort_mm(ideal + sim.camera.principal_point_mm))
        np.testing.assert_allclose(v.nadir_px[k], px[0], atol=1e-6)
        # own nadir at the origin; the neighbours' nadirs exactly on the radial line of the base
        own = v.xy_mm[(v.image_index == k) & (v.point_id == f"nadir:{p.image}")]
        np.testing.assert_allclose(own, [[0.0, 0.0]])
        for j in (k - 1, k + 1):
            if not 0 <= j < len(photos):
                continue
            row = (v.image_index == k) & (v.point_id == f"nadir:{photos[j].image}")
            assert row.sum() == 1
            xy = v.xy_mm[row][0]
            d = sim.photos[j][3] - C
            az_true = np.arctan2(d[1], d[0]) - p.kappa_rad
            assert abs(np.angle(np.exp(1j * (np.arctan2(xy[1], xy[0]) - az_true)))) < 1e-7
            # and near where the plumb line meets the terrain (within the relief's effect)
            Z = [sim.points[i][2] for i in sim.points]
            N = np.array([[sim.photos[j][3][0], sim.photos[j][3][1], np.median(Z)]])
            assert np.linalg.norm(xy - true_vertical(sim, k, N, p.kappa_rad)[0]) < 15.0


def test_propagated_covariance_matches_monte_carlo():
    sim = SimStrip(n_photos=2, n_per_pair=50, tilt_deg=3.0, seed=24)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    photos = true_photos(sim, sigma_rad=2e-4)
    v = correct_tilts(pc, photos, sim.camera, include_orientation_uncertainty=True)
    rng = np.random.default_rng(0)
    f = sim.camera.focal_mm
    for i in (int(np.argmax(np.hypot(*pc.xy_mm.T))), int(np.argmin(np.hypot(*pc.xy_mm.T)))):
        k = pc.image_index[i]
        p = photos[k]
        n = 10000
        # independent re-computation of the vertical photo for perturbed inputs
        xy = pc.xy_mm[i] + rng.multivariate_normal(np.zeros(2), pc.cov_mm2[i], n)
        w = p.omega_rad + 2e-4 * rng.normal(size=n)
        ph = p.phi_rad + 2e-4 * rng.normal(size=n)
        out = np.empty((n, 2))
        for j in range(n):
            R = rotation_matrix(w[j], ph[j], p.kappa_rad)
            q = rot_z(p.kappa_rad).T @ R @ np.array([xy[j, 0], xy[j, 1], -f])
            out[j] = -f * q[:2] / q[2]
        emp = np.cov(out.T)
        np.testing.assert_allclose(out.mean(0), v.xy_mm[i], atol=3 * np.sqrt(np.max(np.diag(emp)) / n) + 1e-9)
        np.testing.assert_allclose(v.cov_mm2[i], emp, rtol=0.05, atol=0.05 * np.sqrt(emp[0, 0] * emp[1, 1]))


def _directions(sim, v, photos):
    """Normalised errors of the radial directions to the control/check points, per photo."""
    z_all, err_all = [], []
    for k, p in enumerate(photos):
        m = (v.image_index == k) & np.char.startswith(v.point_id.astype(str), "G")
        P = np.array([sim.points[i] for i in v.point_id[m]])
        d = P - sim.photos[k][3]
        az_true = np.arctan2(d[:, 1], d[:, 0]) - p.kappa_rad
        xy = v.xy_mm[m]
        err = np.angle(np.exp(1j * (np.arctan2(xy[:, 1], xy[:, 0]) - az_true)))
        g = np.column_stack([-xy[:, 1], xy[:, 0]]) / np.sum(xy ** 2, 1)[:, None]
        sd = np.sqrt(np.einsum("ni,nij,nj->n", g, v.cov_mm2[m], g))
        z_all.append(err / sd)
        err_all.append(err)
    return np.concatenate(z_all), np.concatenate(err_all)


def test_radial_directions_of_tilted_photos_agree_with_truth_after_correction(tmp_path):
    sim = SimStrip(n_photos=4, tilt_deg=2.0, relief_m=150.0, seed=25)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    ros = [relative_orientation(pc, k, k + 1) for k in range(3)]
    so = orient_strip(pc, ros, sim.control)
    # one direction on its own carries the photo's tilt error: test it with the marginal
    v = correct_tilts(pc, so.photos, sim.camera, include_orientation_uncertainty=True,
                      debug_dir=tmp_path)
    z, err = _directions(sim, v, so.photos)
    assert len(z) >= 16
    # within what the precision predicts: chi-square-like RMS and no outlier
    assert np.sqrt(np.mean(z ** 2)) < 1.6, z
    assert np.max(np.abs(z)) < 4.0, z
    # with the true tilts, only the image noise is left (0.1 px over ~50-150 mm)
    zt, errt = _directions(sim, correct_tilts(pc, true_photos(sim), sim.camera,
                                              include_orientation_uncertainty=False), true_photos(sim))
    assert np.sqrt(np.mean(zt ** 2)) < 1.6 and np.max(np.abs(zt)) < 4.0, zt
    # the test can fail: the uncorrected (tilted) coordinates are far off
    raw = type(v)(v.images, pc.point_id, pc.image_index, pc.xy_mm, pc.cov_mm2, v.focal_mm, v.nadir_px)
    zr, errr = _directions(sim, raw, true_photos(sim))
    assert np.max(np.abs(errr)) > 30 * np.max(np.abs(err))
    assert len(list(tmp_path.glob("tilt_*.png"))) == 4


def test_rendered_nominal_radial_directions_after_correction(render):
    """On the renderer's nominal strip: the corrected directions from each nadir point to
    every measured control and check point agree with the true ground azimuths within the
    propagated precision (0.1 px measurements and the reported phi/omega errors)."""
    from helpers import orient_rendered

    truth, coords, ros, so, camera = orient_rendered(render("nominal"))
    v = correct_tilts(coords, so.photos, camera, include_orientation_uncertainty=True)
    z_all, n = [], 0
    for k, p in enumerate(so.photos):
        m = (v.image_index == k) & np.isin(v.point_id, list(truth.points))
        P = np.array([[truth.points[i][c] for c in "XYZ"] for i in v.point_id[m]])
        d = P - truth.photos[k].center_m
        az_true = np.arctan2(d[:, 1], d[:, 0]) - p.kappa_rad
        xy = v.xy_mm[m]
        err = np.angle(np.exp(1j * (np.arctan2(xy[:, 1], xy[:, 0]) - az_true)))
        g = np.column_stack([-xy[:, 1], xy[:, 0]]) / np.sum(xy ** 2, 1)[:, None]
        z_all.append(err / np.sqrt(np.einsum("ni,nij,nj->n", g, v.cov_mm2[m], g)))
        n += int(m.sum())
        # the nadir of each neighbour lies on the radial line towards its true centre
        for j in (k - 1, k + 1):
            if 0 <= j < len(so.photos):
                xy_n = v.xy_mm[(v.image_index == k) & (v.point_id == f"nadir:{truth.images[j]}")][0]
                dc = truth.photos[j].center_m - truth.photos[k].center_m
                e = np.angle(np.exp(1j * (np.arctan2(xy_n[1], xy_n[0]) - np.arctan2(dc[1], dc[0])
                                          + p.kappa_rad)))
                assert abs(e) < 5e-4, (k, j, e)
    z = np.concatenate(z_all)
    assert n >= 20
    assert np.sqrt(np.mean(z ** 2)) < 1.6 and np.max(np.abs(z)) < 4.0, z
