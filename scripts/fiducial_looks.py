"""Fiducial centres against truth on the rendered looks of real cameras' frames, with no hint and with one.

Renders (once, cached like the tests: ``$RADTRI_TEST_CACHE`` or ``.radtri-cache``) the
cases of ``tests/test_fiducials_appearance.py`` and runs the fiducial stage on each
with the shape hint removed from camera.json, and with the renderer's hint::

    python scripts/fiducial_looks.py

Prints per look and run: marks found / rendered, centre error RMS / max (px), the
verdict; and the CPU time of the stage with no hint and with the hint (same process).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from conftest import render_cached  # noqa: E402
from test_fiducials_appearance import APPEARANCES, BASE, U_NOTCHES, V_NOTCHES, _no_hint  # noqa: E402

from pipeline.camera import load_camera  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import interior_orientation  # noqa: E402
from pipeline.synth import load_truth  # noqa: E402


def _errors_px(io, true_px) -> np.ndarray:
    return np.array([np.hypot(m.col_px - true_px[m.id][0], m.row_px - true_px[m.id][1])
                     for m in io.marks if m.status == "ok" and m.id in true_px])


def main() -> None:
    print(f"{'look':44s} {'no hint: found rms/max px status':36s} {'hint: found rms/max px status':34s} cpu s")
    # U notches with no hint are unverified by design: within the fit's reach a U's bottom is a
    # dot's edge, so only the hint can say which point is the mark's (the centres are printed).
    looks = {**APPEARANCES, "v-notches": V_NOTCHES, "u-notches": U_NOTCHES}
    for name, overrides in looks.items():
        case = render_cached("nominal", **BASE, **overrides)
        truth = load_truth(case)
        hinted = load_camera(case / "scans" / "camera.json")
        scan_path = case / "scans" / truth.images[0]
        cells, cpu = [], []
        for camera in (_no_hint(hinted), hinted):
            t0 = time.process_time()
            io = interior_orientation(open_scan(scan_path), camera)
            cpu.append(time.process_time() - t0)
            errs = _errors_px(io, truth.fiducials_px[0])
            cells.append(f"{len(errs)}/{len(truth.fiducials_px[0])} {np.sqrt(np.mean(errs ** 2)):.4f}/"
                         f"{errs.max():.4f} {io.status}")
        print(f"{name:44s} {cells[0]:36s} {cells[1]:34s} {cpu[0]:.2f} / {cpu[1]:.2f}")


if __name__ == "__main__":
    main()
