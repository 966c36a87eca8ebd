"""Where the right 3 x 4 block's focal lengths read +0.47 % (issue 20m): stages 3 (and
the focal check) on the run's observations with one input swapped for the truth's at a
time, and the matched tie points' errors against the truth averaged in cells.

    radtri run BLOCK --block --out RUN      # or tests/test_block.py's block_run
    python scripts/focal_check_ties.py CASE_DIR RUN WORK [--cells-only]

CASE_DIR: the rendered case (``render_block_cached()`` of tests/conftest.py: block/,
truth.json); RUN: a results folder of that block (its cache is linked into WORK, never
written); WORK: a scratch folder. Prints per variant the focal check's estimates
(estimate, sigma, z per strip) and, per cell size, the RMS of the cell means of the
tie points' errors against what their noise alone gives.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]


def tie_errors(truth, t):
    """Each tie measurement's error (px) against the truth: a track's first measurement
    cast onto the terrain and projected into its other photos (the first's own error is
    0). Returns the errors (NaN where not projected), the first row of each row's track."""
    import numpy as np

    seg = tuple(truth.images)
    uid, inv = np.unique(t.point_id.astype(str), return_inverse=True)
    first = np.full(len(uid), -1)
    for r in range(len(t))[::-1]:
        first[inv[r]] = r
    P = np.full((len(uid), 3), np.nan)
    for k in range(len(seg)):
        sel = np.flatnonzero(t.image_index[first] == k)
        P[sel] = truth.pixel_to_ground(k, t.px[first[sel]])
    true_px = np.full_like(t.px, np.nan)
    for k in range(len(seg)):
        rows = t.image_index == k
        true_px[rows] = truth.project(k, P[inv[rows]])
    e = t.px - true_px
    e[first[inv] == np.arange(len(t))] = np.nan
    return e, first[inv], true_px


def cell_means(truth, t, e, first, cells=(2, 4, 8)):
    import numpy as np

    from pipeline.geometry import apply_homogeneous

    ok = np.isfinite(e).all(1)
    a = t.image_index[first]
    film = np.full_like(t.px, np.nan)
    for k in range(len(truth.images)):
        s = ok & (a == k)
        film[s] = apply_homogeneous(truth.pixel_to_film[k], t.px[first[s]])
    half = 0.5 * float(truth.camera.format_mm[0])
    for K in cells:
        ij = np.clip(((film[ok] + half) / (2 * half) * K).astype(int), 0, K - 1)
        key = ((a[ok] * len(truth.images) + t.image_index[ok]) * K + ij[:, 0]) * K + ij[:, 1]
        _, kinv, cnt = np.unique(key, return_inverse=True, return_counts=True)
        m = np.array([np.bincount(kinv, e[ok][:, j]) / cnt for j in (0, 1)]).T
        big = cnt >= 20
        sd = e[ok].std(0)
        rms, noise = np.sqrt((m[big] ** 2).mean(0)), sd * np.sqrt((1 / cnt[big]).mean())
        beyond = np.sqrt(np.maximum(rms ** 2 - noise ** 2, 0))
        print(f"cells {K} x {K} of the format: {big.sum()} (20 rays or more); RMS of the cell means "
              f"{rms[0]:.4f}, {rms[1]:.4f} px, their noise alone {noise[0]:.4f}, {noise[1]:.4f}: beyond it "
              f"{beyond[0]:.4f}, {beyond[1]:.4f} px (x, y)", flush=True)


def main(case: Path, run: Path, work: Path, cells_only: bool = False) -> None:
    import numpy as np

    from block_runs import link_cache, truth_observations
    from focal_cases import stages_3_to_5, truth_ios
    from pipeline.batch import RunOptions, run_project
    from pipeline.project import load_block, measurements_to_observations
    from pipeline.stages.tiepoints import merge_pairs
    from pipeline.synth import load_truth
    from pipeline.types import Observations

    truth, proj = load_truth(case), load_block(case / "block")
    seg = tuple(truth.images)
    if not (work / "cache").exists():
        link_cache(run, work)
    state = run_project(case / "block", RunOptions(out_dir=work, progress="none", block=True, only="tiepoints"))
    ties = merge_pairs(seg, [state.pair_matches[p] for p in state.pairs if p in state.pair_matches]).observations
    e, first, true_px = tie_errors(truth, ties)
    ok = np.isfinite(e).all(1)
    print(f"matched tie points against the truth: {ok.sum()} measurements, median {np.median(np.linalg.norm(e[ok], axis=1)):.3f} px")
    cell_means(truth, ties, e, first)
    if cells_only:
        return
    ios_m, ios_t = [state.ios[n] for n in seg], truth_ios(truth)
    ctrl = measurements_to_observations(proj.measurements, seg)
    tp = np.array([truth.measurements_true_px[(seg[i], p)] for i, p in zip(ctrl.image_index, ctrl.point_id)])
    ctrl_0 = Observations(ctrl.images, ctrl.point_id, ctrl.image_index, tp, ctrl.cov_px)
    obs_t = truth_observations(truth, proj, n_grid=20, seed=100)
    ids = {c.id for c in proj.control}

    def part(o, control):
        keep = np.array([(p in ids) == control for p in o.point_id])
        return Observations(o.images, o.point_id[keep], o.image_index[keep], o.px[keep], o.cov_px[keep])

    def moved(px):
        return Observations(ties.images, ties.point_id, ties.image_index, np.where(np.isfinite(true_px), px, ties.px),
                            ties.cov_px)

    E = np.nan_to_num(e)
    both = Observations.concatenate
    variants = [
        ("matched ties, render's control, matched IOs (the run)", both([ties, ctrl]), ios_m),
        ("matched ties, render's control, true IOs", both([ties, ctrl]), ios_t),
        ("matched ties, control at its true pixels, matched IOs", both([ties, ctrl_0]), ios_m),
        ("matched ties, control at its true pixels, true IOs", both([ties, ctrl_0]), ios_t),
        ("truth-cast ties and control, true IOs", obs_t, ios_t),
        ("truth-cast ties, render's control, true IOs", both([part(obs_t, False), ctrl]), ios_t),
        ("the same tracks at their true pixels, control at its true pixels, true IOs", both([moved(true_px), ctrl_0]), ios_t),
        ("the same, matched IOs", both([moved(true_px), ctrl_0]), ios_m),
        ("true pixels + the matched errors shuffled among the rays, true IOs",
         both([moved(true_px + E[np.random.default_rng(1).permutation(len(E))]), ctrl_0]), ios_t),
        ("true pixels + the matched errors in place (check), true IOs", both([moved(true_px + E), ctrl_0]), ios_t),
    ]
    cams = [proj.camera] * len(seg)
    for name, obs, ios in variants:
        try:
            _, so, _ = stages_3_to_5(truth, proj, obs, ios, cams, ground=False)
        except Exception as exc:  # a variant that fails stage 3 is a result too
            print(f"{name}: FAILED {type(exc).__name__}: {exc}", flush=True)
            continue
        fc = so.extra["focal_check"]
        est = "; ".join(f"{c['estimate_mm']:.3f} +- {c['sigma_mm']:.3f} ({c['z']:+.2f} sigma, ties' systematic "
                        f"{c.get('tie_systematic_mm', 0):.3f})" for c in fc["cameras"])
        print(f"{name}: sigma0 {so.sigma0:.3f}; {fc['status']}; {est}", flush=True)


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    main(*map(Path, args[:3]), cells_only="--cells-only" in sys.argv)
