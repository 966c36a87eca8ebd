#!/usr/bin/env python3
"""Render a synthetic strip with exact ground truth (see docs/renderer.md).

    python scripts/render_strip.py nominal out/nominal --seed 0
    python scripts/render_strip.py big out/big --set n_photos=1 --measure
    python scripts/render_strip.py nominal out/small --size 1000 --set file_format='"jpg"'

``--set FIELD=VALUE`` overrides any StripCase field (VALUE is JSON, or a plain
string). ``--measure`` prints the wall and CPU time and the peak memory.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
import tracemalloc
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from pipeline.synth import CASES, render_case  # noqa: E402


def _value(text: str):
    try:
        return json.loads(text)
    except json.JSONDecodeError:
        return text


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("case", choices=sorted(CASES))
    ap.add_argument("out_dir", type=Path)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--size", type=int, help="scan size in pixels (square)")
    ap.add_argument("--photos", type=int, help="number of photos")
    ap.add_argument("--set", action="append", default=[], metavar="FIELD=VALUE")
    ap.add_argument("--measure", action="store_true", help="report time and peak memory")
    ap.add_argument("--tracemalloc", action="store_true", help="also trace Python allocations (slower)")
    args = ap.parse_args(argv)
    overrides = {}
    if args.size:
        overrides["scan_size_px"] = args.size
    if args.photos:
        overrides["n_photos"] = args.photos
    for item in args.set:
        key, _, val = item.partition("=")
        overrides[key] = _value(val)
    if args.tracemalloc:
        tracemalloc.start()
    t0, c0 = time.perf_counter(), time.process_time()
    render_case(args.case, args.out_dir, seed=args.seed, **overrides)
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    print(f"rendered {args.case} -> {args.out_dir}")
    if args.measure or args.tracemalloc:
        rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        print(f"wall {wall:.1f} s, cpu {cpu:.1f} s, peak RSS {rss_mb:.0f} MB")
        if args.tracemalloc:
            _, peak = tracemalloc.get_traced_memory()
            print(f"tracemalloc peak {peak / 2**20:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
