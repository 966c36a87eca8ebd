"""The data strip's density ratios (densest side over the next) that turn.find_data_strip sees:
on rendered scans turned four ways (each with its true interior orientation) and on the
Canberra development frames (with the interior orientation of their labelled marks).

    python scripts/data_strip_figures.py [--seeds 1 3 4 5]

Renders come from the test cache ($RADTRI_TEST_CACHE); the real frames from
/tmp/radtri-realframes/canberra and ../shared/realdata/canberra.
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
sys.path.insert(0, str(ROOT / "tests"))


def main() -> None:
    from conftest import REALDATA, render_cached
    from test_turned import FRAMES, _label_side, _turn_matrix

    from pipeline.camera import camera_from_dict, load_camera
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import fit_interior_orientation, turn
    from pipeline.synth import load_truth
    from pipeline.synth.substrip import turn_scan
    from pipeline.types import FiducialMark, InteriorOrientation

    ap = argparse.ArgumentParser()
    ap.add_argument("--seeds", type=int, nargs="*", default=[1, 3, 4, 5])
    args = ap.parse_args()
    layouts = {1: ("cross", "corner"), 3: ("ring", "corner+side"), 4: ("circle_cross", "corner"),
               5: ("cross", "corner")}
    with tempfile.TemporaryDirectory() as tmp:
        for seed in args.seeds:
            shape_, layout = layouts.get(seed, ("cross", "corner"))
            extra = {"camera_fiducial_error_mm": 0.5} if seed == 3 else {}
            case = render_cached("nominal", seed=seed, n_photos=3 if seed == 5 else 2, mark_shape=shape_,
                                 mark_layout=layout, grain_dn=3.0, **extra)
            truth = load_truth(case)
            cam = camera_from_dict({**load_camera(case / "scans" / "camera.json").to_dict(), "data_strip": "left"})
            ratios, sides = [], []
            for i, name in enumerate(truth.images):
                for k in range(4):
                    dst = Path(tmp) / f"{seed}_{k}_{name}"
                    shape = turn_scan(case / "scans" / name, dst, k)
                    H = np.asarray(truth.pixel_to_film[i]) @ np.linalg.inv(_turn_matrix(shape, k))
                    io = InteriorOrientation(name, "affine", H, (), 0.0, 0.0, (125.0, 125.0))
                    st = turn.find_data_strip(open_scan(dst), cam, io)
                    ratios.append(st.ratio)
                    sides.append(st.screen_side == ["left", "bottom", "right", "top"][k])
            print(f"render seed {seed}: {len(ratios)} scans, side right on {sum(sides)}, "
                  f"ratio {min(ratios):.1f}-{max(ratios):.1f}")
    for path in sorted((REALDATA / "canberra").glob("*.json")):
        label = json.loads(path.read_text())
        cam = camera_from_dict({**label["camera"], "data_strip": "left"})
        marks = [FiducialMark(k, *label["marks"][k], "ok") if k in label["marks"] else
                 FiducialMark(k, float("nan"), float("nan"), "missing") for k in cam.fiducial_ids]
        io = fit_interior_orientation(label["frame"], marks, cam)
        st = turn.find_data_strip(open_scan(FRAMES / label["frame"]), cam, io)
        dens = {s: (round(v, 2) if v is not None else None) for s, v in st.density.items()}
        print(f"{path.stem}: label {_label_side(label['what'])}, found {st.screen_side}, ratio {st.ratio:.2f}, "
              f"clear {st.clear}, density per photo side {dens}")


if __name__ == "__main__":
    main()
