"""Benchmark of the fiducial stage: centre error against truth, time per scan, peak memory.

Renders (once, cached under ``--cache``) the renderer's cases and runs
:func:`pipeline.stages.fiducials.interior_orientation` on every scan::

    python scripts/bench_fiducials.py                      # 2,000 px cases only
    python scripts/bench_fiducials.py --big                # and the 11,500 px 'big' case
    python scripts/bench_fiducials.py --real-only          # only the real whole frames
    python scripts/bench_fiducials.py --baseline /tmp/base --case-dir DIR   # this tree against an earlier one

Real whole frames (``--real``, default on when present): every frame of
``../shared/realdata/canberra`` (labels and camera files) found in ``--frames``
(default ``/tmp/radtri-realframes/canberra``, see ``../shared/tools/realframes.py``),
run with no hint; per frame the marks found of those labelled, the centre error
against the labels (max and RMS, px), the verdict, the stage's time and the time to
decode the scan alone (the floor).

Figures per case: centre error (RMS and max over all marks, px), time per scan
(s, wall clock, the stage alone), peak memory of the stage (the largest
numpy/Python allocation peak seen by ``tracemalloc`` during one scan, MB) and the
process's peak resident size after the run (MB, includes the interpreter and the
renderer when it ran in this process).
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import sys
import time
import tracemalloc
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if "--worker-root" in sys.argv:   # a worker of --baseline: import the pipeline of that tree
    sys.path.insert(0, sys.argv[sys.argv.index("--worker-root") + 1])
else:
    sys.path.insert(0, str(ROOT))

from pipeline.camera import load_camera  # noqa: E402
from pipeline.scan import open_scan  # noqa: E402
from pipeline.stages.fiducials import interior_orientation  # noqa: E402
from pipeline.synth import load_truth, render_case  # noqa: E402

CASES = {
    "nominal-cross-corner": ("nominal", dict(seed=1, n_photos=2, mark_shape="cross", mark_layout="corner")),
    "nominal-dot-corner+side": ("nominal", dict(seed=1, n_photos=2, mark_shape="dot",
                                                mark_layout="corner+side")),
    "nominal-ring-corner": ("nominal", dict(seed=1, n_photos=2, mark_shape="ring", mark_layout="corner")),
    "nominal-circle_cross-corner+side": ("nominal", dict(seed=1, n_photos=2, mark_shape="circle_cross",
                                                         mark_layout="corner+side")),
    "hard": ("hard", dict(seed=1, n_photos=2)),
}
BIG = {"big": ("big", dict(seed=1))}


def _rendered(cache: Path, key: str, name: str, overrides: dict) -> Path:
    out = cache / key
    if not (out / "truth.json").is_file():
        t0 = time.perf_counter()
        render_case(name, out, **overrides)
        print(f"  rendered {key} in {time.perf_counter() - t0:.0f} s", flush=True)
    return out


def bench_case(case_dir: Path, debug_dir: Path | None, no_hint: bool = False, scans: int | None = None) -> dict:
    """One rendered case: every scan (the first ``scans`` where given), the camera file's hint
    dropped with ``no_hint`` (as a user who gives none)."""
    truth = load_truth(case_dir)
    camera = load_camera(case_dir / "scans" / "camera.json")
    if no_hint:
        from pipeline.synth.looks import no_hint as without_hint
        camera = without_hint(camera)
    errs, times, peaks, shapes = [], [], [], []
    for i, name in enumerate(truth.images[:scans]):
        scan = open_scan(case_dir / "scans" / name)
        shapes.append(scan.shape)
        tracemalloc.start()
        t0 = time.perf_counter()
        io = interior_orientation(scan, camera, debug_dir=debug_dir)
        times.append(time.perf_counter() - t0)
        peaks.append(tracemalloc.get_traced_memory()[1] / 2 ** 20)
        tracemalloc.stop()
        for m in io.marks:
            if m.status == "ok" and m.id in truth.fiducials_px[i]:
                c, r = truth.fiducials_px[i][m.id]
                errs.append(math.hypot(m.col_px - c, m.row_px - r))
    e = np.array(errs)
    return {"scan_px": list(shapes[0]), "n_scans": len(times), "n_marks": int(len(e)),
            "centre_rms_px": float(np.sqrt(np.mean(e ** 2))), "centre_max_px": float(e.max()),
            "time_per_scan_s": float(np.mean(times)), "time_max_s": float(np.max(times)),
            "peak_traced_mb": float(np.max(peaks))}


LABELS = ROOT.parent / "shared" / "realdata" / "canberra"


def bench_real(labels: Path, frames: Path, debug_dir: Path | None) -> dict:
    """Per real frame: error against the labels, verdict and time (no hint)."""
    from pipeline.camera import camera_from_dict
    from pipeline.stages.fiducials import FiducialError
    out = {}
    for lab_path in sorted(labels.glob("*.json")):
        lab = json.loads(lab_path.read_text())
        path = frames / lab["frame"]
        if not path.is_file():
            continue
        camera = camera_from_dict(lab["camera"])
        t0 = time.perf_counter()
        scan = open_scan(path)
        scan.read_window(0, 0, *scan.shape)
        decode_s = time.perf_counter() - t0
        scan = open_scan(path)
        t0 = time.perf_counter()
        try:
            io = interior_orientation(scan, camera, debug_dir=debug_dir)
            verdict, marks = io.status, {m.id: m for m in io.marks}
        except FiducialError as exc:
            verdict, marks = "failed: " + str(exc)[len(path.name) + 2:][:60], {}
        dt = time.perf_counter() - t0
        errs = [math.hypot(marks[k].col_px - c, marks[k].row_px - r) for k, (c, r) in lab["marks"].items()
                if k in marks and marks[k].status == "ok"]
        e = np.array(errs) if errs else np.array([np.nan])
        out[lab_path.stem] = {"scan_px": list(scan.shape), "labelled": len(lab["marks"]), "found": len(errs),
                              "err_max_px": float(e.max()), "err_rms_px": float(np.sqrt(np.mean(e ** 2))),
                              "verdict": verdict, "time_s": dt, "decode_s": decode_s}
    return out


def _one_scan(scan_path: Path, camera_path: Path | None, label_path: Path | None, truth_dir: Path | None,
              index: int, no_hint: bool = False, warm: bool = False) -> dict:
    """One scan with the pipeline this process imported: time, verdict, error against truth or labels.
    ``warm``: the scan is run once untimed first (imports done, templates cached: a scan of a
    batch after the first), then timed on a freshly opened scan."""
    from pipeline.camera import camera_from_dict
    from pipeline.stages.fiducials import FiducialError
    if label_path is not None:
        lab = json.loads(label_path.read_text())
        camera, ref = camera_from_dict(lab["camera"]), lab["marks"]
    else:
        camera, ref = load_camera(camera_path), load_truth(truth_dir).fiducials_px[index]
        if no_hint:
            from pipeline.synth.looks import no_hint as without_hint
            camera = without_hint(camera)
    if warm:
        try:
            interior_orientation(open_scan(scan_path), camera)
        except FiducialError:
            pass
    scan = open_scan(scan_path)
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        io = interior_orientation(scan, camera)
        verdict, marks = io.status, {m.id: m for m in io.marks}
    except FiducialError as exc:
        verdict, marks = "failed: " + str(exc)[len(scan_path.name) + 2:][:50], {}
    dt, cpu = time.perf_counter() - t0, time.process_time() - c0
    errs = [math.hypot(marks[k].col_px - c, marks[k].row_px - r) for k, (c, r) in ref.items()
            if k in marks and marks[k].status == "ok"]
    return {"time_s": dt, "cpu_s": cpu, "verdict": verdict, "found": len(errs), "n": len(ref),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "err_max_px": max(errs) if errs else float("nan"),
            "err_rms_px": float(np.sqrt(np.mean(np.square(errs)))) if errs else float("nan")}


def _times(rs: list[dict]) -> str:
    return " ".join(f"{r['time_s']:.2f}" for r in rs)


def compare(baseline: Path, jobs: list[dict], repeat: int) -> list[dict]:
    """Each job in a fresh process of the baseline tree and of this one, taking turns
    (``repeat`` times each; the machine is shared, so only the ratio of the medians means much)."""
    import subprocess
    out = []
    for job in jobs:
        runs: dict = {"baseline": [], "this": []}
        for _ in range(repeat):
            for which, root in (("baseline", baseline), ("this", ROOT)):
                cmd = [sys.executable, str(Path(__file__).resolve()), "--worker-root", str(root),
                       "--worker", json.dumps({k: str(v) if isinstance(v, Path) else v for k, v in job.items()})]
                res = subprocess.run(cmd, capture_output=True, text=True, check=True)
                runs[which].append(json.loads(res.stdout.strip().splitlines()[-1]))
        row = {"job": job["name"]}
        for which, rs in runs.items():
            row[which] = {**rs[-1], "time_s": float(np.median([r["time_s"] for r in rs])),
                          "cpu_s": float(np.median([r.get("cpu_s", np.nan) for r in rs]))}
        row["ratio"] = row["this"]["time_s"] / row["baseline"]["time_s"]
        row["cpu_ratio"] = row["this"]["cpu_s"] / row["baseline"]["cpu_s"]   # steadier than wall on a loaded machine
        out.append(row)
        b, t = row["baseline"], row["this"]
        print(f"{job['name']:26s} base {b['found']}/{b['n']} {b['err_max_px']:6.3f} {b['time_s']:7.2f} s "
              f"{b['verdict'][:28]:28s} | this {t['found']}/{t['n']} {t['err_max_px']:6.3f} {t['time_s']:7.2f} s "
              f"{t['verdict'][:28]:28s} | x{row['ratio']:.2f} wall, x{row['cpu_ratio']:.2f} CPU "
              f"({b['cpu_s']:.2f} / {t['cpu_s']:.2f} s) | runs base {_times(runs['baseline'])} "
              f"this {_times(runs['this'])} s | peak RSS base "
              f"{b.get('peak_rss_mb', float('nan')):.0f} this {t.get('peak_rss_mb', float('nan')):.0f} MB", flush=True)
    return out


def _compare_jobs(args) -> list[dict]:
    jobs = []
    if not args.no_real and args.labels.is_dir():
        for lab_path in sorted(args.labels.glob("*.json")):
            frame = args.frames / json.loads(lab_path.read_text())["frame"]
            if frame.is_file():
                jobs.append({"name": f"real {lab_path.stem}", "scan": frame, "labels": lab_path, "warm": args.warm})
    if not args.real_only:
        for d in args.case_dir:
            truth = load_truth(d)
            jobs.append({"name": f"{d.name[:18]} {truth.images[0]}" + (" no hint" if args.no_hint else ""),
                         "scan": d / "scans" / truth.images[0], "camera": d / "scans" / "camera.json",
                         "truth": d, "index": 0, "no_hint": args.no_hint, "warm": args.warm})
    return jobs


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cache", type=Path, default=ROOT / ".radtri-cache" / "bench-fiducials")
    ap.add_argument("--big", action="store_true", help="also the 11,500 px 'big' case (slow to render)")
    ap.add_argument("--only-big", action="store_true", help="only the 'big' case")
    ap.add_argument("--debug", type=Path, default=None, help="write the debug images here")
    ap.add_argument("--json", type=Path, default=None, help="write the figures as JSON")
    ap.add_argument("--labels", type=Path, default=LABELS, help="label files of the real whole frames")
    ap.add_argument("--frames", type=Path, default=Path("/tmp/radtri-realframes/canberra"),
                    help="the real whole frames (../shared/tools/realframes.py)")
    ap.add_argument("--case-dir", type=Path, action="append", default=[],
                    help="an already rendered case folder (truth.json, scans/): benchmark it instead of rendering")
    ap.add_argument("--no-real", action="store_true", help="skip the real whole frames")
    ap.add_argument("--real-only", action="store_true", help="only the real whole frames")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="a tree of an earlier version (git archive REV | tar -x -C DIR): each real frame and "
                         "--case-dir scan in a fresh process of it and of this tree, taking turns; ratios")
    ap.add_argument("--repeat", type=int, default=1, help="with --baseline: runs of each, medians")
    ap.add_argument("--no-hint", action="store_true",
                    help="the rendered cases' cameras without their mark hint (as a user gives none)")
    ap.add_argument("--scans", type=int, default=None, help="only the first N scans of each rendered case")
    ap.add_argument("--warm", action="store_true",
                    help="with --baseline: each scan run once untimed first in its process (imports and template "
                         "caches warm: a scan of a batch after the first), then timed")
    ap.add_argument("--worker", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--worker-root", default=None, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        job = json.loads(args.worker)
        p = lambda k: Path(job[k]) if job.get(k) else None
        print(json.dumps(_one_scan(Path(job["scan"]), p("camera"), p("labels"), p("truth"), int(job.get("index", 0)),
                                   bool(job.get("no_hint")), bool(job.get("warm")))))
        return 0
    if args.baseline is not None:
        rows = compare(args.baseline, _compare_jobs(args), args.repeat)
        if args.json:
            args.json.write_text(json.dumps({"compare": rows}, indent=1))
        return 0
    real = {}
    if not args.no_real and args.labels.is_dir():
        print(f"{'real frame':10s} {'scan':>11s} {'found':>7s} {'max px':>7s} {'rms px':>7s} "
              f"{'s':>6s} {'decode s':>8s}  verdict")
        real = bench_real(args.labels, args.frames, args.debug)
        for key, r in real.items():
            print(f"{key:10s} {r['scan_px'][1]:>5d}x{r['scan_px'][0]:<5d} {r['found']:>3d}/{r['labelled']:<3d} "
                  f"{r['err_max_px']:7.3f} {r['err_rms_px']:7.3f} {r['time_s']:6.2f} {r['decode_s']:8.2f}  "
                  f"{r['verdict']}", flush=True)
        if args.real_only:
            if args.json:
                args.json.write_text(json.dumps({"real": real}, indent=1))
            return 0
    cases = {} if args.only_big or args.case_dir else dict(CASES)
    if args.big or args.only_big:
        cases.update(BIG)
    results = {}
    print(f"{'case':34s} {'scan':>11s} {'marks':>5s} {'rms px':>7s} {'max px':>7s} "
          f"{'s/scan':>7s} {'peak MB':>8s}")
    todo = [(key, _rendered(args.cache, key, name, ov)) for key, (name, ov) in cases.items()] if not args.case_dir \
        else [(d.name, d) for d in args.case_dir]
    for key, case_dir in todo:
        r = bench_case(case_dir, args.debug, args.no_hint, args.scans)
        results[key] = r
        print(f"{key:34s} {r['scan_px'][0]:>5d}x{r['scan_px'][1]:<5d} {r['n_marks']:5d} "
              f"{r['centre_rms_px']:7.3f} {r['centre_max_px']:7.3f} {r['time_per_scan_s']:7.2f} "
              f"{r['peak_traced_mb']:8.1f}", flush=True)
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(f"process peak resident size: {rss_mb:.0f} MB")
    if args.json:
        args.json.write_text(json.dumps({"real": real, "cases": results, "process_peak_rss_mb": rss_mb}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
