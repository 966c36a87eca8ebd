"""Time and memory of a block: 3 strips x 6 scans (30 % side lap, the middle strip
flown back), serial and on N local workers (and a Dask LocalCluster of N workers).

Renders the block (``pipeline.synth.block``, ``--size`` px scans) once, then runs
``radtri run BLOCK --block`` once per configuration, each in a fresh process with an
empty results folder (no cache), and prints wall time, speed-up against 1 worker, CPU
time, the peak resident memory of the driver and of the largest worker process, the
stages' times, and whether points.csv is byte-identical in every configuration.

    python scripts/bench_block.py                 # 3 x 6, 1400 px, 1 vs 2 workers
    python scripts/bench_block.py --dask --keep /tmp/blk
    python scripts/bench_block.py --tries BLOCK   # CPU of the block's overlap tries alone
    python scripts/bench_block.py --graph 8000    # the driver's cost of a node waiting for 8,000

Times on a shared machine are inflated by the other load; compare the ratios of the
runs made one after the other here.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "scripts"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--strips", type=int, default=3)
    ap.add_argument("--photos", type=int, default=6)
    ap.add_argument("--size", type=int, default=1400, help="scan side in px")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--dask", action="store_true", help="also a Dask LocalCluster of --workers workers")
    ap.add_argument("--keep", type=Path, help="render into (and reuse) this folder")
    ap.add_argument("--tries", type=Path, metavar="BLOCK",
                    help="only time the overlap tries of this rendered block (every pair of scans of different strips)")
    ap.add_argument("--graph", type=int, metavar="K",
                    help="only time the graph's driver: one node waiting for K nodes that finish one by one")
    ap.add_argument("--one", nargs=4, metavar=("BLOCK", "OUT", "MODE", "N"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.tries:
        return time_tries(args.tries)
    if args.graph:
        return time_graph(args.graph)
    if args.one:
        from bench_batch import run_one

        block, out, mode, n = args.one
        print(json.dumps(run_one(Path(block), Path(out), mode, int(n), block=True)))
        return 0
    from pipeline.synth.block import render_block_case

    work = args.keep or Path(tempfile.mkdtemp(prefix="bench_block_"))
    try:
        t0 = time.perf_counter()
        if not (work / "truth.json").is_file():
            render_block_case(work, n_strips=args.strips, n_photos=args.photos, scan_size_px=args.size)
        block = work / "block"
        print(f"block of {args.strips} x {args.photos} scans, {args.size} px, rendered in "
              f"{time.perf_counter() - t0:.0f} s; {os.cpu_count()} CPUs")
        configs = [("local", 1), ("local", args.workers)] + ([("dask", args.workers)] if args.dask else [])
        results, ref = [], None
        for mode, n in configs:
            out = work / f"out_{mode}_{n}"
            shutil.rmtree(out, ignore_errors=True)
            line = subprocess.run([sys.executable, __file__, "--one", str(block), str(out), mode, str(n)],
                                  capture_output=True, text=True, check=True).stdout.strip().splitlines()[-1]
            r = json.loads(line)
            r["timings"] = json.loads((out / "report.json").read_text())["timings_s"]
            points = (out / "points.csv").read_bytes()
            r["identical"] = ref is None or points == ref
            ref = ref if ref is not None else points
            results.append((mode, n, r))
        base = results[0][2]["wall_s"]
        print(f"{'run':<22}{'wall s':>8}{'speed-up':>10}{'CPU s':>8}{'driver MB':>11}{'worker MB':>11}"
              "  same points.csv  stages (s)")
        for mode, n, r in results:
            name = "1 worker" if n == 1 else (f"{n} local workers" if mode == "local" else f"LocalCluster {n} workers")
            stages = " ".join(f"{k} {v:.0f}" for k, v in r["timings"].items())
            print(f"{name:<22}{r['wall_s']:>8.1f}{base / r['wall_s']:>10.2f}{r['cpu_s']:>8.1f}"
                  f"{r['driver_peak_mb']:>11.0f}{(r['worker_peak_mb'] or float('nan')):>11.0f}  "
                  f"{'yes' if r['identical'] else 'NO':<16} {stages}{'' if r['rc'] == 0 else ' (exit %d)' % r['rc']}")
        return 0 if all(r["identical"] and r["rc"] == 0 for _, _, r in results) else 1
    finally:
        if args.keep is None:
            shutil.rmtree(work, ignore_errors=True)


def time_tries(block: Path) -> int:
    """CPU per overlap try of ``block`` (``coarse_overlap`` on each scan's ``format``
    features, as ``batch._overlap_unit`` does; the features and interior orientations
    are made first, untimed), and a digest of the answers to compare trees by."""
    import hashlib

    from pipeline.camera import camera_from_dict
    from pipeline.scan import open_scan
    from pipeline.stages import tiepoints as tp
    from pipeline.stages.fiducials import interior_orientation

    cam = camera_from_dict(json.loads((block / "camera.json").read_text()))
    strips = sorted(p.name for p in block.iterdir() if p.is_dir())
    names = [(s, f.name) for s in strips for f in sorted((block / s).glob("*.tif"))]
    scans = {n: open_scan(block / n[0] / n[1]) for n in names}
    feats = {n: tp.overview_features(scans[n], interior_orientation(scans[n], cam), cam, kind="format")
             for n in names}
    tries = [(a, b) for a in names for b in names if a[0] < b[0]]
    answers, t0 = [], time.process_time()
    for a, b in tries:
        try:
            r = tp.coarse_overlap(scans[a], scans[b], features=(feats[a], feats[b]))
            answers.append((r["fraction"], r["n_matches"]))
        except tp.MatchError:
            answers.append(None)
    cpu_s = time.process_time() - t0
    print(f"{len(tries)} overlap tries, {cpu_s / len(tries) * 1e3:.1f} ms CPU each; answers "
          f"{hashlib.sha1(repr(answers).encode()).hexdigest()[:12]}")
    return 0


def time_graph(k: int) -> int:
    """CPU of the graph's driver alone (``batch._Graph``, no units): one node waiting for
    ``k`` nodes that finish one by one, in order (a block's side-pair choice waiting for
    its overlap tries)."""
    from pipeline import batch

    class State:                  # the two lists of RunState that _Graph touches here
        failures: list = []
        warnings: list = []

    g = batch._Graph(State(), None)

    def gate():
        return None
        yield

    def leaf(i):
        yield batch._Wait((("gate", i),))

    def side():
        got = yield batch._Wait(tuple(("try", i) for i in range(k)))
        return len(got)

    for i in range(k):
        g.nodes[("gate", i)] = batch._Node(("gate", i), gate(), (0,))
        g.spawn(("try", i), leaf(i))
    g.spawn(("side",), side())

    def drain():
        while g.ready:
            g._step(*g.ready.popleft())

    t0 = time.process_time()
    drain()
    for i in range(k):
        g.ready.append((g.nodes[("gate", i)], None))
        drain()
    assert g.nodes[("side",)].value == k
    print(f"a node waiting for {k} nodes: {time.process_time() - t0:.2f} s CPU in the driver")
    return 0


if __name__ == "__main__":
    sys.exit(main())
