"""Tests of the simultaneous direction-network adjustment (pipeline.stages.network)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from pipeline.stages.network import adjust_network
from pipeline.stages.radial import TriangulationError
from pipeline.stages.adjustment import triangulate
from pipeline.types import VerticalPhotoCoordinates
from helpers import network_monte_carlo, simulate_strip, strip_control as _control


@pytest.mark.parametrize("n_photos,seed,own_mm", [(4, 31, 0.0), (7, 32, 0.0), (10, 33, 0.0),
                                                  (6, 38, 0.010)])
def test_network_not_worse_than_sequential_and_sigma0_consistent(n_photos, seed, own_mm):
    """own_mm: standard error of each photo's own nadir point (common to all its directions)."""
    sim = simulate_strip(n_photos, 60 * n_photos, seed=seed, tilt=True, own_nadir_sigma_mm=own_mm)
    v = sim["vertical"]
    rng = np.random.default_rng(seed)
    sc = 0.05
    ctrl = _control(sim, v, 6, 40, rng=rng, sigma_m=sc)
    net = triangulate(v, ctrl, method="network", control_sigma_m=sc)
    seq_rmse, net_rmse = net.extra["sequential_check_rmse_m"], net.extra["check_rmse_m"]
    chi2 = net.sigma0 ** 2 * net.redundancy
    lo, hi = stats.chi2.ppf([0.005, 0.995], net.redundancy)
    print(f"{n_photos} photos (nadir sigma {1000 * own_mm:.0f} um): check RMSE sequential {seq_rmse:.3f} m, network {net_rmse:.3f} m; "
          f"network sigma0 {net.sigma0:.3f} (r = {net.redundancy}, chi2 {chi2:.1f} in [{lo:.1f}, {hi:.1f}])")
    assert net.method == "network" and net.extra["n_check"] >= 30
    assert net_rmse <= seq_rmse
    assert lo < chi2 < hi
    # every direction has its residual; check points never entered
    assert len(net.extra["directions"]["residual_rad"]) == net.extra["n_directions"]
    assert not set(net.check_id) & set(net.control_id)
    assert np.all(np.isfinite(net.cov_XY_m2)) and np.all(np.linalg.eigvalsh(net.cov_XY_m2) > 0)
    assert net.stations_XY_m.shape == (n_photos, 2)
    assert np.max(np.abs(net.stations_XY_m - sim["C"][:, :2])) < 1.0


def test_network_exact_without_noise_and_agrees_with_its_covariance():
    sim = simulate_strip(5, 300, seed=34, noise=False)
    v = sim["vertical"]
    ctrl = _control(sim, v, 3, 10)
    net = adjust_network(v, ctrl, control_sigma_m=0.01)
    g = sim["ground"]
    true = np.array([g[p] for p in net.point_id])
    assert np.max(np.abs(net.XY_m - true)) < 1e-6
    assert net.sigma0 < 1e-4


def test_blunder_is_reported():
    # 75 % overlap: points in four photos, so a blunder can be told from its neighbours
    # (a point in three photos has one redundant direction: its w-values are equal)
    sim = simulate_strip(6, 300, seed=35, base_m=450.0)
    v = sim["vertical"]
    ctrl = _control(sim, v, 5, 10)
    xy = v.xy_mm.copy()
    # the direction (from photo 2) with the largest redundancy number in a clean run
    clean = adjust_network(v, ctrl, control_sigma_m=0.05)
    assert clean.extra["n_blunders"] == 0
    assert np.sum(clean.extra["directions"]["redundancy"]) <= clean.redundancy + 1e-6
    dirs = clean.extra["directions"]
    red = np.where((dirs["image"] == "002") & ~np.char.startswith(dirs["id"].astype(str), "nadir:"),
                   dirs["redundancy"], 0)
    pid = clean.extra["directions"]["id"][np.argmax(red)]
    row = np.flatnonzero((v.image_index == 2) & (v.point_id == pid))[0]
    r = np.hypot(*xy[row])
    xy[row] += 0.2 * np.array([-xy[row, 1], xy[row, 0]]) / r     # 0.2 mm across the direction
    vb = VerticalPhotoCoordinates(v.images, v.point_id, v.image_index, xy, v.cov_mm2, v.focal_mm,
                                  v.nadir_px)
    net = adjust_network(vb, ctrl, control_sigma_m=0.05)
    top = net.extra["blunders"][0]
    assert top["id"] == v.point_id[row] and top["image"] == "002"
    assert abs(top["standardised"]) > 10
    assert any("standardised residual" in n for n in net.notes)
    # the robust re-weighting takes the blunder out: the point moves back to the clean solution
    rob = adjust_network(vb, ctrl, control_sigma_m=0.05, robust=True)
    k = np.flatnonzero((rob.extra["directions"]["id"] == pid) & (rob.extra["directions"]["image"] == "002"))
    assert rob.extra["directions"]["robust_sigma_factor"][k[0]] > 3
    j = {p: i for i, p in enumerate(clean.point_id)}[pid]
    d_plain = np.hypot(*(net.XY_m[j] - clean.XY_m[j]))
    d_rob = np.hypot(*(rob.XY_m[j] - clean.XY_m[j]))
    s_pt = np.sqrt(np.trace(rob.cov_XY_m2[j]))
    print(f"blundered point: plain {d_plain:.3f} m, robust {d_rob:.3f} m from the clean solution "
          f"(its standard error {s_pt:.3f} m)")
    assert d_rob < 0.5 * d_plain and d_rob < 2 * s_pt


def test_network_bad_inputs():
    sim = simulate_strip(4, 200, seed=36)
    v = sim["vertical"]
    ctrl = _control(sim, v, 4, 5)
    seq = triangulate(v, ctrl, method="sequential")
    with pytest.raises(TriangulationError, match="fewer than two ground control"):
        adjust_network(v, ctrl[:1], initial=seq)   # initial values in a ground datum: needs control
    with pytest.raises(TriangulationError, match="control_sigma_m must be > 0"):
        adjust_network(v, ctrl, control_sigma_m=0.0)
    # photos 0,1 and 2,3 share nothing: a disconnected network
    a = set(v.point_id[v.image_index <= 1])
    b = set(v.point_id[v.image_index >= 2])
    both = list(a & b)
    m = ~(np.isin(v.point_id, both) & (v.image_index >= 2))
    own = v.point_id == np.char.add("nadir:", np.char.zfill(v.image_index.astype(str), 3))
    m |= own
    m &= ~((v.image_index <= 1) & np.isin(v.point_id, ["nadir:002", "nadir:003"]))
    v2 = VerticalPhotoCoordinates(v.images, v.point_id[m], v.image_index[m], v.xy_mm[m],
                                  v.cov_mm2[m], v.focal_mm, v.nadir_px)
    with pytest.raises(TriangulationError, match="disconnected.*000, 001.*002, 003"):
        adjust_network(v2, ctrl)


def test_debug_image(tmp_path):
    import cv2
    sim = simulate_strip(4, 200, seed=37)
    v = sim["vertical"]
    ctrl = _control(sim, v, 4, 10)
    triangulate(v, ctrl, method="network", debug_dir=tmp_path)
    img = cv2.imread(str(tmp_path / "strip_debug.png"))
    assert img is not None and img.shape[1] == 1600 and img.std() > 5


def test_through_the_tilt_stage_exact_and_within_its_errors():
    """Stage 4's real output (the tilt correction of analytic tilted photos) feeds the core:
    exact without noise (conventions of the nadir rows agree), and with noise and
    estimated tilts the errors stay within the reported standard errors."""
    from helpers import SimStrip, true_photos
    from pipeline.stages.parallax import orient_strip, relative_orientation
    from pipeline.stages.photo import photo_coordinates
    from pipeline.stages.tilt import correct_tilts

    sim = SimStrip(n_photos=4, tilt_deg=2.0, relief_m=150.0, n_per_pair=150, noise_px=0.0,
                   ctrl_noise_px=0.0, seed=25)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    v = correct_tilts(pc, true_photos(sim), sim.camera, include_orientation_uncertainty=False)
    for method in ("sequential", "network"):
        adj = triangulate(v, sim.control, method=method)
        true = np.array([sim.points[p][:2] for p in adj.point_id])
        assert len(adj.point_id) > 300
        assert np.max(np.abs(adj.XY_m - true)) < 1e-6
    sim = SimStrip(n_photos=4, tilt_deg=2.0, relief_m=150.0, n_per_pair=150, seed=25)
    pc = photo_coordinates(sim.obs, sim.ios, sim.camera)
    so = orient_strip(pc, [relative_orientation(pc, k, k + 1) for k in range(3)], sim.control)
    v = correct_tilts(pc, so.photos, sim.camera)
    adj = triangulate(v, sim.control)
    d = adj.XY_m - np.array([sim.points[p][:2] for p in adj.point_id])
    z = np.einsum("ni,nij,nj->n", d, np.linalg.inv(adj.cov_XY_m2), d)
    print(f"through stage 4: RMS error {np.sqrt((d ** 2).sum(1).mean()):.3f} m, mean z^2/2 "
          f"{z.mean() / 2:.2f}, sigma0 {adj.sigma0:.2f}")
    assert np.sqrt(z.max()) < 5 and adj.sigma0 < 1.5


@pytest.mark.parametrize("nadir_sigma_mm", [0.0, 0.008])
def test_network_covariances_by_monte_carlo_through_the_engine(nadir_sigma_mm):
    """300 adjustments with fresh image and control noise: the propagated covariance of
    every point (from the least-squares engine) agrees with the empirical one within
    the sampling error of a variance."""
    n = 300
    rel = network_monte_carlo(n, nadir_sigma_mm)
    s = np.sqrt(2 / n)
    print(f"\nnetwork Monte Carlo ({n}, nadir {nadir_sigma_mm * 1000:.0f} um): median {np.median(rel):.3f}, "
          f"95th percentile {np.percentile(rel, 95):.3f} (sampling error {s:.3f})")
    assert np.median(rel) < s and np.percentile(rel, 95) < 2.5 * s
