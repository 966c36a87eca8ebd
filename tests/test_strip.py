"""Tests of strip formation and the ground transformation (pipeline.stages.strip)."""

from __future__ import annotations

import numpy as np
import pytest

from pipeline.stages.radial import TriangulationError, triangulate_pair
from pipeline.geometry import fit_transform, transform_derivatives, transform_design
from pipeline.stages.strip import _fit_ground, _ground_batch, _strip_batch, fit_ground, form_strip
from pipeline.stages.adjustment import triangulate
from pipeline.types import ControlPoint, VerticalPhotoCoordinates
from helpers import (empirical_cov, mc_compare, noise_sample, simulate_strip,
                     strip_control as _control)


def test_helmert_textbook_example():
    """Three control points E,N <-> x,y (the widely reproduced 2D Helmert example)."""
    xy = [[121.622, -128.066], [141.228, 187.718], [175.802, 135.728]]
    EN = [[1049422.40, 51089.20], [1049413.95, 49659.30], [1049244.95, 49884.95]]
    fit = fit_transform(xy, EN, "similarity")
    a, b, tx, ty = fit.similarity_params     # E = a x - b y + Tx, N = b x + a y + Ty
    assert round(a, 5) == -4.51249
    assert round(b, 5) == -0.25371
    assert round(tx, 3) == 1050003.715
    assert round(ty, 3) == 50542.131
    assert round(fit.sigma0, 3) == 0.140
    assert fit.redundancy == 2


def test_fit_derivatives_against_numerical_differentiation():
    rng = np.random.default_rng(1)
    src = rng.uniform(-3, 3, (7, 2))
    dst = src @ [[0.8, 0.5], [-0.5, 0.8]] + [10, 20] + rng.normal(0, 0.05, (7, 2))
    W = np.linalg.inv(np.array([np.diag(rng.uniform(0.5, 2, 2)) for _ in range(7)]))
    for model in ("similarity", "polynomial2"):
        fit = fit_transform(src, dst, model, W)
        Dp, Dq = transform_derivatives(fit, src, W)
        h = 1e-6
        for i in range(7):
            for k in range(2):
                for arr, D in ((src, Dp), (dst, Dq)):
                    ap, am = arr.copy(), arr.copy()
                    ap[i, k] += h
                    am[i, k] -= h
                    fp = fit_transform(ap if arr is src else src, ap if arr is dst else dst, model, W)
                    fm = fit_transform(am if arr is src else src, am if arr is dst else dst, model, W)
                    # same conditioning (centre, scale) for the comparison: compare T(points)
                    num = (fp.apply(src) - fm.apply(src)) / (2 * h)
                    A = transform_design(model, (src - fit.centre) / fit.scale)
                    ana = np.einsum("nip,p->ni", A, D[:, i, k])
                    if arr is src:   # T(src) also moves with the point itself
                        ana[i] += fit.jacobian_xy(src[i:i + 1])[0][:, k]
                        num = num + 0.0
                        num[i] = (fp.apply(ap[i:i + 1]) - fm.apply(am[i:i + 1]))[0] / (2 * h)
                    np.testing.assert_allclose(ana, num, rtol=1e-5, atol=1e-8)


def test_strip_and_ground_exact_with_two_control_points():
    sim = simulate_strip(6, 400, seed=21, tilt=True, noise=False)
    v = sim["vertical"]
    ctrl = _control(sim, v, 2, 20)
    adj = triangulate(v, ctrl, method="sequential")
    g = sim["ground"]
    true = np.array([g[p] for p in adj.point_id])
    assert adj.method == "sequential" and len(adj.point_id) > 200
    assert np.max(np.abs(adj.XY_m - true)) < 1e-6
    assert np.max(np.abs(adj.stations_XY_m - sim["C"][:, :2])) < 1e-6
    assert adj.redundancy == 0 and adj.sigma0 == 1.0
    assert np.max(np.abs(adj.check_difference_m)) < 1e-6
    assert set(adj.kind) == {"tie", "control", "check"}
    assert not any(p.startswith("nadir:") for p in adj.point_id)
    assert np.all(adj.n_photos >= 2)
    assert np.all(np.isfinite(adj.cov_XY_m2))


def test_monte_carlo_after_strip_formation_and_ground_transformation():
    sim = simulate_strip(5, 60, seed=22, grid=True, own_nadir_sigma_mm=0.002)
    v = sim["vertical"]
    models = [triangulate_pair(v, i, i + 1) for i in range(4)]
    strip = form_strip(models)
    assert strip.covariance_mode == "exact"
    ctrl = _control(sim, v, 5, 5, eligible=strip.point_id)
    adj, plan = _fit_ground(strip, ctrl, "similarity", 0.0, 0.05)
    rng = np.random.default_rng(23)
    batch = v.xy_mm[None] + noise_sample(rng, v.cov_mm2, 4000)
    sxy = _strip_batch(strip, batch)
    tie = ~np.char.startswith(strip.point_id.astype(str), "nadir:")
    tie[:2] = False  # the first model's nadir points are exact (they define the frame)
    err_strip = mc_compare(empirical_cov(sxy[:, tie]), strip.cov_xy[tie])
    gxy = _ground_batch(plan, sxy)
    keep = ~np.char.startswith(strip.point_id.astype(str), "nadir:")
    err_ground = mc_compare(empirical_cov(gxy[:, keep]), adj.cov_XY_m2)
    print(f"Monte Carlo (4000 samples, {tie.sum()} points): strip {err_strip:.3f}, ground {err_ground:.3f}")
    assert err_strip < 0.10
    assert err_ground < 0.10


def test_polynomial_only_where_significant():
    sim = simulate_strip(8, 400, seed=24)
    v = sim["vertical"]
    ctrl = _control(sim, v, 8, 20)
    plain = triangulate(v, ctrl, method="sequential", polynomial="auto")
    test = plain.extra["polynomial_test"]
    # the polynomial only where the F-test says so (a sequential strip does bend a little
    # from the carried scale and azimuth errors, so it may be significant on its own)
    assert plain.extra["ground_model"] == ("polynomial2" if test["p_value"] < 0.05 else "similarity")
    assert triangulate(v, ctrl, method="sequential").extra["ground_model"] == "similarity"  # default
    # bend the ground system (a conformal quadratic, as an uncorrected strip deformation)
    c = np.array([p.X_m + 1j * p.Y_m for p in ctrl])
    z0 = c.mean()
    bent = c + 2e-5 * (c - z0) ** 2
    ctrl_b = [ControlPoint(p.id, z.real, z.imag, None, p.role) for p, z in zip(ctrl, bent)]
    auto = triangulate(v, ctrl_b, method="sequential", polynomial="auto")
    sim_only = triangulate(v, ctrl_b, method="sequential", polynomial="off")
    assert auto.extra["ground_model"] == "polynomial2"
    assert auto.extra["polynomial_test"]["significant"]
    assert auto.extra["check_rmse_m"] < 0.5 * sim_only.extra["check_rmse_m"]
    with pytest.raises(TriangulationError, match="at least 4 non-collinear"):
        triangulate(v, ctrl_b[:3] + ctrl_b[8:], method="sequential", polynomial="on")


def _drop(v, mask):
    m = ~mask
    return VerticalPhotoCoordinates(v.images, v.point_id[m], v.image_index[m], v.xy_mm[m],
                                    v.cov_mm2[m], v.focal_mm, v.nadir_px)


def test_bad_inputs_raise_clear_errors():
    sim = simulate_strip(4, 200, seed=25)
    v = sim["vertical"]
    ctrl = _control(sim, v, 4, 5)
    with pytest.raises(TriangulationError, match="fewer than two ground control"):
        fit_ground(form_strip([triangulate_pair(v, i, i + 1) for i in range(3)]), ctrl[:1] + ctrl[4:])
    # a coincident control point needs to be in the strip: reuse an existing id's position
    ids = [p for p in sim["ids"] if p in set(v.point_id) and p not in {c.id for c in ctrl}]
    twin = ControlPoint(ids[0], ctrl[0].X_m, ctrl[0].Y_m, None, "control")
    with pytest.raises(TriangulationError, match="coincident ground control"):
        triangulate(v, ctrl + [twin], method="sequential")
    # collinear control cannot carry a polynomial
    g = sim["ground"]
    line = [ControlPoint(p, g[p][0], 0.0 * g[p][1] + 5.0, None, "control") for p in ids[:5]]
    with pytest.raises(TriangulationError, match="collinear"):
        triangulate(v, line, method="sequential", polynomial="on")
    # a pair without common points
    in1 = set(v.point_id[v.image_index == 1])
    in2 = set(v.point_id[v.image_index == 2])
    in3 = set(v.point_id[v.image_index == 3])
    cut = (in1 & in2) - {"nadir:001", "nadir:002"}
    v2 = _drop(v, (v.image_index == 2) & np.isin(v.point_id, list(cut)))
    with pytest.raises(TriangulationError, match=r"pair '001'-'002': no common points"):
        triangulate(v2, ctrl, method="sequential")
    # a disconnected strip: models (1,2) and (2,3) share only the nadir point of photo 2
    triple = (in1 & in3) - {"nadir:002"}
    v3 = _drop(v, ((v.image_index == 3) & np.isin(v.point_id, list(triple)))
               | ((v.image_index == 1) & (v.point_id == "nadir:003")))
    with pytest.raises(TriangulationError, match=r"pair '002'-'003' shares 1 point.*nadir:002.*disconnected"):
        triangulate(v3, ctrl, method="sequential")
    with pytest.raises(TriangulationError, match="unknown method"):
        triangulate(v, ctrl, method="magic")


def test_approximate_covariance_mode_as_documented():
    """Big strips: single-model points keep exact covariances, the others within 60 %."""
    sim = simulate_strip(5, 250, seed=26, own_nadir_sigma_mm=0.002)
    v = sim["vertical"]
    models = [triangulate_pair(v, i, i + 1) for i in range(4)]
    exact = form_strip(models, "exact")
    approx = form_strip(models, "approximate")
    assert approx.covariance_mode == "approximate" and approx.notes
    np.testing.assert_allclose(approx.xy, exact.xy, rtol=0, atol=1e-12)
    tie = ~np.char.startswith(exact.point_id.astype(str), "nadir:")
    var = np.einsum("nii->ni", exact.cov_xy[tie]).max(axis=1)
    rel = np.abs(approx.cov_xy[tie] - exact.cov_xy[tie]).max(axis=(1, 2)) / var
    single = exact.n_models[tie] == 1
    assert single.sum() > 50
    assert rel[single].max() < 1e-9
    assert rel.max() < 0.6
    ctrl = _control(sim, v, 4, 10, eligible=exact.point_id)
    a, b = fit_ground(exact, ctrl), fit_ground(approx, ctrl)
    # only the control weights differ: the ground coordinates agree well within their errors
    sd = np.sqrt(np.einsum("nii->ni", a.cov_XY_m2))
    assert np.max(np.abs(b.XY_m - a.XY_m) / sd) < 0.2
