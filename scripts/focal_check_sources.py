"""Where the focal-length check of 20e's two-camera block, run with the top-level camera for
both strips, goes astray: stage 3 on the run's observations with one input swapped for the
truth's at a time (issue 20j's note).

    radtri run BLOCK --block --out OUT      # BLOCK: the render's block/ without s2/camera.json
    python scripts/focal_check_sources.py CASE_DIR BLOCK OUT

CASE_DIR: the rendered case (``render_block_cached("block-2cams", ...)`` of
tests/test_block_cameras.py: block/, truth.json). Prints the matched tie points' errors
against the truth, the bundle's sigma0 with the focal lengths held at a grid of values
(20k: its minimum is near the truth), and per variant the focal check's verdict and
estimates and the bundle's sigma0.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests"), str(ROOT / "scripts")]


def main(case: Path, block: Path, out: Path) -> None:
    import numpy as np

    from block_runs import truth_observations
    from focal_cases import stages_3_to_5, truth_ios
    from pipeline.batch import RunOptions, run_project
    from pipeline.project import load_block, measurements_to_observations
    from pipeline.stages.tiepoints import merge_pairs
    from pipeline.synth import load_truth
    from pipeline.types import Observations

    truth = load_truth(case)
    one, two = load_block(block), load_block(case / "block")
    state = run_project(block, RunOptions(out_dir=out, progress="none", block=True, only="tiepoints"))
    seg = tuple(truth.images)
    pairs = [p for p in state.pairs if p in state.pair_matches]
    ties_m = merge_pairs(seg, [state.pair_matches[p] for p in pairs]).observations
    ctrl_m = measurements_to_observations(one.measurements, seg)
    obs_t = truth_observations(truth, two, n_grid=20, seed=100)
    ids = {c.id for c in two.control}

    def part(o, control: bool, var: float = 1.0, every: int = 1):
        keep = np.array([(p in ids) == control for p in o.point_id])
        if every > 1:
            chosen = set(np.unique(o.point_id[keep])[::every].tolist())
            keep &= np.array([p in chosen for p in o.point_id])
        return Observations(o.images, o.point_id[keep], o.image_index[keep], o.px[keep], o.cov_px[keep] * var)

    ios_m, ios_t = [state.ios[n] for n in seg], truth_ios(truth)
    top = [one.camera] * len(seg)
    both = Observations.concatenate
    variants = [("matched ties / render's control, matched IOs", both([ties_m, ctrl_m]), ios_m),
                ("matched ties / render's control, true IOs", both([ties_m, ctrl_m]), ios_t),
                ("truth-cast ties and control, true IOs", obs_t, ios_t),
                ("truth-cast ties and control, matched IOs", obs_t, ios_m),
                ("matched ties / truth-cast control, true IOs", both([ties_m, part(obs_t, True)]), ios_t),
                ("truth-cast ties / render's control, true IOs", both([part(obs_t, False), ctrl_m]), ios_t),
                ("a third of the matched ties / render's control", both([part(ties_m, False, every=3), ctrl_m]), ios_m),
                ("matched ties with variances x3 / render's control", both([part(ties_m, False, 3.0), ctrl_m]), ios_m),
                ("matched ties with variances x30 / render's control", both([part(ties_m, False, 30.0), ctrl_m]), ios_m)]
    # 20k: the matched tie points against the truth (each track's first measurement cast onto
    # the terrain, projected into its other photos), the same tracks at their true pixels,
    # and the bundle with the focal lengths held at a grid (its minimum is near the truth)
    from focal_check_ties import tie_errors

    t = ties_m
    e, _, true_px = tie_errors(truth, t)
    later = np.isfinite(e).all(1)
    err = np.linalg.norm(e, axis=1)[later]
    print(f"matched tie points against the truth: {later.sum()} measurements, median {np.nanmedian(err):.3f} px, "
          f"over 1 px {int(np.sum(err > 1))}")
    sig = np.sqrt(t.cov_px[:, [0, 1], [0, 1]])
    noisy = np.where(np.isfinite(true_px), true_px, t.px) + np.random.default_rng(0).normal(0, 1, t.px.shape) * sig
    same = Observations(t.images, t.point_id, t.image_index, noisy, t.cov_px)
    variants.insert(1, ("the same tracks at their true pixels / render's control, matched IOs",
                        both([same, ctrl_m]), ios_m))
    import dataclasses

    from pipeline.stages import parallax

    check = parallax.focal_check
    parallax.focal_check = lambda *a, **k: {"text": "skipped"}
    try:
        for f1, f2 in [(153.012, 153.012), (153.012, 213.74), (143, 199.7), (133, 185.8), (163, 227.7),
                       (153.012, 185.8)]:
            cams = [dataclasses.replace(one.camera, focal_mm=f1 if n.startswith("s1/") else f2) for n in seg]
            _, so, _ = stages_3_to_5(truth, two, both([ties_m, ctrl_m]), ios_m, cams, ground=False)
            print(f"bundle of the matched ties with f held at {f1:g} / {f2:g} mm: sigma0 {so.sigma0:.4f}")
    finally:
        parallax.focal_check = check
    for name, obs, ios in variants:
        try:
            _, so, _ = stages_3_to_5(truth, two, obs, ios, top, ground=False)
        except Exception as exc:  # a variant that fails stage 3 is a result too
            print(f"{name}: FAILED {type(exc).__name__}: {exc}")
            continue
        fc = so.extra["focal_check"]
        est = [(c.get("estimate_mm"), c.get("sigma_mm")) for c in fc["cameras"]]
        print(f"{name}: bundle sigma0 {so.sigma0:.2f}; {fc['status']}; {est}; {(fc.get('reason') or '')[:120]}")


if __name__ == "__main__":
    main(*map(Path, sys.argv[1:4]))
