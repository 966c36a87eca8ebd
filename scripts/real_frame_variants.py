"""Stage 1 on the real development frames transformed with their truth (turned, resampled,
recoloured, 16 bit, re-encoded, the negative, cut, on a wider bed, noisy, blurred).

Every frame of ``../shared/realdata/canberra`` present in ``$RADTRI_REALFRAMES`` is
transformed by each variant of :mod:`pipeline.synth.realvariants` (the labels moved
exactly with the pixels; the variant files cached under ``--cache``) and run with no
hint. Per frame x variant: the labelled marks found, the worst error against the
transformed labels (px), the ids the answer carries (``screen``: where the marks sit on
this scan; ``film``: re-identified by the data strip), the verdict, the stage's time, and
what breaks the rules (:func:`pipeline.synth.realvariants.judge`)::

    python scripts/real_frame_variants.py                         # all frames, all variants
    python scripts/real_frame_variants.py --frames 0b50b18e --variants turn90 85um
    python scripts/real_frame_variants.py --json out.json         # the rows as JSON too

At the end, the same as a Markdown table (variant x frame: worst px, verdict letter).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from pipeline.camera import camera_from_dict  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import FiducialError, interior_orientation  # noqa: E402
from pipeline.synth import realvariants as rv  # noqa: E402


def run_one(made: rv.Made) -> tuple[rv.Judged, float, object]:
    camera = camera_from_dict(made.camera)
    t0 = time.perf_counter()
    try:
        io, error = interior_orientation(open_scan(made.path), camera), None
    except FiducialError as exc:
        io, error = None, str(exc)
    return rv.judge(made, io, error), time.perf_counter() - t0, io


def matrix(rows: list[dict]) -> str:
    """The rows as a Markdown table, one line per variant, one column per frame: the worst
    error (px, '-' where a labelled mark was not found), the verdict's letter (o ok,
    u unverified, F failed), ' film' where the data strip re-identified the marks, and
    ' !' where a rule breaks."""
    stems = list(dict.fromkeys(r["frame"] for r in rows))
    names = list(dict.fromkeys(r["variant"] for r in rows))
    cell = {(r["frame"], r["variant"]): r for r in rows}
    out = ["| variant | " + " | ".join(stems) + " |", "| --- |" + " --- |" * len(stems)]
    for n in names:
        cells = []
        for st in stems:
            r = cell.get((st, n))
            if r is None:
                cells.append("")
                continue
            err = "-" if r["worst_px"] is None else f"{r['worst_px']:.2f}"
            cells.append(f"{err} {r['verdict'][0].replace('f', 'F')}" + (" film" if r["ids"] == "film" else "")
                         + (" !" if r["problems"] else ""))
        out.append(f"| {n} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", nargs="*", help="frame stems (default: every one present)")
    ap.add_argument("--variants", nargs="*", help=f"variant names (default: all: {', '.join(rv.BY_NAME)})")
    ap.add_argument("--cache", type=Path, default=None, help="where the variant files are kept "
                    "(default $RADTRI_TEST_CACHE or /tmp/radtri-cache)")
    ap.add_argument("--json", type=Path, default=None, help="write the rows here")
    ap.add_argument("--why", action="store_true", help="print the doubts of every answer not ok")
    args = ap.parse_args(argv)
    stems = args.frames or rv.frame_stems()
    if not stems:
        print(f"no frames: labels in {rv.LABELS_DIR}, images in {rv.FRAMES_DIR} (../shared/tools/realframes.py)")
        return 1
    rows, n_bad = [], 0
    print(f"{'frame':10s} {'variant':16s} {'found':>6s} {'worst px':>9s} {'ids':>6s} {'verdict':>11s} "
          f"{'s':>6s}  problems", flush=True)
    for stem in stems:
        frame = rv.load_frame(stem)
        native = float(sum(frame[2]) / 2)
        chosen = [rv.BY_NAME[n] for n in args.variants] if args.variants else rv.variants_for(stem, native)
        for v in chosen:
            try:
                made = rv.make_variant(stem, v, args.cache, frame=frame)
            except ValueError as exc:
                print(f"{stem:10s} {v.name:16s} (not made: {exc})", flush=True)
                continue
            j, dt, io = run_one(made)
            n_bad += bool(j.problems)
            worst = "-" if j.worst_px == float("inf") else f"{j.worst_px:.3f}"
            print(f"{stem:10s} {v.name:16s} {j.found:>3d}/{j.labelled:<2d} {worst:>9s} {j.ids:>6s} "
                  f"{j.verdict:>11s} {dt:6.2f}  {'; '.join(j.problems) or '-'}", flush=True)
            if args.why and j.verdict != "ok":
                for d in (io.doubts if io is not None else [j.reason]):
                    print(f"{'':28s}  . {d}")
            rows.append(dict(frame=stem, variant=v.name, found=j.found, labelled=j.labelled,
                             worst_px=None if worst == "-" else j.worst_px, ids=j.ids, verdict=j.verdict,
                             seconds=round(dt, 3), problems=j.problems, note=made.note,
                             doubts=list(io.doubts) if io is not None else [j.reason]))
    print(f"\n{len(rows)} runs, {n_bad} break a rule\n")
    print(matrix(rows))
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0 if n_bad == 0 else 2


if __name__ == "__main__":
    sys.exit(main())
