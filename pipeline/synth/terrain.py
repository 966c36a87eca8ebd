"""Synthetic land: a height field and a ground texture with the structure of real land.

The texture is a raster of reflectance (0..1, float32) finer than the scans' ground
sampling distance: fields of several kinds (meadow, crop rows, stubble), hedges
along field edges, forest, a lake and a river, roads, and villages of buildings
with shadows. Everything is seeded.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.ndimage import gaussian_filter

from pipeline.synth.model import HeightGrid

__all__ = ["make_heights", "GroundTexture", "make_texture", "LAND_COLOURS"]

SOIL, VEG, WATER, BUILT = 0, 1, 2, 3
_RGB = np.array([[1.12, 1.0, 0.80], [0.80, 1.08, 0.72], [0.70, 0.92, 1.15], [1.05, 1.0, 0.97]])
LAND_COLOURS = (_RGB / (_RGB @ [0.299, 0.587, 0.114])[:, None]).astype(np.float32)
"""RGB factors of the land classes (soil, vegetation, water, built), each of unit
luminance (0.299 R + 0.587 G + 0.114 B), so a colour scan's luminance is the grey scan."""


def _octave_noise(rng, shape, sigma_px: float) -> np.ndarray:
    """Unit-variance Gaussian-blurred white noise (float64)."""
    n = gaussian_filter(rng.standard_normal(shape), sigma_px, mode="reflect")
    return (n - n.mean()) / (n.std() + 1e-12)


def make_heights(rng, extent_m, relief_m: float, base_m: float, scale_m: float) -> HeightGrid:
    """Fractal hills and valleys with a peak-to-peak range of ``relief_m``.

    ``scale_m`` (about a photo's footprint) sets the wavelengths: the octaves run
    from 1.5 down to 1/16 of it, amplitudes falling faster than the wavelength so
    that slopes stay gentle enough for a unique ray intersection.
    """
    x0, x1, y0, y1 = extent_m
    cell = max(4.0, scale_m / 200.0)
    nx = int(np.ceil((x1 - x0) / cell)) + 2
    ny = int(np.ceil((y1 - y0) / cell)) + 2
    z = np.zeros((ny, nx))
    for k, frac in enumerate((1.5, 0.75, 0.38, 0.19, 0.095, 0.05)):
        lam = frac * scale_m
        z += (frac ** 1.3) * _octave_noise(rng, (ny, nx), lam / cell / 4.0)
    # A valley across the strip and a hill: land forms, not only noise.
    X = x0 + cell * np.arange(nx)[None, :]
    Y = y0 + cell * np.arange(ny)[:, None]
    xv = rng.uniform(x0, x1)
    z -= 0.8 * np.exp(-((X - xv + 0.2 * (Y - y0)) / (0.18 * scale_m)) ** 2)
    xh, yh = rng.uniform(x0, x1), rng.uniform(y0, y1)
    z += 0.6 * np.exp(-((X - xh) ** 2 + (Y - yh) ** 2) / (0.25 * scale_m) ** 2)
    if relief_m > 0:
        z = (z - z.min()) / (z.max() - z.min()) * relief_m
        z = z - z.mean()
    else:
        z[:] = 0.0
    # whole millimetres, so the truth file stores the grid exactly as integers
    return HeightGrid(x0, y0, cell, heights_from_mm(np.round((base_m + z) * 1000.0).astype(np.int64)))


def heights_from_mm(z_mm: np.ndarray) -> np.ndarray:
    """Height grid values (m, float64) from integer millimetres (one definition for
    the renderer and the truth loader, so both see identical values)."""
    return np.asarray(z_mm, dtype=np.int64) / 1000.0


@dataclass(frozen=True)
class GroundTexture:
    """Reflectance raster: texel ``(r, c)`` is centred on ``X = x0 + c * res``, ``Y = y0 + r * res``."""

    x0_m: float
    y0_m: float
    res_m: float
    image: np.ndarray  # (rows, cols) float32, 0..1
    classes: np.ndarray | None = None  # (rows, cols) uint8 land class, for colour

    def texel(self, X, Y):
        """Ground X, Y to (col, row) texel coordinates (float)."""
        return (np.asarray(X) - self.x0_m) / self.res_m, (np.asarray(Y) - self.y0_m) / self.res_m


def _line_mask(shape, polylines, widths_px, shift=4):
    """Anti-aliased thick polylines (lists of (N, 2) texel col/row arrays) as 0..1 float32."""
    m = np.zeros(shape, np.uint8)
    f = 1 << shift
    for pts, w in zip(polylines, widths_px):
        cv2.polylines(m, [np.round(pts * f).astype(np.int32)], False, 255,
                      thickness=max(1, int(round(w))), lineType=cv2.LINE_AA, shift=shift)
    return m.astype(np.float32) / 255.0


def make_texture(rng, extent_m, res_m: float, contrast: float = 1.0, height_grid: HeightGrid | None = None,
                 hillshade: float = 0.0, classes: bool = False) -> GroundTexture:
    """Render the ground texture over ``extent_m = (x0, x1, y0, y1)`` at ``res_m`` spacing.

    With ``height_grid`` and ``hillshade > 0`` the reflectance is modulated by the
    Lambertian shading of the terrain under a sun from the south-west at 40 deg
    elevation (``hillshade`` is the fraction of the light that is directional).
    With ``classes`` a land-class raster (:data:`LAND_COLOURS`) is made as well,
    for colour scans; it draws no random numbers, so the grey texture is the same.
    """
    x0, x1, y0, y1 = extent_m
    nc = int(np.ceil((x1 - x0) / res_m)) + 1
    nr = int(np.ceil((y1 - y0) / res_m)) + 1
    shape = (nr, nc)
    f32 = np.float32
    cols = np.arange(nc, dtype=f32) * f32(res_m)
    rows = np.arange(nr, dtype=f32) * f32(res_m)

    def noise(sigma_m):
        n = rng.standard_normal(shape, dtype=f32)
        s = max(sigma_m / res_m, 0.3)
        n = cv2.GaussianBlur(n, (0, 0), s)
        return n / (n.std() + 1e-6)

    def lowfreq(sigma_m):
        # Cheap smooth noise: a small grid upsampled (the sigma is hundreds of metres).
        k = max(1, int(sigma_m / res_m / 4))
        small = gaussian_filter(rng.standard_normal((nr // k + 3, nc // k + 3)), 2.0, mode="wrap")
        small = (small - small.mean()) / small.std()
        big = cv2.resize(small.astype(f32), (nc + 3 * k, nr + 3 * k), interpolation=cv2.INTER_CUBIC)
        return big[:nr, :nc]

    # --- fields: rows of parcels in a rotated frame ---------------------
    a = rng.uniform(0, np.pi / 2)
    ca, sa = f32(np.cos(a)), f32(np.sin(a))
    u = cols[None, :] * ca + rows[:, None] * sa
    v = rows[:, None] * ca - cols[None, :] * sa
    vmin, vmax = float(v.min()), float(v.max())
    heights = rng.uniform(60.0, 260.0, 400)
    v_edges = vmin - 10.0 + np.cumsum(heights)
    v_edges = v_edges[: np.searchsorted(v_edges, vmax) + 2].astype(f32)
    row = np.searchsorted(v_edges, v).astype(np.int32)
    n_rows = len(v_edges) + 1
    width = rng.uniform(70.0, 320.0, n_rows).astype(f32)
    shift = rng.uniform(0, 300.0, n_rows).astype(f32)
    w_r = width[row]
    uu = (u + shift[row]) / w_r
    colid = np.floor(uu).astype(np.int32)
    frac = uu - colid
    del uu
    pid = (row * 7919 + colid * 104729) % 65521   # int32: row < 1e3, colid < 1e3
    del colid
    # per-parcel tables: brightness and the amplitudes of each texture component
    # kinds: 0 meadow, 1 crop rows, 2 stubble, 3 orchard, 4 bare soil with blotches
    m = 65521
    kind_t = rng.choice(5, m, p=[0.3, 0.3, 0.17, 0.08, 0.15]).astype(np.int8)
    tab_b = rng.uniform(0.22, 0.72, m).astype(f32)
    amp_mid = np.choose(kind_t, [0.06, 0.0, 0.04, 0.0, 0.10]).astype(f32)
    amp_fine = np.choose(kind_t, [0.03, 0.03, 0.10, 0.02, 0.04]).astype(f32)
    amp_str = np.where(kind_t == 1, rng.uniform(0.04, 0.11, m), 0.0).astype(f32)
    ang = rng.uniform(0, np.pi, m)
    per = rng.uniform(2.5, 9.0, m)
    kx = (2 * np.pi * np.cos(ang) / per).astype(f32)
    ky = (2 * np.pi * np.sin(ang) / per).astype(f32)
    # distance to the parcel edge, in metres
    v_lo = np.concatenate([[vmin - 1e4], v_edges]).astype(f32)
    v_hi = np.concatenate([v_edges, [vmax + 1e4]]).astype(f32)
    edge = np.minimum(np.minimum(v - v_lo[row], v_hi[row] - v), np.minimum(frac, 1 - frac) * w_r)
    del v_lo, v_hi, frac, w_r, row
    fine, mid, crown = noise(0.6 * res_m), noise(2.5), noise(1.8)
    img = tab_b[pid] + amp_mid[pid] * mid + amp_fine[pid] * fine
    img += amp_str[pid] * np.sin(u * kx[pid] + v * ky[pid])
    cls = np.where(np.isin(kind_t, (2, 4)), SOIL, VEG).astype(np.uint8)[pid] if classes else None
    orch = np.nonzero(kind_t[pid] == 3)
    uo, vo = u[orch], v[orch]
    tree = (np.sin(2 * np.pi * uo / 8.0) * np.sin(2 * np.pi * vo / 8.0)) > 0.55
    img[orch] = np.where(tree, 0.16 + 0.05 * crown[orch], img[orch])
    del u, v, pid, orch, uo, vo, tree
    # hedges on some field edges (dark, with crowns)
    hedge = (edge < 2.0) & (lowfreq(150.0) > -0.3)
    img = np.where(hedge, 0.14 + 0.06 * crown, img)
    if classes:
        cls[hedge] = VEG
    track = (edge < 0.8) & ~hedge
    img = np.where(track, img * 0.7, img)
    del edge, hedge, track
    # --- forest and water from low-frequency noise ----------------------
    lf = lowfreq(250.0)
    forest = lf > 1.15
    canopy = 0.12 + 0.07 * crown + 0.05 * (crown > 0.8) + 0.02 * mid
    img = np.where(forest, canopy, img)
    if classes:
        cls[forest] = VEG
    # soft forest edge: a band of scattered trees
    img = np.where((lf > 0.95) & ~forest & (crown > 1.0), 0.11, img)
    lake = lowfreq(300.0) > 1.7
    img = np.where(lake, 0.07 + 0.01 * mid, img)
    if classes:
        cls[lake] = WATER
    del lf, forest, canopy, lake
    # --- river and roads -------------------------------------------------
    def wiggle(n_pts, along, start, end, amp, lam):
        t = np.linspace(0, 1, n_pts)
        main = start + (end - start) * t[:, None]
        perp = np.array([-(end - start)[1], (end - start)[0]]) / np.linalg.norm(end - start)
        off = amp * np.sin(2 * np.pi * t * along / lam + rng.uniform(0, 6.3))
        off += 0.4 * amp * np.sin(2 * np.pi * t * along / (0.37 * lam) + rng.uniform(0, 6.3))
        return (main + off[:, None] * perp) / res_m

    L = x1 - x0
    Wd = y1 - y0
    river = wiggle(400, L, np.array([0.0, rng.uniform(0.1, 0.9) * Wd]),
                   np.array([L, rng.uniform(0.1, 0.9) * Wd]), 0.08 * Wd, 900.0)
    rmask = _line_mask(shape, [river], [rng.uniform(14, 28) / res_m])
    img = img * (1 - rmask) + (0.06 + 0.01 * mid) * rmask
    if classes:
        cls[rmask > 0.5] = WATER
    roads = [wiggle(300, L, np.array([0.0, rng.uniform(0.3, 0.7) * Wd]),
                    np.array([L, rng.uniform(0.3, 0.7) * Wd]), 0.05 * Wd, 1500.0)]
    xs = np.sort(rng.uniform(0.05, 0.95, max(3, int(L / 1200)))) * L
    for xr in xs:
        roads.append(wiggle(120, Wd, np.array([xr, 0.0]),
                            np.array([xr + rng.uniform(-0.3, 0.3) * Wd, Wd]), 0.03 * Wd, 1100.0))
    widths = [9.0 / res_m] + [rng.uniform(4.0, 7.0) / res_m for _ in xs]
    road = _line_mask(shape, roads, widths)
    img = img * (1 - road) + (0.78 + 0.02 * fine) * road
    if classes:
        cls[road > 0.5] = BUILT
    del road, rmask
    # --- villages: buildings with shadows along the roads ----------------
    for pts in roads:
        for _ in range(max(1, int(len(pts) * res_m / 1500))):
            k = rng.integers(0, len(pts))
            centre = pts[k] * res_m
            for _ in range(rng.integers(15, 40)):
                c = centre + rng.normal(0, 70.0, 2)
                w, h = rng.uniform(7, 22), rng.uniform(7, 16)
                t = rng.uniform(0, np.pi)
                corners = np.array([[-w, -h], [w, -h], [w, h], [-w, h]]) / 2
                R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
                poly = (corners @ R.T + c) / res_m
                shadow = poly + np.array([3.0, -3.0]) / res_m
                cv2.fillPoly(img, [np.round(shadow * 16).astype(np.int32)], 0.05,
                             lineType=cv2.LINE_AA, shift=4)
                roof = float(rng.choice([rng.uniform(0.55, 0.92), rng.uniform(0.25, 0.4)]))
                cv2.fillPoly(img, [np.round(poly * 16).astype(np.int32)], roof,
                             lineType=cv2.LINE_AA, shift=4)
                if classes:
                    cv2.fillPoly(cls, [np.round(poly * 16).astype(np.int32)], BUILT, shift=4)
    # --- single trees and bushes in the open, with shadows --------------
    n_trees = int((x1 - x0) * (y1 - y0) / 4000.0)
    centres = np.column_stack([rng.uniform(0, nc, n_trees), rng.uniform(0, nr, n_trees)])
    radii = rng.uniform(1.5, 5.0, n_trees) / res_m
    shade = np.array([2.0, -2.0]) / res_m
    for (cx, cy), rad in zip(centres, radii):
        c = (int(cx * 16), int(cy * 16))
        cs = (int((cx + shade[0] * rad * res_m / 3) * 16), int((cy + shade[1] * rad * res_m / 3) * 16))
        cv2.circle(img, cs, int(rad * 16), 0.06, -1, cv2.LINE_AA, 4)
        cv2.circle(img, c, int(rad * 16), float(rng.uniform(0.1, 0.22)), -1, cv2.LINE_AA, 4)
        if classes:
            cv2.circle(cls, c, int(rad * 16), VEG, -1, cv2.LINE_8, 4)
    # --- broad illumination / soil moisture variation --------------------
    img *= (1.0 + 0.06 * lowfreq(30.0)).astype(f32)
    img *= (1.0 + 0.12 * lowfreq(400.0)).astype(f32)
    if height_grid is not None and hillshade > 0:
        img *= _hillshade(height_grid, x0, y0, res_m, shape, hillshade)
    img = 0.45 + contrast * (img - 0.45)
    img = cv2.GaussianBlur(img, (0, 0), 0.5)  # band-limit before sampling
    np.clip(img, 0.02, 0.98, out=img)
    return GroundTexture(float(x0), float(y0), float(res_m), img.astype(f32), cls)


def _hillshade(heights: HeightGrid, x0, y0, res_m, shape, strength) -> np.ndarray:
    gy, gx = np.gradient(heights.values, heights.cell_m)
    az, el = np.deg2rad(225.0), np.deg2rad(40.0)      # sun from the south-west
    sun = np.array([-np.sin(az) * np.cos(el) * -1, -np.cos(az) * np.cos(el) * -1, np.sin(el)])
    n = np.stack([-gx, -gy, np.ones_like(gx)]) / np.sqrt(gx ** 2 + gy ** 2 + 1)
    lam = np.clip(np.tensordot(sun, n, 1), 0, 1) / np.sin(el)   # 1 on flat ground
    shade = (1 - strength) + strength * lam
    # onto the texture raster: texel (r, c) at X = x0 + c res, Y = y0 + r res
    cc = ((x0 - heights.x0_m) + res_m * np.arange(shape[1])) / heights.cell_m
    rr = ((y0 - heights.y0_m) + res_m * np.arange(shape[0])) / heights.cell_m
    mx = np.broadcast_to(cc.astype(np.float32)[None, :], shape)
    my = np.broadcast_to(rr.astype(np.float32)[:, None], shape)
    out = np.empty(shape, np.float32)
    step = 4096   # cv2.remap's size limit
    for c0 in range(0, shape[1], step):
        out[:, c0:c0 + step] = cv2.remap(shade.astype(np.float32), np.ascontiguousarray(mx[:, c0:c0 + step]),
                                         np.ascontiguousarray(my[:, c0:c0 + step]), cv2.INTER_LINEAR,
                                         borderMode=cv2.BORDER_REPLICATE)
    return out


def detail_tile(rng, size: int = 1021) -> np.ndarray:
    """A periodic fine-noise tile (unit variance) for detail below the texture raster."""
    n = gaussian_filter(rng.standard_normal((size, size)), 0.8, mode="wrap")
    return ((n - n.mean()) / n.std()).astype(np.float32)
