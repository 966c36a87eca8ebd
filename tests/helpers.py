"""Simulated strips and statistics shared by the tests (a helper module, not tests).

* :func:`simulate_strip`: exact vertical-photo coordinates of a strip (cameras at
  different flying heights, optionally tilted and rectified analytically) over
  points at very different heights, for the radial core;
* :class:`SimStrip`: an analytic strip in scan pixels (interior orientation,
  distortion, noise) for stages 3 and 4; :func:`orient_rendered` for a rendered case;
* Monte Carlo helpers (:func:`noise_sample`, :func:`empirical_cov`, :func:`mc_compare`).
"""

from __future__ import annotations

import numpy as np

from pipeline.camera import camera_from_dict
from pipeline.geometry import rot_z, rotation_matrix
from pipeline.stages.parallax import orient_strip, relative_orientation
from pipeline.stages.photo import photo_coordinates
from pipeline.types import ControlPoint, InteriorOrientation, Observations, PhotoOrientation, VerticalPhotoCoordinates


F_MM = 153.0


HALF_FORMAT_MM = 110.0


def project_vertical(P, C, kappa):
    """Equivalent vertical photo (nadir origin, axes turned by kappa) of ground points P."""
    d = (P - C) @ rot_z(kappa)          # = (Rz^T (P - C))^T
    return F_MM * d[:, :2] / (C[2] - P[:, 2])[:, None]


def project_tilted_then_rectify(P, C, omega, phi, kappa):
    """Project into the tilted photo, then rectify analytically to the vertical photo."""
    R = rotation_matrix(omega, phi, kappa)
    c = (P - C) @ R                      # camera frame, rows R^T (P - C)
    xy_tilt = -F_MM * c[:, :2] / c[:, 2:3]
    ray = np.column_stack([xy_tilt, np.full(len(P), -F_MM)]) @ R.T   # ground-frame rays
    ray_v = ray @ rot_z(kappa)           # in the vertical photo's frame
    return -F_MM * ray_v[:, :2] / ray_v[:, 2:3]


def random_cov(rng, n, sigma_mm):
    s = sigma_mm * rng.uniform(0.6, 1.4, (n, 2))
    a = rng.uniform(0, np.pi, n)
    c, sn = np.cos(a), np.sin(a)
    R = np.stack([np.stack([c, -sn], -1), np.stack([sn, c], -1)], -2)
    return np.einsum("nij,nj,nkj->nik", R, s ** 2, R)


def simulate_strip(n_photos=4, n_points=120, seed=0, tilt=False, sigma_mm=0.005,
                   own_nadir_sigma_mm=0.0, noise=True, base_m=850.0, width_m=1400.0, grid=False):
    """Exact strip geometry; returns a dict with the vertical coordinates and the truth."""
    rng = np.random.default_rng(seed)
    C = np.column_stack([np.arange(n_photos) * base_m + rng.uniform(-40, 40, n_photos),
                         rng.uniform(-40, 40, n_photos),
                         rng.uniform(1700, 2000, n_photos)])
    kappa = rng.uniform(-0.15, 0.15, n_photos)
    omega = rng.uniform(-0.03, 0.03, n_photos) if tilt else np.zeros(n_photos)
    phi = rng.uniform(-0.03, 0.03, n_photos) if tilt else np.zeros(n_photos)
    P = np.column_stack([rng.uniform(-600, (n_photos - 1) * base_m + 600, n_points),
                         rng.uniform(-width_m / 2, width_m / 2, n_points),
                         rng.uniform(0, 400, n_points)])
    if grid:   # a regular grid over the strip (n_points per row of 5 across)
        gx, gy = np.meshgrid(np.linspace(-500, (n_photos - 1) * base_m + 500, n_points // 5),
                             np.linspace(-width_m / 2, width_m / 2, 5))
        P = np.column_stack([gx.ravel(), gy.ravel(), rng.uniform(0, 400, gx.size)])
        n_points = len(P)
    ids = [f"p{j:05d}" for j in range(n_points)]
    nad_ground = np.column_stack([C[:, :2], rng.uniform(0, 400, n_photos)])
    allP = np.vstack([P, nad_ground])
    allid = ids + [f"nadir:{i:03d}" for i in range(n_photos)]
    pid, img, xy = [], [], []
    for i in range(n_photos):
        if tilt:
            q = project_tilted_then_rectify(allP, C[i], omega[i], phi[i], kappa[i])
        else:
            q = project_vertical(allP, C[i], kappa[i])
        inside = np.all(np.abs(q) < HALF_FORMAT_MM, axis=1)
        inside[n_points + i] = True
        for j in np.flatnonzero(inside):
            pid.append(allid[j]); img.append(i)
            xy.append(np.zeros(2) if j == n_points + i else q[j])
    pid = np.array(pid); img = np.array(img); xy = np.array(xy)
    own = np.array([p == f"nadir:{i:03d}" for p, i in zip(pid, img)])
    cov = random_cov(rng, len(pid), sigma_mm)
    cov[own] = own_nadir_sigma_mm ** 2 * np.eye(2)
    truth_xy = xy.copy()
    if noise:
        xy = xy + noise_sample(rng, cov, 1)[0]
    images = tuple(f"{i:03d}" for i in range(n_photos))
    vert = VerticalPhotoCoordinates(images, pid, img, xy, cov, F_MM, np.zeros((n_photos, 2)))
    return dict(vertical=vert, truth_xy_mm=truth_xy, C=C, kappa=kappa, P=P, ids=np.array(ids),
                ground={**dict(zip(ids, P[:, :2])),
                        **{f"nadir:{i:03d}": C[i, :2] for i in range(n_photos)}})


def noise_sample(rng, cov, n_samples):
    """(S, M, 2) Gaussian errors with per-row 2 x 2 covariances."""
    L = np.linalg.cholesky(cov + 1e-30 * np.eye(2))
    z = rng.standard_normal((n_samples, len(cov), 2))
    return np.einsum("mij,smj->smi", L, z)


def with_xy(vert, xy):
    return VerticalPhotoCoordinates(vert.images, vert.point_id, vert.image_index, xy,
                                    vert.cov_mm2, vert.focal_mm, vert.nadir_px)


def mc_compare(emp, prop, tol=0.10):
    """Max relative disagreement per element (off-diagonals scaled by sqrt of diagonals)."""
    s = np.sqrt(np.einsum("...ii->...i", prop))
    scale = s[..., :, None] * s[..., None, :]
    return float(np.max(np.abs(emp - prop) / scale))


def empirical_cov(samples):
    """samples (S, N, 2) -> (N, 2, 2)."""
    d = samples - samples.mean(axis=0)
    return np.einsum("sni,snj->nij", d, d) / (len(samples) - 1)


def strip_control(sim, v, n_control, n_check, rng=None, sigma_m=0.0, start=0, eligible=None):
    """Control and check points of a simulated strip, spread along it (true
    coordinates, or with ``sigma_m`` of noise drawn from ``rng``)."""
    g = sim["ground"]
    present = set(v.point_id) if eligible is None else set(eligible)
    ids = [p for p in sim["ids"] if p in present]
    ctrl_ids = ids[start::max(1, len(ids) // max(n_control, 1))][:n_control]  # spread along the strip
    rest = [p for p in ids if p not in ctrl_ids]
    chk_ids = rest[::max(1, len(rest) // max(n_check, 1))][:n_check]
    noise = (lambda: rng.normal(0, sigma_m, 2)) if rng is not None else (lambda: np.zeros(2))
    return ([ControlPoint(p, *(g[p] + noise()), None, "control") for p in ctrl_ids]
            + [ControlPoint(p, *g[p], 0.0, "check") for p in chk_ids])


CAMERA = {"name": "sim RC10", "focal_length_mm": 153.0, "principal_point_mm": [0.01, -0.02],
          "format_mm": [230.0, 230.0],
          "fiducials_mm": {"1": [-106, -106], "2": [106, 106], "3": [-106, 106], "4": [106, -106]},
          "radial_distortion": {"r_mm": [0, 20, 40, 60, 80, 100, 120, 140, 150],
                                "dr_um": [0, 1.2, 2.0, 1.1, -0.8, -2.4, -1.9, 0.7, 2.5]}}


PIXEL_UM = 20.0


def terrain(X, Y, relief_m):
    return relief_m * (0.5 * np.sin(X / 700.0) * np.cos(Y / 500.0)
                       + 0.3 * np.sin((X + 2 * Y) / 300.0) + 2e-4 * X)


class SimStrip:
    """A strip of vertical-ish photos over a height field, with its truth.

    ``photos[k] = (omega, phi, kappa, C)``; ``points`` id -> XYZ; observations of
    tie points (``t<pair>_<i>``, ``n_per_pair`` per overlap) with ``noise_px``
    and of control/check points (``G..``) with ``ctrl_noise_px``.
    """

    def __init__(self, n_photos=4, tilt_deg=1.0, relief_m=60.0, n_per_pair=2500,
                 noise_px=0.09, ctrl_noise_px=0.1, seed=0, with_z=True, blunder_frac=0.0,
                 kappa0_deg=0.0):
        rng = np.random.default_rng(seed)
        self.camera = cam = camera_from_dict(CAMERA)
        f = cam.focal_mm
        H = 1500.0
        base = 0.4 * 230.0 * H / f
        self.photos = []
        for k in range(n_photos):
            w, p = np.deg2rad(rng.uniform(-tilt_deg, tilt_deg, 2))
            kap = np.deg2rad(kappa0_deg + rng.uniform(-2, 2))
            C = np.array([k * base + rng.normal(0, 20), rng.normal(0, 20), H + rng.normal(0, 15)])
            self.photos.append((w, p, kap, C))
        npx = 230e3 / PIXEL_UM
        self.ios = []
        for k in range(n_photos):
            rot = np.deg2rad(rng.uniform(-1, 1))
            s = PIXEL_UM * 1e-3
            A = s * np.array([[np.cos(rot), np.sin(rot)], [np.sin(rot), -np.cos(rot)]])
            M = np.eye(3)
            M[:2, :2] = A
            M[:2, 2] = -A @ (npx / 2 + rng.normal(0, 3, 2))
            self.ios.append(InteriorOrientation(f"{k + 1:03d}.tif", "affine", M, (), 0.0, 0.0,
                                                (PIXEL_UM, PIXEL_UM)))
        pts = {}
        for k in range(n_photos - 1):
            cx = 0.5 * (self.photos[k][3][0] + self.photos[k + 1][3][0])
            m = int(1.9 * n_per_pair)
            P = np.column_stack([rng.uniform(cx - 700, cx + 700, m), rng.uniform(-850, 850, m)])
            P = np.column_stack([P, terrain(P[:, 0], P[:, 1], relief_m)])
            inside = np.all([np.all(np.abs(self.ideal(j, P)) < 112, axis=1) for j in (k, k + 1)], axis=0)
            for i, Pi in enumerate(P[inside][:n_per_pair]):
                pts[f"t{k}_{i}"] = Pi
        self.control = []
        xs = np.linspace(self.photos[0][3][0], self.photos[-1][3][0], n_photos)
        for i, x in enumerate(xs):
            for j, y in enumerate((-600.0, 600.0)):
                pid = f"G{i}{j}"
                pts[pid] = np.array([x, y, terrain(x, y, relief_m)])
                role = "check" if (i + j) % 3 == 0 else "control"
                self.control.append(ControlPoint(pid, x, y, pts[pid][2] if with_z else None, role))
        self.points = pts
        ids_all = np.array(list(pts))
        P_all = np.array(list(pts.values()))
        ids, img, px = [], [], []
        for k in range(n_photos):
            xy = self.ideal(k, P_all)
            ok = np.all(np.abs(xy) < 112, axis=1)
            ids.append(ids_all[ok])
            img.append(np.full(ok.sum(), k))
            px.append(self.ios[k].mm_to_px(cam.distort_mm(xy[ok] + cam.principal_point_mm)))
        ids, img, px = np.concatenate(ids), np.concatenate(img), np.concatenate(px)
        self.px_true = px.copy()
        sig = np.where(np.char.startswith(ids.astype(str), "G"), ctrl_noise_px, noise_px)
        px = px + rng.normal(0.0, 1.0, px.shape) * sig[:, None]
        self.blunder = np.zeros(len(ids), bool)
        if blunder_frac > 0:
            tie = np.flatnonzero(~np.char.startswith(ids.astype(str), "G"))
            bad = rng.choice(tie, int(blunder_frac * len(tie)), replace=False)
            px[bad] += rng.choice([-1, 1], (len(bad), 2)) * rng.uniform(3, 8, (len(bad), 2))
            self.blunder[bad] = True
        sig_cov = np.where(sig > 0, sig, 0.09)  # noise-free data still carry a nominal weight
        cov = (sig_cov ** 2)[:, None, None] * np.eye(2)[None]
        self.obs = Observations(tuple(io.image for io in self.ios), ids, img, px, cov)

    def rotation(self, k):
        w, p, kap, _ = self.photos[k]
        return rotation_matrix(w, p, kap)

    def ideal(self, k, P):
        """Ideal photo coordinates (mm about the principal point) of ground points P."""
        q = (np.asarray(P) - self.photos[k][3]) @ self.rotation(k)
        return -self.camera.focal_mm * q[:, :2] / q[:, 2:3]


def truth_strip(case_dir, n_grid=60, noise_px=0.09, seed=0, measurements="case"):
    """Observations of a rendered case built from its truth (the tie-point stage is not used).

    Tie points: a regular grid of ``n_grid`` x ``n_grid`` film positions of each left
    photo, cast onto the terrain and projected into every scan that sees them (so
    tracks run through the triple overlaps), plus each photo's principal point
    transferred the same way, all with ``noise_px`` Gaussian noise. Control/check
    points: the case's ``measurements.csv`` (its own 0.1 px noise) or, with
    ``measurements="truth"``, the true positions with fresh 0.1 px noise.
    Interior orientation: the truth's pixel-to-film transformation.
    """
    from pipeline.camera import load_camera
    from pipeline.geometry import apply_homogeneous
    from pipeline.project import measurements_to_observations, read_control, read_measurements
    from pipeline.synth import load_truth

    truth = load_truth(case_dir)
    scans = case_dir / "scans"
    camera = load_camera(scans / "camera.json")
    control, _ = read_control(scans / "control.csv")
    meas, _ = read_measurements(scans / "measurements.csv", scans, truth.images)
    mobs = measurements_to_observations(meas, truth.images)
    rng = np.random.default_rng(seed)
    if measurements == "truth":
        px = np.array([truth.measurements_true_px[(mobs.images[i], p)]
                       for i, p in zip(mobs.image_index, mobs.point_id)])
        mobs = Observations(mobs.images, mobs.point_id, mobs.image_index,
                            px + rng.normal(0, 0.1, px.shape), np.tile(np.eye(2) * 0.01, (len(px), 1, 1)))
    n = len(truth.images)
    ios = [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
           for i, im in enumerate(truth.images)]
    half = 0.5 * float(truth.camera.format_mm[0]) - 3.0
    g = np.linspace(-half, half, n_grid)
    film = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    pts = {}
    for k in range(n):
        if k < n - 1:
            P = truth.pixel_to_ground(k, apply_homogeneous(truth.film_to_pixel[k], film))
            ok = np.isfinite(truth.project(k + 1, P)).all(1)
            pts.update({f"t{k}_{i}": Pi for i, Pi in enumerate(P[ok])})
        pp = apply_homogeneous(truth.film_to_pixel[k], truth.camera.principal_point_mm[None])
        pts[f"pp:{truth.images[k]}"] = truth.pixel_to_ground(k, pp)[0]
    ids_all, P_all = np.array(list(pts)), np.array(list(pts.values()))
    ids, img, pxs = [], [], []
    for k in range(n):
        px = truth.project(k, P_all)
        ok = np.isfinite(px).all(1)
        ids.append(ids_all[ok])
        img.append(np.full(ok.sum(), k))
        pxs.append(px[ok])
    px = np.concatenate(pxs)
    ties = Observations(tuple(truth.images), np.concatenate(ids), np.concatenate(img),
                        px + rng.normal(0, noise_px, px.shape),
                        np.tile(np.eye(2) * noise_px ** 2, (len(px), 1, 1)))
    return truth, Observations.concatenate([ties, mobs]), ios, camera, control


def truth_rotation(truth, k):
    p = truth.photos[k]
    return rotation_matrix(p.omega_rad, p.phi_rad, p.kappa_rad)


def orient_rendered(case_dir, **kw):
    truth, obs, ios, camera, control = truth_strip(case_dir, **kw)
    coords = photo_coordinates(obs, ios, camera)
    ros = [relative_orientation(coords, k, k + 1) for k in range(len(coords.images) - 1)]
    return truth, coords, ros, orient_strip(coords, ros, control), camera


def true_photos(sim, sigma_rad=0.0):
    return [PhotoOrientation(io.image, w, p, k, sigma_rad, sigma_rad, sigma_rad, "control")
            for io, (w, p, k, _) in zip(sim.ios, sim.photos)]


def network_monte_carlo(n: int, nadir_sigma_mm: float = 0.0, seed: int = 1):
    """``n`` full network adjustments of a 5-photo strip with fresh image and control
    noise: the relative differences of the empirical covariance of every point from
    the propagated one (off-diagonals scaled by the standard errors), (P, 2, 2)."""
    from pipeline.stages.network import adjust_network

    sim = simulate_strip(5, 150, seed=41, noise=False, own_nadir_sigma_mm=nadir_sigma_mm)
    v = sim["vertical"]
    ctrl = strip_control(sim, v, 4, 1)
    ref = adjust_network(v, ctrl, control_sigma_m=0.05)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        e = noise_sample(rng, v.cov_mm2, 1)[0]
        c2 = [ControlPoint(c.id, c.X_m + rng.normal(0, 0.05), c.Y_m + rng.normal(0, 0.05), None, c.role)
              for c in ctrl]
        adj = adjust_network(with_xy(v, v.xy_mm + e), c2, initial=ref, control_sigma_m=0.05)
        if not np.array_equal(adj.point_id, ref.point_id):
            raise RuntimeError("a sample changed the set of adjusted points")
        out.append(adj.XY_m)
    emp = empirical_cov(np.array(out))
    s = np.sqrt(np.einsum("nii->ni", ref.cov_XY_m2))
    return np.abs(emp - ref.cov_XY_m2) / (s[:, :, None] * s[:, None, :])
