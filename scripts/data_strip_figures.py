"""The data strip's density ratios (densest side over the next) that
``pipeline.stages.fiducials.turn.find_data_strip`` sees: on rendered scans turned four ways
(each with its true interior orientation) and on the Canberra development frames (with the
interior orientation of their labelled marks).

    python scripts/data_strip_figures.py --case-dir CASE [CASE ...] \\
        [--labels ../shared/realdata/canberra] [--frames /tmp/radtri-realframes/canberra]

``CASE``: a rendered case folder (``scans/`` and ``truth.json``, e.g. from the test cache).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.camera import camera_from_dict, load_camera  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import fit_interior_orientation, turn  # noqa: E402
from pipeline.synth import load_truth  # noqa: E402
from pipeline.synth.substrip import turn_matrix, turn_scan  # noqa: E402
from pipeline.types import FiducialMark, InteriorOrientation  # noqa: E402

SEEN = ["left", "bottom", "right", "top"]      # the render's strip (left) on the scan turned k times


def label_side(what: str) -> str | None:
    """The side a label's ``what`` text puts the data strip on."""
    low = what.lower()
    for side in ("left", "right", "bottom", "top"):
        if any(f"data strip {w} {side}" in low for w in ("on the", "at the", "is at the")) or \
                f"altimeter) on the {side}" in low:
            return side
    return None


def renders(cases: list[Path]) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        for case in cases:
            truth = load_truth(case)
            cam = camera_from_dict({**load_camera(case / "scans" / "camera.json").to_dict(), "data_strip": "left"})
            ratios, right = [], 0
            for i, name in enumerate(truth.images):
                for k in range(4):
                    dst = Path(tmp) / f"{k}_{name}"
                    shape = turn_scan(case / "scans" / name, dst, k)
                    H = np.asarray(truth.pixel_to_film[i]) @ np.linalg.inv(turn_matrix(shape, k))
                    pix_um = 1e3 * float(np.sqrt(abs(np.linalg.det(H[:2, :2]))))
                    io = InteriorOrientation(name, "affine", H, (), 0.0, 0.0, (pix_um, pix_um))
                    st = turn.find_data_strip(open_scan(dst), cam, io)
                    ratios.append(st.ratio)
                    right += st.screen_side == SEEN[k] and st.clear
            print(f"{case.name}: {len(ratios)} scans, the side right and clear on {right}, "
                  f"densest over the next {min(ratios):.1f}-{max(ratios):.1f}")


def real(labels: Path, frames: Path) -> None:
    for path in sorted(labels.glob("*.json")):
        label = json.loads(path.read_text())
        cam = camera_from_dict({**label["camera"], "data_strip": "left"})
        marks = [FiducialMark(k, *label["marks"][k], "ok") if k in label["marks"] else
                 FiducialMark(k, float("nan"), float("nan"), "missing") for k in cam.fiducial_ids]
        io = fit_interior_orientation(label["frame"], marks, cam)
        st = turn.find_data_strip(open_scan(frames / label["frame"]), cam, io)
        dens = {s: (round(v, 2) if v is not None else None) for s, v in st.density.items()}
        print(f"{path.stem}: label {label_side(label['what'])}, found {st.screen_side}, ratio {st.ratio:.2f}, "
              f"clear {st.clear}, density per photo side {dens}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--case-dir", type=Path, nargs="*", default=[])
    ap.add_argument("--labels", type=Path, default=ROOT.parent / "shared" / "realdata" / "canberra")
    ap.add_argument("--frames", type=Path, default=Path("/tmp/radtri-realframes/canberra"))
    args = ap.parse_args()
    renders(args.case_dir)
    if args.labels.is_dir() and args.frames.is_dir():
        real(args.labels, args.frames)


if __name__ == "__main__":
    main()
