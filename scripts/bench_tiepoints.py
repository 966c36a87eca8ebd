"""Benchmark: the plain OpenCV tie points a user would write vs. this matcher.

Both run on the same rendered pair (photos 1 and 2 of a strip); accuracy is the
error of each match against the renderer's exact geometry: for a match (p, q),
``q - truth.project(1, truth.pixel_to_ground(0, p))``. Each method runs in its
own process so that its peak memory (max RSS) is its own.

    python scripts/bench_tiepoints.py --case nominal            # 2,000 px
    python scripts/bench_tiepoints.py --case big                # 11,500 px
    python scripts/bench_tiepoints.py --case-dir PATH           # an already rendered case

The plain approach: full-resolution SIFT on both scans (8-bit stretch), FLANN
matching with Lowe's ratio test (0.8), RANSAC fundamental matrix (1 px), the
inliers as tie points.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _truth_errors(case: Path, p_left: np.ndarray, q_right: np.ndarray) -> np.ndarray:
    from pipeline.synth import load_truth

    truth = load_truth(case)
    true = truth.project(1, truth.pixel_to_ground(0, p_left))
    return q_right - true


def run_opencv(case: Path) -> dict:
    import cv2

    from pipeline.synth import load_truth

    truth = load_truth(case)
    cv2.setRNGSeed(0)
    t0 = time.perf_counter()
    imgs = []
    for name in truth.images[:2]:
        img = cv2.imread(str(case / "scans" / name), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        imgs.append(img)
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(imgs[0], None)
    k2, d2 = sift.detectAndCompute(imgs[1], None)
    # FLANN as in OpenCV's tutorial (brute force on 10^5..10^6 descriptors of a big
    # scan would take hours).
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
    knn = flann.knnMatch(d1, d2, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    p = np.float64([k1[m.queryIdx].pt for m in good])
    q = np.float64([k2[m.trainIdx].pt for m in good])
    F, mask = cv2.findFundamentalMat(p, q, cv2.FM_RANSAC, 1.0, 0.999)
    inl = mask.ravel().astype(bool)
    seconds = time.perf_counter() - t0
    err = _truth_errors(case, p[inl], q[inl])
    return _figures("opencv SIFT full-res + ratio + RANSAC", err, seconds, int(inl.sum()))


def run_matcher(case: Path, grid_cells: int) -> dict:
    import torch

    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import TiePointParams, match_pair
    from pipeline.synth import load_truth
    from pipeline.types import InteriorOrientation

    torch.set_num_threads(int(os.environ.get("BENCH_THREADS", "2")))
    truth = load_truth(case)
    ios = [InteriorOrientation(truth.images[i], "projective", np.asarray(truth.pixel_to_film[i], float),
                               (), 0.0, 0.0, (0.0, 0.0)) for i in (0, 1)]
    t0 = time.perf_counter()
    scans = [open_scan(case / "scans" / truth.images[i]) for i in (0, 1)]
    pm = match_pair(scans[0], scans[1], ios[0], ios[1], truth.camera,
                    params=TiePointParams(grid_cells=grid_cells))
    seconds = time.perf_counter() - t0
    # Points of either photo: error of the matched observation against truth.
    err = np.zeros((len(pm), 2))
    for side, (src, dst) in enumerate(((0, 1), (1, 0))):
        m = pm.reference == side
        p, q = (pm.px_left[m], pm.px_right[m]) if side == 0 else (pm.px_right[m], pm.px_left[m])
        err[m] = q - truth.project(dst, truth.pixel_to_ground(src, p))
    out = _figures(f"radtri coarse-to-fine LSM (grid {grid_cells})", err, seconds, len(pm))
    out["median_predicted_sigma_px"] = float(np.median(pm.sigma_px))
    return out


def _figures(method: str, err: np.ndarray, seconds: float, n: int) -> dict:
    ok = np.isfinite(err).all(axis=1)
    e = err[ok]
    d = np.linalg.norm(e, axis=1)
    return {"method": method, "points": n, "seconds": round(seconds, 2),
            "rms_px_per_axis": float(np.sqrt((e ** 2).mean())) if len(e) else float("nan"),
            "median_px": float(np.median(d)) if len(d) else float("nan"),
            "p99_px": float(np.quantile(d, 0.99)) if len(d) else float("nan"),
            "over_0.5px": int((d > 0.5).sum()), "over_1px": int((d > 1.0).sum()),
            "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="nominal", help="renderer case (nominal: 2,000 px, big: 11,500 px)")
    ap.add_argument("--case-dir", type=Path, help="use this rendered case instead of rendering")
    ap.add_argument("--cache", type=Path, default=ROOT / ".radtri-cache", help="where rendered cases are kept")
    ap.add_argument("--grid", type=int, default=48, help="reference grid cells (TiePointParams.grid_cells)")
    ap.add_argument("--only", choices=["opencv", "matcher"], help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.only:
        res = run_opencv(args.case_dir) if args.only == "opencv" else run_matcher(args.case_dir, args.grid)
        print(json.dumps(res))
        return 0
    case = args.case_dir
    if case is None:
        os.environ.setdefault("RADTRI_TEST_CACHE", str(args.cache))
        from tests.conftest import render_cached

        t0 = time.perf_counter()
        case = render_cached(args.case, n_photos=2)
        print(f"case {args.case}: {case} ({time.perf_counter() - t0:.0f} s to render or find)")
    rows = []
    for method in ("opencv", "matcher"):
        cmd = [sys.executable, __file__, "--only", method, "--case-dir", str(case), "--grid", str(args.grid)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            print(proc.stderr[-2000:], file=sys.stderr)
            why = proc.stderr.strip().splitlines()[-1:] or [
                f"exit status {proc.returncode}" + (" (killed: out of memory?)" if proc.returncode in (-9, 137) else "")]
            rows.append({"method": method, "error": why})
            continue
        rows.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    from pipeline.scan import open_scan
    from pipeline.synth import load_truth

    shape = open_scan(case / "scans" / load_truth(case).images[0]).shape
    print(f"pair: {case.name}, scans {shape[1]} x {shape[0]} px")
    keys = ["points", "rms_px_per_axis", "median_px", "p99_px", "over_0.5px", "over_1px",
            "seconds", "peak_rss_mb"]
    print(f"{'method':48s} " + " ".join(f"{k:>15s}" for k in keys))
    for r in rows:
        if "error" in r:
            print(f"{r['method']:48s} failed: {r['error']}")
            continue
        print(f"{r['method']:48s} " + " ".join(
            f"{r[k]:15.4f}" if isinstance(r[k], float) else f"{r[k]:15d}" for k in keys))
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
