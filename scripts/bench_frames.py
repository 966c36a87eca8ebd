"""Benchmark of ``--export frames`` on a big scan: time, peak memory, and the
resampled frame's fiducial marks against the certificate.

Resamples one scan of a rendered case (default: the renderer's ``big`` case, 11,500
px 16-bit scans at 20 um, rendered once into ``--cache``) into its camera frame with
the interior orientation the fiducial stage finds, then finds the marks in the
frame::

    python scripts/bench_frames.py                 # the big case
    python scripts/bench_frames.py --case nominal  # 2,000 px

Figures: time of the resampling (s, wall clock and CPU), peak of the numpy/Python
allocations during it (``tracemalloc``, MB) against the size of the scan as float32,
the process's peak resident size (MB), and the fiducial marks found in the frame
against their certificate positions (px, max).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.camera import load_camera  # noqa: E402
from pipeline.export import fiducials_frame_px, frame_spec, resample_frame  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import interior_orientation  # noqa: E402


def _case_dir(name: str, cache: Path) -> Path:
    """The case as the tests' conftest renders and caches it."""
    sys.path.insert(0, str(ROOT / "tests"))
    os.environ.setdefault("RADTRI_TEST_CACHE", str(cache))
    from conftest import render_cached
    return render_cached(name)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="big")
    ap.add_argument("--cache", type=Path, default=Path(os.environ.get("RADTRI_TEST_CACHE", ROOT / ".radtri-cache")))
    ap.add_argument("--undistort", action="store_true")
    args = ap.parse_args()
    case = _case_dir(args.case, args.cache)
    scans = case / "scans"
    camera = load_camera(scans / "camera.json")
    name = sorted(p.name for p in scans.glob("*.tif"))[0]
    scan = open_scan(scans / name)
    t0 = time.perf_counter()
    io = interior_orientation(scan, camera)
    t_io = time.perf_counter() - t0
    spec = frame_spec(camera, [io], undistort=args.undistort)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "frame.tif"
        tracemalloc.start()
        w0, c0 = time.perf_counter(), time.process_time()
        resample_frame(scan, io, camera, spec, path)
        wall, cpu = time.perf_counter() - w0, time.process_time() - c0
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
        frame = open_scan(path)
        found = interior_orientation(frame, camera)
        want = fiducials_frame_px(camera, spec)
        err = [float(np.hypot(m.col_px - want[m.id][0], m.row_px - want[m.id][1]))
               for m in found.marks if m.status == "ok"]
        size_mb = path.stat().st_size / 1e6
    print(json.dumps({
        "case": args.case, "scan": name, "scan_px": list(scan.shape), "dtype": str(scan.dtype),
        "frame_px": [spec.rows, spec.cols], "frame_pixel_um": spec.pixel_mm * 1e3, "frame_mb": round(size_mb, 1),
        "interior_orientation_s": round(t_io, 1), "resample_wall_s": round(wall, 1), "resample_cpu_s": round(cpu, 1),
        "resample_peak_alloc_mb": round(peak / 1e6, 1),
        "scan_as_float32_mb": round(scan.shape[0] * scan.shape[1] * 4 / 1e6, 1),
        "max_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3, 1),
        "frame_fiducials_found": len(err), "frame_fiducial_max_error_px": round(max(err), 4) if err else None,
    }, indent=1))


if __name__ == "__main__":
    main()
