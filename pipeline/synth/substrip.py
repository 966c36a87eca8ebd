"""Strips cut from a rendered case, and check points measured from its truth.

A rendered strip's few check points (often 3 or 4, 6-8 coordinates) cannot tell honest
standard errors from wrong ones: the RMS of 6 normal values scatters by a factor of
0.45-1.55 (95 %). These helpers cut the first scans of a rendered case into a strip folder
of their own and add a grid of check points over it, measured from the truth, so that a
run's stated errors can be compared with enough true errors (``tests/test_short_strip.py``,
``scripts/short_strip_errors.py``, ``tests/test_roll.py``). They draw no scans.

:func:`turn_scan` turns a rendered scan by quarter turns (exactly: a permutation of its
pixels) and :func:`turned_px` carries its true pixel positions along: the scans an archive
laid on the scanner turned (``tests/test_turned.py``).
"""

from __future__ import annotations

import csv
import json
import shutil
from pathlib import Path

import numpy as np

from .truth import load_truth

__all__ = ["first_scans", "add_grid_check_points", "add_block_grid_check_points", "check_point_errors",
           "turn_scan", "turned_px", "turn_matrix"]


def first_scans(case: Path, dst: Path, camera: dict, n: int) -> Path:
    """The first ``n`` scans of a rendered case as a strip folder ``dst`` with ``camera``
    as its camera.json: its control, and the measurements on those scans."""
    dst.mkdir(parents=True)
    names = load_truth(case).images[:n]
    for name in names:
        shutil.copy2(case / "scans" / name, dst / name)
    shutil.copy2(case / "scans" / "control.csv", dst / "control.csv")
    with open(case / "scans" / "measurements.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    with open(dst / "measurements.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(r for r in rows if r["image"] in names)
    (dst / "camera.json").write_text(json.dumps(camera))
    return dst


def add_grid_check_points(case: Path, scans: Path, n: int, noise_px: float = 0.1, seed: int = 3) -> dict:
    """Check points on a grid of a third of the base over the strip of the first ``n``
    photos, appended to ``scans``' control.csv and measurements.csv.

    The grid stays off the flight line (on it a radial intersection is degenerate); each
    point is seen by two or more of those photos, at its pixel positions projected from the
    truth plus ``noise_px`` of Gaussian noise (stated as its sigma_px). Returns the true
    ``(X, Y)`` of each new point by id (``Q1``, ``Q2``, ...).
    """
    truth = load_truth(case)
    centres = np.array([p.center_m for p in truth.photos], float)[:n]
    base = float(np.median(np.diff(centres[:, 0])))
    line_y = float(centres[:, 1].mean())
    step = base / 3.0
    xs = np.arange(centres[0, 0] - base / 3.0, centres[-1, 0] + base / 3.0 + 1.0, step)
    ys = line_y + np.arange(-3, 4) * step
    grid = [(X, Y) for X in xs for Y in ys[np.abs(ys - line_y) > 0.2 * base]]
    true_xyz = _append_measured(truth, scans, grid, n, noise_px, np.random.default_rng(seed))
    return {pid: (X, Y) for pid, (X, Y, _) in true_xyz.items()}


def add_block_grid_check_points(case: Path, block: Path, noise_px: float = 0.1, seed: int = 3) -> dict:
    """Check points on a grid of a third of the base over a rendered block, appended to
    ``block``'s control.csv and measurements.csv (images named ``STRIP/SCAN``).

    The block's version of :func:`add_grid_check_points`: the grid spans every strip and
    the side laps, stays off each flight line, and each point is measured (projected from
    the truth plus ``noise_px`` of Gaussian noise) in every photo that sees it, two at
    least. Returns the true ``(X, Y, Z)`` of each new point by id (``Q1``, ``Q2``, ...).
    """
    truth = load_truth(case)
    rng = np.random.default_rng(seed)
    centres = np.array([p.center_m for p in truth.photos], float)
    strips = [name.split("/")[0] for name in truth.images]
    lines_y = np.array([centres[[s == t for s in strips], 1].mean() for t in dict.fromkeys(strips)])
    same = np.array([a == b for a, b in zip(strips, strips[1:])])
    base = float(np.median(np.abs(np.diff(centres[:, 0]))[same]))
    step = base / 3.0
    xs = np.arange(centres[:, 0].min() - step, centres[:, 0].max() + step + 1.0, step)
    ys = np.arange(lines_y.min() - 3 * step, lines_y.max() + 3 * step + 1.0, step)
    grid = [(X, Y) for X in xs for Y in ys[np.abs(ys[:, None] - lines_y[None]).min(1) > 0.2 * base]]
    return _append_measured(truth, block, grid, len(truth.images), noise_px, rng)


def _append_measured(truth, folder: Path, grid, n: int, noise_px: float, rng) -> dict:
    """Each grid point ``(X, Y)`` on the terrain, projected into the first ``n`` photos
    with ``noise_px`` of noise, kept where two or more see it: appended to ``folder``'s
    control.csv (role check) and measurements.csv; the true ``(X, Y, Z)`` by id."""
    true_xyz, control, meas = {}, [], []
    for X, Y in grid:
        Z = float(np.asarray(truth.height(np.array([X]), np.array([Y]))).ravel()[0])
        rows = [(name, truth.project(i, np.array([[X, Y, Z]]))[0]) for i, name in enumerate(truth.images[:n])]
        rows = [(name, px + rng.normal(0.0, noise_px, 2)) for name, px in rows if np.all(np.isfinite(px))]
        if len(rows) < 2:
            continue
        pid = f"Q{len(true_xyz) + 1}"
        true_xyz[pid] = (float(X), float(Y), Z)
        control.append(f"{pid},{X:.4f},{Y:.4f},{Z:.4f},check\n")
        meas += [f"{name},{pid},{px[0]:.4f},{px[1]:.4f},{noise_px}\n" for name, px in rows]
    with open(folder / "control.csv", "a") as fh:
        fh.writelines(control)
    with open(folder / "measurements.csv", "a") as fh:
        fh.writelines(meas)
    return true_xyz


def check_point_errors(out: Path, truth_xy: dict):
    """Every check point of a results folder's points.csv: ``(ids, errors, covariances)``,
    its error against ``truth_xy`` (m, an ``(n, 2)`` array) and its stated 2 x 2 covariance
    (``(n, 2, 2)``)."""
    d, cov, ids = [], [], []
    with open(Path(out) / "points.csv", newline="") as fh:
        for r in csv.DictReader(fh):
            if r["kind"] != "check":
                continue
            ids.append(r["id"])
            d.append([float(r["X"]) - truth_xy[r["id"]][0], float(r["Y"]) - truth_xy[r["id"]][1]])
            cxy = float(r["cXY"])
            cov.append([[float(r["sX"]) ** 2, cxy], [cxy, float(r["sY"]) ** 2]])
    return ids, np.array(d), np.array(cov)


def turn_scan(src: Path, dst: Path, quarter_turns: int) -> tuple[int, int]:
    """The TIFF scan ``src`` turned ``quarter_turns`` times by 90 degrees counter-clockwise on
    the screen (``numpy.rot90``), written to ``dst``; returns ``src``'s shape ``(rows, cols)``
    (for :func:`turned_px`)."""
    import tifffile

    img = tifffile.imread(src)
    tifffile.imwrite(dst, np.ascontiguousarray(np.rot90(img, quarter_turns % 4)))
    return int(img.shape[0]), int(img.shape[1])


def turned_px(px: np.ndarray, shape: tuple[int, int], quarter_turns: int) -> np.ndarray:
    """Pixel positions ``(N, 2)`` as ``(col, row)`` of a scan of ``shape`` ``(rows, cols)``,
    where they lie on the scan turned as :func:`turn_scan` turns it."""
    px = np.array(px, float).reshape(-1, 2)
    rows, cols = shape
    for _ in range(quarter_turns % 4):   # one counter-clockwise quarter: (c, r) -> (r, cols - 1 - c)
        px = np.column_stack([px[:, 1], cols - 1 - px[:, 0]])
        rows, cols = cols, rows
    return px


def turn_matrix(shape: tuple[int, int], quarter_turns: int) -> np.ndarray:
    """Pixels ``(col, row, 1)`` of a scan of ``shape`` to pixels of it turned as
    :func:`turn_scan` turns it (3 x 3): a true ``pixel_to_film`` ``P`` becomes
    ``P @ inv(turn_matrix(...))`` on the turned scan."""
    rows, cols = shape
    T = np.eye(3)
    for _ in range(quarter_turns % 4):   # (c, r) -> (r, cols - 1 - c)
        T = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, cols - 1.0], [0.0, 0.0, 1.0]]) @ T
        rows, cols = cols, rows
    return T
