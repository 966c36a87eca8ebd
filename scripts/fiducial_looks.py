"""Fiducial centres against truth on the rendered looks of real cameras' frames, no hint.

Renders (once, cached like the tests: ``$RADTRI_TEST_CACHE`` or ``.radtri-cache``) the
cases of ``tests/test_fiducials_appearance.py`` and runs the fiducial stage on each
with the shape hint removed from camera.json::

    python scripts/fiducial_looks.py

Prints per look: marks found / rendered, centre error RMS and max (px), the verdict,
and the CPU time of the stage with no hint and with the renderer's hint (same process).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from conftest import render_cached  # noqa: E402
from test_fiducials_appearance import APPEARANCES, BASE, U_NOTCHES, _no_hint  # noqa: E402

from pipeline.camera import load_camera  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import interior_orientation  # noqa: E402
from pipeline.synth import load_truth  # noqa: E402


def main() -> None:
    print(f"{'look':44s} found  rms px  max px  status      cpu s (no hint / hint)")
    # U notches with no hint: centred off their apex, so the verdict must not be ok (the
    # centres are printed as they are, to keep the size of the problem visible)
    for name, overrides in {**APPEARANCES, "u-notches (no hint: must not be ok)": U_NOTCHES}.items():
        case = render_cached("nominal", **BASE, **overrides)
        truth = load_truth(case)
        hinted = load_camera(case / "scans" / "camera.json")
        scan_path = case / "scans" / truth.images[0]
        t0 = time.process_time()
        io = interior_orientation(open_scan(scan_path), _no_hint(hinted))
        t1 = time.process_time()
        interior_orientation(open_scan(scan_path), hinted)
        t2 = time.process_time()
        true_px = truth.fiducials_px[0]
        errs = np.array([np.hypot(m.col_px - true_px[m.id][0], m.row_px - true_px[m.id][1])
                         for m in io.marks if m.status == "ok"])
        print(f"{name:44s} {len(errs)}/{len(true_px)}   {np.sqrt(np.mean(errs ** 2)):.4f}  {errs.max():.4f}  "
              f"{io.status:10s}  {t1 - t0:.2f} / {t2 - t1:.2f}")


if __name__ == "__main__":
    main()
