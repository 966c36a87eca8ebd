"""The one orchestrator: the five stages over a project folder.

``run(path, options)`` processes a scan folder (or a folder of such folders) into
a results folder:

1. ``fiducials``  per scan: interior orientation (parallel over scans), and the
   re-identification of scans turned against their neighbours;
2. ``tiepoints``  per consecutive pair (a block: every overlapping pair): matching
   (parallel over pairs, in one graph of tasks with stage 1), then the merge into
   tracks;
3. ``parallax``   photo coordinates, the relative orientation of every pair, the
   tilts of the strip;
4. ``tilt``       image coordinates on the equivalent vertical photos;
5. ``strip``      the radial triangulation and the ground adjustment.

Every unit of work (a scan, a pair, a global step) is cached in the results
folder under a key of all its inputs, parameters and the code of its stage (the
import closure of the modules it uses and the versions of the numerical
libraries, see :func:`stage_code`), so a rerun with nothing changed does no stage
work, and a changed scan redoes only its scan, its two pairs and the global
steps. Entries are written atomically when their unit is done: a run killed at
any moment and started again reuses every finished unit and gives the same
outputs. A scan or a pair that fails is recorded with its reason and the batch
goes on with the rest: the strip is cut at failed scans and pairs and its
longest connected part is triangulated. Anything failed makes the exit status
non-zero.

Every unit of work goes through the cache the same way (from a small
:class:`UnitStage` spec: its key inputs, the unit's function and arguments, what
is stored and how it is loaded): a unit per scan (fiducials), per pair (a
block's overlap tries, tie points, relative orientations), or one for a joint
step (the orientation, tilt, strip).

Where the units run: in this process (``--workers 1``), on N local processes
(``--workers N``), or on a Dask distributed cluster (``--scheduler ADDRESS``,
through ``client.get_executor()``), where a folder of strip folders is processed
strip by strip in parallel. The five stages of a strip or a block are one graph of
tasks (:class:`_Graph`, :func:`_run_graph`): a task per scan, the re-identification
of turned scans, a task per scan's SIFT features, per pair's coarse step, per pair's
tie points, per overlap try of a block and its side-pair choice, per pair's relative
orientation (as soon as the pairs that share its photos are matched, while the
others still match), then the joint steps (the strip's or block's orientation with
its levelling, bundle and focal-length check, the tilt correction, the radial
triangulation with its adjustment and error propagation), each submitted as soon
as what it needs is done (a pair's cache key holds its scans' interior
orientations; a block's side pairs come from its overlap tries). Every unit runs on
one thread wherever it runs, and the report takes the failures and warnings in the
nodes' order, so the results are the same byte for byte however the work is spread.
"""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import itertools
import logging
import sys
import textwrap
import threading
import time
import traceback
import types
from collections import deque
from concurrent.futures import Executor, Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

from pipeline.project import (Cache, Problem, Project, ProjectError, code_version, digest,
                              is_project_folder, load_block, load_project, measurements_to_observations,
                              modules_imported_by, natural_key, remove_stale_temporaries,
                              results_folder_lock, scan_fingerprint)

__all__ = ["STAGES", "SCHEDULER_ENV", "RunOptions", "RunState", "run", "run_project",
           "run_folder_of_folders", "stage_code"]

log = logging.getLogger("radtri")

STAGES = ("fiducials", "tiepoints", "parallax", "tilt", "strip")

SCHEDULER_ENV = "RADTRI_SCHEDULER"
"""Environment variable with the Dask scheduler address (``--scheduler`` overrides it)."""

# The functions of this module that compute each stage. The modules they import
# or call, with those modules' own import closure, and their source make the
# code part of the stage's cache keys (see :func:`stage_code`): nothing to list
# by hand, nothing to forget.
STAGE_FUNCTIONS = {
    "fiducials": ("_fiducials_unit",),
    "overlap": ("_overlap_unit",),
    "coarse": ("_coarse_unit",),
    "tiepoints": ("_tiepoints_unit",),
    "relative": ("_relative_unit", "_relative_inputs"),
    "parallax": ("_parallax_steps", "_parallax_unit"),
    "tilt": ("_tilt_steps", "_tilt_unit"),
    "strip": ("_strip_steps", "_strip_unit"),
}
# Names from pipeline.project that build keys or report problems, not numbers.
_KEY_HELPERS = {"Cache", "Problem", "ProjectError", "code_version", "digest", "scan_fingerprint"}


def _modules_used_by(fn: Callable) -> set[str]:
    """Project modules ``fn`` imports (anywhere in its body) or calls by a global name."""
    modules = set(modules_imported_by(textwrap.dedent(inspect.getsource(fn))))
    codes = [fn.__code__]
    while codes:
        code = codes.pop()
        codes += [c for c in code.co_consts if isinstance(c, types.CodeType)]
        for name in code.co_names:
            obj = fn.__globals__.get(name)
            mod = obj.__name__ if isinstance(obj, types.ModuleType) else getattr(obj, "__module__", None)
            if mod and mod.startswith("pipeline.") and mod != __name__ and name not in _KEY_HELPERS:
                modules.add(mod)
    return modules


_STAGE_CODE_LOCK = threading.Lock()


def stage_code(stage: str) -> str:
    """The code version of ``stage``: the import closure of every project module
    its functions use, their own source, and the numerical libraries' versions."""
    with _STAGE_CODE_LOCK:          # strips may be driven by several threads
        return _stage_code(stage)


@functools.lru_cache(maxsize=None)
def _stage_code(stage: str) -> str:
    fns = [globals()[name] for name in STAGE_FUNCTIONS[stage]]
    modules = set().union(*(_modules_used_by(fn) for fn in fns))
    return code_version(*sorted(modules), extra="".join(inspect.getsource(fn) for fn in fns))


@dataclass
class RunOptions:
    """Everything the command line can set (see ``radtri run --help``)."""

    out_dir: Path
    debug: bool = False
    workers: int = 1
    device: str = "cpu"
    order_file: Path | None = None
    only: str | None = None           # stop after this stage
    from_stage: str | None = None     # recompute this stage and the later ones
    method: str = "network"
    flying_height_m: float | None = None   # scale of a strip without control (else camera.json's)
    polynomial: str = "off"
    io_model: str = "affine"
    seed: int = 0
    progress: str = "auto"            # 'auto' | 'bar' | 'lines' | 'none'
    use_cache: bool = True
    export: Any = None                # pipeline.export.ExportOptions
    scheduler: str | None = None      # Dask scheduler address: run the units on that cluster
    block: bool = False               # the folder is a block of strip folders, adjusted as one
    client: Any = field(default=None, repr=False)   # the Dask client of --scheduler (set by run)

    def __getstate__(self) -> dict:
        # a whole-strip step sent to the cluster carries the run's state: never its client
        return {**self.__dict__, "client": None}
    reference_ortho: Path | None = None   # a modern orthophoto + DEM: automatic control
    reference_dem: Path | None = None


@dataclass
class RunState:
    """What a run produced, stage by stage (the report is built from it)."""

    scans_dir: Path
    out_dir: Path
    options: RunOptions
    project: Project | None = None
    ios: dict = field(default_factory=dict)              # image -> InteriorOrientation
    scan_shapes: dict = field(default_factory=dict)      # image -> (rows, cols)
    pair_matches: dict = field(default_factory=dict)     # (left, right) -> PairMatches
    pairs: list = field(default_factory=list)            # a block: every overlapping pair, forward first
    block: dict = field(default_factory=dict)            # a block: the overlaps found, the strip order
    segment: tuple = ()                                  # images of the triangulated strip
    tiepoints: Any = None                                # TiePoints
    observations: Any = None                             # tie points + measurements
    coords: Any = None
    ros: list = field(default_factory=list)
    strip: Any = None                                    # StripOrientation
    vertical: Any = None
    adjustment: Any = None
    failures: list = field(default_factory=list)         # Problem
    warnings: list = field(default_factory=list)
    timings_s: dict = field(default_factory=dict)        # stage -> wall seconds
    cache_counts: dict = field(default_factory=dict)
    stopped_after: str | None = None
    keys: dict = field(default_factory=dict)             # stage -> cache key(s)
    total_s: float = 0.0
    exports: dict = field(default_factory=dict)          # kind -> what was written

    @property
    def exit_code(self) -> int:
        return 1 if self.failures else 0


# ------------------------------------------------------------------ progress
class Progress:
    """A bar per stage on a terminal, plain log lines otherwise."""

    def __init__(self, stage: str, total: int, mode: str):
        self.stage, self.total, self.done = stage, total, 0
        if mode == "auto":
            mode = "bar" if sys.stderr.isatty() else "lines"
        if mode == "bar" and not log.isEnabledFor(logging.INFO):
            mode = "none"
        self.mode = mode
        self.t0 = time.perf_counter()

    def step(self, item: str, status: str, seconds: float | None = None) -> None:
        self.done += 1
        took = f" in {seconds:.1f} s" if seconds is not None else ""
        if self.mode == "lines":
            log.info("%s %d/%d %s: %s%s", self.stage, self.done, self.total, item, status, took)
        elif self.mode == "bar":
            width = 30
            fill = int(width * self.done / max(self.total, 1))
            sys.stderr.write(f"\r{self.stage:<10} [{'#' * fill}{'.' * (width - fill)}] "
                             f"{self.done}/{self.total} {item[:30]:<30}")
            sys.stderr.flush()

    def close(self) -> None:
        if self.mode == "bar" and not getattr(self, "closed", False):
            self.closed = True
            sys.stderr.write("\n")
            sys.stderr.flush()


# ------------------------------------------------------------------ workers
def _init_worker() -> None:
    # One process per scan or pair: keep each to one thread so N workers use N cores.
    # torch is not imported here (2-3 s): the tie-point stage imports it, once per
    # worker process, and sets its own threads (TiePointParams.torch_threads).
    try:
        import cv2
        cv2.setNumThreads(1)
    except Exception:
        pass
    if "torch" in sys.modules:
        sys.modules["torch"].set_num_threads(1)


def _fiducials_unit(path: str, camera, model: str, debug_dir: Path | None):
    """Interior orientation of one scan (runs in a worker). The orientation carries the
    scan's file name; a block's ``STRIP/SCAN`` name is given when it is loaded
    (:func:`_in_block`), so the cache entry is the same in a block and in a strip."""
    from pipeline.scan import open_scan
    from pipeline.stages.fiducials import interior_orientation

    t0 = time.perf_counter()
    scan = open_scan(path)
    io = interior_orientation(scan, camera, model=model, debug_dir=debug_dir)
    return {"io": io, "shape": tuple(scan.shape), "seconds": time.perf_counter() - t0}


def _tiepoints_unit(path_l: str, path_r: str, io_l, io_r, camera, device: str, seed: int,
                    debug_dir: Path | None, coarse: dict | None = None):
    """Tie points of one pair (runs in a worker), under the scans' file names (a block's
    names are given when they are loaded, :func:`_renamed`); ``coarse``: the pair's
    coarse step done already (:func:`_coarse_unit`), or None."""
    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import MatchError, match_pair

    t0 = time.perf_counter()
    if coarse is not None and coarse["error"] is not None:
        raise MatchError(coarse["error"])
    matches = match_pair(open_scan(path_l), open_scan(path_r), io_l, io_r, camera, device=device, seed=seed,
                         debug_dir=debug_dir, coarse=coarse["coarse"] if coarse is not None else None)
    return {"matches": matches, "seconds": time.perf_counter() - t0}


def _in_block(io, name: str):
    """A scan's interior orientation under its name in the block (``STRIP/SCAN``)."""
    return io if io.image == name else dataclasses.replace(io, image=name)


def _renamed(pm, left: str, right: str):
    """A pair's matches under the block's image names: ``s2/003.tif`` for ``003.tif``,
    in the pair and in its point ids (``s2/003.tif:r04c17``, ``pp:s2/003.tif``), so the
    ids are unique in the block and the tracks join across strips. (Done when a pair is
    loaded, not cached: a pair's entry is the same in a block, in its strips one by one
    and in a block whose strip folders were renamed.) Each id is renamed by the side
    that defines it (:func:`pipeline.stages.tiepoints.rename_pair`): a side pair of one
    file name in two strips (``s1/002.tif``, ``s2/002.tif``) keeps its points apart."""
    from pipeline.stages.tiepoints import rename_pair

    return rename_pair(pm, left, right)


def _features_unit(path: str, io, camera, kind: str):
    """A scan's SIFT features of the coarse matching (runs in a worker), once per scan for
    every pair, overlap try and turn check it is in
    (:func:`pipeline.stages.tiepoints.overview_features`: the same answers as features
    computed in each)."""
    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import overview_features

    t0 = time.perf_counter()
    found = overview_features(open_scan(path), io, camera, kind=kind)
    return {"features": found, "seconds": time.perf_counter() - t0}


def _coarse_unit(path_l: str, path_r: str, features=None):
    """The coarse step of a pair's tie points (runs in a worker; ``features``: both scans'
    SIFT features, :func:`_features_unit`): the rotation between the scans as read (the
    check of turned scans) and the tie points' start. No consistent geometry is an
    answer, ``error`` (the pair's failure when its tie points are asked for)."""
    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import MatchError, coarse_match

    t0 = time.perf_counter()
    try:
        found, error = coarse_match(open_scan(path_l), open_scan(path_r), features=features), None
    except MatchError as exc:
        found, error = None, str(exc)
    return {"coarse": found, "error": error, "seconds": time.perf_counter() - t0}


def _overlap_unit(path_l: str, path_r: str, io_l, io_r, camera, seed: int, features=None):
    """How far two scans of a block overlap, from their coarse matching (runs in a worker).
    No consistent coarse matches, or matches too degenerate for a transform (a singular
    system: a few chance matches between scans of different strips), is no overlap."""
    import numpy as np

    from pipeline.scan import open_scan
    from pipeline.stages.tiepoints import MatchError, coarse_overlap

    t0 = time.perf_counter()
    try:
        found = coarse_overlap(open_scan(path_l), open_scan(path_r), io_l, io_r, camera, seed=seed,
                               features=features)
        found = {"fraction": found["fraction"], "n_matches": found["n_matches"]}
    except (MatchError, np.linalg.LinAlgError):
        found = {"fraction": 0.0, "n_matches": 0}
    return {**found, "seconds": time.perf_counter() - t0}


def _unit_failed(state: RunState, cache: Cache, progress: Progress, stage: str, item: str,
                 value: dict) -> str:
    """Record a scan's or a pair's failure for the report; the batch goes on."""
    state.failures.append(Problem(stage, item, value["reason"]))
    _log_failure(progress, stage, item, value["reason"])
    log.debug("%s", value.get("traceback", ""))
    cache.count(stage, "failed")
    return "failed"


def _log_failure(progress: Progress, stage: str, item: str, reason: str) -> None:
    if progress.mode == "bar":
        sys.stderr.write("\n")
    log.warning("%s %s: FAILED: %s", stage, item, reason)


def _guarded(fn: Callable, *args):
    """Run a unit and turn any exception into a reason (the batch goes on)."""
    _init_worker()
    try:
        return "ok", fn(*args)
    except Exception as exc:  # every stage has its own error types; all are reported
        reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
        return "error", {"reason": reason, "traceback": traceback.format_exc()}


@contextlib.contextmanager
def _no_cv2_threads():
    """OpenCV's thread pool does not survive a fork: a worker forked while the parent's pool
    threads exist hangs in its first cv2 call. Stop them while the workers are forked and run."""
    import cv2
    n = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        yield
    finally:
        cv2.setNumThreads(n)


class _InlineExecutor(Executor):
    """The serial executor: each unit runs when it is submitted, in this process."""

    def submit(self, fn, /, *args, **kwargs):
        fut: Future = Future()
        try:
            fut.set_result(fn(*args, **kwargs))
        except BaseException as exc:  # noqa: BLE001 - handed to the caller through the future
            fut.set_exception(exc)
        return fut


@contextlib.contextmanager
def _executor(options: "RunOptions", n_units: int):
    """Where the units run: Dask's ``client.get_executor()`` on a cluster, local worker
    processes for ``--workers N``, else this process. All three are
    ``concurrent.futures`` executors, so one loop serves them."""
    if options.client is not None:
        yield options.client.get_executor(pure=False)
    elif options.workers <= 1 or n_units <= 1:
        yield _InlineExecutor()
    else:
        # here: concurrent.futures.process imports multiprocessing, which a --workers 1 run never needs
        from concurrent.futures import ProcessPoolExecutor

        with _no_cv2_threads(), ProcessPoolExecutor(max_workers=min(options.workers, n_units),
                                                    initializer=_init_worker) as pool:
            yield pool


# ------------------------------------------------------------------ the cluster
@contextlib.contextmanager
def cluster(address: str | None):
    """Connect to the Dask scheduler at ``address`` for the units of the runs
    inside the block (nothing when ``address`` is None)."""
    if not address:
        yield None
        return
    try:
        from distributed import Client
    except ImportError:
        raise ProjectError("--scheduler needs Dask distributed: pip install 'radtri[cluster]'") from None
    try:
        client = Client(address)       # waits distributed.comm.timeouts.connect (30 s)
    except Exception as exc:  # refused, timed out, a malformed address: all "cannot connect"
        raise ProjectError(f"--scheduler {address}: cannot connect ({type(exc).__name__}: {exc})") from None
    log.info("cluster: %s, %d workers", address, len(client.scheduler_info().get("workers", {})))
    try:
        yield client
    finally:
        client.close()


# ------------------------------------------------------------------ the run
def _stage_index(name: str | None, default: int) -> int:
    return STAGES.index(name) if name else default


def _io_digest(io) -> str:
    import numpy as np
    return digest({"H": np.asarray(io.pixel_to_mm).round(12), "model": io.model})


def run_project(scans_dir: str | Path, options: RunOptions) -> RunState:
    """Process one scan folder into ``options.out_dir``; see the module notes."""
    scans_dir, out = Path(scans_dir), Path(options.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    with results_folder_lock(out):
        # What a killed run was writing when it died: never renamed into place, removed.
        for p in remove_stale_temporaries(out):
            log.info("removed %s (left by a run that was stopped while writing it)", p)
        return _run_project_locked(scans_dir, out, options)


def _run_project_locked(scans_dir: Path, out: Path, options: RunOptions) -> RunState:
    from pipeline import report

    state = RunState(scans_dir, out, options)
    t_start = time.perf_counter()
    cache = Cache(out / "cache", enabled=options.use_cache)
    last = _stage_index(options.only, len(STAGES) - 1)
    force_from = _stage_index(options.from_stage, len(STAGES))
    try:
        # Stage 1 alone (the quick check of a camera file) works on a single scan.
        if options.block:
            project = load_block(scans_dir, min_scans=1 if last == 0 else 2)
        else:
            project = load_project(scans_dir, options.order_file, min_scans=1 if last == 0 else 2)
    except ProjectError as exc:
        state.failures.append(Problem("input", scans_dir.name or str(scans_dir), str(exc)))
        log.error("%s", exc)
        state.total_s = time.perf_counter() - t_start
        report.write_outputs(state)
        return state
    state.project = project
    state.failures += project.problems
    state.warnings += project.warnings
    for p in project.problems:
        log.warning("%s", p)
    for w in project.warnings:
        log.warning("%s", w)

    try:        # the five stages as one graph of tasks (:func:`_run_graph`)
        _run_graph(state, cache, last, force_from)
    except Exception as exc:  # the graph's own unexpected error (a node's is its stage's) still leaves a report
        state.failures.append(Problem("fiducials", "strip", f"{type(exc).__name__}: {exc}"))
        log.error("fiducials: %s: %s", type(exc).__name__, exc)
        log.debug("%s", traceback.format_exc())
    if options.export:
        from pipeline.export import run_exports
        run_exports(state)
    state.cache_counts = cache.counts
    state.total_s = time.perf_counter() - t_start
    report.write_outputs(state)
    return state


def _debug_dir(state: RunState, stage: str) -> Path | None:
    if not state.options.debug:
        return None
    d = state.out_dir / "debug" / stage
    d.mkdir(parents=True, exist_ok=True)
    return d


def _camera_of(project: Project, *names: str):
    """The camera of images ``names``: the one Camera where they share it (a strip, a
    block of one camera), else a tuple of one per name (a block whose strip folders
    hold cameras of their own, :meth:`Project.camera_of`)."""
    cams = [project.camera_of(n) for n in names] or [project.camera]
    return cams[0] if all(c is cams[0] for c in cams) else tuple(cams)


def _camera_digest(project: Project, *names: str) -> str | list[str]:
    """The camera part of a unit's key: of the images' own cameras (one digest where
    they share one, as the key of a strip has always been)."""
    cam = _camera_of(project, *names)
    return [digest(c.to_dict()) for c in cam] if isinstance(cam, tuple) else digest(cam.to_dict())


@dataclass(frozen=True)
class UnitStage:
    """A stage made of cached units (one per scan, per pair, or one for a whole-strip
    step): what the graph's runner (:class:`_Graph`) needs.

    ``key(item)`` the key inputs of an item (besides the stage and its code),
    ``unit(item)`` the function and arguments that compute it in a worker,
    ``store(result)`` what of the unit's result is cached, ``load(item, value)`` puts
    a cached or computed value into the run's state; ``debug``: its entries carry
    debug images (a debug run recomputes entries made without them).
    """

    name: str
    key: Callable[[Any], dict]
    unit: Callable[[Any], tuple[Callable, tuple]]
    store: Callable[[Any], Any] = lambda value: value
    load: Callable[[Any, Any], None] = lambda item, value: None
    debug: bool = True
    cached: bool = True          # False: computed every run, never stored (nor counted)


def _fiducials_spec(state: RunState) -> UnitStage:
    project, opts = state.project, state.options
    debug_dir = _debug_dir(state, "fiducials")

    def load(name, value):
        state.ios[name] = _in_block(value["io"], name)
        state.scan_shapes[name] = value["shape"]

    return UnitStage(
        "fiducials",
        key=lambda name: {"scan": scan_fingerprint(project.scan_path(name)), "camera": _camera_digest(project, name),
                          "model": opts.io_model},
        unit=lambda name: (_fiducials_unit, (str(project.scan_path(name)), project.camera_of(name), opts.io_model,
                                             _unit_debug_dir(debug_dir, name))),
        store=lambda value: {"io": value["io"], "shape": value["shape"]}, load=load)


def _tiepoints_spec(state: RunState) -> UnitStage:
    project, opts = state.project, state.options
    debug_dir = _debug_dir(state, "tiepoints")
    return UnitStage(
        "tiepoints",
        key=lambda p: {**_pair_key(state, *p), "device": opts.device, "seed": opts.seed},
        unit=lambda p: (_tiepoints_unit, (str(project.scan_path(p[0])), str(project.scan_path(p[1])),
                                          state.ios[p[0]], state.ios[p[1]], _camera_of(project, *p), opts.device,
                                          opts.seed, _unit_debug_dir(debug_dir, *p))),
        store=lambda value: value["matches"],
        load=lambda p, matches: state.pair_matches.__setitem__(p, _renamed(matches, *p)))


def _run_graph(state: RunState, cache: Cache, last: int, force_from: int) -> None:
    """The five stages of a strip or a block as one graph of tasks (:class:`_Graph`): a node
    per scan (its interior orientation); the re-identification of turned scans (where the
    camera's layout cannot tell a turn: it needs every scan's orientation and the rotation
    between neighbours, and the pairs' keys hold its result); a node per pair (its tie
    points); a block's overlap tries, the side-pair choice and the side-lap pairs it
    chooses; a node per pair's relative orientation, started as soon as the tie points of
    every pair that shares a photo with it are there (they measure its points in its two
    photos), while other pairs still match; then the joint steps, one node that needs
    them all (:func:`_global_node`: the segment, the block's or strip's orientation with
    its levelling, bundle and focal-length check, the tilt correction, the radial
    triangulation and adjustment, the reference). A pair's coarse step is a cached unit
    of its own (it reads no interior orientation): the turn check reads the rotation from
    it and the tie points start from it. Each scan's SIFT features are a unit too,
    computed once where a coarse step or an overlap try needs them (not cached: cached
    steps need none). ``last``, ``force_from``: indices into :data:`STAGES` (``--only``,
    ``--from``)."""
    project = state.project
    force_scans, force_pairs = force_from <= 0, force_from <= 1
    pairs, orient = last >= 1, last >= 2
    g = _Graph(state, cache)
    fid, tie = _fiducials_spec(state), _tiepoints_spec(state)
    features = _features_nodes(g, state)
    label = "-".join
    found_coarse: dict = {}
    coarse_spec = _coarse_spec(state, found_coarse)
    relative = _relative_nodes(g, state, force_from <= 2)

    def coarse_node(a, b):
        if not g.lookup(coarse_spec, (a, b), label((a, b)), force_pairs):
            fa, fb = yield _Wait((features(a, "pair"), features(b, "pair")))
            both = (fa, fb) if fa is not None and fb is not None else None
            yield _Run(coarse_spec, (a, b), label((a, b)), force_pairs, extra=(both,), lookup=False)
        return found_coarse.get((a, b))

    def coarse(a, b):
        """The node of the pair's coarse step (added where first asked for)."""
        return g.spawn(("coarse", a, b), coarse_node(a, b))

    g.expect("fiducials", len(project.images))
    scans = [g.spawn(("scan", n), g.unit(fid, n, n, force_scans), rank=(0, i))
             for i, n in enumerate(project.images)]
    turns = [] if not _layout_turns(project) else \
        [g.spawn(("turns",), _turn_node(g, state, scans, coarse), rank=(1,))]
    t0 = time.perf_counter()
    stage1 = g.spawn(("stage 1",), _stage1_done(scans + turns))

    def unit_extra(a, b, kind):
        """What a pair's unit needs from other nodes: its coarse step (tie points), both
        scans' features (an overlap try)."""
        if kind == "pair":
            (extra,) = yield _Wait((coarse(a, b),))
            return extra
        fa, fb = yield _Wait((features(a, kind), features(b, kind)))
        return (fa, fb) if fa is not None and fb is not None else None

    def unit_node(spec, a, b, kind, waits=()):
        """A pair's unit: from the cache, else computed from its coarse step (tie points)
        or from both scans' features (an overlap try). Where turned scans are re-identified
        (``turns``), the unit is started on the scans' orientations as first read while the
        other scans are still read (:func:`guess_node`), and taken where the
        re-identification left both as they were; else computed again."""
        if waits:
            yield _Wait(waits)
        guess = None
        if turns and not g.nodes[turns[0]].done and a in state.ios and b in state.ios:
            guess = g.spawn(("guess", spec.name, a, b), guess_node(spec, a, b, kind))
        if turns:
            yield _Wait(tuple(turns))
        if a not in state.ios or b not in state.ios or g.lookup(spec, (a, b), label((a, b)), force_pairs):
            return
        if guess is not None:
            (got,) = yield _Wait((guess,))
            if got is not None and got[0][0] is state.ios[a] and got[0][1] is state.ios[b]:
                yield _Adopt(_Run(spec, (a, b), label((a, b)), force_pairs), got[1])
                return
        extra = yield from unit_extra(a, b, kind)
        yield _Run(spec, (a, b), label((a, b)), force_pairs, extra=(extra,), lookup=False)

    def guess_node(spec, a, b, kind):
        """A pair's unit on the orientations its scans have now, before the re-identification
        of turned scans is known (it waits for every scan): ``(their orientations, the
        unit's outcome)``, or None where the cache holds that unit already."""
        if not force_pairs and cache.has(spec.name, digest({"stage": spec.name, "code": _code(state.options, spec.name),
                                                           **spec.key((a, b))})):
            return None
        extra = yield from unit_extra(a, b, kind)
        ios = (state.ios[a], state.ios[b])   # the unit's arguments are made from these at once
        fn, args = spec.unit((a, b))
        outcome = yield _Run(_guess_spec, (fn, args), label((a, b)), True, extra=(extra,), lookup=False)
        return None if outcome is None else (ios, outcome)

    chosen: list = []
    forward: dict = {}                       # a block's strip -> its forward pairs
    spawned: list = []                       # every pair node, as spawned

    def pair(a, b, rank, waits=()):
        spawned.append(g.spawn(("pair", a, b), unit_node(tie, a, b, "pair", waits), rank=rank))
        if orient:
            g.spawn(("early relative", a, b), early_relative(a, b), rank=(6, 1, a, b))

    def known_pairs():
        """The pairs known so far, in the project's order (forward pairs first, then the side pairs)."""
        if not project.is_block:
            return list(zip(project.images[:-1], project.images[1:]))
        return [p for k in range(len(project.strips)) for p in forward.get(k, [])] + chosen

    def early_relative(a, b):
        """A pair's relative orientation as soon as every pair that shares a photo with it
        is matched (:func:`_relative_nodes`; the joint step asks for the same node)."""
        if project.is_block:    # which pairs share its photos: the strips' forward pairs, the side pairs
            yield _Wait((("side",),) + tuple(("forward", k) for k, s in enumerate(project.strips)
                                              if a in s or b in s))
        touching = [p for p in known_pairs() if a in p or b in p]
        yield _Wait(tuple(("pair", *p) for p in touching))
        if (a, b) in state.pair_matches:
            fmt = project.camera_of(project.images[0]).format_mm    # the joint step's, where its first photo is
            yield _Wait((relative((a, b), [p for p in touching if p in state.pair_matches], fmt),))

    if pairs and not project.is_block:
        g.expect("tiepoints", len(project.images) - 1)
        for i, (a, b) in enumerate(zip(project.images[:-1], project.images[1:])):
            pair(a, b, (3, 0, i), (("scan", a), ("scan", b)))
    elif pairs:
        strips = project.strips
        found: dict = {}
        over = _overlap_stage(state, found)
        cand = [(a, b) for i, si in enumerate(strips) for sj in strips[i + 1:] for a in si for b in sj]

        def forward_node(k, strip):
            yield _Wait(tuple(("scan", n) for n in strip))   # its pairs wait for the turns themselves
            have = [n for n in strip if n in state.ios]
            forward[k] = list(zip(have[:-1], have[1:]))
            g.expect("tiepoints", len(forward[k]))
            for j, (a, b) in enumerate(forward[k]):
                pair(a, b, (3, k, j))

        def side_node():
            yield _Wait(tuple(("try", a, b) for a, b in cand))
            tried = [p for p in cand if p[0] in state.ios and p[1] in state.ios]
            chosen.extend(_block_side_pairs(state, tried, found))
            g.expect("tiepoints", len(chosen))
            for j, (a, b) in enumerate(chosen):
                pair(a, b, (5, j))

        g.expect("overlap", len(cand))
        for j, (a, b) in enumerate(cand):
            g.spawn(("try", a, b), unit_node(over, a, b, "format", (("scan", a), ("scan", b))),
                    rank=(2, j))
        for k, strip in enumerate(strips):
            g.spawn(("forward", k), forward_node(k, strip), rank=(3, k, -1))
        g.spawn(("side",), side_node(), rank=(4,))

    def tables():
        """Stages 1 and 2 done: the run's tables in the project's order, as the stage-by-stage
        runner left them; whether the later stages have two scans to work on."""
        yield _Wait((stage1,) + (tuple(n for n in g.nodes if n[0] in ("forward", "side")) if pairs else ()))
        yield _Wait(tuple(spawned))
        order = {n: i for i, n in enumerate(project.images)}
        for table in ("ios", "scan_shapes"):
            setattr(state, table, dict(sorted(getattr(state, table).items(), key=lambda kv: order[kv[0]])))
        if project.is_block and pairs:
            state.pairs = known_pairs()
        every = known_pairs()
        rank = {p: i for i, p in enumerate(every)}
        state.pair_matches = dict(sorted(state.pair_matches.items(), key=lambda kv: rank.get(kv[0], len(rank))))
        got = g.keys.get("fiducials", {})
        state.keys["fiducials"] = {n: got[n] for n in project.images if n in got}
        state.timings_s["fiducials"] = g.nodes[stage1].value - t0
        if pairs:
            got = g.keys.get("tiepoints", {})
            state.keys["tiepoints"] = {p: got[p] for p in every if p in got}
            state.timings_s["tiepoints"] = time.perf_counter() - g.nodes[stage1].value
        if len(state.ios) < (2 if pairs else 1):
            state.failures.append(Problem("fiducials", "strip", f"{len(state.ios)} scan(s) with an interior "
                                                                "orientation; the later stages need two"))
            return False
        return True

    g.spawn(("tables",), tables(), rank=(6,))
    g.spawn(("global",), _global_node(g, state, cache, relative, last, force_from), rank=(7,))
    g.run()
    g.finish()


_guess_spec = UnitStage("speculative", key=lambda item: {}, unit=lambda item: (_guarded, (item[0], *item[1])),
                        store=lambda value: value, cached=False, debug=False)
"""A pair's unit computed before its scans' re-identification is known (item: the unit's
function and arguments): its outcome as :func:`_guarded` gives it, never stored."""


def _coarse_spec(state: RunState, found: dict) -> UnitStage:
    """A pair's coarse step (:func:`_coarse_unit`), a cached unit loaded into ``found``. It
    reads no interior orientation; its key holds the scans' as they are when it is asked
    for only as more of what identifies a scan than its name, size and time (two strips'
    scans of one name, size and a time kept by an archive to the second)."""
    project, opts = state.project, state.options
    return UnitStage(
        "coarse", key=lambda p: {"left": scan_fingerprint(project.scan_path(p[0])),
                                 "right": scan_fingerprint(project.scan_path(p[1])),
                                 "io_left": _io_digest(state.ios[p[0]]), "io_right": _io_digest(state.ios[p[1]]),
                                 "seed": opts.seed},
        unit=lambda p: (_coarse_unit, (str(project.scan_path(p[0])), str(project.scan_path(p[1])))),
        store=lambda value: {"coarse": value["coarse"], "error": value["error"]}, load=found.__setitem__,
        debug=False)


def _features_nodes(g: "_Graph", state: RunState) -> Callable[[str, str], Any]:
    """``features(name, kind)``: the node of a scan's SIFT features (:func:`_features_unit`;
    ``kind`` ``"pair"`` for the pairs' coarse steps, ``"format"`` for a block's overlap
    tries, of the scan's interior orientation as it is then), added where first asked for."""
    project = state.project
    spec = UnitStage("features", key=lambda item: {},
                     unit=lambda item: (_features_unit, (str(project.scan_path(item[0])),
                                                         state.ios[item[0]] if item[1] == "format" else None,
                                                         project.camera_of(item[0]) if item[1] == "format" else None,
                                                         item[1])),
                     store=lambda value: value["features"], cached=False, debug=False)

    def features(name: str, kind: str):
        io = _io_digest(state.ios[name]) if kind == "format" else None
        return g.spawn(("features", name, kind, io), g.unit(spec, (name, kind), f"{name} ({kind})", True))

    return features


def _stage1_done(names: list):
    """A node that is done when stage 1 is (its value: the time)."""
    yield _Wait(tuple(names))
    return time.perf_counter()


def _layout_turns(project: Project) -> bool:
    """Whether a camera's layout maps onto itself turned (its marks cannot tell a turn; in a
    block of strip cameras, any strip's own): only then are scans re-identified from their
    neighbours (:func:`_turn_node`)."""
    from pipeline.stages.fiducials import turn

    return any(turn.self_turns(camera) for camera, _ in project.cameras())


def _turn_node(g: "_Graph", state: RunState, scans: list, coarse: Callable):
    """The re-identification of turned scans as a node of the graph: after every scan's
    interior orientation (whether there is anything to catch is the whole project's),
    the rotation between consecutive scans as read, from the coarse step of their tie
    points (``coarse(a, b)``: its node, which the pair's tie points use too), then
    :func:`_reidentify_turned`. The pairs wait for it: their keys hold its result."""
    import numpy as np

    yield _Wait(tuple(scans))
    if not _turn_check_needed(state):
        return
    # here, after the early return: a run with nothing to catch (every rerun of a strip
    # whose scans are told) does not import the tie-point stage's module
    from pipeline.stages.tiepoints import frame_rotation_deg

    project = state.project
    strips = [[n for n in s if n in state.ios] for s in (project.strips if project.is_block else (project.images,))]
    steps = [(a, b) for names in strips for a, b in zip(names[:-1], names[1:])]
    got = yield _Wait(tuple(coarse(a, b) for a, b in steps))
    rotations = {}
    for (a, b), found in zip(steps, got):
        try:          # no consistent coarse matches, or a degenerate homography: no rotation
            rotations[(a, b)] = frame_rotation_deg(found["coarse"].H, state.ios[a], state.ios[b]) \
                if found is not None and found["coarse"] is not None else None
        except np.linalg.LinAlgError:
            rotations[(a, b)] = None
    _reidentify_turned(state, strips, rotations)


def _turn_check_needed(state: RunState) -> bool:
    """Nothing to catch: a layout the marks turn, every turn told, or every scan's clear
    data strip beside one side as read (the scans are read alike)."""
    from pipeline.stages.fiducials import turn

    sides = {getattr(io, "data_strip_side", None) for io in state.ios.values()}
    return not (not _layout_turns(state.project) or all(turn.anchored(io) for io in state.ios.values())
                or (len(sides) == 1 and None not in sides))


def _reidentify_turned(state: RunState, strips: list[list[str]], rotations: dict) -> None:
    """Scans whose interior orientation is read turned by a quarter against their neighbours'
    (a symmetric layout read in the nominal orientation) are caught by the coarse matching
    between consecutive scans (``rotations``, degrees or None, :func:`_turn_unit`) and read
    again turned (:func:`pipeline.stages.fiducials.turn.strip_turns`); the scan's warnings
    and the run's say so. Only for a layout its marks cannot turn, and only while some
    scan's turn is not told by its marks or a clear data strip (:func:`_turn_check_needed`)."""
    from pipeline.stages.fiducials import turn

    for names in strips:
        # a strip's scans are read with its own camera (a block's strip folder may hold one)
        camera = state.project.camera_of(names[0]) if names else state.project.camera
        for name, (k, doubt) in turn.strip_turns(names, rotations, state.ios, camera).items():
            io, said = state.ios[name], [d for d in (doubt,) if d]
            if k:
                why = (f"re-identified: the coarse matching with its neighbours shows this scan "
                       f"{turn.turn_text(k)} against them; the marks are read that way")
                turned = turn.reidentify(io, camera, k, why)
                said = [why] + said if turned is not None else \
                    [f"{why}, but they cannot be read that way: its orientation is in doubt"]
                io = turned if turned is not None else turn.with_doubts(io, said[-1:])
            state.ios[name] = turn.with_doubts(io, [d for d in (doubt,) if d])
            for text in said:
                state.warnings.append(f"{name}: {text}")
                log.warning("%s: %s", name, text)


def _unit_debug_dir(debug_dir: Path | None, *names: str) -> Path | None:
    """A unit's debug folder: the stage's, and in a block the strip's folder inside it
    (scans of different strips share file names); a side-lap pair's ``s1+s2``."""
    if debug_dir is None:
        return None
    sub = Path("+".join(dict.fromkeys(str(Path(n).parent) for n in names)))
    if sub != Path("."):
        (debug_dir / sub).mkdir(parents=True, exist_ok=True)
    return debug_dir / sub


def _pairs(state: RunState) -> list[tuple[str, str]]:
    """A strip's consecutive pairs of scans with an interior orientation."""
    imgs = state.project.images
    return [(a, b) for a, b in zip(imgs[:-1], imgs[1:]) if a in state.ios and b in state.ios]


def _pair_key(state: RunState, left: str, right: str) -> dict:
    """The key inputs of a pair's unit: both scans, their interior orientations, the camera."""
    project = state.project
    return {"left": scan_fingerprint(project.scan_path(left)), "right": scan_fingerprint(project.scan_path(right)),
            "io_left": _io_digest(state.ios[left]), "io_right": _io_digest(state.ios[right]),
            "camera": _camera_digest(project, left, right)}


def _choose_segment(state: RunState) -> bool:
    """The longest run of consecutive scans joined by matched pairs; the rest reported.
    (A block: its largest part joined by matched pairs, see :mod:`pipeline.block`.)"""
    if state.project.is_block:
        return _choose_block_segment(state)
    imgs = state.project.images
    runs, cur = [], []
    for i, name in enumerate(imgs):
        if name not in state.ios:
            if cur:
                runs.append(cur)
            cur = []
            continue
        if cur and (cur[-1], name) not in state.pair_matches:
            runs.append(cur)
            cur = []
        cur.append(name)
    if cur:
        runs.append(cur)
    runs = [r for r in runs if len(r) >= 2]
    if not runs:
        state.failures.append(Problem("tiepoints", "strip", "no two consecutive scans could be matched"))
        return False
    _keep_largest(state, runs, "strip", "cut off from the main strip {} by a failed scan or pair; not "
                                        "triangulated (process them as a project of their own, e.g. with --order)")
    return True


def _keep_largest(state: RunState, parts: list[list[str]], stage: str, why: str) -> None:
    """The first of the largest parts is the segment; every other part is reported
    (``why`` with ``{}`` for the kept part's first..last image)."""
    best = max(parts, key=len)
    state.segment = tuple(best)
    for p in parts:
        problem = Problem(stage, f"{p[0]}..{p[-1]}", f"{len(p)} scans " + why.format(f"{best[0]}..{best[-1]}"))
        if p is not best and problem not in state.failures:   # chosen again after a cut: said once
            state.failures.append(problem)


# ------------------------------------------------------------------ the graph of tasks
@dataclass(frozen=True)
class _Run:
    """A node's request: one unit of a cached stage (``spec``, ``item``) through the cache;
    the node is resumed with its stored value (None where it failed)."""

    spec: UnitStage
    item: Any
    label: str
    force: bool
    extra: tuple = ()            # more arguments of the unit (what other nodes gave: features)
    lookup: bool = True          # False: the node looked in the cache already (:meth:`_Graph.lookup`)


@dataclass(frozen=True)
class _Wait:
    """A node's request: wait for the nodes ``names``; resumed with their values."""

    names: tuple


@dataclass(frozen=True)
class _Adopt:
    """A node's request: the outcome of a unit computed already (``outcome``: what
    :func:`_guarded` gave, e.g. a speculative pair's whose inputs turned out right) taken
    as unit ``run``'s: stored under its key, loaded, counted and said as if computed."""

    run: _Run
    outcome: tuple


@dataclass(frozen=True)
class _Thrown:
    """What a node is resumed with where the driver met an error for it: raised in the node."""

    error: BaseException


@dataclass(eq=False)
class _Node:
    name: Any
    body: Any                                   # the node's generator
    rank: tuple                                 # where its failures and warnings go in the report
    done: bool = False
    value: Any = None
    waiting: tuple | None = None                # the nodes it waits for
    pending: int = 0                            # of those, how many are not done yet
    waiters: list = field(default_factory=list)
    failures: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


class _Graph:
    """The stages of a strip or a block as one graph of tasks: a node per scan, per
    pair, per overlap try, per pair's relative orientation and per global step (the
    re-identification of turned scans, a block's side-pair choice, the joint steps), each a generator in this process that asks for the
    units it needs (:class:`_Run`, through the cache) and
    for the nodes it depends on (:class:`_Wait`). A unit is submitted to the run's
    executor (:func:`_executor`: this process, local processes or a Dask cluster) as
    soon as what it needs is known, with no barrier between the stages.

    The results are the same however the work is spread: every unit is computed as it
    would be alone; the failures and warnings of each node are kept apart and go into
    the report in the order of the nodes' ranks (the order the stage-by-stage runner
    gave them); the run's tables are put in the project's order at the end
    (:meth:`finish`)."""

    def __init__(self, state: RunState, cache: Cache):
        self.state, self.cache = state, cache
        self.nodes: dict = {}
        self.ready: deque = deque()
        self.futures: dict = {}
        self.finished = self._finished_queue()  # the futures done, as they finish (:meth:`run`)
        self.keys: dict = {}                    # stage -> {item: key}
        self.progress: dict = {}
        self.order = itertools.count()
        self._stack = contextlib.ExitStack()
        self._pool = None

    # --- building
    def spawn(self, name, body, rank: tuple | None = None):
        """Add node ``name`` (once: a second spawn of a name is the first node)."""
        if name not in self.nodes:
            node = _Node(name, body, rank if rank is not None else (99, next(self.order)))
            self.nodes[name] = node
            self.ready.append((node, None))
        return name

    @staticmethod
    def unit(spec: UnitStage, item, label: str, force: bool):
        """A node that is one unit: its value is the unit's stored value (None: failed)."""
        return (yield _Run(spec, item, label, force))

    # --- running
    def run(self) -> None:
        with self._stack:
            while self.ready or self.futures:
                while self.ready:
                    node, value = self.ready.popleft()
                    self._step(node, value)
                if self.futures:
                    done = [self.finished.get()]
                    while not self.finished.empty():
                        done.append(self.finished.get())
                    for fut in sorted(done, key=lambda f: self.futures[f][0]):
                        self._finished(fut)
        for p in self.progress.values():
            p.close()
        stuck = [n.name for n in self.nodes.values() if not n.done]
        if stuck:
            raise RuntimeError(f"the graph of tasks stopped with nodes waiting: {stuck[:5]}")

    @contextlib.contextmanager
    def _as(self, node: _Node):
        """The failures and warnings said while ``node`` runs are kept apart (:meth:`finish`)."""
        st = self.state
        saved = st.failures, st.warnings
        st.failures, st.warnings = node.failures, node.warnings
        try:
            yield
        finally:
            st.failures, st.warnings = saved

    def _step(self, node: _Node, value) -> None:
        with self._as(node):
            try:      # an error met in the driver for the node (building a unit's arguments) is its own
                request = node.body.throw(value.error) if isinstance(value, _Thrown) else node.body.send(value)
            except StopIteration as stop:
                node.done, node.value = True, stop.value
                for waiter in node.waiters:
                    self._wake(waiter, 1)
                node.waiters = []
                return
        if isinstance(request, _Wait):
            node.waiting, node.pending = request.names, 0
            for name in request.names:
                if not self.nodes[name].done:
                    self.nodes[name].waiters.append(node)
                    node.pending += 1
            self._wake(node, 0)
        elif isinstance(request, _Run):
            self._submit(node, request)
        elif isinstance(request, _Adopt):
            spec = request.run.spec
            self._count(spec.name)
            self._complete(node, request.run, self._key(spec, request.run.item) if spec.cached else None,
                           self.state.options.debug and spec.debug, *request.outcome)
        else:
            raise TypeError(f"a node of the graph asked for {request!r}")

    def _wake(self, node: _Node, finished: int) -> None:
        """``finished`` more of the nodes ``node`` waits for are done: it is ready when
        none is left (a count, not a look at every name: the side-pair choice of a block
        of N scans per strip waits for its N**2 overlap tries, and looking at all of them
        at each try's end made that quadratic in the tries)."""
        names = node.waiting
        node.pending -= finished
        if names is not None and node.pending == 0:
            node.waiting = None
            self.ready.append((node, [self.nodes[n].value for n in names]))

    @staticmethod
    def _finished_queue():
        """A queue that every submitted future puts itself into when it is done
        (:meth:`_submit_unit`). :meth:`run` takes the done futures from it instead of
        ``concurrent.futures.wait`` on every future in flight, which costs time in
        proportion to them at each unit's end (19 ms with 10,000 in flight): quadratic
        in the overlap tries of a large block, whose tries are all in flight at once."""
        import queue

        return queue.SimpleQueue()

    def _progress(self, stage: str) -> Progress:
        if stage not in self.progress:
            self.progress[stage] = Progress(stage, 0, self.state.options.progress)
            self.progress[stage].seen = 0
        return self.progress[stage]

    def expect(self, stage: str, n: int) -> None:
        """``n`` more units of ``stage`` to come (the progress lines' totals: ``3/5``)."""
        self._progress(stage).total += n

    def _count(self, stage: str) -> Progress:
        progress = self._progress(stage)
        progress.seen += 1
        progress.total = max(progress.total, progress.seen)
        return progress

    def key(self, spec: UnitStage, item) -> str:
        """A unit's key, made once (a node that looked in the cache computes under that key)."""
        return self._key(spec, item)

    def _key(self, spec: UnitStage, item) -> str:
        """A unit's key, made once (a node that looked in the cache computes under that key)."""
        keys = self.keys.setdefault(spec.name, {})
        if item not in keys:
            keys[item] = digest({"stage": spec.name, "code": _code(self.state.options, spec.name), **spec.key(item)})
        return keys[item]

    def lookup(self, spec: UnitStage, item, label: str, force: bool) -> bool:
        """Called in a node: the unit's cache entry loaded where there is one (True); else
        the node asks for what the unit needs, then for the unit (``_Run(lookup=False)``)."""
        return self._cached(spec, item, label, force) is not None

    def _cached(self, spec: UnitStage, item, label: str, force: bool) -> dict | None:
        opts = self.state.options
        hit = None if force or not spec.cached else \
            self.cache.get(spec.name, self._key(spec, item), need_debug=opts.debug and spec.debug)
        if hit is not None:
            spec.load(item, hit["value"])
            self.cache.count(spec.name, "cached")
            _step(self._count(spec.name), label, "cached")
        return hit

    def _submit(self, node: _Node, run: _Run) -> None:
        try:
            self._submit_unit(node, run)
        except Exception as exc:  # its key or arguments could not be made: the node's error
            self.ready.append((node, _Thrown(exc)))

    def _submit_unit(self, node: _Node, run: _Run) -> None:
        opts, spec = self.state.options, run.spec
        if run.lookup:
            with self._as(node):
                hit = self._cached(spec, run.item, run.label, run.force)
            if hit is not None:
                self.ready.append((node, hit["value"]))
                return
        key = self._key(spec, run.item) if spec.cached else None
        self._count(spec.name)
        if self._pool is None:
            self._pool = self._stack.enter_context(_executor(opts, max(opts.workers, 2)))
        fn, args = spec.unit(run.item)
        fut = self._pool.submit(_guarded, fn, *args, *run.extra)
        self.futures[fut] = (next(self.order), node, run, key, opts.debug and spec.debug)
        fut.add_done_callback(self.finished.put)     # at once where it is done already (this process)

    def _finished(self, fut) -> None:
        _, node, run, key, need_debug = self.futures.pop(fut)
        try:
            status, value = fut.result()
        except Exception as exc:  # a worker that died (memory, signal), a task whose workers
            # kept dying on the cluster (KilledWorker), a lost scheduler
            status, value = "error", {"reason": f"worker or cluster task failed: {type(exc).__name__}: "
                                                f"{exc}", "traceback": ""}
        self._complete(node, run, key, need_debug, status, value)

    def _complete(self, node: _Node, run: _Run, key: str | None, need_debug: bool, status: str, value) -> None:
        """A unit's outcome into the run: stored, loaded, counted, a failure recorded; the node resumed."""
        spec, cache, progress = run.spec, self.cache, self._progress(run.spec.name)
        with self._as(node):
            if status != "ok" and not spec.cached:     # its node says what it means
                _step(progress, run.label, "failed")
                self.ready.append((node, None))
                return
            if status != "ok":
                _unit_failed(self.state, cache, progress, spec.name, run.label, value)
                _step(progress, run.label, "failed")
                self.ready.append((node, None))
                return
            stored = spec.store(value)
            spec.load(run.item, stored)
        if spec.cached:
            cache.put(spec.name, key, stored, debug=need_debug)
            cache.count(spec.name, "computed")
        _step(progress, run.label, "computed", value.get("seconds") if isinstance(value, dict) else None)
        self.ready.append((node, stored))

    def finish(self) -> None:
        """The nodes' failures and warnings into the run's, in the order of their ranks."""
        for node in sorted(self.nodes.values(), key=lambda n: n.rank):
            self.state.failures += node.failures
            self.state.warnings += node.warnings


def _step(progress: Progress, label: str, word: str, seconds: float | None = None) -> None:
    """A unit of a stage done; its bar closed when the stage's units known so far are all
    done (and drawn again on a line of its own when more come: a block's side pairs)."""
    progress.closed = False
    progress.step(label, word, seconds)
    if progress.done == progress.total:
        progress.close()


# ------------------------------------------------------------------ blocks
MIN_SIDE_OVERLAP = 0.05     # of a scan's area: less is no side-lap pair
MIN_SIDE_MATCHES = 30       # consistent coarse SIFT matches: fewer is no overlap (chance matches
                            # between scans that do not overlap came to 12-16 on rendered blocks)


def _overlap_stage(state: RunState, found: dict) -> UnitStage:
    """A block's overlap tries: the coarse matching of two scans of different strips
    (each a cached unit), loaded into ``found``."""
    project, opts = state.project, state.options
    return UnitStage(
        "overlap", key=lambda p: {**_pair_key(state, *p), "seed": opts.seed},
        unit=lambda p: (_overlap_unit, (str(project.scan_path(p[0])), str(project.scan_path(p[1])),
                                        state.ios[p[0]], state.ios[p[1]], _camera_of(project, *p), opts.seed)),
        store=lambda value: {"fraction": value["fraction"], "n_matches": value["n_matches"]},
        load=found.__setitem__, debug=False)


def _block_side_pairs(state: RunState, candidates: list[tuple[str, str]], found: dict) -> list[tuple[str, str]]:
    """A block's side-lap pairs: of the scans of different strips whose coarse matching
    overlaps (the side lap, found from the scans: any two strips are tried, so a strip
    folder out of place is found too, see :func:`_check_strip_order`), each scan's
    best partner in each other strip."""
    side = _side_pairs([p for p in candidates if p in found and found[p]["fraction"] >= MIN_SIDE_OVERLAP
                        and found[p]["n_matches"] >= MIN_SIDE_MATCHES], found)
    state.block = {"overlaps": [{"left": a, "right": b, **found[(a, b)]} for a, b in side]}
    _check_strip_order(state, side)
    return side


def _side_pairs(overlapping: list[tuple[str, str]], found: dict) -> list[tuple[str, str]]:
    """Of the overlapping scans of two strips, each scan's best-overlapping partner in
    the other strip (both ways): the side lap's pairs without the weaker diagonal
    ones, whose tie points cost the matching more than they add."""
    best: dict[tuple[str, str], tuple[float, tuple[str, str]]] = {}
    for a, b in overlapping:
        for scan, other in ((a, b), (b, a)):
            key = (scan, _strip_name(other))
            if key not in best or found[(a, b)]["fraction"] > best[key][0]:
                best[key] = (found[(a, b)]["fraction"], (a, b))
    keep = {p for _, p in best.values()}
    return [p for p in overlapping if p in keep]


def _strip_name(name: str) -> str:
    return name.split("/", 1)[0]


def _check_strip_order(state: RunState, side: list[tuple[str, str]]) -> None:
    """The strips' order is a fact to check: neighbouring folders (natural order) must
    overlap, others must not. A folder out of place is reported (a warning and
    ``report.json`` ``block.strip_order``), and a pair of neighbours that does not
    overlap is a failure of that pair; the block is adjusted on the overlaps found."""
    names = [_strip_name(s[0]) for s in state.project.strips]
    links = {}
    for a, b in side:
        key = tuple(sorted((names.index(_strip_name(a)), names.index(_strip_name(b)))))
        links[key] = links.get(key, 0) + 1
    order = _strip_path(len(names), links)
    entry = {"folders": names, "links": [{"strips": [names[i], names[j]], "side_pairs": n}
                                         for (i, j), n in sorted(links.items())]}
    far = [(names[i], names[j]) for (i, j) in links if j - i > 1]
    if order is not None and order != list(range(len(names))) and order != list(range(len(names)))[::-1]:
        found = [names[i] for i in order]
        entry["order_found"] = found
        moved = [names[i] for k, i in enumerate(order) if i != k and order[::-1][k] != k]
        msg = (f"the strip folders are not in flight-line order: the side lap joins them as "
               f"{', '.join(found)} (natural order {', '.join(names)}); "
               f"out of place: {', '.join(moved) or ', '.join(found)}")
        entry["problem"] = msg
        state.warnings.append(f"block: {msg}")
        log.warning("block: %s", msg)
    elif far:
        msg = f"strips that are not neighbours overlap: {far}"
        entry["problem"] = msg
        state.warnings.append(f"block: {msg}")
    for i in range(len(names) - 1):
        if (i, i + 1) not in links and (order is None or order == list(range(len(names)))):
            state.failures.append(Problem("overlap", f"{names[i]}-{names[i + 1]}",
                                          "no side lap found between these neighbouring strips (coarse "
                                          f"matching: fewer than {MIN_SIDE_MATCHES} consistent matches or "
                                          f"under {MIN_SIDE_OVERLAP:.0%} overlap in every pair of their scans)"))
    state.block["strip_order"] = entry


def _strip_path(n: int, links: dict) -> list[int] | None:
    """The strips as one chain of overlapping neighbours (each strip overlapping at
    most two others), from strip 0's end; None when the overlaps form no chain."""
    nbr = {i: [j for key in links for j in key if i in key and j != i] for i in range(n)}
    if any(len(v) > 2 for v in nbr.values()) or len(links) != n - 1:
        return None
    ends = [i for i in range(n) if len(nbr[i]) == 1]
    if len(ends) != 2:
        return None
    path, prev = [min(ends)], None
    while len(path) < n:
        nxt = [j for j in nbr[path[-1]] if j != prev]
        if not nxt:
            return None
        prev = path[-1]
        path.append(nxt[0])
    return path


def _choose_block_segment(state: RunState) -> bool:
    """The largest part of the block joined by matched pairs (forward and side); the
    other parts are reported, not triangulated."""
    imgs = [n for n in state.project.images if n in state.ios]
    parent = {n: n for n in imgs}

    def root(n):
        while parent[n] != n:
            parent[n] = parent[parent[n]]
            n = parent[n]
        return n

    for a, b in state.pairs:
        if (a, b) in state.pair_matches:
            parent[root(a)] = root(b)
    parts: dict[str, list[str]] = {}
    for n in imgs:
        parts.setdefault(root(n), []).append(n)
    parts_l = [p for p in parts.values() if len(p) >= 2]
    if not parts_l:
        state.failures.append(Problem("tiepoints", "block", "no two scans of the block could be matched"))
        return False
    _keep_largest(state, list(parts.values()), "block",
                  "not joined to the main block ({}) by matched pairs; not triangulated")
    return True


def _code(options: RunOptions, stage: str) -> str:
    """The code part of a cache key: :func:`stage_code`, which reads the stages' import
    closure (0.8 s of a run's start), only where a cache is read or written."""
    return stage_code(stage) if options.use_cache else "no cache"


# ------------------------------------------------------------------ the global steps in the graph
def _relative_unit(observations, ios: list, camera, format_mm, left: int, right: int, debug_dir: Path | None):
    """The relative orientation of one pair (runs in a worker) from the observations of every
    pair that shares a photo with it (:func:`_relative_inputs`): the same numbers as from the
    whole strip's (its points are those of its two photos, taken by id). A failure is its
    answer (``reason``: the pair is then cut, as a result like any other)."""
    import numpy as np

    from pipeline.stages import parallax, photo

    t0 = time.perf_counter()
    coords = photo.photo_coordinates(observations, ios, camera)
    # the standard positions of von Gruber's points: the format of the segment's first photo,
    # as the joint step's photo coordinates have it
    coords = dataclasses.replace(coords, format_mm=np.asarray(format_mm, float))
    try:
        ro, reason, tb = parallax.relative_orientation(coords, left, right, debug_dir=debug_dir), None, None
    except Exception as exc:  # one pair's orientation failed: the strip is cut there
        ro, reason, tb = None, f"{type(exc).__name__}: {exc}", traceback.format_exc()
    return {"ro": ro, "reason": reason, "traceback": tb, "seconds": time.perf_counter() - t0}


def _relative_inputs(state: RunState, item) -> tuple:
    """The observations of a pair's relative orientation (:func:`_relative_unit`): the tie
    points of ``touching`` (the matched pairs that share a photo with it, in the run's pair
    order) merged as the whole strip's are (a point's row in a photo is the most precise
    of the pairs that measure it there, so only the pairs of that photo decide it), and the
    measurements in their photos."""
    from pipeline.stages.tiepoints import merge_pairs
    from pipeline.types import Observations

    project = state.project
    (a, b), touching, fmt = item
    names = {n for p in touching for n in p}
    images = tuple(n for n in project.images if n in names)
    obs = merge_pairs(images, [state.pair_matches[p] for p in touching]).observations
    meas = measurements_to_observations(project.measurements, images)
    obs = Observations.concatenate([obs, meas]) if len(meas) else obs
    return (obs, [state.ios[n] for n in images], _camera_of(project, *images), fmt, images.index(a),
            images.index(b), _debug_dir(state, "parallax"))


def _relative_nodes(g: "_Graph", state: RunState, force: bool) -> Callable:
    """``relative(pair, touching, format_mm)``: the node of a pair's relative orientation
    (a cached unit, ``relative``), added where first asked for: by the pair as soon as its
    neighbours' tie points are there, by the joint step for the segment's pairs (the same
    node where the inputs are the same; another where a cut changed them)."""
    project = state.project
    found: dict = {}

    def key(item):
        (a, b), touching, fmt = item
        names = [n for n in project.images if n in {n for p in touching for n in p}]
        return {"pair": [a, b], "images": names, "pairs": [g.keys["tiepoints"][p] for p in touching],
                "io": [_io_digest(state.ios[n]) for n in names],
                "measurements": [m.__dict__ for m in project.measurements if m.image in names],
                "camera": _camera_digest(project, *names), "format_mm": list(fmt)}

    spec = UnitStage("relative", key=key, unit=lambda item: (_relative_unit, _relative_inputs(state, item)),
                     store=lambda v: {k: v[k] for k in ("ro", "reason", "traceback")}, load=found.__setitem__)

    def relative(pair, touching, format_mm):
        item = (tuple(pair), tuple(tuple(p) for p in touching), tuple(float(x) for x in format_mm))
        return g.spawn(("relative", item), g.unit(spec, item, "-".join(pair), force), rank=(6, 2, *pair))

    return relative


def _global_node(g: "_Graph", state: RunState, cache: Cache, relative: Callable, last: int, force_from: int):
    """The joint steps of the run as one node of its graph, after stages 1 and 2: the segment
    (tiepoints), the orientation (parallax: each pair's relative orientation, a node of its
    own started as soon as its neighbours are matched, then the strip's or block's levelling,
    bundle and focal-length check), the tilt correction, the radial triangulation with its
    adjustment and error propagation (strip, then the reference where there is one). Each
    step's unexpected error is that stage's failure; a failed step ends the run there."""
    (ok,) = yield _Wait((("tables",),))
    if not ok:
        return
    steps = {"tiepoints": lambda force: _segment_step(state),
             "parallax": lambda force: _parallax_steps(g, state, cache, relative, force),
             "tilt": lambda force: _tilt_steps(g, state, force),
             "strip": lambda force: _strip_and_reference_steps(g, state, cache, relative, force)}
    for index, name in enumerate(STAGES):
        if index > last:
            state.stopped_after = STAGES[last]
            return
        if index == 0:
            continue
        t0 = time.perf_counter()
        try:
            ok = yield from steps[name](index >= force_from)
        except Exception as exc:  # a stage's unexpected error still leaves a report
            state.failures.append(Problem(name, "strip", f"{type(exc).__name__}: {exc}"))
            log.error("%s: %s: %s", name, type(exc).__name__, exc)
            log.debug("%s", traceback.format_exc())
            ok = False
        state.timings_s.setdefault(name, time.perf_counter() - t0)
        if not ok:
            return


def _segment_step(state: RunState):
    """The tie-point stage's step after its pairs: the segment to triangulate."""
    return _choose_segment(state)
    yield  # a step of the graph (a generator)


def _parallax_unit(observations, ios: list, camera, control: list, debug_dir: Path | None, block: bool,
                   ros: list, failed: list):
    """Photo coordinates and the strip's (block's) tilts from the pairs' relative
    orientations (one task). Pairs whose relative orientation failed (``failed``:
    ``(pair, reason, traceback)``) come back with no strip, so the caller cuts there."""
    from pipeline.stages import parallax, photo

    coords = photo.photo_coordinates(observations, ios, camera)
    if failed:
        return coords, ros, failed, None
    orient = parallax.orient_block if block else parallax.orient_strip
    return coords, ros, [], orient(coords, ros, control, debug_dir=debug_dir)


def _parallax_steps(g: "_Graph", state: RunState, cache: Cache, relative: Callable, force: bool):
    """The relative orientations and the strip's (block's) tilts: one cached unit of the
    joint steps, from the pairs' relative orientations (nodes of their own, asked for only
    where the joint unit is not cached); where a pair's orientation failed, the strip is
    cut there and the rest oriented (:func:`_cut_at_failed_orientations`)."""
    from pipeline.stages.tiepoints import merge_pairs
    from pipeline.types import Observations

    project, seg = state.project, state.segment
    pairs = _segment_pairs(state)
    # The tie points are merged every run: cheap, and the report needs them.
    state.tiepoints = merge_pairs(seg, [state.pair_matches[p] for p in pairs])
    meas = measurements_to_observations(project.measurements, seg)
    parts = [state.tiepoints.observations] + ([meas] if len(meas) else [])
    state.observations = Observations.concatenate(parts) if len(parts) > 1 else parts[0]
    upstream = digest({"io": [state.keys['fiducials'][n] for n in seg],
                       "pairs": [state.keys['tiepoints'][p] for p in pairs],
                       "measurements": [m.__dict__ for m in project.measurements if m.image in seg],
                       "control": [c.__dict__ for c in project.control]})
    got: dict = {}
    spec = UnitStage(
        "parallax", key=lambda _: {"upstream": upstream}, load=got.__setitem__,
        unit=lambda _: (_parallax_unit, (state.observations, [state.ios[n] for n in seg], _camera_of(project, *seg),
                                         list(project.control), _debug_dir(state, "parallax"), project.is_block)))
    state.keys["parallax"] = g.key(spec, upstream)
    if not g.lookup(spec, upstream, "strip", force):
        fmt = project.camera_of(seg[0]).format_mm
        nodes = [relative(p, [q for q in pairs if set(q) & set(p)], fmt) for p in pairs]
        found = yield _Wait(tuple(nodes))
        ros, failed = [], []
        for p, value in zip(pairs, found):
            if value is None:      # its unit failed (said): the pair cannot be oriented
                failed.append((p, "its relative orientation could not be computed", ""))
            elif value["ro"] is None:
                failed.append((p, value["reason"], value["traceback"]))
            else:
                ros.append(value["ro"])
        yield _Run(spec, upstream, "strip", force, extra=(ros, failed), lookup=False)
    value = got.get(upstream)
    if value is None:
        return False
    coords, ros, failed, strip = value
    if failed:   # a result like any other: the same inputs fail the same way (cached)
        return (yield from _cut_at_failed_orientations(g, state, cache, relative, force, failed))
    state.coords, state.ros, state.strip = coords, list(ros), strip
    return True


def _segment_pairs(state: RunState) -> list[tuple[str, str]]:
    """The matched pairs inside the triangulated part: consecutive ones of a strip;
    of a block every overlapping pair, forward pairs first."""
    seg = state.segment
    if not state.project.is_block:
        return [(a, b) for a, b in zip(seg[:-1], seg[1:])]
    inside = set(seg)
    return [p for p in state.pairs if p in state.pair_matches and p[0] in inside and p[1] in inside]


def _cut_at_failed_orientations(g: "_Graph", state: RunState, cache: Cache, relative: Callable, force: bool,
                                failed):
    """Report each pair whose relative orientation failed, cut the strip there (a
    block: leave the pair out) and orient the largest part that is left joined (the
    other parts are reported)."""
    cut = ("the pair is left out of the block" if state.project.is_block
           else "the strip is cut at this pair")
    for (left, right), why, tb in failed:
        reason = f"relative orientation failed ({why}); {cut}"
        state.failures.append(Problem("parallax", f"{left}-{right}", reason))
        log.error("parallax: %s-%s: %s", left, right, reason)
        log.debug("%s", tb)
        cache.count("parallax", "failed")
        state.pair_matches.pop((left, right), None)
    if not _choose_segment(state):
        return False
    return (yield from _parallax_steps(g, state, cache, relative, force))


def _tilt_unit(coords, photos, camera, pairs, debug_dir: Path | None):
    """Image coordinates on the equivalent vertical photos (one task)."""
    from pipeline.stages import tilt

    return tilt.correct_tilts(coords, photos, camera, pairs=pairs, debug_dir=debug_dir)


def _tilt_steps(g: "_Graph", state: RunState, force: bool):
    """The tilt correction: one cached unit of the joint steps, after the orientation."""
    upstream = state.keys["parallax"]
    spec = UnitStage(
        "tilt", key=lambda _: {"upstream": upstream},
        unit=lambda _: (_tilt_unit, (state.coords, state.strip.photos, _camera_of(state.project, *state.segment),
                                     _forward_pairs(state), _debug_dir(state, "tilt"))))
    state.keys["tilt"] = g.key(spec, upstream)
    state.vertical = yield _Run(spec, upstream, "strip", force)
    return state.vertical is not None


def _forward_pairs(state: RunState) -> list[tuple[int, int]] | None:
    """The pairs whose nadir points are transferred (indices into the segment): a
    block's forward pairs (across the side lap a nadir lies outside the photo);
    None for a strip (its consecutive pairs)."""
    if not state.project.is_block:
        return None
    index = {n: i for i, n in enumerate(state.segment)}
    project = state.project
    return [(index[a], index[b]) for a, b in _segment_pairs(state)
            if project.strip_of(a) == project.strip_of(b)]


def _strip_unit(vertical, control: list, levelling, block: bool, method: str, polynomial: str,
                flying_height_m: float | None, debug_dir: Path | None):
    """The radial triangulation and the ground adjustment of the strip, or of the
    block (one direction network), one task; ``levelling``: the parallax stage's
    strip orientation."""
    from pipeline.stages import adjustment

    if block:
        return adjustment.triangulate_block(vertical, control, levelling, debug_dir=debug_dir,
                                            flying_height_m=flying_height_m)
    return adjustment.triangulate(vertical, control, method=method, polynomial=polynomial, debug_dir=debug_dir,
                                  flying_height_m=flying_height_m, levelling=levelling)


def _strip_steps(g: "_Graph", state: RunState, force: bool):
    """The radial triangulation, the adjustment and its error propagation: one cached unit
    of the joint steps, after the tilt correction."""
    opts, block = state.options, state.project.is_block
    height = _flying_height_m(state)
    upstream = state.keys["tilt"]
    spec = UnitStage(
        "strip", key=lambda _: {"upstream": upstream, "method": opts.method,
                                "polynomial": opts.polynomial, "flying_height_m": height,
                                **({"block": True} if block else {})},
        unit=lambda _: (_strip_unit, (state.vertical, list(state.project.control), state.strip, block,
                                      opts.method, opts.polynomial, height, _debug_dir(state, "strip"))))
    state.keys["strip"] = g.key(spec, upstream)
    state.adjustment = yield _Run(spec, upstream, "strip", force)
    return state.adjustment is not None


def _strip_and_reference_steps(g: "_Graph", state: RunState, cache: Cache, relative: Callable, force: bool):
    return (yield from _strip_steps(g, state, force)) and (
        yield from _reference_steps(g, state, cache, relative, force))


def _reference_steps(g: "_Graph", state: RunState, cache: Cache, relative: Callable, force: bool):
    """Automatic control from a modern orthophoto + DEM (``--reference-ortho``,
    ``--reference-dem``), after the strip's first adjustment (relative, or on the
    hand control): control points found on the reference
    (:func:`pipeline.stages.reference.find_control`), then the levelling, tilts and
    adjustment again with them and the hand control (their own weights), in a frame
    shifted by a round origin that is added back (the reference's CRS). A reference
    that cannot give control is a named failure; the result stays as it was."""
    opts = state.options
    if not opts.reference_ortho:
        return True
    from dataclasses import replace as _replace

    from pipeline.scan import open_scan
    from pipeline.stages import adjustment, reference

    project, adj = state.project, state.adjustment
    item = Path(opts.reference_ortho).name
    progress = Progress("reference", 1, opts.progress)
    hand = [c.id for c in project.control]
    try:
        scans = []
        for name in state.segment:
            scan = open_scan(project.scan_path(name))
            level = scan.level_for(4000)
            scans.append(reference.ScanImage(name, scan.overview(level), 0.5 ** level))
        ortho, dem, window = _read_reference(state, scans, hand)
        auto = reference.find_control(scans, state.observations, adj.point_id, adj.XY_m, ortho, dem,
                                      exclude=hand, debug_dir=_debug_dir(state, "reference"))
    except (reference.ReferenceError, ProjectError) as exc:
        state.failures.append(Problem("reference", item, f"no control from the reference: {exc}; "
                                      "the result is that of the strip without it"))
        state.reference = {"status": "failed", "reason": str(exc), "ortho": str(opts.reference_ortho),
                           "dem": str(opts.reference_dem)}
        log.error("reference: %s", exc)
        progress.step("strip", "failed")
        progress.close()
        return True
    import numpy as np

    XY = np.array([[c.X_m, c.Y_m] for c in auto.points])
    origin = np.round(XY.mean(0) / 1000.0) * 1000.0       # keeps the adjustments' numbers small
    shifted = [_replace(c, X_m=c.X_m - origin[0], Y_m=c.Y_m - origin[1])
               for c in list(project.control) + list(auto.points)]
    state.project = _replace(project, control=tuple(shifted))
    ok = (yield from _parallax_steps(g, state, cache, relative, force)) and \
        (yield from _tilt_steps(g, state, force)) and (yield from _strip_steps(g, state, force))
    state.project = project
    if ok:
        state.adjustment = adjustment.in_reference_frame(state.adjustment, origin, auto)
    state.reference = {"status": "used" if ok else "failed", "ortho": str(opts.reference_ortho),
                       "dem": str(opts.reference_dem), "crs": auto.crs, "source": auto.source,
                       "origin_m": origin.tolist(), "similarity": auto.similarity, "figures": auto.figures,
                       "read": window,
                       "notes": list(auto.notes), "outliers": list(auto.outliers),
                       "points": [{"id": c.id, "X": c.X_m, "Y": c.Y_m, "Z": c.Z_m, "sXY": c.sigma_m,
                                   "sZ": c.sigma_z_m, "source": c.source} for c in auto.points]}
    progress.step("strip", "computed" if ok else "failed")
    progress.close()
    return ok


def _read_reference(state: RunState, scans: list, exclude: list):
    """The orthophoto and the DEM where the strip is: a small orthophoto read whole,
    a large one in two passes (an overview read tile by tile, the strip found on it
    by :func:`pipeline.stages.reference.locate`, then only that window); the DEM
    read over the orthophoto's window. Returns them and what was read."""
    from pipeline.project import geotiff_size, read_geotiff, read_geotiff_overview
    from pipeline.stages import reference

    opts, adj = state.options, state.adjustment
    rows, cols, cell = geotiff_size(opts.reference_ortho)
    read = {"ortho_cells": [rows, cols]}
    if rows * cols <= reference.WHOLE_MAX_CELLS:
        ortho = read_geotiff(opts.reference_ortho)
    else:
        factor = reference.overview_factor(rows, cols, cell)
        found = reference.locate(scans, state.observations, adj.point_id, adj.XY_m,
                                 read_geotiff_overview(opts.reference_ortho, factor), exclude=exclude)
        ortho = read_geotiff(opts.reference_ortho, window_m=found["box_m"])
        read.update({"overview_cell_m": cell * factor, "box_m": found["box_m"],
                     "overview": found["figures"]})
    read["window_cells"] = list(ortho.shape)
    dem_cell = geotiff_size(opts.reference_dem)[2]
    dem = read_geotiff(opts.reference_dem, window_m=ortho.bounds(), margin_m=3 * dem_cell)
    read["dem_cells"] = list(dem.shape)
    return ortho, dem, read


def _flying_height_m(state: RunState) -> float | None:
    """The mean flying height over the terrain: ``--flying-height``, else the optional
    ``flying_height_m`` of camera.json; the scale of a strip without control."""
    if state.options.flying_height_m is not None:
        return float(state.options.flying_height_m)
    return state.project.flying_height_m


# ------------------------------------------------------------------ folders of folders
def run_folder_of_folders(parent: Path, options: RunOptions) -> list[tuple[str, RunState]]:
    """Each subfolder with a ``camera.json`` into ``OUT/<subfolder>``."""
    subs = sorted((p for p in Path(parent).iterdir() if p.is_dir() and is_project_folder(p)),
                  key=lambda p: natural_key(p.name))
    results = []
    if options.client is not None and len(subs) > 1:
        # On a cluster many strips at once: each strip's driver (a thread here)
        # feeds its scan, pair and strip tasks to the scheduler.
        progress = "lines" if options.progress in ("auto", "bar") else options.progress
        with ThreadPoolExecutor(max_workers=min(len(subs), 32)) as pool:
            futures = [(sub.name, pool.submit(_guarded_project, sub, RunOptions(**{
                **options.__dict__, "out_dir": Path(options.out_dir) / sub.name, "progress": progress})))
                       for sub in subs]
            return [(name, fut.result()) for name, fut in futures]
    for sub in subs:
        log.info("== %s", sub.name)
        opts = RunOptions(**{**options.__dict__, "out_dir": Path(options.out_dir) / sub.name})
        results.append((sub.name, _guarded_project(sub, opts)))
    return results


def _guarded_project(scans_dir: Path, options: RunOptions) -> RunState:
    """:func:`run_project`, with a results folder in use reported as that project's failure."""
    try:
        return run_project(scans_dir, options)
    except ProjectError as exc:
        log.error("%s", exc)
        state = RunState(scans_dir, Path(options.out_dir), options)
        state.failures.append(Problem("input", scans_dir.name, str(exc)))
        return state


def device_problem(device: str) -> str | None:
    """Why ``device`` cannot be used, or None."""
    if device == "cpu":
        return None
    if device != "cuda":
        return f"unknown device {device!r} (cpu or cuda)"
    try:
        import torch
    except ImportError:
        return "--device cuda needs torch"
    if not torch.cuda.is_available():
        return "--device cuda: no CUDA device is available here (use --device cpu)"
    return None


def run(path: str | Path, options: RunOptions) -> int:
    """Process a scan folder or a folder of them; print the summary; return the exit status."""
    path = Path(path)
    why = device_problem(options.device)
    if why:
        log.error("%s", why)
        return 2
    try:
        with cluster(options.scheduler) as client:
            return _run(path, dataclasses.replace(options, client=client))
    except ProjectError as exc:  # no cluster to connect to, a results folder in use
        log.error("%s", exc)
        return 2


def _run(path: Path, options: RunOptions) -> int:
    from pipeline import report

    if path.is_dir() and not options.block and not is_project_folder(path) and any(
            p.is_dir() and is_project_folder(p) for p in path.iterdir()):
        results = run_folder_of_folders(path, options)
        report.write_batch_summary(Path(options.out_dir), results)
        for name, st in results:
            report.print_summary(st, title=name)
        failed = [n for n, st in results if st.exit_code]
        if failed:
            print(f"{len(failed)} of {len(results)} projects had failures: {', '.join(failed)}")
        return 1 if failed else 0
    state = run_project(path, options)
    report.print_summary(state)
    return state.exit_code


# ------------------------------------------------------------------ demo and render
# Installed from a wheel, the strip is the package data pipeline/fixtures/; in a
# source checkout it is fixtures/ beside the package (pyproject.toml maps one to the other).
_PACKAGE = Path(__file__).resolve().parent
FIXTURES = next((d for d in (_PACKAGE / "fixtures", _PACKAGE.parent / "fixtures") if d.is_dir()),
                _PACKAGE.parent / "fixtures")


def bundled_strip() -> tuple[Path, Path | None]:
    """The bundled synthetic strip: its scan folder and its truth.json (or None)."""
    found = sorted(FIXTURES.glob("*/scans/camera.json")) + sorted(FIXTURES.glob("*/camera.json"))
    if not found:
        raise FileNotFoundError(f"no bundled strip under {FIXTURES} (a folder with scans/camera.json)")
    scans = found[0].parent
    truth = scans.parent / "truth.json"
    return scans, truth if truth.is_file() else None


def run_demo(options: RunOptions) -> int:
    """Run the whole pipeline on the bundled strip; compare the results with its truth."""
    from pipeline import report

    why = device_problem(options.device)
    if why:
        log.error("%s", why)
        return 2
    try:
        scans, truth = bundled_strip()
    except FileNotFoundError as exc:
        log.error("%s", exc)
        return 1
    log.info("demo: the bundled strip %s", scans)
    try:
        with cluster(options.scheduler) as client:
            state = run_project(scans, dataclasses.replace(options, client=client))
    except ProjectError as exc:  # no cluster to connect to, a results folder in use
        log.error("%s", exc)
        return 2
    report.print_summary(state)
    if truth is not None and state.adjustment is not None:
        try:
            cmp = report.truth_comparison(state, truth.parent)
        except Exception as exc:  # the comparison is a courtesy; the run stands on its own
            log.warning("comparison with the truth failed: %s: %s", type(exc).__name__, exc)
        else:
            from pipeline.project import atomic_write_json
            atomic_write_json(Path(options.out_dir) / "truth_comparison.json", cmp)
            if log.isEnabledFor(logging.INFO):
                for line in report.truth_comparison_lines(cmp):
                    print(line)
    return state.exit_code


def render_command(case: str | None, out: Path | None, seed: int, overrides: dict,
                   list_cases: bool = False) -> int:
    """``radtri render``: the renderer of :mod:`pipeline.synth` on the command line."""
    import pipeline.synth as synth

    if list_cases:
        cases = getattr(synth, "CASES", None) or getattr(synth, "cases", None)
        names = sorted(cases() if callable(cases) else cases) if cases else []
        print("\n".join(names) if names else "(the renderer lists no named cases)")
        return 0
    t0 = time.perf_counter()
    try:
        synth.render_case(case, Path(out), seed=seed, **overrides)
    except (KeyError, TypeError, ValueError) as exc:
        log.error("render %s: %s", case, exc)
        return 2
    log.info("rendered %s (seed %d) into %s in %.1f s: %s/scans, %s/truth.json",
             case, seed, out, time.perf_counter() - t0, out, out)
    return 0
