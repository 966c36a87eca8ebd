"""Tests of the datum of stage 5 (pipeline.stages.datum): strips without ground
control in the local datum, one control point, the free-network standard errors."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stages.adjustment import triangulate
from pipeline.stages.datum import free_network_blocks, similarity_basis, vertical_blocks
from pipeline.stages.radial import TriangulationError
from helpers import noise_sample, simulate_strip, strip_control, with_xy

F_MM = 153.0


def _similarity_residuals(xy, truth):
    """``truth - S(xy)`` after the least-squares 2D similarity ``S``; and its scale."""
    a = xy[:, 0] + 1j * xy[:, 1]
    b = truth[:, 0] + 1j * truth[:, 1]
    am, bm = a.mean(), b.mean()
    z = np.vdot(a - am, b - bm) / np.vdot(a - am, a - am)
    r = z * (a - am) + bm - b
    return np.column_stack([r.real, r.imag]), abs(z)


@pytest.mark.parametrize("method", ["sequential", "network"])
def test_without_control_the_standard_errors_predict_the_shape_errors(method):
    """Monte Carlo: 40 noisy copies of a tilted 5-photo strip, adjusted without any
    control; after a similarity onto the truth the RMS difference agrees with the
    RMS of the reported standard errors (free network) within 25 %."""
    sim = simulate_strip(n_photos=5, n_points=150, seed=3, tilt=True, noise=False)
    v = sim["vertical"]
    rng = np.random.default_rng(1)
    r2, s2 = [], []
    for _ in range(40):
        e = noise_sample(rng, v.cov_mm2, 1)[0]
        adj = triangulate(with_xy(v, sim["truth_xy_mm"] + e), [], method=method, flying_height_m=1850.0)
        assert adj.relative and adj.datum.startswith("local: nadir point of 000 at the origin")
        truth = np.array([sim["ground"][p] for p in adj.point_id])
        res, k = _similarity_residuals(adj.XY_m, truth)
        r2.append(np.mean((res ** 2).sum(axis=1)))
        s2.append(np.mean(np.einsum("nii->n", adj.cov_XY_m2)) * k ** 2)
    ratio = np.sqrt(np.mean(s2) / np.mean(r2))
    print(f"\n{method}: RMS shape error {np.sqrt(np.mean(r2)):.3f} m, predicted {np.sqrt(np.mean(s2)):.3f} m "
          f"(ratio {ratio:.2f})")
    assert 0.8 < ratio < 1.25


@pytest.mark.parametrize("method", ["sequential", "network"])
def test_local_datum_is_the_documented_one(method):
    """First nadir point at the origin, the second on +X at H b' / f; check points
    kept as points but not compared; status relative."""
    sim = simulate_strip(n_photos=4, n_points=150, seed=5, tilt=False)
    v = sim["vertical"]
    ctrl = strip_control(sim, v, 0, 6)              # six check points, no control
    adj = triangulate(v, ctrl, method=method, flying_height_m=1500.0)
    assert adj.relative and "flying height 1500 m" in adj.datum
    row = (v.point_id == "nadir:001") & (v.image_index == 0)
    row2 = (v.point_id == "nadir:000") & (v.image_index == 1)
    b_mm = 0.5 * (np.hypot(*v.xy_mm[row][0]) + np.hypot(*v.xy_mm[row2][0]))
    np.testing.assert_allclose(adj.stations_XY_m[0], [0.0, 0.0], atol=1e-9)
    np.testing.assert_allclose(adj.stations_XY_m[1], [1500.0 * b_mm / v.focal_mm, 0.0], atol=1e-6)
    assert len(adj.check_id) == 0 and len(adj.control_id) == 0
    assert (adj.kind == "check").sum() == 6
    unit = triangulate(v, ctrl, method=method)
    assert "unit base" in unit.datum
    np.testing.assert_allclose(unit.stations_XY_m[1], [1.0, 0.0], atol=1e-9)


@pytest.mark.parametrize("method", ["sequential", "network"])
def test_one_control_point_fixes_the_position(method):
    sim = simulate_strip(n_photos=4, n_points=150, seed=6, tilt=False)
    v = sim["vertical"]
    ctrl = strip_control(sim, v, 1, 0, start=50)
    adj = triangulate(v, ctrl, method=method, flying_height_m=1850.0)
    assert adj.relative and f"control point {ctrl[0].id} is at its given X, Y" in adj.datum
    j = list(adj.point_id).index(ctrl[0].id)
    np.testing.assert_allclose(adj.XY_m[j], [ctrl[0].X_m, ctrl[0].Y_m], atol=1e-9)
    assert list(adj.control_id) == [ctrl[0].id] and np.all(adj.control_residual_m == 0.0)


def test_a_network_given_ground_initial_values_needs_two_control_points():
    from pipeline.stages.network import adjust_network

    sim = simulate_strip(n_photos=4, n_points=150, seed=6, tilt=False)
    v = sim["vertical"]
    ctrl = strip_control(sim, v, 4, 0)
    seq = triangulate(v, ctrl, method="sequential")
    with pytest.raises(TriangulationError, match="fewer than two ground control"):
        adjust_network(v, ctrl[:1], initial=seq)
    with pytest.raises(TriangulationError, match="flying height must be a positive"):
        triangulate(v, ctrl[:1], flying_height_m=-3.0)


def test_free_network_blocks_are_the_S_transformation():
    rng = np.random.default_rng(0)
    P = 30
    xy = rng.uniform(-100, 100, (P, 2))
    L = rng.normal(size=(2 * P, 2 * P))
    C = L @ L.T
    G = similarity_basis(xy)
    S = np.eye(2 * P) - G @ np.linalg.solve(G.T @ G, G.T)
    ref = S @ C @ S.T
    blocks = np.stack([C[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(P)])
    got = free_network_blocks(xy, blocks, C @ G)
    np.testing.assert_allclose(got, np.stack([ref[2 * i:2 * i + 2, 2 * i:2 * i + 2] for i in range(P)]),
                               rtol=1e-9, atol=1e-9 * np.abs(ref).max())


def test_vertical_blocks_predict_the_oblique_projection():
    """Sampled errors of the vertical, the oblique projection they give and a
    similarity fit: the residual covariance is the one predicted."""
    rng = np.random.default_rng(2)
    P = 40
    xy = rng.uniform(-1000, 1000, (P, 2))
    dz = 0.03 * xy[:, 0] + rng.normal(0, 40, P)      # a sloped terrain with relief
    dz -= dz.mean()
    V = np.diag([0.015, 0.01]) ** 2
    e = rng.multivariate_normal([0, 0], V, 4000)
    moved = xy[None] + dz[None, :, None] * np.stack([e[:, 1], -e[:, 0]], -1)[:, None, :]
    res = np.stack([_similarity_residuals(m, xy)[0] for m in moved])
    emp = np.einsum("sni,snj->nij", res, res) / len(res)
    pred = vertical_blocks(xy, dz, V)
    assert np.max(np.abs(emp - pred)) < 0.1 * np.max(np.einsum("nii->n", pred))
