"""A rendered block's tie-point tracks against its truth, pair by pair.

Matches every forward pair and every side pair of a rendered block (side pairs: the
photos of two strips whose centres lie within half a base along the flight; the
true interior orientations), names each pair for the block as the batch does
(:func:`pipeline.stages.tiepoints.rename_pair`), merges them, and for each pair
compares what its relative orientation sees (the tracks observed in both its
photos) with the truth: how many are more than 1 px off, and the median error.
The same is printed with the ids renamed by their image name instead, as the batch
did before (a pair of two scans of one file name, the same frame number in two
strips, then gives one photo's name to all its points)::

    python scripts/block_tracks_truth.py CASE_DIR

``CASE_DIR``: a rendered block (``pipeline.synth.block.render_block_case``), e.g.
``/work/.radtri-cache/block-2x3-800-*``.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from pipeline import synth  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.tiepoints import MatchError, match_pair, merge_pairs, rename_pair  # noqa: E402
from pipeline.types import InteriorOrientation  # noqa: E402


def _by_name(pm, left: str, right: str):
    """Rename by the image name in each id (the batch's rename before rename_pair)."""
    old = {pm.left: left, pm.right: right}            # one entry when both names agree

    def new_id(pid: str) -> str:
        if pid.startswith("pp:"):
            return "pp:" + old.get(pid[3:], pid[3:])
        image, sep, cell = pid.rpartition(":")
        return f"{old.get(image, image)}{sep}{cell}" if sep else pid

    return dataclasses.replace(pm, left=left, right=right, point_id=np.array([new_id(p) for p in pm.point_id]))


def block_pairs(truth) -> list[tuple[int, int]]:
    strip = [n.split("/")[0] for n in truth.images]
    xy = np.array([p.center_m[:2] for p in truth.photos])
    n = len(strip)
    forward = [(k, k + 1) for k in range(n - 1) if strip[k] == strip[k + 1]]
    base = float(np.median([np.linalg.norm(xy[b] - xy[a]) for a, b in forward]))
    side = [(a, b) for a in range(n) for b in range(a + 1, n)
            if strip[a] != strip[b] and abs(xy[a, 0] - xy[b, 0]) < 0.5 * base]
    return forward + side


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", type=Path)
    args = ap.parse_args()
    truth = synth.load_truth(args.case)
    imgs = truth.images

    def io(k):
        return InteriorOrientation(image=imgs[k], model="projective", pixel_to_mm=np.asarray(truth.pixel_to_film[k]),
                                   marks=(), rms_um=0.0, sigma0_um=0.0, pixel_size_um=(0.0, 0.0))

    matched = {}
    for i, j in block_pairs(truth):
        try:
            matched[i, j] = match_pair(open_scan(args.case / "block" / imgs[i]),
                                       open_scan(args.case / "block" / imgs[j]), io(i), io(j), truth.camera)
        except MatchError as exc:
            print(f"{imgs[i]}-{imgs[j]}: {exc}")
    for label, rename in (("named by the side that defines each point (rename_pair)", rename_pair),
                          ("named by the image name in each id (the batch before rename_pair)", _by_name)):
        print(label)
        _table(truth, {(i, j): rename(pm, imgs[i], imgs[j]) for (i, j), pm in matched.items()})


def _table(truth, named: dict) -> None:
    imgs = truth.images
    obs = merge_pairs(tuple(imgs), list(named.values())).observations
    ids = obs.point_id.astype(str)
    print(f"  {'pair':24s} {'matched':>8s} {'tracks in both':>15s} {'> 1 px off':>11s} {'median px':>10s}")
    for (i, j), pm in named.items():
        row = [{p: r for r, p in enumerate(ids) if obs.image_index[r] == k} for k in (i, j)]
        common = sorted(set(row[0]) & set(row[1]))
        ri = np.array([row[0][p] for p in common], int)
        rj = np.array([row[1][p] for p in common], int)
        d = obs.px[rj] - truth.project(j, truth.pixel_to_ground(i, obs.px[ri]))
        n = np.linalg.norm(d[np.isfinite(d).all(axis=1)], axis=1)
        print(f"  {imgs[i] + '-' + imgs[j]:24s} {len(pm):8d} {len(common):15d} "
              f"{int(np.sum(n > 1)):5d} ({np.mean(n > 1):3.0%}) {np.median(n):10.3f}")


if __name__ == "__main__":
    main()
