"""Benchmark: the tie-point stage against plain OpenCV tie points, same pair, one process.

Both run on the same rendered pair (photos 1 and 2 of a strip); accuracy is the
error of each match against the renderer's exact geometry: for a match (p, q) with
p in photo a, ``q - truth.project(b, truth.pixel_to_ground(a, p))``.

    python scripts/bench_tiepoints.py --case nominal             # 2,000 px, 3 rounds
    python scripts/bench_tiepoints.py --case big                 # 11,500 px, 16-bit BigTIFF
    python scripts/bench_tiepoints.py --case-dir PATH            # an already rendered case
    python scripts/bench_tiepoints.py --case nominal --whole-process   # also whole processes
    python scripts/bench_tiepoints.py --strips                   # error / sigma along, across
    python scripts/bench_tiepoints.py --case nominal --phases    # where a whole run's time goes

The plain approach (OpenCV's tutorial, with its most accurate robust estimator):
full-resolution SIFT on both scans (8-bit stretch), FLANN matching with Lowe's ratio
test (0.8), ``findFundamentalMat(USAC_ACCURATE, 1 px)``, the inliers as tie points.

How it is timed. On the 2,000 px pair both methods run in this one process,
alternating (O M M O O M ...), and the medians of wall-clock and CPU time are
compared: the shared machine's load then inflates both alike, and the ratio is what
to read. ``--threads`` (default 2) sets OpenCV's and torch's threads; the stage itself
runs torch on ``TiePointParams.torch_threads`` (1) and OpenCV's SIFT of its
overviews on OpenCV's setting. On the 11,500 px pair each run is a fresh child process, so that its peak
memory (max RSS) is its own; OpenCV's is capped (``--opencv-memory-gb``, its address
space) because full-resolution SIFT on such a pair needs more than 20 GB.

``--whole-process`` races whole processes, alternating: ``python -m pipeline run
--only tiepoints --no-cache`` (imports, stage 1, tie points, the outputs) against a
process that imports cv2 and numpy only, computes OpenCV's tie points of the same two
scans and writes them to a file (``--only opencv-process``; before issue 21b that
child also imported torch and the renderer, 2-3 s of CPU that made OpenCV's side
slower), and a process that only imports the run's modules (the radtri run's floor).

``--phases`` splits one such run into its phases (imports, stage 1, torch, the stage,
writing), medians of fresh processes; ``--kernels`` times a Gauss-Newton step's kernels
in torch and in numpy (is torch's import worth it for a small pair?).

    python scripts/bench_tiepoints.py --case nominal --phases
    python scripts/bench_tiepoints.py --kernels
    python scripts/bench_tiepoints.py --exit        # the interpreter's teardown, with torch loaded
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def _set_threads(n: int, torch_too: bool = True) -> None:
    import cv2

    cv2.setNumThreads(n)
    if torch_too:                   # the OpenCV runs never load torch (2 s of a process)
        import torch

        torch.set_num_threads(n)


def run_opencv(case: Path) -> dict:
    """Full-resolution SIFT + FLANN ratio test + USAC_ACCURATE fundamental matrix."""
    from pipeline.synth import load_truth

    truth = load_truth(case)
    t0, c0 = time.perf_counter(), time.process_time()
    p, q = opencv_matches(case, truth.images[:2])
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    err = q - truth.project(1, truth.pixel_to_ground(0, p))
    return _figures("OpenCV SIFT full-res + FLANN + USAC_ACCURATE", err, None, seconds, cpu)


def opencv_matches(case: Path, names) -> tuple[np.ndarray, np.ndarray]:
    """The OpenCV tie points of scans ``names`` (2) of ``case``: their inliers (p, q)."""
    import cv2

    cv2.setRNGSeed(0)
    imgs = []
    for name in names:
        img = cv2.imread(str(case / "scans" / name), cv2.IMREAD_UNCHANGED)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        if img.dtype != np.uint8:
            img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
        imgs.append(img)
    sift = cv2.SIFT_create()
    k1, d1 = sift.detectAndCompute(imgs[0], None)
    k2, d2 = sift.detectAndCompute(imgs[1], None)
    flann = cv2.FlannBasedMatcher({"algorithm": 1, "trees": 5}, {"checks": 50})
    knn = flann.knnMatch(d1, d2, k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < 0.8 * m[1].distance]
    p = np.float64([k1[m.queryIdx].pt for m in good])
    q = np.float64([k2[m.trainIdx].pt for m in good])
    F, mask = cv2.findFundamentalMat(p, q, cv2.USAC_ACCURATE, 1.0, 0.999)
    inl = mask.ravel().astype(bool)
    return p[inl], q[inl]


def opencv_process(case: Path, out: Path) -> int:
    """The OpenCV side of the whole-process race: its tie points of the case's first
    two scans written to ``out`` (as radtri writes its own), nothing else imported
    (no torch, no truth: the accuracy is the in-process comparison's)."""
    import cv2

    names = sorted(n.name for n in (case / "scans").iterdir() if n.suffix.lower() in (".tif", ".tiff", ".png", ".jpg"))
    p, q = opencv_matches(case, names[:2])
    out.mkdir(parents=True, exist_ok=True)
    np.savetxt(out / "tiepoints.csv", np.column_stack([p, q]), delimiter=",", fmt="%.4f",
               header="col_left,row_left,col_right,row_right", comments="")
    return 0 if len(p) and cv2 else 1


def run_matcher(case: Path, grid_cells: int, device: str = "cpu", threads: int = 0) -> dict:
    """The pipeline's tie-point stage (``match_pair``) with the true interior orientation."""
    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import TiePointParams, epipolar_directions, match_pair
    from pipeline.synth import load_truth
    from pipeline.types import InteriorOrientation

    truth = load_truth(case)
    ios = [InteriorOrientation(truth.images[i], "projective", np.asarray(truth.pixel_to_film[i], float),
                               (), 0.0, 0.0, (0.0, 0.0)) for i in (0, 1)]
    t0, c0 = time.perf_counter(), time.process_time()
    scans = [open_scan(case / "scans" / truth.images[i]) for i in (0, 1)]
    pm = match_pair(scans[0], scans[1], ios[0], ios[1], truth.camera, device=device,
                    params=TiePointParams(grid_cells=grid_cells, threads=threads))
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    # The matched observation of each point (the other defines it) against truth.
    err = np.zeros((len(pm), 2))
    cov = np.zeros((len(pm), 2, 2))
    for side, (src, dst) in enumerate(((0, 1), (1, 0))):
        m = pm.reference == side
        p, q = (pm.px_left[m], pm.px_right[m]) if side == 0 else (pm.px_right[m], pm.px_left[m])
        err[m] = q - truth.project(dst, truth.pixel_to_ground(src, p))
        cov[m] = pm.cov_right_px[m] if side == 0 else pm.cov_left_px[m]
    out = _figures(f"radtri tie-point stage (grid {grid_cells})", err, cov, seconds, cpu)
    out["model_sigma_px"] = float(getattr(pm, "model_sigma_px", float("nan")))
    out["model_sigma_along_px"] = float(getattr(pm, "model_sigma_along_px", float("nan")))
    # Along and across the epipolar lines (their direction at the matched observation).
    along = epipolar_directions(pm.fundamental, pm.px_left, pm.px_right, pm.reference)
    ok = np.isfinite(err).all(axis=1)
    for name, d in (("along", along), ("across", np.column_stack([-along[:, 1], along[:, 0]]))):
        e = (err[ok] * d[ok]).sum(1)
        v = np.einsum("ni,nij,nj->n", d[ok], cov[ok], d[ok])
        out[f"rms_{name}_px"] = float(np.sqrt(np.mean(e ** 2)))
        out[f"sigma_{name}_px"] = float(np.sqrt(np.mean(v)))
        out[f"error_over_sigma_{name}"] = float(np.sqrt(np.mean(e ** 2 / v)))
    return out


def _figures(method: str, err: np.ndarray, cov: np.ndarray | None, seconds: float, cpu: float) -> dict:
    ok = np.isfinite(err).all(axis=1)
    e = err[ok]
    d = np.linalg.norm(e, axis=1)
    out = {"method": method, "points": int(len(err)), "wall_s": round(seconds, 2), "cpu_s": round(cpu, 2),
           "rms_px_per_axis": float(np.sqrt((e ** 2).mean())) if len(e) else float("nan"),
           "median_px": float(np.median(d)) if len(d) else float("nan"),
           "p99_px": float(np.quantile(d, 0.99)) if len(d) else float("nan"),
           "over_0.5px": int((d > 0.5).sum()), "over_1px": int((d > 1.0).sum()),
           "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0, 1)}
    if cov is not None and len(e):
        # Predicted / actual: RMS over points of the error whitened by its covariance
        # (per axis); 1 when the covariances are honest.
        z = np.linalg.solve(np.linalg.cholesky(cov[ok]), e[..., None])[..., 0]
        out["error_over_sigma"] = float(np.sqrt((z ** 2).mean()))
        out["predicted_px_per_axis"] = float(np.sqrt(np.trace(cov[ok], axis1=1, axis2=2).mean() / 2))
    return out


def phases_process(case: Path, out: Path) -> int:
    """``--only phases``: one ``radtri run --only tiepoints --no-cache`` in this fresh
    process, its CPU and wall time split into phases (printed as JSON): the
    interpreter's start, the run's modules, the stages' modules, loading the project,
    stage 1, torch and kornia, the tie-point stage, writing the outputs. The imports
    are taken ahead of the code that would import them, which changes no total. The
    process's exit is not in it (the ``--whole-process`` race counts it)."""
    start = resource.getrusage(resource.RUSAGE_SELF)
    marks = [("interpreter start, numpy (this script's own import)", start.ru_utime + start.ru_stime, None)]
    t = [time.perf_counter(), time.process_time()]

    def mark(name):
        now = time.perf_counter(), time.process_time()
        marks.append((name, now[1] - t[1], now[0] - t[0]))
        t[:] = now

    import pipeline.batch as batch
    import pipeline.cli as cli
    import pipeline.report as report
    mark("import pipeline.cli, pipeline.batch, pipeline.report")
    import pipeline.scan  # noqa: F401
    import pipeline.stages.fiducials  # noqa: F401
    import pipeline.stages.tiepoints  # noqa: F401
    mark("import the stages' modules (fiducials, tiepoints, scan)")

    def timed(name, fn, before=None):
        def wrapper(*a, **k):
            mark("(between)")
            if before:
                before()
            out = fn(*a, **k)
            mark(name)
            return out
        return wrapper

    def torch_first():
        try:                            # as the stage imports them (issue 21d: the collector paused)
            from pipeline.stages.tiepoints import _import_torch
        except ImportError:             # an older tree
            def _import_torch():
                import kornia  # noqa: F401
                import torch  # noqa: F401
        _import_torch()
        import pipeline.stages.lsm  # noqa: F401
        mark("import torch, kornia, lsm (the matcher's)")

    batch.load_project = timed("load the project (camera.json, scans, points)", batch.load_project)
    # stages 1 and 2 are one graph of tasks (batch._Graph): its units are timed, in this
    # process (--workers 1); the pair's features and coarse step belong to its tie points
    if hasattr(batch, "_coarse_unit"):
        batch._fiducials_unit = timed("stage 1: fiducials, both scans", batch._fiducials_unit)
        for unit in ("_features_unit", "_coarse_unit", "_tiepoints_unit"):
            setattr(batch, unit, timed("tie-point stage (the pair)", getattr(batch, unit),
                                       torch_first if unit == "_tiepoints_unit" else None))
    else:                               # an older tree: a stage after the other
        batch._run_fiducials = timed("stage 1: fiducials, both scans", batch._run_fiducials)
        batch._run_tiepoints = timed("tie-point stage (the pair)", batch._run_tiepoints, torch_first)
    report.write_outputs = timed("write the outputs (report.json, csv, html)", report.write_outputs)
    rc = cli.main(["run", str(case / "scans"), "--out", str(out), "--only", "tiepoints", "--no-cache", "-q"])
    mark("the rest")
    end = resource.getrusage(resource.RUSAGE_SELF)
    phases = {}
    for name, cpu, wall in marks:
        c, w = phases.get(name, (0.0, 0.0))
        phases[name] = (c + cpu, w + (wall or 0.0))
    print(json.dumps({"rc": rc, "cpu_total_s": end.ru_utime + end.ru_stime,
                      "phases": {k: [round(c, 3), round(w, 3)] for k, (c, w) in phases.items()}}))
    return rc


def phases(case: Path, rounds: int, threads: int) -> None:
    """Where a whole ``radtri run --only tiepoints --no-cache`` process spends its time:
    ``rounds`` fresh ``--only phases`` processes, medians per phase."""
    import tempfile

    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    got = []
    for _ in range(rounds):
        out = tempfile.mkdtemp(prefix="bench-phases-")
        proc = subprocess.run([sys.executable, __file__, "--only", "phases", "--case-dir", str(case), "--out", out],
                              capture_output=True, text=True, cwd=ROOT, env=env)
        if proc.returncode != 0:
            print("  phases: " + (proc.stderr.strip().splitlines() or ["failed"])[-1][:200])
            return
        got.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    total = statistics.median(g["cpu_total_s"] for g in got)
    print(f"whole process by phase (medians of {rounds} fresh processes; CPU s, wall s; "
          f"total CPU {total:.2f} s):")
    for name in got[0]["phases"]:
        cpu = statistics.median(g["phases"][name][0] for g in got)
        wall = statistics.median(g["phases"][name][1] for g in got)
        print(f"  {cpu:6.2f} {wall:6.2f}  {cpu / total:5.1%}  {name}")


def _keys_weights(x: np.ndarray, a: float = -0.75) -> np.ndarray:
    """Keys' cubic convolution kernel (torch's bicubic, a = -0.75)."""
    x = np.abs(x)
    return np.where(x <= 1, ((a + 2) * x - (a + 3)) * x * x + 1,
                    np.where(x < 2, ((a * x - 5 * a) * x + 8 * a) * x - 4 * a, 0.0)).astype(np.float32)


def _numpy_bicubic(win: np.ndarray, pos: np.ndarray) -> np.ndarray:
    """torch's ``grid_sample(mode="bicubic", align_corners=True)`` in numpy, for samples
    at least a pixel inside their windows: a 16-tap gather per sample."""
    m, s = win.shape[0], win.shape[-1]
    c, r = pos[..., 0], pos[..., 1]
    c0, r0 = np.floor(c).astype(np.int64), np.floor(r).astype(np.int64)
    wc = [_keys_weights(c - c0 + 1 - j) for j in range(4)]
    wr = [_keys_weights(r - r0 + 1 - i) for i in range(4)]
    flat, n = win.reshape(m, -1), np.arange(m)[:, None, None]
    out = np.zeros(c.shape, np.float32)
    for i in range(4):
        rows = (r0 - 1 + i) * s
        out += wr[i] * sum(wc[j] * flat[n, rows + c0 - 1 + j] for j in range(4))
    return out


def kernels(rounds: int) -> None:
    """Could the matcher run without torch (its import is 1.5-2 s of a process)? Its
    Gauss-Newton step at the 2,000 px pair's sizes (1,000 points, 27 x 27 samples with
    the rim from 41 x 41 windows), one thread, CPU time, medians of ``rounds``: the
    bicubic resampling in torch against the same interpolation in numpy (OpenCV's
    ``remap`` is no substitute: it rounds sample positions to 1/32 px), and the normal
    equations with the batched 8 x 8 solve."""
    import torch
    import torch.nn.functional as F

    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    m, s, t = 1000, 41, 27
    win = rng.random((m, 1, s, s), dtype=np.float32)
    grid = np.stack(np.meshgrid(np.arange(t), np.arange(t), indexing="xy"), -1).astype(np.float32) + 7.0
    pos = grid[None] + rng.uniform(-0.5, 0.5, (m, 1, 1, 2)).astype(np.float32)
    wt, nt = torch.from_numpy(win), torch.from_numpy(pos * (2.0 / (s - 1)) - 1.0)
    J = torch.from_numpy(rng.random((m, 9, 625), dtype=np.float32))
    Jn = J.numpy()

    def cpu(fn):
        out = []
        for _ in range(rounds):
            c = time.process_time()
            fn()
            out.append(time.process_time() - c)
        return statistics.median(out)

    def torch_sample():
        return F.grid_sample(wt, nt, mode="bicubic", padding_mode="border", align_corners=True)[:, 0]

    def torch_solve():
        NR = torch.bmm(J, J.transpose(1, 2)).double()
        return torch.linalg.solve(NR[:, :8, :8], NR[:, :8, 8:])

    def numpy_solve():
        NR = np.matmul(Jn, Jn.transpose(0, 2, 1)).astype(np.float64)
        return np.linalg.solve(NR[:, :8, :8], NR[:, :8, 8:])

    diff = float(np.abs(_numpy_bicubic(win, pos) - torch_sample().numpy()).max())
    a, b = cpu(torch_sample), cpu(lambda: _numpy_bicubic(win, pos))
    print(f"one Gauss-Newton step's kernels, {m} points, one thread, CPU, medians of {rounds}:")
    print(f"  bicubic resampling: torch {a * 1e3:.1f} ms, numpy {b * 1e3:.1f} ms ({b / a:.1f}x; "
          f"largest difference {diff:.1e})")
    a, b = cpu(torch_solve), cpu(numpy_solve)
    print(f"  normal equations + (N, 8, 8) solve: torch {a * 1e3:.1f} ms, numpy {b * 1e3:.1f} ms ({b / a:.1f}x)")


RUN_MODULES = ("import pipeline.cli, pipeline.batch, pipeline.report, pipeline.scan, pipeline.stages.fiducials, "
               "pipeline.stages.tiepoints, scipy.interpolate")
MATCHER = "from pipeline.stages.tiepoints import _import_torch; _import_torch(); import pipeline.stages.lsm"
RUN_IMPORTS = f"{RUN_MODULES}; {MATCHER}; pipeline.cli.exit_now(0)"     # what a run imports, in its order


def _child_cpu(cmd: list[str], env=None) -> tuple[float, float]:
    """Wall and CPU seconds (user + system, the exit included) of one fresh process."""
    t0, before = time.perf_counter(), resource.getrusage(resource.RUSAGE_CHILDREN)
    subprocess.run(cmd, check=True, cwd=ROOT, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (time.perf_counter() - t0,
            after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime)


def exit_cost(rounds: int) -> None:
    """What the interpreter's teardown costs once a run's modules (torch among them)
    are loaded: alternating fresh processes that import them and exit the ordinary
    way, or by ``pipeline.cli.exit_now`` (what ``radtri`` and ``python -m pipeline`` do),
    and the same with torch and kornia imported with the garbage collector paused
    (``tiepoints._import_torch``, what a matching process does after stage 1)."""
    plain = f"{RUN_MODULES}; import torch, kornia, pipeline.stages.lsm"
    ways = {"ordinary exit": plain, "exit_now": plain + "; pipeline.cli.exit_now(0)",
            "torch with the collector paused, exit_now (a run)": RUN_IMPORTS}
    got = {k: [] for k in ways}
    for k in range(rounds):
        for way in (list(ways) if k % 2 == 0 else list(ways)[::-1]):
            got[way].append(_child_cpu([sys.executable, "-c", ways[way]]))
    print(f"a process importing a run's modules, medians of {rounds}, alternating:")
    for way, v in got.items():
        print(f"  {way}: {statistics.median(x[0] for x in v):.2f} s wall, "
              f"{statistics.median(x[1] for x in v):.2f} s CPU")


def _whole_process(method: str, case: Path, threads: int) -> dict:
    """One whole process, from the interpreter's start to its exit: OpenCV's tie points
    (the ``--only opencv-process`` child: cv2 and numpy, its matches written to a
    file) against ``python -m pipeline run --only tiepoints --no-cache`` (fiducials,
    tie points, imports, set-up, writing the results); ``imports``: a process that
    only imports the modules of such a run (its floor)."""
    import tempfile

    env = dict(os.environ, OMP_NUM_THREADS=str(threads))
    out = tempfile.mkdtemp(prefix="bench-tiepoints-")
    if method == "opencv":
        cmd = [sys.executable, __file__, "--only", "opencv-process", "--case-dir", str(case),
               "--threads", str(threads), "--out", out]
    elif method == "imports":
        # What such a run imports (issue 21d: kornia, and scipy.interpolate for the
        # camera's distortion spline, which it also imports, are counted too).
        cmd = [sys.executable, "-c", RUN_IMPORTS]
    else:
        cmd = [sys.executable, "-m", "pipeline", "run", str(case / "scans"), "--out", out,
               "--only", "tiepoints", "--no-cache", "-q"]
    t0 = time.perf_counter()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT, env=env)
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    res = {"method": method, "wall_s": round(time.perf_counter() - t0, 2),
           "cpu_s": round(after.ru_utime + after.ru_stime - before.ru_utime - before.ru_stime, 2)}
    if proc.returncode != 0:
        res["error"] = (proc.stderr.strip().splitlines() or [f"exit status {proc.returncode}"])[-1][:200]
    return res


def whole_process(case: Path, rounds: int, threads: int) -> None:
    """Alternating whole processes (O M M O O M ...), medians."""
    runs: dict[str, list[dict]] = {"opencv": [], "pipeline": [], "imports": []}
    for k in range(rounds):
        for method in (("opencv", "pipeline", "imports") if k % 2 == 0 else ("imports", "pipeline", "opencv")):
            runs[method].append(_whole_process(method, case, threads))
            r = runs[method][-1]
            print(f"  whole process, round {k + 1} {method}: " + (r.get("error") or f"{r['wall_s']} s wall, {r['cpu_s']} s CPU"),
                  flush=True)
    med = {m: (statistics.median(r["wall_s"] for r in v), statistics.median(r["cpu_s"] for r in v))
           for m, v in runs.items()}
    print(f"whole process, medians of {rounds}: OpenCV {med['opencv'][0]:.2f} s wall ({med['opencv'][1]:.2f} s CPU), "
          f"radtri run --only tiepoints {med['pipeline'][0]:.2f} s wall ({med['pipeline'][1]:.2f} s CPU): "
          f"ratio {med['pipeline'][0] / med['opencv'][0]:.3f} wall, {med['pipeline'][1] / med['opencv'][1]:.3f} CPU")
    print(f"  of which the imports alone (a process importing the run's modules): {med['imports'][0]:.2f} s wall "
          f"({med['imports'][1]:.2f} s CPU) = {med['imports'][0] / med['opencv'][0]:.3f} of OpenCV's whole process")


def strips(grid: int, cache: Path) -> None:
    """Error / sigma along and across the epipolar lines on the named strips (pair 0-1)."""
    os.environ.setdefault("RADTRI_TEST_CACHE", str(cache))
    from tests.conftest import render_cached

    cases = [("nominal", {}), ("grain-free", {"grain_dn": 0.0}), ("hard", {}), ("big", {})]
    print(f"{'strip':12s} {'points':>7s} {'rms px':>8s} {'along rms':>10s} {'sigma':>8s} {'e/s':>6s} "
          f"{'across rms':>10s} {'sigma':>8s} {'e/s':>6s} {'model across/along px':>22s}")
    for label, kw in cases:
        name = "nominal" if label == "grain-free" else label
        r = run_matcher(render_cached(name, n_photos=2, **kw), grid)
        print(f"{label:12s} {r['points']:7d} {r['rms_px_per_axis']:8.4f} {r['rms_along_px']:10.4f} "
              f"{r['sigma_along_px']:8.4f} {r['error_over_sigma_along']:6.2f} {r['rms_across_px']:10.4f} "
              f"{r['sigma_across_px']:8.4f} {r['error_over_sigma_across']:6.2f} "
              f"{r['model_sigma_px']:10.4f} / {r['model_sigma_along_px']:.4f}", flush=True)


def _child(method: str, case: Path, grid: int, threads: int, device: str, memory_gb: float) -> dict:
    cmd = [sys.executable, __file__, "--only", method, "--case-dir", str(case), "--grid", str(grid),
           "--threads", str(threads), "--device", device]
    if method == "opencv" and memory_gb > 0:
        cmd += ["--memory-gb", str(memory_gb)]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        tail = proc.stderr.strip().splitlines()[-1:] or [f"exit status {proc.returncode}"]
        return {"method": method, "error": tail[0][:200]}
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _table(rows: list[dict]) -> None:
    keys = ["points", "rms_px_per_axis", "median_px", "p99_px", "over_1px", "error_over_sigma",
            "wall_s", "cpu_s", "peak_rss_mb"]
    print(f"{'method':46s} " + " ".join(f"{k:>16s}" for k in keys))
    for r in rows:
        if "error" in r:
            print(f"{r['method']:46s} failed: {r['error']}")
            continue
        cells = []
        for k in keys:
            v = r.get(k, float("nan"))
            cells.append(f"{v:16.4f}" if isinstance(v, float) else f"{v:16d}")
        print(f"{r['method']:46s} " + " ".join(cells))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--case", default="nominal", help="renderer case (nominal: 2,000 px, big: 11,500 px)")
    ap.add_argument("--case-dir", type=Path, help="use this rendered case instead of rendering")
    ap.add_argument("--cache", type=Path, default=ROOT / ".radtri-cache",
                    help="where rendered cases are kept (RADTRI_TEST_CACHE wins)")
    ap.add_argument("--grid", type=int, default=48, help="reference grid cells (TiePointParams.grid_cells)")
    ap.add_argument("--rounds", type=int, default=3, help="alternating rounds (in-process mode)")
    ap.add_argument("--threads", type=int, default=2, help="torch and OpenCV threads, both methods")
    ap.add_argument("--device", default="cpu", help="torch device of the stage's matching")
    ap.add_argument("--subprocess", action="store_true",
                    help="one fresh process per run (own peak memory); default for scans over 4,000 px")
    ap.add_argument("--opencv-memory-gb", type=float, default=6.0,
                    help="address-space cap of the OpenCV child (0: none)")
    ap.add_argument("--profile", action="store_true",
                    help="run the stage once under cProfile and print where its time goes")
    ap.add_argument("--whole-process", action="store_true",
                    help="also time whole processes, alternating: OpenCV's child against "
                         "`python -m pipeline run --only tiepoints --no-cache`")
    for flag, what in (("--strips", "print error / sigma along and across the epipolar lines on the "
                                    "nominal, grain-free, hard and 11,500 px strips"),
                       ("--phases", "print where a whole `radtri run --only tiepoints --no-cache` process "
                                    "spends its CPU and wall time (imports, stage 1, torch, the stage, writing)"),
                       ("--kernels", "time one Gauss-Newton step's kernels in torch and in numpy (could "
                                     "the matcher do without torch's import?)"),
                       ("--exit", "time the interpreter's teardown once a run's modules are loaded "
                                  "(ordinary exit against pipeline.cli.exit_now) and torch's import "
                                  "with the garbage collector paused")):
        ap.add_argument(flag, action="store_true", help="only " + what)
    ap.add_argument("--only", choices=["opencv", "matcher", "opencv-process", "phases"], help=argparse.SUPPRESS)
    ap.add_argument("--memory-gb", type=float, default=0.0, help=argparse.SUPPRESS)
    ap.add_argument("--out", type=Path, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.only == "phases":
        return phases_process(args.case_dir, args.out)
    if args.only == "opencv-process":
        _set_threads(args.threads, torch_too=False)
        return opencv_process(args.case_dir, args.out)
    if args.only:
        if args.memory_gb > 0:
            cap = int(args.memory_gb * 2 ** 30)
            resource.setrlimit(resource.RLIMIT_AS, (cap, cap))
        _set_threads(args.threads, torch_too=args.only == "matcher")
        res = (run_opencv(args.case_dir) if args.only == "opencv"
               else run_matcher(args.case_dir, args.grid, args.device, args.threads))
        print(json.dumps(res))
        return 0
    if args.kernels:
        kernels(max(args.rounds, 5))
        return 0
    if args.exit:
        exit_cost(args.rounds)
        return 0
    if args.strips:
        strips(args.grid, Path(os.environ.get("RADTRI_TEST_CACHE", args.cache)))
        return 0
    case = args.case_dir
    if case is None:
        os.environ.setdefault("RADTRI_TEST_CACHE", str(args.cache))
        from tests.conftest import render_cached

        t0 = time.perf_counter()
        case = render_cached(args.case, n_photos=2)
        print(f"case {args.case}: {case} ({time.perf_counter() - t0:.0f} s to render or find)")
    from pipeline.scan import open_scan
    from pipeline.synth import load_truth

    shape = open_scan(case / "scans" / load_truth(case).images[0]).shape
    print(f"pair: {case.name}, scans {shape[1]} x {shape[0]} px; load: {os.getloadavg()}; "
          f"threads {args.threads}")
    if args.phases:
        phases(case, args.rounds, args.threads)
        return 0
    if args.profile:
        import cProfile
        import pstats

        _set_threads(args.threads)
        prof = cProfile.Profile()
        prof.enable()
        res = run_matcher(case, args.grid, args.device)
        prof.disable()
        print(f"stage: {res['wall_s']} s wall, {res['cpu_s']} s CPU, {res['points']} points")
        pstats.Stats(prof).sort_stats("cumulative").print_stats(r"pipeline|cv2|grid_sample|fft|bmm|linalg", 28)
        return 0
    children = args.subprocess or max(shape) > 4000
    runs: dict[str, list[dict]] = {"opencv": [], "matcher": []}
    order = ["opencv", "matcher"]
    for k in range(1 if children else args.rounds):
        for method in (order if k % 2 == 0 else order[::-1]):
            if children:
                res = _child(method, case, args.grid, args.threads, args.device, args.opencv_memory_gb)
            else:
                _set_threads(args.threads)
                res = run_opencv(case) if method == "opencv" else run_matcher(case, args.grid, args.device,
                                                                               args.threads)
            runs[method].append(res)
            print(f"  round {k + 1} {method}: " + (res.get("error") or f"{res['wall_s']} s wall, {res['cpu_s']} s CPU"),
                  flush=True)
    rows = []
    for method in order:
        ok = [r for r in runs[method] if "error" not in r]
        if not ok:
            rows.append(runs[method][-1])
            continue
        row = dict(ok[-1])
        row["wall_s"] = statistics.median(r["wall_s"] for r in ok)
        row["cpu_s"] = statistics.median(r["cpu_s"] for r in ok)
        rows.append(row)
    _table(rows)
    o, m = rows
    if "error" not in o and "error" not in m:
        print(f"time ratio stage / OpenCV (medians of {len(runs['matcher'])}): wall {m['wall_s'] / o['wall_s']:.3f}, "
              f"CPU {m['cpu_s'] / o['cpu_s']:.3f}; accuracy ratio (RMS) {m['rms_px_per_axis'] / o['rms_px_per_axis']:.3f}")
    if children:
        # The big pair: the stage alone on 1 and 2 threads, each its own process (own peak memory).
        for k in (1, 2):
            r = _child("matcher", case, args.grid, k, args.device, 0)
            print(f"  stage, {k} thread(s): " + (r.get("error") or
                  f"{r['wall_s']} s wall, {r['cpu_s']} s CPU, peak RSS {r['peak_rss_mb']:.0f} MB, {r['points']} points"),
                  flush=True)
    if args.whole_process:
        whole_process(case, args.rounds, args.threads)
    print(f"load after: {os.getloadavg()}")
    print(json.dumps(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
