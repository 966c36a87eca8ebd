"""A wrong focal length told from a right one? (issue 20, 20i; docs/parallax.md)

Stages 3-5 of rendered strips and blocks run with camera.json's focal length
changed by each factor, against the render's truth: sigma0 of the relative
orientations, the levelling's and the bundle's height-control residuals, the check
points, phi/omega against truth, and the focal-length check of the levelling step
(:func:`pipeline.stages.parallax.focal_check`).

Observations:

* ``--obs truth`` (default): cast from the truth (tie points on a grid of every
  photo, 0.05 px noise; the control at its true pixels plus 0.02 px, as
  ``tests/block_runs.truth_observations``); the cases are rendered *without their
  scans* (geometry only, into ``--work``): quick, any number of seeds;
* ``--obs matched``: the scans rendered (the tests' cache, ``$RADTRI_TEST_CACHE``),
  stages 1-2 run once through the orchestrator with the right camera, its tie points
  and interior orientations then through stages 3-5 with each focal length (the
  matching itself does not use the focal length).

Usage::

    python scripts/focal_check.py --cases nominal hard block --seeds 0 1 2
    python scripts/focal_check.py --cases nominal --obs matched --factors -0.05 0 0.05
    python scripts/focal_check.py --cases nominal --no-height   # control without Z
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tests"))

FACTORS = (-0.40, -0.05, -0.01, 0.0, 0.01, 0.05, 0.40)
BLOCK_2x3 = dict(n_strips=2, n_photos=3, n_control=10, n_check=6, scan_size_px=800)


@contextlib.contextmanager
def geometry_only():
    """Render cases without drawing their scans or texture (truth and inputs only)."""
    from pipeline.synth import block, render

    class _NoScan:
        def __init__(self, *a, **k):
            pass

        def block(self, r0, r1):
            return None

    saved = (render._ScanRenderer, render._write_scan, render._preview, render._to_samples, render.ground_model)
    gm = render.ground_model
    render._ScanRenderer = _NoScan
    def no_scan(path, blocks, case):       # an empty file: the folder lists the scan
        for _ in blocks:
            pass
        Path(path).write_bytes(b"")

    render._write_scan = no_scan
    render._preview = lambda *a, **k: None
    render._to_samples = lambda dn, case: None
    render.ground_model = lambda case, seed=0, texture=True: gm(case, seed, texture=False)
    bgm = block._block_ground
    block._block_ground = lambda case, seed, texture=True: bgm(case, seed, texture=False)
    try:
        yield
    finally:
        (render._ScanRenderer, render._write_scan, render._preview, render._to_samples,
         render.ground_model) = saved
        block._block_ground = bgm


def case_dir(case: str, seed: int, work: Path, obs: str) -> Path:
    """The folder of a rendered case: ``scans/`` (a strip) or ``block/``, and truth.json."""
    if obs == "matched":
        from conftest import render_block_cached, render_cached

        if case.startswith("block"):
            return render_block_cached("block-2x3-800", seed=seed, **BLOCK_2x3)
        return render_cached(case, seed=seed)
    from pipeline.synth import render_case
    from pipeline.synth.block import render_block_case

    d = work / f"{case}-{seed}"
    if not (d / "truth.json").is_file():
        with geometry_only():
            if case.startswith("block"):
                render_block_case(d, seed=seed, **BLOCK_2x3)
            else:
                render_case(case, d, seed=seed)
    return d


def observations(d: Path, truth, project, obs: str, seed: int, work: Path):
    """Observations and interior orientations of every image."""
    from pipeline.types import InteriorOrientation

    if obs == "truth":
        from block_runs import truth_observations

        ios = [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
               for i, im in enumerate(truth.images)]
        return truth_observations(truth, project, n_grid=20, seed=100 + seed), ios
    from pipeline.batch import RunOptions, run_project

    out = work / f"run-{d.name}"
    state = run_project(d / ("block" if project.is_block else "scans"),
                        RunOptions(out_dir=out, workers=1, progress="none", block=project.is_block))
    assert state.observations is not None, [str(p) for p in state.failures]
    return state.observations, [state.ios[n] for n in state.segment]


def stages_3_to_5(truth, project, obs, ios, cameras):
    """Photo coordinates, relative orientations, levelling and bundle, tilts, ground."""
    from pipeline.stages import adjustment, tilt
    from pipeline.stages.parallax import orient_block, orient_strip, relative_orientation
    from pipeline.stages.photo import photo_coordinates

    coords = photo_coordinates(obs, ios, cameras)
    n = len(truth.images)
    if project.is_block:
        strip = [project.strip_of(im) for im in truth.images]
        forward = [(i, i + 1) for i in range(n - 1) if strip[i] == strip[i + 1]]
        X = np.array([p.center_m[0] for p in truth.photos])
        side = [(i, j) for i in range(n) for j in range(n) if strip[j] == strip[i] + 1
                and abs(X[i] - X[j]) < 300]
        ros = [relative_orientation(coords, i, j) for i, j in forward + side]
        so = orient_block(coords, ros, list(project.control))
        vertical = tilt.correct_tilts(coords, so.photos, cameras, pairs=forward)
        adj = adjustment.triangulate_block(vertical, list(project.control), so)
    else:
        ros = [relative_orientation(coords, i, i + 1) for i in range(n - 1)]
        so = orient_strip(coords, ros, list(project.control))
        vertical = tilt.correct_tilts(coords, so.photos, cameras)
        adj = adjustment.triangulate(vertical, list(project.control), levelling=so)
    return ros, so, adj


def scaled(camera, factor: float):
    return dataclasses.replace(camera, focal_mm=round(camera.focal_mm * (1.0 + factor), 4))


def one_case(case: str, seed: int, factors, obs_kind: str, work: Path, no_height: bool) -> list[dict]:
    from pipeline.project import load_block, load_project
    from pipeline.synth import load_truth

    d = case_dir(case, seed, work, obs_kind)
    truth = load_truth(d)
    is_block = (d / "block").is_dir()
    project = load_block(d / "block") if is_block else load_project(d / "scans")
    if no_height:
        project = dataclasses.replace(project, control=[dataclasses.replace(c, Z_m=None) for c in project.control])
    obs, ios = observations(d, truth, project, obs_kind, seed, work)
    rows = []
    for fac in factors:
        # a block: the last strip's camera wrong (a strip camera of its own), the rest right
        if is_block:
            last = project.strips[-1]
            cams = [scaled(project.camera_of(im), fac) if im in last else project.camera_of(im)
                    for im in truth.images]
        else:
            cams = scaled(project.camera, fac)
        row = {"case": case, "seed": seed, "factor": fac, "obs": obs_kind}
        try:
            ros, so, adj = stages_3_to_5(truth, project, obs, ios, cams)
        except Exception as exc:      # a wrong camera may fail a stage: that is a result too
            row["failed"] = f"{type(exc).__name__}: {exc}"[:200]
            rows.append(row)
            continue
        err = np.array([[o.phi_rad - t.phi_rad, o.omega_rad - t.omega_rad]
                        for o, t in zip(so.photos, truth.photos)])
        sig = np.array([[o.sigma_phi_rad, o.sigma_omega_rad] for o in so.photos])
        chk = np.hypot(*np.asarray(adj.check_difference_m).reshape(-1, 2).T) / truth.gsd_m
        fc = so.extra["focal_check"]
        row.update(ro_sigma0=float(np.mean([r.sigma0 for r in ros])),
                   ro_sigma0_max=float(np.max([r.sigma0 for r in ros])),
                   ypar_um=float(np.mean([r.y_parallax_rms_um for r in ros])),
                   levelling_rms_m=so.extra.get("levelling_rms_m"), control_rms_m=so.extra.get("control_rms_m"),
                   bundle_sigma0=so.sigma0, tilt_err_max=float(np.abs(err).max()),
                   tilt_z_max=float((np.abs(err) / sig).max()),
                   check_max_gsd=float(chk.max()) if len(chk) else None,
                   strip_sigma0=float(adj.sigma0), status=fc["status"], reason=fc["reason"],
                   cams=[{k: c.get(k) for k in ("focal_mm", "estimate_mm", "sigma_mm", "z", "off")}
                         for c in fc["cameras"]], relief_m=fc["relief_m"])
        rows.append(row)
        print(line(row), flush=True)
    return rows


def line(r: dict) -> str:
    if "failed" in r:
        return f"{r['case']:8s} s{r['seed']} {100 * r['factor']:+6.1f}%  FAILED {r['failed']}"
    c = r["cams"][-1]
    est = (f"f {c['estimate_mm']:.2f}+-{c['sigma_mm']:.2f} ({c['z']:+.1f}s)" if c.get("estimate_mm") is not None
           else "f -")
    lev = r["levelling_rms_m"][2] if r["levelling_rms_m"] else float("nan")
    ctl = r["control_rms_m"][2] if r["control_rms_m"] else float("nan")
    return (f"{r['case']:8s} s{r['seed']} {100 * r['factor']:+6.1f}%  RO s0 {r['ro_sigma0']:.2f} "
            f"ypar {r['ypar_um']:.2f}um  levZ {lev:.3f}m  ctlZ {ctl:.3f}m  bundle s0 {r['bundle_sigma0']:.2f}  "
            f"tilt {r['tilt_err_max']:.1e} ({r['tilt_z_max']:.1f}s)  check {r['check_max_gsd'] or 0:.3f}GSD  "
            f"{est}  -> {r['status']}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cases", nargs="+", default=["nominal", "hard", "block"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0])
    ap.add_argument("--factors", nargs="+", type=float, default=list(FACTORS))
    ap.add_argument("--obs", choices=("truth", "matched"), default="truth")
    ap.add_argument("--no-height", action="store_true", help="control.csv's heights left out")
    ap.add_argument("--work", type=Path, default=None, help="folder for geometry-only renders and runs")
    ap.add_argument("--json", type=Path, default=None, help="write every row here")
    a = ap.parse_args(argv)
    work = a.work or Path(tempfile.mkdtemp(prefix="focal-check-"))
    work.mkdir(parents=True, exist_ok=True)
    rows = []
    for case in a.cases:
        for seed in a.seeds:
            rows += one_case(case, seed, a.factors, a.obs, work, a.no_height)
    # detection table: per case and factor, how many seeds named it
    print("\ncase      factor   named off / runs   cannot be checked")
    for case in a.cases:
        for fac in a.factors:
            rs = [r for r in rows if r["case"] == case and r["factor"] == fac]
            off = sum(r.get("status") == "off" for r in rs)
            cbc = sum(r.get("status") == "cannot be checked" for r in rs)
            failed = sum("failed" in r for r in rs)
            print(f"{case:8s} {100 * fac:+6.1f}%   {off} / {len(rs)}" + (f" ({failed} failed)" if failed else "")
                  + f"   {cbc}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
