"""The ``radtri`` command line: argument parsing only, no logic of its own."""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
from pathlib import Path

from pipeline import __version__

STAGES = ("fiducials", "tiepoints", "parallax", "tilt", "strip")

EPILOG_RUN = """\
example:
  radtri run flight_1957/scans --out flight_1957/results --debug --workers 2
  radtri run archive/ --out results/ --scheduler tcp://head-node:8786

  SCANS_DIR holds camera.json, the scans (001.tif 002.tif ...; natural sort order
  is the strip order unless --order names another), and optionally control.csv
  and measurements.csv. A folder of such folders is processed folder by folder
  into OUT_DIR/<folder>. OUT_DIR gets report.json, points.csv, tiepoints.csv,
  report.html and debug/<stage>/ (and export/<kind>/ with --export). A rerun
  reuses every cached result whose inputs did not change. Exit status 0 when
  everything was processed, 1 when any scan,
  pair or input row failed (the report says what and why), 2 for a usage error.
"""

EPILOG_MAIN = """\
commands:
  run     process a folder of scans (or a folder of such folders)
  demo    run the whole pipeline on the bundled synthetic strip
  render  render a synthetic strip with known truth (for tests and trials)
  camera  estimate the fiducial marks' coordinates from the scans of a roll
  cameras list the camera library (nominal layouts of survey cameras)

example:
  radtri demo --out demo-results        # then open demo-results/report.html
  radtri run scans/ --out results/ --debug
"""


def _workers(text: str) -> int:
    n = int(text)
    if n < 1:
        raise argparse.ArgumentTypeError("must be 1 or more")
    return n


# The kinds of :data:`pipeline.export.EXPORTS`, named here so that a wrong --export is
# said without importing the export module (numpy and the project's modules: issue 21f);
# tests/test_startup.py checks that the two are the same.
EXPORT_KINDS = ("frames", "colmap", "gis")


def _exports(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    bad = [k for k in kinds if k not in EXPORT_KINDS]
    if bad or not kinds:
        raise argparse.ArgumentTypeError(f"unknown export {', '.join(bad) or text!r} "
                                         f"(choose from {', '.join(EXPORT_KINDS)})")
    return kinds


def _positive(text: str) -> float:
    v = float(text)
    if not v > 0:
        raise argparse.ArgumentTypeError("must be positive")
    return v


def _crs(text: str) -> str:
    from pyproj import CRS
    from pyproj.exceptions import CRSError

    try:
        return CRS.from_user_input(text).to_string()
    except CRSError as exc:
        raise argparse.ArgumentTypeError(f"{text!r} is no coordinate system pyproj knows ({exc})") from None


def _add_run_options(p: argparse.ArgumentParser) -> None:
    p.add_argument("--debug", action="store_true",
                   help="write each stage's debug images into OUT_DIR/debug/<stage>/")
    p.add_argument("--workers", type=_workers, default=1, metavar="N",
                   help="process scans and pairs on N local processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", default=os.environ.get("RADTRI_SCHEDULER") or None,
                   help="run the scans, pairs and strips as tasks on the Dask distributed cluster "
                        "of this scheduler (tcp://HOST:PORT; default $RADTRI_SCHEDULER); a folder of "
                        "strip folders is processed many strips at once")
    p.add_argument("--block", action="store_true",
                   help="SCANS_DIR is a block: one folder per strip, adjusted as one block with tie "
                        "points across the side lap (without it a folder of strip folders is a "
                        "batch of independent strips)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu",
                   help="where the least-squares matching runs (default cpu)")
    p.add_argument("--method", choices=("network", "sequential"), default="network",
                   help="ground adjustment: simultaneous direction network (default) or Hallert's "
                        "sequential pair, strip and transformation")
    p.add_argument("--flying-height", dest="flying_height_m", type=float, metavar="M",
                   help="mean flying height over the terrain, m: the scale of a strip adjusted "
                        "without ground control (default: camera.json's flying_height_m, else a unit base)")
    p.add_argument("--reference-ortho", dest="reference_ortho", type=Path, metavar="ORTHO.tif",
                   help="a modern orthophoto (GeoTIFF, projected CRS): control points are found on it "
                        "and the strip is adjusted in its CRS (needs --reference-dem)")
    p.add_argument("--reference-dem", dest="reference_dem", type=Path, metavar="DEM.tif",
                   help="the DEM (GeoTIFF, same CRS) giving the heights of those control points")
    p.add_argument("--only", choices=STAGES, metavar="STAGE",
                   help=f"stop after STAGE ({', '.join(STAGES)}); earlier stages come from the "
                        "cache or are computed")
    p.add_argument("--from", dest="from_stage", choices=STAGES, metavar="STAGE",
                   help="recompute STAGE and every later one even when cached")
    p.add_argument("--no-cache", action="store_true", help="ignore and do not write the cache")
    p.add_argument("--export", metavar="KIND[,KIND]", type=_exports, action="append", default=[],
                   help="also write OUT_DIR/export/KIND: frames (every scan resampled into its camera "
                        "frame, with a sidecar of the ideal camera), colmap (a COLMAP text model of the "
                        "strip in the frames' pixels), gis (points, nadir points and footprints as a "
                        "GeoPackage); repeatable or comma-separated")
    p.add_argument("--crs", metavar="EPSG:NNNN", type=_crs,
                   help="the coordinate system of control.csv: the GIS layers get it, and GeoJSON "
                        "copies in WGS 84 are written (default: local coordinates, said in the layers)")
    p.add_argument("--frame-pixel-um", type=_positive, metavar="UM",
                   help="pixel size of the resampled frames (default: the scans' median pixel size)")
    p.add_argument("--frame-undistort", action="store_true",
                   help="remove the certificate's radial distortion in the frames too (always done "
                        "with --export colmap)")
    verb = p.add_mutually_exclusive_group()
    verb.add_argument("-q", "--quiet", action="store_true", help="print only what failed")
    verb.add_argument("-v", "--verbose", action="store_true", help="print details (tracebacks of failures)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="radtri",
        description="Analytical radial triangulation of a strip of scanned aerial film photographs "
                    "(after B. Hallert, 1957): fiducial marks and interior orientation, sub-pixel tie "
                    "points, y-parallaxes and the tilts phi and omega, tilt correction, and the radial "
                    "intersection, strip formation and ground adjustment with standard errors.",
        epilog=EPILOG_MAIN, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--version", action="version", version=f"radtri {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")

    run = sub.add_parser("run", help="process a folder of scans into a results folder",
                         description="Triangulate one strip of scans (or each strip of a folder of "
                                     "strip folders) into a results folder.",
                         epilog=EPILOG_RUN, formatter_class=argparse.RawDescriptionHelpFormatter)
    run.add_argument("scans_dir", metavar="SCANS_DIR", type=Path)
    run.add_argument("--out", dest="out_dir", metavar="OUT_DIR", type=Path, required=True)
    run.add_argument("--order", metavar="FILE", type=Path,
                     help="strip order: a text file with one scan name a line (default: natural "
                          "sort order of the file names)")
    _add_run_options(run)

    demo = sub.add_parser("demo", help="run the whole pipeline on the bundled synthetic strip",
                          description="Run the whole pipeline on the bundled synthetic strip "
                                      "(fixtures/) and compare with its truth.",
                          epilog="example:\n  radtri demo --out demo-results",
                          formatter_class=argparse.RawDescriptionHelpFormatter)
    demo.add_argument("--out", dest="out_dir", metavar="DIR", type=Path, default=Path("radtri-demo"),
                      help="results folder (default ./radtri-demo)")
    _add_run_options(demo)

    render = sub.add_parser("render", help="render a synthetic strip with known truth",
                            description="Render a named synthetic case into OUT: OUT/scans (a project "
                                        "folder per the contract) and OUT/truth.json.",
                            epilog="example:\n  radtri render nominal /tmp/nominal --seed 1 --set n_photos=6",
                            formatter_class=argparse.RawDescriptionHelpFormatter)
    render.add_argument("case", metavar="CASE", nargs="?", help="case name (see --list)")
    render.add_argument("out", metavar="OUT", type=Path, nargs="?")
    render.add_argument("--seed", type=int, default=0)
    render.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                        help="override a case parameter (VALUE read as JSON when it parses, else text); "
                             "repeatable")
    render.add_argument("--list", action="store_true", help="list the named cases")

    cam = sub.add_parser("camera", help="estimate the fiducial marks' coordinates from a roll's scans",
                         description="Find the marks on every scan of SCANS_DIR and estimate their common "
                                     "pattern (a generalised Procrustes fit with a similarity or affine "
                                     "per scan); SCANS_DIR/camera.json holds a nominal layout or names a "
                                     "model. Writes OUT (camera.json with the estimated fiducials_mm and "
                                     "fiducial_sigma_mm) and OUT.report.txt / OUT.report.json.",
                         epilog="example:\n  radtri camera roll_12/ --out roll_12/camera.json --model 'Wild RC10'",
                         formatter_class=argparse.RawDescriptionHelpFormatter)
    cam.add_argument("scans_dir", metavar="SCANS_DIR", type=Path)
    cam.add_argument("--out", metavar="CAMERA_JSON", type=Path, required=True)
    cam.add_argument("--model", metavar="NAME", help="start from this library camera's nominal layout "
                                                     "instead of camera.json's fiducials_mm")
    cam.add_argument("--transform", choices=("auto", "similarity", "affine"), default="auto",
                     help="per-scan transformation (default auto: affine for prints, see the README)")
    cam.add_argument("--distance", nargs=3, metavar=("ID", "ID", "MM"),
                     help="the pattern's scale from this known distance instead of the nominal layout")
    _add_verbosity(cam)

    cams = sub.add_parser("cameras", help="list the camera library",
                          description="The survey cameras of the library: model, format, focal lengths, "
                                      "marks, and where each figure comes from.")
    cams.add_argument("--json", action="store_true", help="the whole library as JSON")
    return parser


def _add_verbosity(p: argparse.ArgumentParser) -> None:
    verb = p.add_mutually_exclusive_group()
    verb.add_argument("-q", "--quiet", action="store_true", help="print only what failed")
    verb.add_argument("-v", "--verbose", action="store_true", help="print details")


def _list_cameras(as_json: bool) -> int:
    from pipeline.camera import camera_library, library_layout

    lib = camera_library()
    if as_json:
        print(json.dumps(lib, indent=1, ensure_ascii=False))
        return 0
    for name, e in lib.items():
        fmt = "x".join(f"{v:g}" for v in e["format_mm"]) + " mm" if e.get("format_mm") else "format unknown"
        foc = ", ".join(f"{v:g}" for v in e["focal_lengths_mm"]) + " mm" if e.get("focal_lengths_mm") \
            else "focal lengths unknown"
        if e.get("fiducials_source_mm"):
            ids, xy, _ = library_layout(e)
            marks = f"{len(ids)} marks " + " ".join(f"{k}({x:+.1f},{y:+.1f})" for k, (x, y) in zip(ids, xy))
        else:
            marks = "layout unknown"
        shape = (e.get("fiducial_mark") or {}).get("shape", "design unknown")
        print(f"{name}  [{', '.join(e.get('aliases', []))}]\n  {fmt}; f {foc}; {shape}; {marks}\n"
              f"  layout: {e.get('fiducials_source', '')}")
    return 0


# What a CUDA device (or ROCm's, which torch.cuda also drives) leaves on a system: the
# driver's device nodes and its /proc entry, WSL's GPU node. Where none is there, torch
# cannot find a device either, and ``--device cuda`` is refused without importing torch
# (1.5-2 s of CPU, more than the rest of a usage error: issue 21f).
GPU_TRACES = ("/dev/nvidia*", "/proc/driver/nvidia", "/dev/kfd", "/dev/dxg")


def _device_problem_early(device: str) -> str | None:
    """Why ``device`` cannot be used, where this is known without importing torch; None
    where only torch can tell (then :func:`pipeline.batch.device_problem` asks it).

    The same messages as :func:`pipeline.batch.device_problem`: torch not installed, or
    (on Linux) no trace of a GPU driver (:data:`GPU_TRACES`).
    """
    import glob
    import importlib.util

    if device != "cuda":
        return None
    if importlib.util.find_spec("torch") is None:
        return "--device cuda needs torch"
    if sys.platform.startswith("linux") and not any(glob.glob(pattern) for pattern in GPU_TRACES):
        return "--device cuda: no CUDA device is available here (use --device cpu)"
    return None


def _configure_logging(args) -> None:
    level = logging.ERROR if getattr(args, "quiet", False) else (
        logging.DEBUG if getattr(args, "verbose", False) else logging.INFO)
    logger = logging.getLogger("radtri")
    logger.handlers.clear()
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(logging.Formatter("%(asctime)s %(levelname).1s %(message)s", "%H:%M:%S"))
    logger.addHandler(handler)
    logger.setLevel(level)
    logger.propagate = False


def _options(args):
    from pipeline.batch import RunOptions

    return RunOptions(out_dir=args.out_dir, debug=args.debug, workers=args.workers, device=args.device,
                      order_file=getattr(args, "order", None), only=args.only,
                      from_stage=args.from_stage, method=args.method, use_cache=not args.no_cache,
                      flying_height_m=args.flying_height_m, export=_export_options(args),
                      scheduler=args.scheduler, block=getattr(args, "block", False),
                      reference_ortho=getattr(args, "reference_ortho", None),
                      reference_dem=getattr(args, "reference_dem", None))


def _export_options(args):
    kinds = tuple(dict.fromkeys(k for group in args.export for k in group))
    if not kinds:
        return None
    from pipeline.export import ExportOptions     # only a run that exports imports the module
    return ExportOptions(kinds=kinds, crs=args.crs, frame_pixel_um=args.frame_pixel_um,
                         frame_undistort=args.frame_undistort)


def _parse_overrides(items: list[str], parser) -> dict:
    out = {}
    for item in items:
        if "=" not in item:
            parser.error(f"--set {item!r}: expected KEY=VALUE")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = json.loads(v)
        except json.JSONDecodeError:
            out[k.strip()] = v
    return out


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "crs", None) and not any("gis" in group for group in args.export):
        parser.error("--crs is the coordinate system of the GIS layers: give it with --export gis")
    if bool(getattr(args, "reference_ortho", None)) != bool(getattr(args, "reference_dem", None)):
        parser.error("--reference-ortho and --reference-dem go together")
    # Usage errors first, before the pipeline's modules (numpy, scipy, ...) are imported.
    if args.command in ("run", "camera") and not args.scans_dir.is_dir():
        parser.error(f"SCANS_DIR {args.scans_dir}: no such folder")
    _configure_logging(args)
    if args.command in ("run", "demo"):
        why = _device_problem_early(args.device)
        if why:
            logging.getLogger("radtri").error("%s", why)
            return 2
    if args.command == "run":
        from pipeline.batch import run

        return run(args.scans_dir, _options(args))
    if args.command == "demo":
        from pipeline.batch import run_demo

        return run_demo(_options(args))
    if args.command == "render":
        overrides = _parse_overrides(args.overrides, parser)
        if not args.list and (args.case is None or args.out is None):
            parser.error("render needs CASE and OUT (or --list)")
        from pipeline.batch import render_command

        return render_command(args.case, args.out, args.seed, overrides, list_cases=args.list)
    if args.command == "cameras":
        return _list_cameras(args.json)
    if args.command == "camera":
        dist = None
        if args.distance:
            try:
                dist = (args.distance[0], args.distance[1], _positive(args.distance[2]))
            except (ValueError, argparse.ArgumentTypeError):
                parser.error(f"--distance {' '.join(args.distance)}: MM must be a positive number")
        from pipeline.roll import camera_command

        return camera_command(args.scans_dir, args.out, args.model, args.transform, dist,
                              echo=(lambda _text: None) if args.quiet else print)
    parser.print_help()
    return 2


def entry() -> None:
    """The ``radtri`` command and ``python -m pipeline``: :func:`main` in this process,
    then :func:`exit_now` with its status."""
    exit_now(main())


def exit_now(status: int | None) -> None:
    """End the process with ``status`` without the interpreter's teardown.

    Once torch is loaded, the teardown (every module's objects freed one by one,
    where the system frees the whole process at once) costs 0.6-0.7 s of CPU,
    about a tenth of a whole run on a 2,000 px pair (issue 21d, ``python
    scripts/bench_tiepoints.py --exit``). Every output is written and closed when
    :func:`main` returns; the atexit handlers (logging's flush, the libraries' own)
    still run and stdout and stderr are flushed. While another thread is alive (its
    threads are joined), or under a profiler or tracer (``python -m cProfile -m
    pipeline`` writes its profile after this returns), the process exits the
    ordinary way.
    """
    import atexit
    import threading

    code = int(status or 0)
    if threading.active_count() > 1 or sys.getprofile() is not None or sys.gettrace() is not None:
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):       # closed or a broken pipe: nothing left to say
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
