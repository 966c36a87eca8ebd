"""Tests of Hallert's radial intersection (pipeline.stages.radial) on exact simulated geometry.

The strip simulator (tests/helpers.py): cameras at different flying heights
(optionally tilted, then rectified analytically to the equivalent vertical photo)
over points at very different terrain heights.
"""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stages.radial import (TriangulationError, hallert_cofactors, intersect_pair,
                                    pair_covariance, pair_jacobian, triangulate_pair,
                                    pair_xy_batch)
from pipeline.types import VerticalPhotoCoordinates
from helpers import F_MM, empirical_cov, mc_compare, noise_sample, simulate_strip, with_xy


# ---------------------------------------------------------------- simulator


def model_truth(sim, pm):
    """True model coordinates of a pair model's points (frame: left nadir, x to the right one)."""
    g = sim["ground"]
    N0, N1 = g[f"nadir:{pm.left}"], g[f"nadir:{pm.right}"]
    B = np.linalg.norm(N1 - N0)
    u = (N1 - N0) / B
    nrm = np.array([-u[1], u[0]])
    rel = np.array([g[p] - N0 for p in pm.point_id])
    return pm.base * np.column_stack([rel @ u, rel @ nrm]) / B


# ---------------------------------------------------------------- tests
@pytest.mark.parametrize("tilt", [False, True])
def test_pair_exact_for_any_heights(tilt):
    """Points 0-400 m high under photos at 1700-2000 m (each photo its own height) are exact."""
    sim = simulate_strip(2, 150, seed=11, tilt=tilt, noise=False)
    pm = triangulate_pair(sim["vertical"], 0, 1, base=3.0)
    true = model_truth(sim, pm)
    assert len(pm.point_id) > 40
    assert np.max(np.abs(pm.xy - true)) < 1e-9 * pm.base
    assert np.all(np.isfinite(pm.cov_xy))
    # different flying heights: the y-parallax y' - y'' is not zero, the result still exact
    assert np.max(np.abs(pm.y_parallax_mm)) > 0.5


def test_radial_invariance_distortion_and_film_scale():
    """Any radial error dr(r) and a uniform film scale leave x, y unchanged (rel 1e-9)."""
    sim = simulate_strip(2, 150, seed=12, noise=False)
    v = sim["vertical"]
    ref = triangulate_pair(v, 0, 1)
    xy = v.xy_mm.copy()
    r = np.hypot(*xy.T)
    left = v.image_index == 0
    # left photo: a strong radial distortion; right photo: film shrinkage of 0.3 %
    dr = 1e-3 * (0.02 * r - 3e-4 * r ** 2 + 2e-6 * r ** 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        fac = np.where(r > 0, 1 + dr / r, 1.0)
    xy[left] *= fac[left, None]
    xy[~left] *= 0.997
    got = triangulate_pair(with_xy(v, xy), 0, 1)
    assert np.array_equal(got.point_id, ref.point_id)
    assert np.max(np.abs(got.xy - ref.xy)) <= 1e-9 * np.max(np.abs(ref.xy))


def test_general_form_reduces_to_parallax_equations():
    rng = np.random.default_rng(1)
    x1, y = rng.uniform(10, 100, 50), rng.uniform(-100, 100, 50)
    x2 = x1 - rng.uniform(60, 95, 50)
    x, yy, ok, reason = intersect_pair(x1, y, x2, y, base=2.0)
    assert ok.all() and (reason == "").all()
    np.testing.assert_allclose(x, 2.0 * x1 / (x1 - x2), rtol=1e-13)
    np.testing.assert_allclose(yy, 2.0 * y / (x1 - x2), rtol=1e-13)


def test_flags_instead_of_nan_or_inf():
    # on the base line between the nadir points, beyond it, at a nadir point, non-finite
    x, y, ok, reason = intersect_pair([40.0, 120.0, 0.0, 30.0, np.nan], [0.0, 0.1, 0.0, 50.0, 1.0],
                                      [-50.0, 30.0, -80.0, -60.0, 1.0], [0.0, 0.1, 5.0, 50.0, 1.0])
    assert ok.tolist() == [False, False, False, True, False]
    assert "base line" in reason[0] and "parallel" in reason[1] and "nadir" in reason[2]
    assert "non-finite" in reason[4]
    assert not np.isinf(x).any() and not np.isinf(y).any()
    assert np.isfinite(x[3]) and np.isnan(x[~ok]).all()


def test_jacobian_against_numerical_differentiation():
    rng = np.random.default_rng(2)
    n = 40
    x1, y1 = rng.uniform(5, 100, n), rng.choice([-1, 1], n) * rng.uniform(20, 100, n)
    x2, y2 = x1 - 90 + rng.uniform(-5, 5, n), y1 + rng.uniform(-3, 3, n)
    b = 1.7
    J = pair_jacobian(x1, y1, x2, y2, b)
    args = np.stack([np.full(n, b), x1, y1, x2, y2])
    h = 1e-6
    for k in range(5):
        ap, am = args.copy(), args.copy()
        ap[k] += h
        am[k] -= h
        fp = np.stack(intersect_pair(*ap[1:], base=ap[0, 0] if k == 0 else b)[:2], -1)
        fm = np.stack(intersect_pair(*am[1:], base=am[0, 0] if k == 0 else b)[:2], -1)
        np.testing.assert_allclose(J[:, :, k], (fp - fm) / (2 * h), rtol=1e-6, atol=1e-9)
    # Hallert's (9) and the corrected (10) where y' = y'' (b' = x' - x'', S = b / b');
    # the paper orders the terms db, dx', dx'', dy', dy''; J's columns are b, x', y', x'', y''
    bp = x1 - x2
    Sc = b / bp
    J = pair_jacobian(x1, y1, x2, y1, b)
    q = x1 / bp
    np.testing.assert_allclose(J[:, 0], np.column_stack(
        [q, -(q - 1) * Sc, x1 / y1 * (q - 1) * Sc, q * Sc, -x1 / y1 * (q - 1) * Sc]), rtol=1e-12)
    np.testing.assert_allclose(J[:, 1], np.column_stack(
        [y1 / bp, -y1 / bp * Sc, q * Sc, y1 / bp * Sc, -(q - 1) * Sc]), rtol=1e-12)


def test_triangulate_pair_jacobian_numeric():
    sim = simulate_strip(2, 60, seed=3, own_nadir_sigma_mm=0.002)
    v = sim["vertical"]
    pm = triangulate_pair(v, 0, 1)
    plan = pm.plan
    x0 = v.xy_mm.ravel()
    h = 1e-6
    Jn = np.zeros((2 * len(plan.ids), len(x0)))
    for k in range(len(x0)):
        xp, xm = x0.copy(), x0.copy()
        xp[k] += h
        xm[k] -= h
        Jn[:, k] = ((pair_xy_batch(xp.reshape(-1, 2), plan, 1.0)
                     - pair_xy_batch(xm.reshape(-1, 2), plan, 1.0)) / (2 * h)).ravel()
    Ja = pm.jacobian.toarray()[4:]
    assert np.max(np.abs(Jn - Ja)) < 1e-7 * np.max(np.abs(Ja))


def test_hallert_cofactors_by_monte_carlo_of_the_comparator():
    """(19)-(24): u, v of the point and of both nadir points measured independently (mu)."""
    rng = np.random.default_rng(4)
    bp, mu, S = 90.0, 0.004, 20000
    u = rng.uniform(-20, 110, 12)
    vv = rng.uniform(-100, 100, 12)
    # left photo: origin 1' at (0,0), 2' at (b', 0)
    e = rng.normal(0, mu, (S, 12, 5))           # du, dv of the point; du1, dv1; dv2
    dk = (e[..., 4] - e[..., 3]) / bp
    xl = u + e[..., 0] - e[..., 2] + (vv + e[..., 1]) * dk
    yl = vv + e[..., 1] - e[..., 3] - (u + e[..., 0]) * dk
    # right photo: origin 2'' measured at (0, 0), the direction through 1'' at (-b', 0):
    # d kappa = (dv2 - dv1) / b', x'' = u - du2 + v dk, y'' = v - dv2 - u dk
    ur = u - bp
    f = rng.normal(0, mu, (S, 12, 5))           # du, dv of the point; du2, dv2; dv1
    dkr = (f[..., 3] - f[..., 4]) / bp
    xr = ur + f[..., 0] - f[..., 2] + (vv + f[..., 1]) * dkr
    yr = vv + f[..., 1] - f[..., 3] - (ur + f[..., 0]) * dkr
    Q = hallert_cofactors(u, vv, ur, vv, bp)
    emp_l = empirical_cov(np.stack([xl, yl], -1)) / mu ** 2
    emp_r = empirical_cov(np.stack([xr, yr], -1)) / mu ** 2
    assert mc_compare(emp_l, Q[:, :2, :2]) < 0.05
    assert mc_compare(emp_r, Q[:, 2:, 2:]) < 0.05


def _aligned_pair(x1, y1, x2, y2, bp, mu):
    """VerticalPhotoCoordinates of one pair already in Hallert's frame, all rows sigma mu."""
    n = len(x1)
    ids = [f"q{i}" for i in range(n)]
    pid = ids + ["nadir:L", "nadir:R"] + ids + ["nadir:R", "nadir:L"]
    img = [0] * (n + 2) + [1] * (n + 2)
    xy = np.vstack([np.column_stack([x1, y1]), [[0, 0], [bp, 0]], np.column_stack([x2, y2]),
                    [[0, 0], [-bp, 0]]])
    cov = np.broadcast_to(mu ** 2 * np.eye(2), (len(pid), 2, 2)).copy()
    return VerticalPhotoCoordinates(("L", "R"), np.array(pid), np.array(img), xy, cov, F_MM,
                                    np.zeros((2, 2)))


def test_pair_covariance_with_mu_equals_rigorous_propagation():
    """Hallert's cofactors are what triangulate_pair propagates from independent rows."""
    rng = np.random.default_rng(5)
    n, bp, mu = 30, 88.0, 0.003
    x1, y1 = rng.uniform(10, 100, n), rng.uniform(-100, 100, n)
    x2, y2 = x1 - bp + rng.uniform(-4, 4, n), y1 + rng.uniform(-2, 2, n)
    v = _aligned_pair(x1, y1, x2, y2, bp, mu)
    pm = triangulate_pair(v, 0, 1, base=2.5)
    order = np.argsort([int(p[1:]) for p in pm.point_id[2:]])
    got = pm.cov_xy[2:][order]
    want = pair_covariance(x1, y1, x2, y2, 2.5, mu_mm=mu, image_base_mm=bp)
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * np.abs(want).max())
    # the same through per-point image covariances
    Q = mu ** 2 * hallert_cofactors(x1, y1, x2, y2, bp)
    np.testing.assert_allclose(pair_covariance(x1, y1, x2, y2, 2.5, image_cov_mm2=Q), want, rtol=1e-12)


def test_pair_monte_carlo_over_a_grid():
    """Empirical covariance of x, y (4000 samples, one batch) agrees with the propagated one."""
    sim = simulate_strip(2, 60, seed=6, grid=True, own_nadir_sigma_mm=0.002, tilt=True)
    v = sim["vertical"]
    pm = triangulate_pair(v, 0, 1)
    assert len(pm.point_id) >= 20
    rng = np.random.default_rng(7)
    batch = v.xy_mm[None] + noise_sample(rng, v.cov_mm2, 4000)
    xy = pair_xy_batch(batch, pm.plan, pm.base)
    err = mc_compare(empirical_cov(xy), pm.cov_xy[2:])
    print(f"pair Monte Carlo: max relative element difference {err:.3f} over {len(pm.point_id) - 2} points")
    assert err < 0.10


def test_missing_nadir_transfer_is_a_clear_error():
    sim = simulate_strip(2, 40, seed=8)
    v = sim["vertical"]
    m = ~((v.point_id == "nadir:001") & (v.image_index == 0))
    v2 = VerticalPhotoCoordinates(v.images, v.point_id[m], v.image_index[m], v.xy_mm[m],
                                  v.cov_mm2[m], v.focal_mm, v.nadir_px)
    with pytest.raises(TriangulationError, match=r"nadir:001.*not transferred into '000'"):
        triangulate_pair(v2, 0, 1)
