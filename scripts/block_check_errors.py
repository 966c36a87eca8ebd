"""Stated against actual check-point errors of rendered blocks (docs/block.md, "Is the
stated error honest").

A rendered block's 6-12 check points cannot tell honest standard errors from wrong
ones. For each seed and block this adds a grid of check points over the block,
measured from the truth (``pipeline.synth.substrip.add_block_grid_check_points``,
0.1 px), runs ``python -m pipeline run BLOCK --block``, and prints, for the grid and
the rendered check points, per axis: the RMS error against the truth, the RMS stated
standard error, predicted / actual, the mean error (a bias shows as |mean| well beyond
its standard error RMS/sqrt(n)) and mean z^2 (z^2/2 for the plane, with each point's
2 x 2 covariance); and the photos' mean phi / omega errors against the truth::

    RADTRI_TEST_CACHE=/work/.radtri-cache python scripts/block_check_errors.py \\
        --blocks 2x3-800 2x3-800-straight --seeds 0 1 2

The blocks are those of the tests (``tests/conftest.py::render_block_cached``):
``2x3-800`` (2 strips x 3 scans of 800 px, 10 control, 6 check, the second strip
flown back), ``2x3-800-straight`` (the same flown the same way), ``3x4`` (the
default 3 x 4 block of 1,400 px; slow). A rerun reuses ``--work``'s results cache;
``--cache-from OUT`` copies the stage 1-2 entries of another run of the same render (or,
given an earlier ``--work`` folder, those of each case's run there).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

from pipeline.synth import load_truth  # noqa: E402
from pipeline.synth.substrip import add_block_grid_check_points, check_point_errors  # noqa: E402

BLOCKS = {
    "2x3-800": dict(name="block-2x3-800", n_strips=2, n_photos=3, n_control=10, n_check=6, scan_size_px=800),
    "2x3-800-straight": dict(name="block-2x3-800-straight", n_strips=2, n_photos=3, n_control=10, n_check=6,
                             scan_size_px=800, flown_back="none"),
    "3x4": dict(name="block"),
}


def render(block: str, seed: int) -> Path:
    from conftest import render_block_cached

    kw = dict(BLOCKS[block])
    return render_block_cached(kw.pop("name"), seed=seed, **kw)


def prepare(case: Path, work: Path, grid_seed: int = 3) -> tuple[Path, dict]:
    """The case's block folder (scans hard-linked) with the grid added; the true
    coordinates of every check point."""
    block = work / "block"
    if block.exists():
        shutil.rmtree(block)
    block.mkdir(parents=True)
    for p in sorted((case / "block").iterdir()):
        if p.is_dir():
            (block / p.name).mkdir()
            for f in p.iterdir():
                os.link(f, block / p.name / f.name)
        else:
            shutil.copy2(p, block / p.name)
    grid = add_block_grid_check_points(case, block, seed=grid_seed)
    pts = json.loads((case / "truth.json").read_text())["points"]
    return block, {**{k: (v["X"], v["Y"]) for k, v in pts.items()}, **{k: v[:2] for k, v in grid.items()}}


def stats(d: np.ndarray, cov: np.ndarray) -> dict:
    """Per axis and for the plane: actual RMS, predicted RMS, mean error, mean z^2."""
    n = len(d)
    out = {"n": n}
    for k, ax in enumerate("XY"):
        out[ax] = dict(actual=float(np.sqrt((d[:, k] ** 2).mean())), predicted=float(np.sqrt(cov[:, k, k].mean())),
                       mean=float(d[:, k].mean()), z2=float((d[:, k] ** 2 / cov[:, k, k]).mean()))
    z2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    out["XY"] = dict(actual=float(np.sqrt((d ** 2).sum(1).mean() / 2)),
                     predicted=float(np.sqrt(np.trace(cov, axis1=1, axis2=2).mean() / 2)), z2=float(z2.mean() / 2))
    return out


def _line(label: str, s: dict) -> str:
    xy = s["XY"]
    parts = [f"{label:>9} {s['n']:3d} pts  plane: actual {xy['actual']:.3f} m, predicted {xy['predicted']:.3f} m, "
             f"ratio {xy['predicted'] / xy['actual']:.2f}, mean z^2/2 {xy['z2']:.2f}"]
    for ax in "XY":
        a = s[ax]
        parts.append(f"{ax}: act {a['actual']:.3f} pred {a['predicted']:.3f} ratio {a['predicted'] / a['actual']:.2f} "
                     f"mean {a['mean']:+.3f} (+-{a['actual'] / np.sqrt(s['n']):.3f}) z^2 {a['z2']:.2f}")
    return " | ".join(parts)


def run_case(block: str, seed: int, work: Path, workers: int, cache_from: Path | None = None,
             grid_seed: int = 3) -> dict | None:
    from block_runs import angle_errors

    case = render(block, seed)
    work = work / f"{block}-s{seed}"
    blk, truth_xy = prepare(case, work, grid_seed)
    out = work / "out"
    if cache_from is not None and (cache_from / work.name / "out").is_dir():
        cache_from = cache_from / work.name / "out"       # a --work folder of an earlier run
    for stage in ("fiducials", "overlap", "tiepoints") if cache_from else ():
        if (cache_from / "cache" / stage).is_dir() and not (out / "cache" / stage).exists():
            shutil.copytree(cache_from / "cache" / stage, out / "cache" / stage)
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(blk), "--block", "--out", str(out),
                        "--workers", str(workers), "-q"], capture_output=True, text=True, cwd=ROOT)
    if r.returncode != 0:
        print(f"{block} seed {seed}: exit {r.returncode}\n{r.stderr[-2000:]}", flush=True)
        return None
    ids, d, cov = check_point_errors(out, truth_xy)
    grid = np.array([p.startswith("Q") for p in ids])
    rep = json.loads((out / "report.json").read_text())
    e = np.array(list(angle_errors(rep, load_truth(case)).values()))
    res = {"block": block, "seed": seed, "grid_seed": grid_seed,
           "grid": stats(d[grid], cov[grid]), "rendered": stats(d[~grid], cov[~grid]),
           "phi_mean": float(e[:, 0].mean()), "omega_mean": float(e[:, 1].mean()),
           "phi_sigma": float(np.sqrt((e[:, 2] ** 2).mean())), "omega_sigma": float(np.sqrt((e[:, 3] ** 2).mean())),
           "sigma0": rep["adjustment"].get("sigma0")}
    print(f"{block} seed {seed} ({case.name}, grid noise seed {grid_seed}): network sigma0 {res['sigma0']:.3f}; "
          f"mean phi error "
          f"{res['phi_mean']:+.2e} rad, omega {res['omega_mean']:+.2e} (sigma per photo {res['phi_sigma']:.1e}, "
          f"{res['omega_sigma']:.1e})\n{_line('grid', res['grid'])}\n{_line('rendered', res['rendered'])}", flush=True)
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--blocks", nargs="+", default=["2x3-800", "2x3-800-straight"], choices=sorted(BLOCKS))
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--work", type=Path, default=Path("/tmp/block_check_errors"))
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--grid-seed", type=int, default=3, help="the seed of the grid's measuring noise")
    ap.add_argument("--json", type=Path, help="write the figures here")
    ap.add_argument("--cache-from", type=Path, help="a results folder of the same render whose scans' and pairs' "
                    "cache entries are copied first (keyed by content: stale ones are recomputed)")
    args = ap.parse_args(argv)
    results = [run_case(b, s, args.work, args.workers, args.cache_from, args.grid_seed)
               for b in args.blocks for s in args.seeds]
    if args.json:
        args.json.write_text(json.dumps([r for r in results if r], indent=1))
    return 0 if all(results) else 1


if __name__ == "__main__":
    sys.exit(main())
