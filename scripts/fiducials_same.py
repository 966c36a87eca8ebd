"""Stage 1's answers on a fixed set of scans, written to JSON, and two such files compared.

A refactoring of :mod:`pipeline.stages.fiducials` must not change any answer. This script
records, per scan and camera file, what :func:`interior_orientation` says: every mark's
status, centre and reason, the verdict, its doubts and warnings, or the refusal's text;
and what :func:`detect_fiducials` returns. The scans: every look of
:mod:`pipeline.synth.looks` under ``--seeds`` seeds, each with no hint and with the
renderer's hint (rendered once, cached like the tests: ``$RADTRI_TEST_CACHE``), the two
Apollo 15 frames of ``../shared/realdata`` (with and without their notch hint), and the
seven Canberra frames of ``/tmp/radtri-realframes/canberra`` with their camera files::

    PYTHONPATH=/tmp/base python scripts/fiducials_same.py --out /tmp/before.json
    PYTHONPATH=. python scripts/fiducials_same.py --out /tmp/after.json
    python scripts/fiducials_same.py --compare /tmp/before.json /tmp/after.json

``--compare`` prints every difference (centres beyond ``--tol`` px, any other field that
differs) and exits 1 when there is one. The code measured is the ``pipeline`` package
first on ``sys.path`` (``PYTHONPATH``), so one copy of this script serves both trees.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SHARED = ROOT.parent / "shared" / "realdata"
FRAMES = Path("/tmp/radtri-realframes/canberra")


def _answer(run) -> dict:
    """What one call says: its marks, verdict, doubts and warnings, or its refusal."""
    from pipeline.stages.fiducials import FiducialError
    t0 = time.perf_counter()
    try:
        out = run()
    except FiducialError as exc:
        return {"error": str(exc), "s": time.perf_counter() - t0}
    s = time.perf_counter() - t0
    marks = out.marks if hasattr(out, "marks") else out
    rec = {"marks": [[m.id, m.status, m.col_px, m.row_px, m.reason] for m in marks], "s": s}
    if hasattr(out, "status"):
        rec.update(status=out.status, doubts=list(out.doubts), warnings=list(out.warnings), rms_um=out.rms_um)
    return rec


def _scans():
    """``(key, scan path, camera)`` of every scan recorded."""
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import render_cached

    from pipeline.camera import camera_from_dict, load_camera
    from pipeline.synth import load_truth
    from pipeline.synth.looks import BASE, looks, no_hint, seeded
    seeds = ARGS.seeds
    for name, look in looks().items():
        for overrides in seeded(look, seeds):
            case = render_cached("nominal", **BASE, **overrides)
            truth = load_truth(case)
            hinted = load_camera(case / "scans" / "camera.json")
            path = case / "scans" / truth.images[0]
            yield f"{name} seed {overrides['seed']} no hint", path, no_hint(hinted)
            yield f"{name} seed {overrides['seed']} hint", path, hinted
    sys.path.insert(0, str(ROOT / "tests"))
    from test_fiducials_realdata import APOLLO_CAMERA
    apollo = camera_from_dict(APOLLO_CAMERA)
    for frame in ("AS15-M-0114.png", "AS15-M-0115.png"):
        path = SHARED / "apollo15-metric" / frame
        if path.is_file():
            yield f"apollo {frame} hint", path, apollo
            yield f"apollo {frame} no hint", path, no_hint(apollo)
    for lab in sorted((SHARED / "canberra").glob("*.json")):
        d = json.loads(lab.read_text())
        path = FRAMES / d["frame"]
        if path.is_file():
            yield f"canberra {lab.stem}", path, camera_from_dict(d["camera"])
    yield from _refusals()


def _refusals():
    """Scans the stage must refuse, as the tests build them (tests/test_fiducials*.py): crops,
    a blank page, grain, marks painted out, camera files of another pattern."""
    import tempfile

    import numpy as np
    import tifffile
    from conftest import render_cached
    from test_fiducials import CAM, CASE_A, _paint_out_marks

    from pipeline.camera import camera_from_dict, load_camera
    from pipeline.synth import load_truth
    from pipeline.synth.looks import no_hint
    case = render_cached("nominal", **CASE_A)
    truth = load_truth(case)
    camera = load_camera(case / "scans" / "camera.json")
    name = truth.images[0]
    img = tifffile.imread(case / "scans" / name)
    out = Path(tempfile.mkdtemp(prefix="fiducials_same_"))
    scans = {"crop": (img[250:1750, 250:1750], camera), "crop off centre": (img[400:1400, 300:1500], no_hint(camera)),
             "blank": (np.full((1200, 1200), 230, np.uint8), no_hint(camera)),
             "grain": (np.random.default_rng(1).normal(200, 20, (1000, 1000)).clip(0, 255).astype(np.uint8), camera)}
    for key, (pixels, cam) in scans.items():
        tifffile.imwrite(out / f"{key.replace(' ', '_')}.tif", pixels)
        yield f"refusal {key}", out / f"{key.replace(' ', '_')}.tif", cam
    _paint_out_marks(case / "scans" / name, out / name, truth.fiducials_px[0], radius_px=20)
    yield "refusal marks painted out", out / name, camera
    yield "refusal eight-mark camera", case / "scans" / name, camera_from_dict(
        {**CAM, "fiducial_mark": {"shape": "cross", "size_mm": 3.0}})
    yield "refusal oblong camera", case / "scans" / name, camera_from_dict({**CAM, "format_mm": [230.0, 127.0], "fiducials_mm": {
        "1": [-110.0, -58.0], "2": [110.0, 58.0], "3": [-110.0, 58.0], "4": [110.0, -58.0]}})


def record(out: Path) -> None:
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import detect_fiducials, interior_orientation
    res = {}
    for key, path, camera in _scans():
        if ARGS.only and not any(key.startswith(s) for s in ARGS.only):
            continue
        res[key] = {"io": _answer(lambda: interior_orientation(open_scan(path), camera)),
                    "detect": _answer(lambda: detect_fiducials(open_scan(path), camera))}
        io = res[key]["io"]
        print(f"{key:60s} {io.get('status', 'failed'):10s} {io['s']:6.2f} s", flush=True)
        out.write_text(json.dumps(res, indent=1))   # after each scan: a long run can be read as it goes


def _diff(a, b, tol: float, where: str, out: list) -> None:
    if isinstance(a, dict) and isinstance(b, dict):
        for k in sorted(set(a) | set(b)):
            if k == "s":
                continue
            if k not in a or k not in b:
                out.append(f"{where}/{k}: only in {'after' if k not in a else 'before'}")
            else:
                _diff(a[k], b[k], tol, f"{where}/{k}", out)
    elif isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            out.append(f"{where}: {len(a)} items before, {len(b)} after")
        for i, (x, y) in enumerate(zip(a, b)):
            _diff(x, y, tol, f"{where}[{i}]", out)
    elif isinstance(a, float) and isinstance(b, float):
        if not ((math.isnan(a) and math.isnan(b)) or abs(a - b) <= tol):
            out.append(f"{where}: {a!r} before, {b!r} after")
    elif a != b:
        out.append(f"{where}: {a!r} before, {b!r} after")


def compare(before: Path, after: Path, tol: float) -> int:
    a, b = json.loads(before.read_text()), json.loads(after.read_text())
    if ARGS.common:   # the scans both files hold (a run cut short, or fewer seeds after)
        left = sorted(set(a) ^ set(b))
        print(f"{len(left)} scans in one file only, left out")
        a, b = ({k: v for k, v in d.items() if k in a and k in b} for d in (a, b))
    if ARGS.only:   # the scans of both files that --only names
        a, b = ({k: v for k, v in d.items() if k in a and k in b and any(k.startswith(s) for s in ARGS.only)}
                for d in (a, b))
    out: list[str] = []
    _diff(a, b, tol, "", out)
    ta = sum(v["io"]["s"] for v in a.values())
    tb = sum(v["io"]["s"] for v in b.values())
    print(f"{len(a)} scans before, {len(b)} after; {len(out)} differences (centres to {tol:g} px); "
          f"interior_orientation {ta:.1f} s before, {tb:.1f} s after")
    for line in out:
        print(line)
    return 1 if out else 0


def main(argv=None) -> int:
    global ARGS
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, help="record the answers of the pipeline on sys.path here")
    ap.add_argument("--seeds", type=int, default=3, help="seeds per look (the tests use 3)")
    ap.add_argument("--compare", type=Path, nargs=2, metavar=("BEFORE", "AFTER"))
    ap.add_argument("--only", nargs="*", default=[], help="only the scans whose key starts with one of these")
    ap.add_argument("--common", action="store_true", help="compare only the scans both files hold")
    ap.add_argument("--tol", type=float, default=1e-6, help="px (and um) two answers may differ by")
    ARGS = ap.parse_args(argv)
    if ARGS.compare:
        return compare(*ARGS.compare, ARGS.tol)
    record(ARGS.out)
    return 0


ARGS = None

if __name__ == "__main__":
    sys.exit(main())
