"""The command-line runs of rendered blocks that the block tests share (memoised per
session, like :mod:`e2e_runs`): the block, its strips one by one on the same control,
and variants that reuse the block's results cache."""

from __future__ import annotations

import csv
import os
import shutil
from pathlib import Path

import numpy as np

from e2e_runs import Run, radtri


def link_tree(src: Path, dst: Path, rename: dict | None = None) -> Path:
    """A copy of a block folder with its scans hard-linked (same name, size and mtime:
    the results cache of a run on ``src`` applies); ``rename`` maps strip folders."""
    rename = rename or {}
    dst.mkdir(parents=True)
    for p in sorted(src.iterdir()):
        if p.is_dir():
            d = dst / rename.get(p.name, p.name)
            d.mkdir()
            for f in p.iterdir():
                os.link(f, d / f.name)
        else:
            shutil.copy2(p, dst / p.name)
    return dst


def link_cache(src_out: Path, dst_out: Path) -> Path:
    """``dst_out/cache`` as hard links to the entries of the results folder ``src_out``
    (a run replaces entries by renaming, never writes into one: ``src_out`` is left as it was)."""
    shutil.copytree(src_out / "cache", dst_out / "cache", copy_function=os.link)
    return dst_out


def run_block(case_dir: Path, work: Path, *extra: str, block: Path | None = None,
              cache_from: Path | None = None) -> Run:
    """``radtri run BLOCK --block`` (--workers 2); ``cache_from``: a results folder whose
    cache is copied first (the scans' own stages are then reused)."""
    block = block or case_dir / "block"
    out = work / "out"
    if cache_from is not None:
        shutil.copytree(cache_from / "cache", out / "cache")
    rc, so, se, sec = radtri("run", block, "--block", "--out", out, "--workers", "2", *extra)
    return Run(case_dir, block, out, rc, so, se, sec)


def split_into_strips(block: Path, dst: Path) -> Path:
    """The block as a folder of strip projects: each strip with the block's camera and
    control and its own rows of measurements.csv (``image`` = the scan's name)."""
    with open(block / "measurements.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    for strip in sorted(p for p in block.iterdir() if p.is_dir()):
        d = dst / strip.name
        d.mkdir(parents=True)
        for f in strip.iterdir():
            os.link(f, d / f.name)
        shutil.copy2(block / "camera.json", d)
        shutil.copy2(block / "control.csv", d)
        with open(d / "measurements.csv", "w", newline="") as fh:
            w = csv.writer(fh)
            w.writerow(["image", "id", "col", "row", "sigma_px"])
            for r in rows:
                if r["image"].startswith(strip.name + "/"):
                    w.writerow([r["image"].split("/", 1)[1], r["id"], r["col"], r["row"], r["sigma_px"]])
    return dst


def angle_errors(report: dict, truth, prefix: str = "") -> dict:
    """image -> (phi error, omega error, sigma phi, sigma omega), rad, against the truth."""
    index = {n: i for i, n in enumerate(truth.images)}
    out = {}
    for im in report["images"]:
        if im.get("phi") is None:
            continue
        p = truth.photos[index[prefix + im["name"]]]
        out[prefix + im["name"]] = (im["phi"] - p.phi_rad, im["omega"] - p.omega_rad,
                                    im["sigma_phi"], im["sigma_omega"])
    return out


def check_errors_m(report: dict) -> dict:
    """Check point id -> planimetric error (m), and id -> predicted (m) where given."""
    return {c["id"]: float(np.hypot(c["dX"], c["dY"])) for c in report["adjustment"]["check"]}


_RUNS: dict[str, Run] = {}


def memo(name: str, make) -> Run:
    if name not in _RUNS:
        _RUNS[name] = make()
    return _RUNS[name]


def truth_observations(truth, project, n_grid: int = 24, seed: int = 3):
    """Observations of a rendered block cast from its truth (the image stages left out):
    tie points on an ``n_grid`` x ``n_grid`` grid of film positions of every photo,
    cast onto the terrain and into every photo that sees them (0.05 px noise), and the
    control/check points of measurements.csv at their true pixels (0.02 px)."""
    from pipeline.geometry import apply_homogeneous
    from pipeline.project import measurements_to_observations
    from pipeline.types import Observations

    rng = np.random.default_rng(seed)
    half = 0.5 * float(truth.camera.format_mm[0]) - 3.0
    g = np.linspace(-half, half, n_grid)
    film = np.array(np.meshgrid(g, g)).reshape(2, -1).T
    n = len(truth.images)
    P = np.concatenate([truth.pixel_to_ground(k, apply_homogeneous(truth.film_to_pixel[k], film)) for k in range(n)])
    ids_all = np.array([f"t{i}" for i in range(len(P))])
    parts = []
    for k in range(n):
        px = truth.project(k, P)
        ok = np.isfinite(px).all(1)
        parts.append(Observations(truth.images, ids_all[ok], np.full(ok.sum(), k),
                                  px[ok] + rng.normal(0, 0.05, (ok.sum(), 2)),
                                  np.tile(np.eye(2) * 0.05 ** 2, (ok.sum(), 1, 1))))
    meas = measurements_to_observations(project.measurements, truth.images)
    true_px = np.array([truth.measurements_true_px[(truth.images[i], p)] for i, p in zip(meas.image_index, meas.point_id)])
    parts.append(Observations(truth.images, meas.point_id, meas.image_index,
                              true_px + rng.normal(0, 0.02, true_px.shape), np.tile(np.eye(2) * 0.02 ** 2, (len(true_px), 1, 1))))
    return Observations.concatenate(parts)
