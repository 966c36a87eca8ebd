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
    python scripts/focal_check.py --cases block-2cams --factors 0 0.4
        # 20e's 2 x 3 block, strip 2 flown with 213.74 mm: each strip's own camera (0),
        # the top-level 153.012 mm camera for both (0.4)
"""

from __future__ import annotations

import argparse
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


def case_dir(case: str, seed: int, work: Path, obs: str) -> Path:
    """The folder of a rendered case: ``scans/`` (a strip) or ``block/``, and truth.json."""
    if obs == "matched":
        from conftest import render_block_cached, render_cached

        if case.startswith("block"):
            return render_block_cached("block-2x3-800", seed=seed, **BLOCK_2x3)
        return render_cached(case, seed=seed)
    from focal_cases import geometry_case

    if case == "block-2cams":
        from test_block_cameras import CASE

        return geometry_case(work, case, seed, **CASE)
    return geometry_case(work, case, seed, **(BLOCK_2x3 if case.startswith("block") else {}))


def observations(d: Path, truth, project, obs: str, seed: int, work: Path):
    """Observations and interior orientations of every image."""
    if obs == "truth":
        from block_runs import truth_observations
        from focal_cases import truth_ios

        return truth_observations(truth, project, n_grid=20, seed=100 + seed), truth_ios(truth)
    from pipeline.batch import RunOptions, run_project

    out = work / f"run-{d.name}"
    state = run_project(d / ("block" if project.is_block else "scans"),
                        RunOptions(out_dir=out, workers=1, progress="none", block=project.is_block))
    assert state.observations is not None, [str(p) for p in state.failures]
    return state.observations, [state.ios[n] for n in state.segment]


def one_case(case: str, seed: int, factors, obs_kind: str, work: Path, no_height: bool) -> list[dict]:
    from focal_cases import scaled, stages_3_to_5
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
        if case == "block-2cams":     # 20e's block: strip 2 flown with a 213.74 mm cone
            cams = [project.camera if fac else project.camera_of(im) for im in truth.images]
            if fac and fac != 0.40:
                continue                 # a nonzero factor: the top-level camera for both strips
        elif is_block:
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
        changed = truth.images[-1]
        row["changed"] = next(k for k, c in enumerate(fc["cameras"]) if changed in c["images"])
        rows.append(row)
        print(line(row), flush=True)
    return rows


def line(r: dict) -> str:
    if "failed" in r:
        return f"{r['case']:8s} s{r['seed']} {100 * r['factor']:+6.1f}%  FAILED {r['failed']}"
    est = " ".join(f"f {c['focal_mm']:g}: {c['estimate_mm']:.2f}+-{c['sigma_mm']:.2f} ({c['z']:+.1f}s)"
                   if c.get("estimate_mm") is not None else f"f {c['focal_mm']:g}: -" for c in r["cams"])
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
            # z of the camera whose focal length was changed (a block: its last strip's)
            z = np.array([r["cams"][r["changed"]]["z"] for r in rs if r.get("cams")
                          and r["cams"][r["changed"]].get("z") is not None])
            zs = f"   z mean {z.mean():+.2f} sd {z.std(ddof=1) if len(z) > 1 else 0:.2f} max|z| {np.abs(z).max():.1f}" \
                if len(z) else ""
            print(f"{case:8s} {100 * fac:+6.1f}%   {off} / {len(rs)}" + (f" ({failed} failed)" if failed else "")
                  + f"   {cbc}" + zs)
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1, default=float))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
