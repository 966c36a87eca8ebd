"""Sub-pixel tie points between overlapping scans: coarse to fine, one pair at a time.

The unit of work is one overlapping pair (:func:`match_pair`); :func:`merge_pairs`
joins the pairs of a strip into :class:`pipeline.types.TiePoints`, tracks through
the triple overlap included.

How a pair is matched
---------------------
1. **Reference points** (:func:`reference_grid`): each photo is divided into a
   regular grid of cells (``grid_cells`` along its longer side); in each cell the
   pixel of strongest texture (Shi-Tomasi minimum eigenvalue on a reduced overview,
   at the scale of the matching window) is that cell's reference point, id
   ``"<image>:r<row>c<col>"``. It is a function of the one photo alone, so the two
   pairs a photo belongs to measure the same points, and the triple overlap gives
   three-photo tracks. ``pp:<image>`` (the principal point, when the interior
   orientation and camera are given) is added as a reference point too.
2. **Coarse**: SIFT on an overview of each scan (longer side at most
   ``overview_max_px``), ratio test, MAGSAC fundamental matrix (fixed seed), and a
   homography over its inliers; a reference point is predicted through the
   homography plus the mean residual of its nearest SIFT matches (relief), then
   placed by normalised cross-correlation on the overview.
3. **Fine**: at full resolution (windows only) a second NCC search in a window
   warped by the local affine of the prediction, then least-squares matching
   (:mod:`pipeline.stages.lsm`) batched over all points.
4. **Checks**: not converged, low correlation, a residual far above the pair's
   median (dust, occlusion), a two-way check (the matched point matched back must
   land within ``max_forward_backward_px`` of the reference) and the epipolar
   consensus (Sampson distance to a MAGSAC fundamental matrix of all refined
   points below ``max_epipolar_px``).

Each photo's reference points are matched into the other photo, in both directions.

Covariances of the observations
-------------------------------
A reference observation defines its point (the point *is* that pixel of that
photo), so its own error is zero by definition; it is given the floor covariance
``(reference_sigma_px)^2 I`` with ``reference_sigma_px = 0.02`` px only to keep
weight matrices finite. The matched observation carries the whole measurement
error of the pair (grain of both scans, relief inside the window) as the LSM
covariance, with the correlated-grain correction of :mod:`pipeline.stages.lsm`,
plus the model error that the sandwich does not see (relief and texture inside the
window that the affine model misses, resampling, lens distortion of a big scan), per
pair and per direction: ``s_x^2 I + (s_a^2 - s_x^2) e e^T`` with ``e`` the epipolar
line's direction at the matched observation. Across the lines ``s_x^2 = floor^2 +
s_pair^2``: ``s_pair^2`` is the pair's variance component from its own epipolar
residuals (:func:`epipolar_variance_component`: the Sampson distances of all
accepted points, after the lens distortion is taken out, against what the
covariances predict), the floor ``model_sigma_px`` = 0.005 px. Along them, where two
photos see no residual, ``s_a^2 = max(s_x^2, along_floor_px^2 + s_r^2)``: ``s_r^2``
is the relief component (:func:`relief_variance_component`) from a second-order
check of every window (how far its centre moves when six quadratic terms are
freed, beyond what the noise moves it; relief bends the displacement field along
the epipolar lines only), ``along_floor_px`` = 0.015 px what the check misses.
``PairMatches.model_sigma_px`` is ``s_x``, ``model_sigma_along_px`` is ``s_a``.
Note that a photo's reference point matched into both neighbours gives two matched
observations whose errors are slightly correlated (both contain the reference
photo's grain); that correlation is not represented.
"""

from __future__ import annotations

import dataclasses
import math
import os
import threading
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from pipeline.camera import Camera
from pipeline.geometry import apply_homogeneous as _apply_h, homography_jacobian as _jacobian_h
from pipeline.matching import nearest_two_l2
from pipeline.scan import Scan, to_uint8
from pipeline.types import InteriorOrientation, Observations, PairTiePointStats, TiePoints

__all__ = ["TiePointParams", "PairMatches", "MatchError", "match_pair", "merge_pairs", "coarse_overlap",
           "coarse_rotation_deg", "OverviewFeatures", "overview_features", "CoarseMatch", "coarse_match",
           "frame_rotation_deg",
           "reference_grid", "sampson_distance_px", "epipolar_variance_component", "window_sizes",
           "epipolar_directions", "relief_variance_component", "rename_pair"]


OVERVIEW_BAND_ROWS = 512
"""Full-resolution rows per band when an overview is built (``Scan.overview``): a band
in cache and little memory (at 11,500 px 0.6 s per scan instead of 0.8-1.0 s with
2,048 rows, and 24 MB of float32 instead of 94 MB; the overview is the same)."""


class MatchError(RuntimeError):
    """A pair that cannot be matched; the message names both scans and the reason."""


@dataclass(frozen=True)
class TiePointParams:
    """Options of :func:`match_pair` (defaults are those the tests prove)."""

    grid_cells: int = 48                 # reference cells along a photo's longer side
    template_px: int = 25                # LSM window side (odd) for a 2,000 px scan
    pp_template_px: int = 45             # larger window for the principal points: their
                                         # place is fixed, not chosen for texture
    scale_windows: bool = True           # windows grow with sqrt(scan side / 2,000 px):
                                         # a finer scan has smoother pixels, needs more
    taper_px: float = 4.0                # cosine taper of the window weights at the rim
    overview_max_px: int = 1600          # coarse level (reference grid, coarse NCC): longer side
    sift_max_px: int = 400               # SIFT on a coarser level still (a pyramid of the
                                         # overview): only the pair's homography comes from it
    min_sift_inliers: int = 60           # fewer there: SIFT again on the overview itself
    sift_features: int = 5000
    sift_ratio: float = 0.8
    coarse_ransac_px: float = 1.5        # MAGSAC threshold on the overview, overview px
    coarse_template_px: int = 15         # NCC template on the overview
    coarse_radius_px: int = 6            # NCC search radius on the overview
    fine_radius_px: int = 1              # NCC search radius at full res (+ 2**level)
    min_coarse_ncc: float = 0.5
    max_iterations: int = 8              # slower convergence = an ill-posed valley: rejected
                                         # (error grows with the iterations a fit needs; at
                                         # 11,500 px a limit of 15 lets through 0.116 px RMS,
                                         # 10 0.095, 8 0.084: docs/tiepoints.md)
    max_shift_inflation: float = 3.0     # see lsm.LSMResult.shift_inflation
    tol_px: float = 0.002                # a step below this at the centre and corners: done
                                         # (with max_iterations a filter too: looser lets
                                         # ill-posed fits through, 0.21 px RMS at 11,500 px)
    two_way_tol_px: float = 0.002        # the same for the backward fit of the two-way check
    give_up: float | None = 4.0          # a fit that cannot get its step below this x tol_px
                                         # by max_iterations (at the rate its step last
                                         # shrank) stops early, not converged (lsm_refine)
    min_correlation: float = 0.7
    max_sigma_px: float = 0.3            # predicted standard error, larger axis
    residual_factor: float = 3.0         # sigma0 above this times the median: rejected
    max_forward_backward_px: float = 0.25
    max_epipolar_px: float = 0.75        # Sampson distance
    min_interest_frac: float = 0.02      # cells with texture below this x median: none
    border_mm: float = 3.0               # keep reference points this far inside the format
    reference_sigma_px: float = 0.02     # floor std of a reference observation
    model_sigma_px: float = 0.005        # floor of the model error in every direction (the
                                         # pair's epipolar residuals add what they show)
    along_floor_px: float = 0.015        # floor of the model error along the epipolar lines:
                                         # relief the second-order check does not catch
                                         # (measured on the grain-free strip)
    tile_px: int = 1024                  # window reading: points grouped by tiles
    torch_threads: int = 1               # torch threads inside the stage (0: torch's own).
                                         # Its batched ops are small: a second thread cost
                                         # 3-4x the CPU and more wall time on the shared
                                         # 2-core machine; parallelism is per pair (--workers)
    chunk_points: int = 2048             # LSM batch size (memory)
    lsm_stride: int = 1                  # LSM on every n-th template pixel (a fine scan's
                                         # pixels are smooth: 2 at 11,500 px costs half the CPU
                                         # but lets 1.8x the points through at 0.112 px RMS
                                         # instead of 0.084: docs/tiepoints.md)
    check_stride: int = 1                # the same for the backward fit of the two-way check
                                         # (2 at 11,500 px: 951 points at 0.089 px RMS instead
                                         # of 877 at 0.084)
    threads: int = 0                     # Python threads over the pair's two halves (each
                                         # scan's overview and grid, each direction's matching);
                                         # 0: two where the process may use two cores. The
                                         # halves are independent: results are identical for
                                         # any number


@dataclass(frozen=True)
class PairMatches:
    """The accepted matches of one pair (all arrays of length M, row-aligned).

    ``reference`` says which scan defines each point (0 left, 1 right); the
    observation in that scan has the floor covariance, the other the LSM one.
    ``fundamental`` is the epipolar geometry fitted to the accepted points,
    ``x_right^T F x_left = 0`` in scan pixels ``(col, row, 1)``.
    """

    left: str
    right: str
    point_id: np.ndarray                 # (M,) str
    reference: np.ndarray                # (M,) int, 0 = left defines the point, 1 = right
    px_left: np.ndarray                  # (M, 2) col, row as measured
    px_right: np.ndarray                 # (M, 2)
    cov_left_px: np.ndarray              # (M, 2, 2) px^2
    cov_right_px: np.ndarray             # (M, 2, 2)
    correlation: np.ndarray              # (M,) LSM weighted correlation
    sigma0: np.ndarray                   # (M,) residual RMS / template grey std
    iterations: np.ndarray               # (M,) Gauss-Newton iterations
    shift_inflation: np.ndarray          # (M,) see LSMResult.shift_inflation
    forward_backward_px: np.ndarray      # (M,) two-way check discrepancy
    sampson_px: np.ndarray               # (M,) distance to the epipolar geometry
    fundamental: np.ndarray              # (3, 3)
    acf_kernel: np.ndarray               # (2L+1, 2L+1) pooled residual autocorrelation
    stats: PairTiePointStats
    gruber_counts: tuple[int, ...] = ()  # points in the six von Gruber regions
    cell_counts: tuple[int, ...] = ()    # points in the 3 x 3 cells of the overlap (row-major)
    model_sigma_px: float = 0.0          # the model error (std, px) in every matched covariance,
                                         # across the epipolar lines: the floor and the pair's
                                         # component from its epipolar residuals
    model_sigma_along_px: float = 0.0    # the same along the epipolar lines (relief)
    relief_sigma_px: float = 0.0         # the second-order check's share of it (0: none seen)

    def __len__(self) -> int:
        return len(self.point_id)

    @property
    def sigma_px(self) -> np.ndarray:
        """Standard error of the matched observation, larger axis, px (M,)."""
        cov = np.where(self.reference[:, None, None] == 0, self.cov_right_px, self.cov_left_px)
        return np.sqrt(np.linalg.eigvalsh(cov)[:, -1])


# ======================================================================= public API
def match_pair(scan_left: Scan, scan_right: Scan, io_left: InteriorOrientation | None,
               io_right: InteriorOrientation | None, camera: Camera | None, *,
               params: TiePointParams = TiePointParams(), device: str = "cpu",
               seed: int = 0, debug_dir: Path | None = None,
               features: tuple[OverviewFeatures, OverviewFeatures] | None = None,
               coarse: CoarseMatch | None = None) -> PairMatches:
    """Match the reference points of two overlapping scans into each other.

    Parameters
    ----------
    scan_left, scan_right : Scan
        The pair, in strip order.
    io_left, io_right : InteriorOrientation or None
        Pixel to photo-mm of each scan. With ``camera`` they restrict reference
        points to the photo format (away from fiducial marks) and give the
        principal points to transfer; without them the work is in pixels only.
    camera : Camera, (Camera, Camera) or None
        The certificate; a pair ``(left's, right's)`` where the scans were taken
        with different cameras (a side-lap pair of a block whose strips have
        cameras of their own).
    params : TiePointParams
    device : str
        Torch device of the least-squares matching (``"cpu"``, ``"cuda"``).
    seed : int
        Seed of the robust estimators (``cv2.setRNGSeed``).
    debug_dir : Path or None
        When given, the matches coloured by precision, the grid coverage and the
        histogram of precisions are written there as PNG.
    features : (OverviewFeatures, OverviewFeatures) or None
        The two scans' ``kind="pair"`` features (:func:`overview_features`), where they
        were computed once per scan for all its pairs; the same matches.
    coarse : CoarseMatch or None
        The pair's coarse step already done (:func:`coarse_match`, which the batch's
        check of turned scans needs first); the same matches.

    Returns
    -------
    PairMatches

    Raises
    ------
    MatchError
        When the scans do not overlap or the coarse matching finds no consistent
        geometry (the message names both scans).
    """
    with _torch_threads(params.torch_threads):
        return _match_pair(scan_left, scan_right, io_left, io_right, camera, params, device,
                           seed, debug_dir, features, coarse)


def _import_torch():
    """torch and kornia, imported once per matching process with the cyclic garbage
    collector paused: their import leaves 171,000 more objects tracked by it, and
    the collections that sets off cost 0.1-0.2 s of its 1.5-2 s of CPU (issue 21d,
    ``python scripts/bench_tiepoints.py --exit``)."""
    import gc
    import sys

    if "kornia" not in sys.modules:
        paused = gc.isenabled()
        gc.disable()
        try:
            import kornia  # noqa: F401
            import torch  # noqa: F401
        finally:
            if paused:
                gc.enable()
    import torch

    return torch


@contextmanager
def _torch_threads(n: int):
    """Run with ``n`` torch intra-op threads (0: as set), and restore the setting."""
    torch = _import_torch()

    before = torch.get_num_threads()
    if n > 0 and n != before:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if torch.get_num_threads() != before:
            torch.set_num_threads(before)


class _Both:
    """Run two independent jobs, on two threads where ``threads`` allows (0: two when
    the process may use two cores). torch, OpenCV and numpy release the GIL in
    their kernels, and torch runs each op on its caller's thread (one intra-op
    thread, ``_torch_threads``), so the two halves of a pair run side by side and
    each computes exactly what it would alone."""

    def __init__(self, threads: int):
        if threads <= 0:
            try:
                threads = len(os.sched_getaffinity(0))
            except AttributeError:                  # not on Linux
                threads = os.cpu_count() or 1
        self.threads = min(2, threads)

    def __call__(self, job_a, job_b):
        if self.threads < 2:
            return job_a(), job_b()
        from concurrent.futures import ThreadPoolExecutor

        with ThreadPoolExecutor(2) as pool:
            fa, fb = pool.submit(job_a), pool.submit(job_b)
            return fa.result(), fb.result()


def _pair_label(scan_left: Scan, scan_right: Scan) -> str:
    """``"<left> / <right>"`` for messages; with their folders where the two scans share a
    file name (the same frame number in two strips of a block)."""
    if scan_left.name != scan_right.name:
        return f"{scan_left.name} / {scan_right.name}"
    return " / ".join(f"{s.path.parent.name}/{s.name}" for s in (scan_left, scan_right))


def _pair_cameras(camera) -> tuple:
    """``(left camera, right camera)`` of :func:`match_pair`'s ``camera`` argument."""
    return tuple(camera) if isinstance(camera, (tuple, list)) else (camera, camera)


def _match_pair(scan_left, scan_right, io_left, io_right, camera, params, device, seed, debug_dir,
                features=None, coarse=None):
    pair = _pair_label(scan_left, scan_right)
    cv2.setRNGSeed(int(seed))
    cam_l, cam_r = _pair_cameras(camera)
    camera = cam_l if cam_l is cam_r else camera
    use_io = cam_l is not None and cam_r is not None and io_left is not None and io_right is not None
    lvl_l, lvl_r = scan_left.level_for(params.overview_max_px), scan_right.level_for(params.overview_max_px)
    both = _Both(params.threads)
    # Bands of OVERVIEW_BAND_ROWS: the two overviews are built at once, each holding one
    # band as float32 (2,048 rows of an 11,500 px scan are 94 MB); the same result.
    ov_l, ov_r = both(lambda: scan_left.overview(lvl_l, band_rows=OVERVIEW_BAND_ROWS),
                      lambda: scan_right.overview(lvl_r, band_rows=OVERVIEW_BAND_ROWS))
    if coarse is None:
        H, pl, pr = _coarse_geometry(ov_l, ov_r, lvl_l, lvl_r,
                                     max(lvl_l, scan_left.level_for(params.sift_max_px)),
                                     max(lvl_r, scan_right.level_for(params.sift_max_px)), params, pair, features)
    else:
        H, pl, pr = coarse.H, coarse.px_left, coarse.px_right
    fwd = _Predictor(pl, pr, H)
    bwd = _Predictor(pr, pl, np.linalg.inv(H))

    (ids_l, ref_l), (ids_r, ref_r) = both(
        lambda: reference_grid(scan_left, ov_l, lvl_l, io_left if use_io else None, cam_l, params),
        lambda: reference_grid(scan_right, ov_r, lvl_r, io_right if use_io else None, cam_r, params))
    if use_io:
        ids_l = np.append(ids_l, f"pp:{scan_left.name}")
        ref_l = np.vstack([ref_l, io_left.mm_to_px(cam_l.principal_point_mm[None])])
        ids_r = np.append(ids_r, f"pp:{scan_right.name}")
        ref_r = np.vstack([ref_r, io_right.mm_to_px(cam_r.principal_point_mm[None])])

    ctx_l = _Side(scan_left, ov_l, lvl_l, io_left if use_io else None, cam_l)
    ctx_r = _Side(scan_right, ov_r, lvl_r, io_right if use_io else None, cam_r)
    a, b = both(lambda: _match_direction(ctx_l, ctx_r, ids_l, ref_l, fwd, params, device),
                lambda: _match_direction(ctx_r, ctx_l, ids_r, ref_r, bwd, params, device))

    # Pair geometry in (left, right) order for both directions.
    px_left = np.vstack([a["p"], b["q"]])
    px_right = np.vstack([a["q"], b["p"]])
    reason = np.concatenate([a["reason"], b["reason"]])
    ok = reason == ""
    F, sampson = _epipolar(px_left, px_right, ok, params, pair)
    reason = np.where(ok & (sampson > params.max_epipolar_px), "epipolar", reason)
    ok = reason == ""
    F, sampson = _refit_fundamental(px_left, px_right, ok, F)

    floor = params.reference_sigma_px ** 2 * np.eye(2)
    cov_m = np.concatenate([a["cov"], b["cov"]]) + params.model_sigma_px ** 2 * np.eye(2)
    ref_side = np.concatenate([np.zeros(len(a["p"]), int), np.ones(len(b["p"]), int)])
    # The pair's model-error variance component, from its own epipolar residuals.
    model_var = _model_variance(px_left[ok], px_right[ok], cov_m[ok], ref_side[ok],
                                ctx_l, ctx_r, camera if use_io else None, F)
    along = epipolar_directions(F, px_left, px_right, ref_side)
    relief = np.concatenate([a["relief"], b["relief"]])
    relief_v = np.concatenate([a["relief_var"], b["relief_var"]])
    relief_var = relief_variance_component(relief[ok], relief_v[ok], along[ok])
    # Along the lines: the relief the check sees plus the floor for what it misses, and
    # never less than the model error across them (dust, texture, resampling err in
    # every direction).
    iso_var = params.model_sigma_px ** 2 + model_var
    along_var = max(params.along_floor_px ** 2 + relief_var, iso_var)
    cov_m = cov_m + model_var * np.eye(2) + (along_var - iso_var) * along[:, :, None] * along[:, None, :]
    cov_left = np.where(ref_side[:, None, None] == 0, floor, cov_m)
    cov_right = np.where(ref_side[:, None, None] == 1, floor, cov_m)
    cat = lambda key: np.concatenate([a[key], b[key]])  # noqa: E731
    ids = np.concatenate([a["id"], b["id"]])

    counts = {}
    for r in reason[~ok]:
        counts[str(r)] = counts.get(str(r), 0) + 1
    sel = np.nonzero(ok)[0]
    sig = np.sqrt(np.linalg.eigvalsh(cov_m[sel])[:, -1]) if sel.size else np.array([np.nan])
    cells, gruber = _distribution(px_left[sel], ctx_l, ctx_r, H, camera if use_io else None)
    pp_transfer, pp_missing = _pp_stats(ids[sel].astype(str), ref_side[sel], px_left[sel], px_right[sel],
                                        scan_left.name, scan_right.name, use_io)
    counts.update(pp_missing)
    stats = PairTiePointStats(
        left=scan_left.name, right=scan_right.name,
        n_candidates=int(len(ids)), n_tiepoints=int(sel.size),
        median_sigma_px=float(np.median(sig)), cells_covered=int(np.count_nonzero(cells)),
        n_rejected=counts, principal_point_transfer_px=pp_transfer)
    pm = PairMatches(
        left=scan_left.name, right=scan_right.name, point_id=ids[sel].astype(str),
        reference=ref_side[sel], px_left=px_left[sel], px_right=px_right[sel],
        cov_left_px=cov_left[sel], cov_right_px=cov_right[sel],
        correlation=cat("corr")[sel], sigma0=cat("sigma0")[sel],
        iterations=cat("iterations")[sel], shift_inflation=cat("vif")[sel], forward_backward_px=cat("fb")[sel],
        sampson_px=sampson[sel], fundamental=F, acf_kernel=a["kernel"], stats=stats,
        gruber_counts=tuple(int(c) for c in gruber), cell_counts=tuple(int(c) for c in cells),
        model_sigma_px=float(np.sqrt(iso_var)), model_sigma_along_px=float(np.sqrt(along_var)),
        relief_sigma_px=float(np.sqrt(relief_var)))
    if debug_dir is not None:
        _write_debug(Path(debug_dir), pm, ov_l, ov_r, lvl_l, lvl_r, ids_l, ref_l, ids_r, ref_r)
    return pm


@dataclass(frozen=True)
class CoarseMatch:
    """The coarse step of a pair (:func:`coarse_match`): what :func:`match_pair` predicts
    its points from."""

    H: np.ndarray                # (3, 3) homography, left px -> right px
    px_left: np.ndarray          # (K, 2) the consistent SIFT matches, full-res px
    px_right: np.ndarray         # (K, 2)


def coarse_match(scan_left: Scan, scan_right: Scan, *, params: TiePointParams = TiePointParams(),
                 features: tuple[OverviewFeatures, OverviewFeatures] | None = None) -> CoarseMatch:
    """The coarse step of :func:`match_pair` on its own: SIFT on the scans' coarse levels
    (``features``: both scans' ``kind="pair"`` features, :func:`overview_features`), MAGSAC,
    a homography over the inliers; again on the overviews where too few are consistent.
    Given to :func:`match_pair` (``coarse=``), the same matches; it needs no interior
    orientation, so the rotation between two scans as read (:func:`frame_rotation_deg`)
    comes from it before their orientations are final.

    Raises
    ------
    MatchError
        When the coarse matching finds no consistent geometry (the message names both scans).
    """
    pair = _pair_label(scan_left, scan_right)
    lvl_l, lvl_r = scan_left.level_for(params.overview_max_px), scan_right.level_for(params.overview_max_px)
    H, pl, pr = _coarse_geometry(lambda: scan_left.overview(lvl_l, band_rows=OVERVIEW_BAND_ROWS),
                                 lambda: scan_right.overview(lvl_r, band_rows=OVERVIEW_BAND_ROWS), lvl_l, lvl_r,
                                 max(lvl_l, scan_left.level_for(params.sift_max_px)),
                                 max(lvl_r, scan_right.level_for(params.sift_max_px)), params, pair, features)
    return CoarseMatch(np.asarray(H, float), pl, pr)


def frame_rotation_deg(H: np.ndarray, io_left: InteriorOrientation, io_right: InteriorOrientation) -> float:
    """The rotation between two photos' frames as their interior orientations read them,
    through the homography ``H`` (left px -> right px) of their coarse matching:
    counter-clockwise in the photo frame, from the left photo's frame to the right one's,
    at the left photo's centre, degrees in (-180, 180] (see :func:`coarse_rotation_deg`)."""
    p = io_left.mm_to_px(np.zeros((1, 2)))
    pts = np.vstack([p, p + [10.0, 0.0], p + [0.0, 10.0]])
    mm_l = io_left.px_to_mm(pts)
    mm_r = io_right.px_to_mm(_apply_h(H, pts))
    d_l, d_r = (mm_l[1:] - mm_l[0]).T, (mm_r[1:] - mm_r[0]).T      # columns: the two steps
    A = d_r @ np.linalg.inv(d_l)                                     # left mm -> right mm, linear part
    return float(np.degrees(np.arctan2(A[1, 0] - A[0, 1], A[0, 0] + A[1, 1])))


def coarse_overlap(scan_left: Scan, scan_right: Scan, io_left: InteriorOrientation | None = None,
                   io_right: InteriorOrientation | None = None, camera: Camera | None = None, *,
                   params: TiePointParams = TiePointParams(), seed: int = 0,
                   features: tuple[OverviewFeatures, OverviewFeatures] | None = None) -> dict:
    """How far two scans overlap, from the coarse matching alone (no fine matching).

    The coarse step of :func:`match_pair` (SIFT on the overviews, MAGSAC, a
    homography over the inliers), then the footprint of each scan in the other.
    Cheap (SIFT once, on overviews of ``params.sift_max_px``): the pair list of a
    block is found with it. With the interior orientations and the camera (or a
    pair ``(left's, right's)``, see :func:`match_pair`), only the photo format is
    matched: every scan shows the same frame, marks and data strip at the same
    place, which would otherwise match as an overlap. ``features``: the two scans'
    ``kind="format"`` features (:func:`overview_features`, with the same interior
    orientations and cameras), computed once per scan for all its tries: the same answer.

    Returns
    -------
    dict
        ``fraction`` (the overlap's area over the left scan's), ``n_matches`` (the
        consistent SIFT matches), ``H`` (left px to right px, 3 x 3).

    Raises
    ------
    MatchError
        When the coarse matching finds no consistent geometry (no overlap).
    """
    pair = _pair_label(scan_left, scan_right)
    cv2.setRNGSeed(int(seed))
    cam_l, cam_r = _pair_cameras(camera)
    lvl_l, lvl_r = scan_left.level_for(params.sift_max_px), scan_right.level_for(params.sift_max_px)
    if features is None:
        features = (overview_features(scan_left, io_left, cam_l, kind="format", params=params),
                    overview_features(scan_right, io_right, cam_r, kind="format", params=params))
    H, pl, _ = _coarse_geometry(None, None, lvl_l, lvl_r, lvl_l, lvl_r, params, pair, features)
    rl, cl = scan_left.shape[:2]
    rr, cr = scan_right.shape[:2]
    box_l = np.array([[0, 0], [cl - 1, 0], [cl - 1, rl - 1], [0, rl - 1]], np.float32)
    box_r = _apply_h(np.linalg.inv(H), np.array([[0, 0], [cr - 1, 0], [cr - 1, rr - 1], [0, rr - 1]], float))
    # a homography that folds the right scan over (not a photo of the same ground) is no overlap
    convex = cv2.isContourConvex(box_r.astype(np.float32).reshape(-1, 1, 2))
    area = cv2.intersectConvexConvex(box_l, box_r.astype(np.float32))[0] if convex else 0.0
    return {"fraction": max(float(area), 0.0) / float(rl * cl), "n_matches": int(len(pl)),
            "H": np.asarray(H, float)}


def coarse_rotation_deg(scan_left: Scan, scan_right: Scan, io_left: InteriorOrientation,
                        io_right: InteriorOrientation, camera: Camera, *,
                        params: TiePointParams = TiePointParams(), seed: int = 0,
                        features: tuple[OverviewFeatures, OverviewFeatures] | None = None) -> dict:
    """The rotation between two photos' frames as their interior orientations read them,
    from the coarse matching alone (:func:`coarse_overlap`).

    Two consecutive photos of a strip are turned alike on the ground (kappa differs by a
    few degrees), so the rotation is near 0; a scan whose interior orientation is read
    turned by a quarter against its neighbour's shows 90, 180 or 270 degrees
    (:func:`pipeline.stages.fiducials.turn.strip_turns`).

    Returns
    -------
    dict
        ``rotation_deg`` (counter-clockwise in the photo frame, from the left photo's
        frame to the right one's, at the left photo's centre, in (-180, 180]),
        ``n_matches``, ``fraction`` (as :func:`coarse_overlap`).

    Raises
    ------
    MatchError
        When the coarse matching finds no consistent geometry.
    """
    found = coarse_overlap(scan_left, scan_right, io_left, io_right, camera, params=params, seed=seed,
                           features=features)
    rotation = frame_rotation_deg(found["H"], io_left, io_right)
    return {"rotation_deg": rotation, "n_matches": found["n_matches"], "fraction": found["fraction"]}


def _format_only(overview: np.ndarray, level: int, io: InteriorOrientation | None,
                 camera: Camera | None, inset: float = 0.45) -> np.ndarray:
    """The overview with everything beyond ``inset`` of the format (frame, marks) blanked."""
    if io is None or camera is None:
        return overview
    rows, cols = np.mgrid[0:overview.shape[0], 0:overview.shape[1]]
    px = _to_full(np.column_stack([cols.ravel(), rows.ravel()]).astype(float), level)
    mm = io.px_to_mm(px) - np.asarray(camera.principal_point_mm, float)
    half = inset * np.asarray(camera.format_mm, float)
    out = np.asarray(overview, np.float32).copy()
    out[~np.all(np.abs(mm) <= half, axis=1).reshape(out.shape)] = np.nan
    return out


def merge_pairs(images: tuple[str, ...], pairs: list[PairMatches]) -> TiePoints:
    """Join the pairs of a strip into tie points with multi-photo tracks.

    A point id names one reference pixel of one photo, so the two pairs of a photo
    measure its reference points under the same id: they become one track. The
    reference observation, identical in both pairs, is kept once; should two pairs
    measure the same point in the same photo, the more precise one is kept.

    Parameters
    ----------
    images : tuple of str
        The strip's images in strip order (``Observations.image_index`` refers to it).
    pairs : list of PairMatches

    Returns
    -------
    TiePoints
        ``correlation`` is 1 for reference rows.
    """
    index = {name: i for i, name in enumerate(images)}
    parts = []
    for pm in pairs:
        if pm.left == pm.right:
            # Two scans of one file name (the same frame number in two strips): the ids
            # cannot say which photo defines a point; rename_pair gives them their names.
            raise ValueError(f"pair {pm.left} / {pm.right}: both scans have one name; give them "
                             "their names in the block first (rename_pair)")
        for name in (pm.left, pm.right):
            if name not in index:
                raise ValueError(f"pair {pm.left} / {pm.right}: image {name} is not in the strip")
        ref_left = pm.reference == 0
        n = len(pm)
        # Each point's left and right rows, interleaved in the order of the pair.
        parts.append((np.repeat(np.asarray(pm.point_id, dtype=str), 2),
                      np.tile([index[pm.left], index[pm.right]], n),
                      np.stack([pm.px_left, pm.px_right], axis=1).reshape(-1, 2),
                      np.stack([pm.cov_left_px, pm.cov_right_px], axis=1).reshape(-1, 2, 2),
                      np.column_stack([np.where(ref_left, 1.0, pm.correlation),
                                       np.where(ref_left, pm.correlation, 1.0)]).reshape(-1)))
    if not parts or sum(len(p[0]) for p in parts) == 0:
        obs = Observations(tuple(images), np.array([], dtype=str), np.zeros(0, int),
                           np.zeros((0, 2)), np.zeros((0, 2, 2)))
        return TiePoints(obs, tuple(pm.stats for pm in pairs), np.zeros(0))
    pid, img, px, cov, corr = (np.concatenate([p[k] for p in parts]) for k in range(5))
    trace = np.trace(cov, axis1=1, axis2=2)
    # One row per (point, image): the most precise, the first of equals; sorted by both.
    order = np.lexsort((np.arange(len(pid)), trace, img, pid))
    pid_s, img_s = pid[order], img[order]
    first = np.ones(len(order), bool)
    first[1:] = (pid_s[1:] != pid_s[:-1]) | (img_s[1:] != img_s[:-1])
    keep = order[first]
    obs = Observations(images=tuple(images), point_id=pid[keep], image_index=img[keep].astype(int),
                       px=px[keep].astype(float), cov_px=cov[keep].astype(float))
    return TiePoints(observations=obs, pairs=tuple(pm.stats for pm in pairs), correlation=corr[keep])


def rename_pair(pm: PairMatches, left: str, right: str) -> PairMatches:
    """The pair's matches under other image names (a block's ``STRIP/SCAN``).

    A point id names the photo that defines the point (``"<image>:r<row>c<col>"``,
    ``"pp:<image>"``), and ``reference`` says which of the two that is, so each id is
    renamed by its row's side, never by its name: two scans of one file name (the same
    frame number in two strips, ``s1/002.tif`` and ``s2/002.tif``) keep their points
    apart. Renamed by name, every point of such a pair took one photo's name and joined
    that photo's own points of the same cells in the merge: wrong tracks, 78 % of them
    off by hundreds of pixels on a 2 x 3 block (docs/tiepoints.md). The principal
    point transfers are rebuilt from the rows for the same reason.

    Parameters
    ----------
    pm : PairMatches
    left, right : str
        The new names of ``pm.left`` and ``pm.right``.

    Returns
    -------
    PairMatches
    """
    if (pm.left, pm.right) == (left, right):
        return pm
    if left == right:
        raise ValueError(f"pair {pm.left} / {pm.right}: cannot give both scans one name ({left})")
    old = (pm.left, pm.right)
    new = (left, right)
    ids = np.asarray(pm.point_id, dtype=str)
    renamed = []
    for pid, side in zip(ids.tolist(), np.asarray(pm.reference).tolist()):
        if pid.startswith("pp:") and pid[3:] == old[side]:
            renamed.append("pp:" + new[side])
            continue
        image, sep, cell = pid.rpartition(":")
        if not sep or image != old[side]:
            raise ValueError(f"pair {pm.left} / {pm.right}: point {pid} is not a point of the "
                             f"{'left' if side == 0 else 'right'} scan that defines it")
        renamed.append(f"{new[side]}:{cell}")
    ids = np.array(renamed, dtype=str)
    n_pp = sum(int(v) for k, v in pm.stats.n_rejected.items() if k.startswith("pp not transferred into "))
    with_pp = n_pp > 0 or bool(np.char.startswith(ids, "pp:").any())
    transfer, missing = _pp_stats(ids, pm.reference, pm.px_left, pm.px_right, left, right, with_pp)
    rejected = {k: v for k, v in pm.stats.n_rejected.items() if not k.startswith("pp not transferred into ")}
    stats = dataclasses.replace(pm.stats, left=left, right=right, n_rejected={**rejected, **missing},
                                principal_point_transfer_px=transfer)
    return dataclasses.replace(pm, left=left, right=right, point_id=ids, stats=stats)


def _pp_stats(ids: np.ndarray, reference: np.ndarray, px_left: np.ndarray, px_right: np.ndarray,
              left: str, right: str, with_pp: bool) -> tuple[dict, dict]:
    """From a pair's accepted rows: where each principal point was transferred
    (``"pp:<a> -> <b>": [col, row]``) and, when the pair had principal points to
    transfer (``with_pp``), ``"pp not transferred into <b>": count`` for those that
    were not. (Of two scans of one name one key holds both.)"""
    names = (left, right)
    transfer, missing = {}, {}
    for side in (0, 1):
        rows = np.nonzero((np.asarray(reference) == side) & (ids == f"pp:{names[side]}"))[0]
        other = names[1 - side]
        if rows.size:
            q = (px_right if side == 0 else px_left)[rows[0]]
            transfer[f"pp:{names[side]} -> {other}"] = [float(q[0]), float(q[1])]
        elif with_pp:
            key = f"pp not transferred into {other}"
            missing[key] = missing.get(key, 0) + 1
    return transfer, missing


def reference_grid(scan: Scan, overview: np.ndarray, level: int,
                   io: InteriorOrientation | None, camera: Camera | None,
                   params: TiePointParams = TiePointParams()) -> tuple[np.ndarray, np.ndarray]:
    """The reference points of one photo: the best-textured pixel of each grid cell.

    A deterministic function of the photo (its overview) alone.

    Parameters
    ----------
    scan : Scan
    overview : ndarray
        ``scan.overview(level)``.
    level : int
    io, camera : optional
        With both, points stay ``border_mm`` inside the format and away from the
        fiducial marks; without, 2 % of the scan inside its edges.
    params : TiePointParams

    Returns
    -------
    ids : ndarray of str, shape (K,)
        ``"<image>:r<row>c<col>"`` (grid row and column of the cell).
    px : ndarray, shape (K, 2)
        Full-resolution ``(col, row)``, integers (the centre of a scan pixel).
    """
    k = 2 ** level
    rows, cols = scan.shape
    cell_px = int(math.ceil(max(rows, cols) / params.grid_cells))
    img = np.nan_to_num(overview, nan=float(np.nanmean(overview))).astype(np.float32)
    t, _ = window_sizes(params, scan.shape)
    block = max(3, int(round(t / k)) | 1)
    interest = cv2.cornerMinEigenVal(img, blockSize=block, ksize=3)
    # Overview pixel centres at full resolution, per row and per column (the grid is
    # separable, so nothing below needs a coordinate image per pixel).
    full_c = np.rint((np.arange(overview.shape[1]) + 0.5) * k - 0.5).astype(np.float32)
    full_r = np.rint((np.arange(overview.shape[0]) + 0.5) * k - 0.5).astype(np.float32)
    margin = t + 8
    valid = np.isfinite(overview)
    valid &= ((full_r >= margin) & (full_r < rows - margin))[:, None]
    valid &= ((full_c >= margin) & (full_c < cols - margin))[None, :]
    if io is not None and camera is not None:
        x_mm, y_mm = _px_to_mm_grid(io.pixel_to_mm, full_c, full_r)
        half = (0.5 * np.asarray(camera.format_mm, dtype=float) - params.border_mm).tolist()
        valid &= (np.abs(x_mm) < half[0]) & (np.abs(y_mm) < half[1])
        keep_out = 2.0 * (camera.mark_size_mm or 3.0) + params.border_mm
        for fx, fy in np.asarray(camera.fiducials_mm, dtype=float).tolist():
            valid &= (x_mm - fx) ** 2 + (y_mm - fy) ** 2 > keep_out ** 2
    else:
        b = 0.02 * max(rows, cols)
        valid &= ((full_r >= b) & (full_r < rows - b))[:, None]
        valid &= ((full_c >= b) & (full_c < cols - b))[None, :]
    n_cr, n_cc = -(-rows // cell_px), -(-cols // cell_px)
    cell_r = np.clip(full_r // cell_px, 0, n_cr - 1).astype(int)
    cell_c = np.clip(full_c // cell_px, 0, n_cc - 1).astype(int)
    # Cells are rectangles of overview pixels (cell indices grow with row and column):
    # the maximum per cell by two reductions, its position as the first pixel that
    # reaches it.
    score = np.where(valid, interest, -np.inf)
    starts_r = np.flatnonzero(np.diff(cell_r, prepend=-1))
    starts_c = np.flatnonzero(np.diff(cell_c, prepend=-1))
    best_cell = np.maximum.reduceat(np.maximum.reduceat(score, starts_c, axis=1), starts_r, axis=0)
    hit = valid & (score == best_cell[np.searchsorted(starts_r, np.arange(len(cell_r)), "right") - 1][
        :, np.searchsorted(starts_c, np.arange(len(cell_c)), "right") - 1])
    hr, hc = np.nonzero(hit)
    labels = cell_r[hr] * n_cc + cell_c[hc]
    present, first = np.unique(labels, return_index=True)
    if present.size == 0:
        return np.array([], dtype=str), np.zeros((0, 2))
    best = score[hr[first], hc[first]]
    keep = best >= params.min_interest_frac * np.median(best)
    present, first = present[keep], first[keep]
    cr, cc = present // n_cc, present % n_cc
    px = np.column_stack([full_c[hc[first]], full_r[hr[first]]]).astype(float)
    ids = np.array([f"{scan.name}:r{r:02d}c{c:02d}" for r, c in zip(cr, cc)])
    return ids, px


def _px_to_mm_grid(H: np.ndarray, cols: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Photo mm of every (row, col) of a pixel grid through the homogeneous ``H`` (IO),
    in the grid's dtype (float32 holds film mm to 1e-5 mm: ample for a border test)."""
    h = [[float(v) for v in row] for row in H]     # Python floats keep the dtype
    u = h[0][0] * cols[None, :] + h[0][1] * rows[:, None] + h[0][2]
    v = h[1][0] * cols[None, :] + h[1][1] * rows[:, None] + h[1][2]
    w = h[2][0] * cols[None, :] + h[2][1] * rows[:, None] + h[2][2]
    return u / w, v / w


def window_sizes(params: TiePointParams, shape: tuple[int, int]) -> tuple[int, int]:
    """LSM window sides (odd) for tie points and principal points of a scan of ``shape``.

    With ``params.scale_windows`` they grow with ``sqrt(longer side / 2000)``: the same
    photo scanned finer has smoother pixels (the film's and lens's blur spans more of
    them), so a window of the same pixel count holds less signal; the square root keeps
    the cost bounded while the window's ground extent, and with it the relief inside,
    shrinks.
    """
    f = max(1.0, math.sqrt(max(shape) / 2000.0)) if params.scale_windows else 1.0

    def odd(v):
        return int(round(v)) // 2 * 2 + 1

    return odd(params.template_px * f), min(odd(params.pp_template_px * f), 101)


def _model_variance(px_left, px_right, cov_m, reference, left: _Side, right: _Side,
                    camera: Camera | None, F: np.ndarray) -> float:
    """:func:`epipolar_variance_component` of the accepted points. With the interior
    orientation and a distortion table the points are first freed of the lens
    distortion (0.1 px at the rim of a 20 um scan), which no fundamental matrix can
    fit and would otherwise count as matching error."""
    cams = _pair_cameras(camera)
    if camera is not None and any(c.has_distortion for c in cams) and len(px_left) >= 8:
        def ideal(side, px):
            cam = cams[0] if side is left else cams[1]
            return side.io.mm_to_px(cam.undistort_mm(side.io.px_to_mm(px)))

        px_left, px_right = ideal(left, px_left), ideal(right, px_right)
        F_ideal, _ = cv2.findFundamentalMat(px_left, px_right, cv2.FM_8POINT)
        if F_ideal is not None and F_ideal.shape == (3, 3):
            F = F_ideal
    return epipolar_variance_component(F, px_left, px_right, cov_m, reference)


def epipolar_variance_component(F: np.ndarray, px_left: np.ndarray, px_right: np.ndarray,
                                cov_matched_px: np.ndarray, reference: np.ndarray,
                                dof: int = 7) -> float:
    """Variance (px^2) of the model error that the matched covariances miss, per pair.

    The Sampson distances ``d`` of the accepted points to a fundamental matrix fitted
    to them are the across-epipolar components of the matching errors (the reference
    observation is exact by definition). With ``g`` the unit normal of the epipolar
    constraint at the matched observation (scaled as in the Sampson distance), the
    predicted ``Var d = g^T (C + s^2 I) g``; ``s^2`` solves
    ``sum d^2 / Var d = n - dof`` (the expected chi-square), and is 0 when the
    matched covariances already predict the residuals (never negative: the stage does
    not shrink the grain model on this evidence). Relief inside the window errs along
    the epipolar lines, which these distances cannot see: that component is
    :func:`relief_variance_component`'s.

    Parameters
    ----------
    F : ndarray, shape (3, 3)
        ``x_r^T F x_l = 0`` fitted to these points.
    px_left, px_right : ndarray, shape (M, 2)
    cov_matched_px : ndarray, shape (M, 2, 2)
        Covariance of each point's matched observation.
    reference : ndarray of int, shape (M,)
        0: the left observation defines the point (the right is matched), 1: the reverse.
    dof : int
        Parameters of the fit (7 for a fundamental matrix).

    Returns
    -------
    float
    """
    n = len(px_left)
    if n <= dof + 5:
        return 0.0
    xl = np.column_stack([px_left, np.ones(n)])
    xr = np.column_stack([px_right, np.ones(n)])
    g_r, g_l = (xl @ F.T)[:, :2], (xr @ F)[:, :2]
    den = (g_l ** 2).sum(1) + (g_r ** 2).sum(1)
    g = np.where(reference[:, None] == 0, g_r, g_l)
    d2 = np.einsum("ij,ij->i", xr, xl @ F.T) ** 2 / np.maximum(den, 1e-300)
    v = np.einsum("ni,nij,nj->n", g, cov_matched_px, g) / den
    u = (g ** 2).sum(1) / den
    target = n - dof

    def excess(s2):
        return float(np.sum(d2 / (v + u * s2))) - target

    if excess(0.0) <= 0:
        return 0.0
    lo, hi = 0.0, float(np.max(d2 / np.maximum(u, 1e-12)))
    for _ in range(60):                          # bisection: excess falls with s2
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def epipolar_directions(F: np.ndarray, px_left: np.ndarray, px_right: np.ndarray,
                        reference: np.ndarray) -> np.ndarray:
    """Unit direction (M, 2) of the epipolar line through each matched observation
    (in the scan of the matched observation; ``reference`` as in
    :func:`epipolar_variance_component`)."""
    xl = np.column_stack([px_left, np.ones(len(px_left))])
    xr = np.column_stack([px_right, np.ones(len(px_right))])
    line = np.where(reference[:, None] == 0, xl @ F.T, xr @ F)[:, :2]
    line = line / np.maximum(np.linalg.norm(line, axis=1, keepdims=True), 1e-300)
    return np.column_stack([-line[:, 1], line[:, 0]])


def relief_variance_component(relief_px: np.ndarray, relief_var_px: np.ndarray,
                              along: np.ndarray) -> float:
    """Variance (px^2) of the model error along the epipolar lines, per pair.

    ``relief_px`` is how far each matched centre moves when the window model is
    freed to second order (:attr:`pipeline.stages.lsm.LSMResult.relief_shift`), and
    ``relief_var_px`` what the noise alone would move it (white noise). Relief bends
    the displacement field along the epipolar lines only (x-parallax), so across
    them the moves are noise: their mean square over the predicted one scales the
    noise prediction (the grain's correlation), and what the moves along the lines
    have beyond that scaled noise is the relief's share. 0 when nothing is left, or
    with fewer than 30 points.
    """
    ok = np.isfinite(relief_px).all(axis=1) & np.isfinite(relief_var_px).all(axis=(1, 2))
    if ok.sum() < 30:
        return 0.0
    d, v, e = relief_px[ok], relief_var_px[ok], along[ok]
    n = np.column_stack([-e[:, 1], e[:, 0]])
    d_e, d_n = (d * e).sum(1), (d * n).sum(1)
    v_e = np.einsum("ni,nij,nj->n", e, v, e)
    v_n = np.einsum("ni,nij,nj->n", n, v, n)
    # Medians of the moves over their predicted variance (a chi-square of one degree
    # of freedom has median 0.455): robust to the few fits that a speck or an edge
    # throws far, and every point counts by its own noise.
    chi2_median = 0.4549
    v_n, v_e = np.maximum(v_n, 1e-300), np.maximum(v_e, 1e-300)
    k = float(np.median(d_n ** 2 / v_n)) / chi2_median
    v_e = k * v_e

    def excess(s2):
        return float(np.median(d_e ** 2 / (v_e + s2))) - chi2_median

    if excess(0.0) <= 0:
        return 0.0
    lo, hi = 0.0, float(np.max(d_e ** 2))
    for _ in range(60):                          # bisection: excess falls with s2
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if excess(mid) > 0 else (lo, mid)
    return 0.5 * (lo + hi)


def sampson_distance_px(F: np.ndarray, px_left: np.ndarray, px_right: np.ndarray) -> np.ndarray:
    """Sampson distance (px) of each match to the epipolar geometry ``x_r^T F x_l = 0``."""
    xl = np.column_stack([px_left, np.ones(len(px_left))])
    xr = np.column_stack([px_right, np.ones(len(px_right))])
    Fx = xl @ F.T
    Ftx = xr @ F
    num = np.einsum("ij,ij->i", xr, Fx)
    den = Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2
    return np.abs(num) / np.sqrt(np.maximum(den, 1e-300))


# ======================================================================= coarse
@dataclass
class _Side:
    scan: Scan
    overview: np.ndarray
    level: int
    io: InteriorOrientation | None
    camera: Camera | None


def _to_full(xy_ov: np.ndarray, level: int) -> np.ndarray:
    return (xy_ov + 0.5) * 2 ** level - 0.5


def _to_overview(xy: np.ndarray, level: int) -> np.ndarray:
    return (xy + 0.5) / 2 ** level - 0.5


def _pyramid_level(overview: np.ndarray, n_down: int) -> np.ndarray:
    """The overview reduced ``n_down`` more octaves by 2 x 2 area averaging, the
    reduction of :meth:`Scan.overview` (pixel centres map alike). A reshape and a
    mean: kornia's Gaussian ``pyrdown`` did the same job 30 times slower on the CPU."""
    img = np.nan_to_num(overview, nan=float(np.nanmean(overview)))
    for _ in range(max(0, n_down)):
        r, c = img.shape[0] // 2, img.shape[1] // 2
        img = img[:2 * r, :2 * c].reshape(r, 2, c, 2).mean(axis=(1, 3))
    return img


@dataclass(frozen=True)
class OverviewFeatures:
    """SIFT keypoints and descriptors of one scan's coarse level (:func:`overview_features`):
    computed once per scan and matched in every pair, overlap try and turn check it is in,
    with the answers of features computed inside each."""

    level: int                   # the pyramid level SIFT ran on
    px: np.ndarray               # (N, 2) keypoints in full-resolution px (col, row)
    descriptors: np.ndarray      # (N, 128) uint8 where SIFT's values are whole numbers (they are), else float32


def overview_features(scan: Scan, io: InteriorOrientation | None = None, camera: Camera | None = None, *,
                      kind: str = "pair", params: TiePointParams = TiePointParams()) -> OverviewFeatures:
    """The SIFT features of one scan that the coarse matching starts from.

    ``kind="pair"``: those of :func:`match_pair`'s coarse step (the overview of
    ``overview_max_px`` reduced to ``sift_max_px``; no interior orientation needed).
    ``kind="format"``: those of :func:`coarse_overlap` (the overview of ``sift_max_px``,
    the photo format only, with ``io`` and ``camera``). Given to those functions
    (``features=``), they give the answers they give computing them.
    """
    if kind == "pair":
        lvl = scan.level_for(params.overview_max_px)
        sift = max(lvl, scan.level_for(params.sift_max_px))
        img = _pyramid_level(scan.overview(lvl, band_rows=OVERVIEW_BAND_ROWS), sift - lvl)
    elif kind == "format":
        sift = scan.level_for(params.sift_max_px)
        img = _pyramid_level(_format_only(scan.overview(sift, band_rows=OVERVIEW_BAND_ROWS), sift, io, camera), 0)
    else:
        raise ValueError(f"unknown kind of features {kind!r} (pair or format)")
    return _detect(img, sift, params)


def _detect(img: np.ndarray, level: int, params: TiePointParams) -> OverviewFeatures:
    """SIFT on one image of pyramid level ``level``."""
    kp, desc = cv2.SIFT_create(nfeatures=params.sift_features).detectAndCompute(to_uint8(img), None)
    px = _to_full(np.array([k.pt for k in kp], dtype=float).reshape(-1, 2), level)
    desc = np.zeros((0, 128), np.float32) if desc is None else desc
    whole = desc.astype(np.uint8)
    return OverviewFeatures(level, px, whole if np.array_equal(whole, desc) else desc)


def _match_features(fl: OverviewFeatures, fr: OverviewFeatures, params) -> tuple[np.ndarray, np.ndarray]:
    """SIFT matches with the ratio test; in full-res pixels. Whole-number descriptors
    (SIFT's are) go through :func:`_knn2_whole`, the same neighbours and ratio test as
    OpenCV's ``BFMatcher(NORM_L2).knnMatch(k=2)`` at a fifth of its CPU; others through OpenCV."""
    if len(fl.px) < 2 or len(fr.px) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2))
    if fl.descriptors.dtype == np.uint8 and fr.descriptors.dtype == np.uint8:
        il, ir = _knn2_whole(fl.descriptors, fr.descriptors, params.sift_ratio)
        return fl.px[il].reshape(-1, 2), fr.px[ir].reshape(-1, 2)
    knn = cv2.BFMatcher(cv2.NORM_L2).knnMatch(fl.descriptors.astype(np.float32),
                                              fr.descriptors.astype(np.float32), k=2)
    good = [m[0] for m in knn if len(m) == 2 and m[0].distance < params.sift_ratio * m[1].distance]
    il = np.array([m.queryIdx for m in good], dtype=int)
    ir = np.array([m.trainIdx for m in good], dtype=int)
    return fl.px[il].reshape(-1, 2), fr.px[ir].reshape(-1, 2)


def _knn2_whole(des_l: np.ndarray, des_r: np.ndarray, ratio: float,
                rows: int = 1024) -> tuple[np.ndarray, np.ndarray]:
    """Each left descriptor's nearest right one where it passes Lowe's ratio test
    (``(left indices, right indices)``, left ascending), for uint8 descriptors: the
    brute-force L2 search of :func:`pipeline.matching.nearest_two_l2`.

    Bit for bit OpenCV's answer, not just close: the search's distances are OpenCV's
    exactly for whole-number descriptors, and the ratio test compares them in double
    as ``m0.distance < ratio * m1.distance`` does. A tie for the nearest fails the test
    in both. (:func:`pipeline.stages.reference._match` applies its own ratio test, in
    float32, to the same search.)"""
    first, dist1, dist2 = nearest_two_l2(des_l, des_r, rows)
    ok = np.flatnonzero(dist1.astype(np.float64) < ratio * dist2.astype(np.float64))
    return ok, first[ok]


def _sift_matches(ov_l, ov_r, lvl_l, lvl_r, sift_l, sift_r, params):
    """SIFT with the ratio test on coarser levels of the two overviews; matches in
    full-res pixels."""
    return _match_features(_detect(_pyramid_level(ov_l, sift_l - lvl_l), sift_l, params),
                           _detect(_pyramid_level(ov_r, sift_r - lvl_r), sift_r, params), params)


def _coarse_geometry(ov_l, ov_r, lvl_l, lvl_r, sift_l, sift_r, params, pair, features=None):
    """Homography and its consistent SIFT matches (full-res px). SIFT runs on the coarse
    pyramid level first (``features``: the two scans' features there, computed once per
    scan, :func:`overview_features`); where that finds fewer than ``min_sift_inliers``
    consistent matches (little texture, small scans) it runs again on the overview itself
    (``ov_l``, ``ov_r``: the overviews, or callables that read them)."""
    levels = [(sift_l, sift_r)] + ([(lvl_l, lvl_r)] if (sift_l, sift_r) != (lvl_l, lvl_r) else [])
    for k, (sl, sr) in enumerate(levels):
        last = k == len(levels) - 1
        if k == 0 and features is not None:
            if (features[0].level, features[1].level) != (sl, sr):
                raise ValueError(f"{pair}: features of levels {features[0].level}, {features[1].level} "
                                 f"given for levels {sl}, {sr}")
            pl, pr = _match_features(features[0], features[1], params)
        else:
            ov_l, ov_r = (ov() if callable(ov) else ov for ov in (ov_l, ov_r))
            pl, pr = _sift_matches(ov_l, ov_r, lvl_l, lvl_r, sl, sr, params)
        if len(pl) < 12:
            if last:
                raise MatchError(f"{pair}: only {len(pl)} coarse SIFT matches; do the scans overlap?")
            continue
        try:
            H, inl = _coarse_consensus(pl, pr, sl, sr, params, pair)
        except MatchError:
            if last:
                raise
            continue
        if inl.sum() >= params.min_sift_inliers or last:
            return H, pl[inl], pr[inl]
    raise AssertionError("unreachable")


def _coarse_consensus(pl, pr, lvl_l, lvl_r, params, pair):
    """MAGSAC fundamental matrix on the SIFT matches, then a homography over its inliers."""
    scale = 2.0 ** max(lvl_l, lvl_r)
    F, mask = cv2.findFundamentalMat(pl, pr, cv2.USAC_MAGSAC, params.coarse_ransac_px * scale,
                                     0.9999, 20000)
    if F is None or mask is None or int(mask.sum()) < 12:
        raise MatchError(f"{pair}: no consistent epipolar geometry among {len(pl)} SIFT matches")
    inl = mask.ravel().astype(bool)
    H, hmask = cv2.findHomography(pl[inl], pr[inl], cv2.USAC_MAGSAC, 8.0 * scale, maxIters=20000,
                                  confidence=0.9999)
    if H is None:
        raise MatchError(f"{pair}: no homography among {int(inl.sum())} SIFT inliers")
    return H, inl


class _Predictor:
    """Position of a source point in the destination: homography plus the median
    residual of the nearest SIFT matches (which carries the relief parallax).

    The median, not a mean: a SIFT match that passed the epipolar test but lies far
    along its epipolar line has a huge residual, and one of them in a neighbourhood
    would otherwise carry a whole group of predictions off."""

    def __init__(self, src, dst, H, k=8):
        self.H = H
        self.src = src
        self.res = dst - _apply_h(H, src)
        self.tree = cKDTree(src)
        self.k = min(k, len(src))

    def __call__(self, p):
        q = _apply_h(self.H, p)
        _, i = self.tree.query(p, k=self.k)
        i = np.atleast_2d(i).reshape(len(p), -1)
        q = q + np.median(self.res[i], axis=1)
        return q, _jacobian_h(self.H, p)


# ======================================================================= windows
_LOCKS: dict[int, threading.Lock] = {}
_LOCKS_LOCK = threading.Lock()


def _scan_lock(scan: Scan) -> threading.Lock:
    """One lock per scan object: the pair's two directions read both scans from two
    threads, and a scan that is not memory-mapped reads through one file handle
    (seek, then read), which two threads must not share at once."""
    with _LOCKS_LOCK:
        return _LOCKS.setdefault(id(scan), threading.Lock())


def _read_windows(scan: Scan, centres: np.ndarray, size: int, tile_px: int) -> np.ndarray:
    """Windows ``(N, size, size)`` centred on integer pixels ``centres`` (N, 2) col,row.

    Points are grouped by tiles of ``tile_px`` so that each part of the scan is read
    (decoded) once per group, whatever the file's layout; NaN outside the scan.
    """
    n = len(centres)
    out = np.full((n, size, size), np.nan, np.float32)
    if n == 0:
        return out
    half = size // 2
    ar = np.arange(size)
    c = centres.astype(np.int64)
    tiles = (c[:, 1] // tile_px) * 1_000_000 + c[:, 0] // tile_px
    for t in np.unique(tiles):
        idx = np.nonzero(tiles == t)[0]
        r0, c0 = c[idx, 1].min() - half, c[idx, 0].min() - half
        r1, c1 = c[idx, 1].max() + half + 1, c[idx, 0].max() + half + 1
        with _scan_lock(scan):
            block = scan.read_window(int(r0), int(c0), int(r1 - r0), int(c1 - c0))
        rows = (c[idx, 1] - half - r0)[:, None, None] + ar[None, :, None]
        cols = (c[idx, 0] - half - c0)[:, None, None] + ar[None, None, :]
        out[idx] = block[rows, cols]
    return out


def _windows_from_array(image: np.ndarray, centres: np.ndarray, size: int) -> np.ndarray:
    """Like :func:`_read_windows` on an in-memory image (the overview)."""
    half = size // 2
    pad = np.pad(image, half + 1, constant_values=np.nan)
    c = centres.astype(np.int64) + half + 1
    out = np.full((len(c), size, size), np.nan, np.float32)
    ok = (c[:, 0] >= half) & (c[:, 1] >= half) & (c[:, 0] < pad.shape[1] - half) & (c[:, 1] < pad.shape[0] - half)
    ar = np.arange(-half, half + 1)
    i = np.nonzero(ok)[0]
    out[i] = pad[(c[i, 1, None] + ar)[:, :, None], (c[i, 0, None] + ar)[:, None, :]]
    return out


def _rectify(windows, centre_local: np.ndarray, A: np.ndarray, half: int):
    """Resample each window at ``centre + A u`` for integer ``u`` in ``[-half, half]^2``.

    Brings the search area into the template's geometry (rotation, scale, shear of
    the prediction) for the NCC search; bilinear is enough there. One batched
    ``kornia.geometry.transform.warp_affine`` (it wants the output-to-input map's
    inverse, hence the 3 x 3 inversion). kornia is imported here, not at the top: its
    import (0.2-0.6 s) is paid only by a process that matches a pair.
    """
    import kornia
    import torch

    n = windows.shape[0]
    out_to_in = np.zeros((n, 3, 3))
    out_to_in[:, :2, :2] = A
    out_to_in[:, :2, 2] = centre_local - A @ np.array([half, half], float)
    out_to_in[:, 2, 2] = 1.0
    M = torch.as_tensor(np.linalg.inv(out_to_in)[:, :2], dtype=torch.float32, device=windows.device)
    side = 2 * half + 1
    return kornia.geometry.transform.warp_affine(windows[:, None], M, (side, side), mode="bilinear",
                                                 padding_mode="border", align_corners=True)[:, 0]


# ======================================================================= one direction
def _inside_area(side: _Side, px: np.ndarray, margin_px: float, params: TiePointParams) -> np.ndarray:
    rows, cols = side.scan.shape
    ok = (px[:, 0] >= margin_px) & (px[:, 0] < cols - 1 - margin_px) & \
         (px[:, 1] >= margin_px) & (px[:, 1] < rows - 1 - margin_px)
    if side.io is not None and side.camera is not None:
        xy = side.io.px_to_mm(px)
        half = 0.5 * np.asarray(side.camera.format_mm, dtype=float) - params.border_mm
        ok &= (np.abs(xy[:, 0]) < half[0]) & (np.abs(xy[:, 1]) < half[1])
    return ok


def _match_direction(src: _Side, dst: _Side, ids, ref_px, predict, params, device):
    """Match the reference points of ``src`` into ``dst``; one row per reference point."""
    n = len(ids)
    reason = np.full(n, "", dtype=object)
    q0, A = predict(ref_px) if n else (np.zeros((0, 2)), np.zeros((0, 2, 2)))
    t_grid, t_pp = window_sizes(params, src.scan.shape)
    acf_radius = max(3, int(round(t_grid / 10)))
    stride = (max(1, params.lsm_stride), max(1, params.check_stride))
    margin = t_grid * 2 + 2 ** dst.level * (params.coarse_radius_px + 2)
    inside = _inside_area(dst, q0, margin, params) if n else np.zeros(0, bool)
    reason[~inside] = "outside"
    q = q0.copy()
    out = {"id": np.asarray(ids, dtype=object), "p": ref_px, "q": q,
           "cov": np.tile(np.eye(2), (n, 1, 1)), "corr": np.zeros(n), "sigma0": np.zeros(n),
           "iterations": np.zeros(n, int), "vif": np.zeros(n), "fb": np.full(n, np.nan),
           "fb_vec": np.full((n, 2), np.nan), "relief": np.full((n, 2), np.nan),
           "relief_var": np.full((n, 2, 2), np.nan), "kernel": np.zeros((2 * acf_radius + 1,) * 2)}
    idx = np.nonzero(inside)[0]
    # -- coarse: NCC on the overviews
    if idx.size:
        q[idx], peak = _coarse_ncc(src, dst, ref_px[idx], q0[idx], A[idx], params, device)
        bad = peak < params.min_coarse_ncc
        reason[idx[bad]] = "coarse"
        idx = idx[~bad]
    kernels = []
    is_pp = np.char.startswith(np.asarray(ids, dtype=str), "pp:") if n else np.zeros(0, bool)
    grid_idx, pp_idx = idx[~is_pp[idx]], idx[is_pp[idx]]
    per_chunk = max(64, int(params.chunk_points * (25.0 / t_grid) ** 2))   # memory
    chunks = [(c, t_grid) for c in np.array_split(grid_idx, max(1, -(-grid_idx.size // per_chunk)))]
    chunks.append((pp_idx, t_pp))
    for chunk, size in chunks:
        if chunk.size == 0:
            continue
        radius = params.fine_radius_px + 2 ** dst.level
        known = np.mean(kernels, axis=0) if size != t_grid and kernels else None
        fr = _refine_two_way(src.scan, dst.scan, ref_px[chunk], q[chunk], A[chunk], radius, size,
                             params, device, known, acf_radius, stride)
        q[chunk] = fr["q"]
        out["cov"][chunk] = fr["cov"]
        out["corr"][chunk] = fr["res"].correlation
        out["sigma0"][chunk] = fr["res"].sigma0
        out["iterations"][chunk] = fr["res"].iterations
        out["vif"][chunk] = fr["res"].shift_inflation
        out["fb"][chunk] = fr["fb"]
        out["fb_vec"][chunk] = fr["fb_vec"]
        out["relief"][chunk] = fr["relief"]
        out["relief_var"][chunk] = fr["relief_var"]
        if size == t_grid:
            kernels.append(fr["res"].acf_kernel)
        reason[chunk[~fr["valid"]]] = "border"
        reason[chunk[fr["valid"] & ~fr["res"].converged]] = "not converged"
    if kernels:
        out["kernel"] = np.mean(kernels, axis=0)
    todo = reason == ""
    sig = np.sqrt(np.linalg.eigvalsh(out["cov"])[:, -1])
    med_s0 = np.median(out["sigma0"][todo]) if todo.any() else 0.0
    checks = [("correlation", out["corr"] < params.min_correlation),
              ("sigma", ~(sig <= params.max_sigma_px)),
              ("ill-conditioned", ~(out["vif"] <= params.max_shift_inflation)),
              ("residual", out["sigma0"] > params.residual_factor * med_s0),
              ("forward-backward", ~(out["fb"] <= params.max_forward_backward_px))]
    for name, fail in checks:
        reason[(reason == "") & fail] = name
    out["q"] = q
    out["reason"] = reason
    return out


def _coarse_ncc(src: _Side, dst: _Side, p, q_pred, A, params, device):
    """Place each prediction by NCC on the overviews; returns full-res q and the peak."""
    from pipeline.stages import lsm

    ks, kd = 2 ** src.level, 2 ** dst.level
    A_ov = A * ks / kd
    t = params.coarse_template_px
    R = params.coarse_radius_px
    p_ov = _to_overview(p, src.level)
    c = np.rint(p_ov)
    delta = p_ov - c
    tmpl = _windows_from_array(src.overview, c, t)
    q_ov = _to_overview(q_pred, dst.level)
    qc = q_ov - np.einsum("nij,nj->ni", A_ov, delta)             # where the template centre lands
    half_s = _footprint_half(A_ov, t // 2 + R) + 3
    wc = np.rint(qc)
    win = _windows_from_array(dst.overview, wc, 2 * half_s + 1)
    bad = ~np.isfinite(tmpl).all(axis=(1, 2)) | ~np.isfinite(win).all(axis=(1, 2))
    win_t = lsm.to_tensor(np.nan_to_num(win), device)
    rect = _rectify(win_t, qc - wc + half_s, A_ov, t // 2 + R)
    shift, peak = lsm.ncc_search(lsm.to_tensor(np.nan_to_num(tmpl), device), rect)
    shift = shift.cpu().numpy().astype(float)
    peak = peak.cpu().numpy().astype(float)
    peak[bad] = -1.0
    q_new_ov = q_ov + np.einsum("nij,nj->ni", A_ov, shift)
    return _to_full(q_new_ov, dst.level), peak


def _footprint_half(A: np.ndarray, half_px: float) -> int:
    """Half side (px) of the square that holds ``A [-half, half]^2`` for every affine of
    the batch: the largest row sum of ``|A|`` times ``half``."""
    if len(A) == 0:
        return int(math.ceil(half_px))
    return int(math.ceil(float(np.abs(A).sum(axis=2).max()) * half_px))


def _sane_affines(A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """A local affine far from a similarity of scale ~1 is a failed fit upstream: it
    must not size the windows of the whole batch. Returns (A with the batch median in
    place of the insane ones, sane flag)."""
    if len(A) == 0:
        return A, np.zeros(0, bool)
    sv = np.linalg.svd(A, compute_uv=False)
    sane = np.isfinite(sv).all(axis=1) & (sv.max(axis=1) < 2.0) & (sv.min(axis=1) > 0.5)
    fallback = np.median(A[sane], axis=0) if sane.any() else np.eye(2)
    return np.where(sane[:, None, None], A, fallback), sane


def _crop(windows: np.ndarray, centre_local: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """``size`` x ``size`` crops of ``windows`` (N, S, S) centred on the integer pixels
    ``centre_local`` (N, 2) col,row; False where a crop would leave its window."""
    n, s, _ = windows.shape
    half = size // 2
    c = centre_local.astype(np.int64)
    ok = (c >= half).all(axis=1) & (c <= s - 1 - half).all(axis=1)
    c = np.where(ok[:, None], c, s // 2)
    ar = np.arange(-half, half + 1)
    rows = (c[:, 1, None] + ar)[:, :, None]
    cols = (c[:, 0, None] + ar)[:, None, :]
    return windows[np.arange(n)[:, None, None], rows, cols], ok


def _refine_two_way(src_scan: Scan, dst_scan: Scan, p, q_pred, A, radius, t, params, device,
                    acf_kernel=None, acf_radius=3, stride=1):
    """Full-resolution NCC and least-squares matching of ``p`` (src) into ``dst``, and the
    two-way check: the matched point matched back into ``src``.

    Each scan is read once per point: the source window is large enough to be the
    backward search window (the template is its centre), and the backward template
    is cut out of the forward search window. The backward fit starts from the
    inverse of the forward one and skips the covariance (only its position is used).
    """
    from pipeline.stages import lsm

    h = t // 2
    A, sane = _sane_affines(A)
    # -- windows: source (template + backward search), destination (forward search)
    c = np.rint(p)
    delta = p - c
    half_b = _footprint_half(np.linalg.inv(A) if len(A) else A, h + 2) + 4
    src_win = _read_windows(src_scan, c, 2 * half_b + 1, params.tile_px)
    tmpl = src_win[:, half_b - h:half_b + h + 1, half_b - h:half_b + h + 1]
    qc = q_pred - np.einsum("nij,nj->ni", A, delta)
    half_f = _footprint_half(A, h + radius + 2) + 4
    wc = np.rint(qc)
    dst_win = _read_windows(dst_scan, wc, 2 * half_f + 1, params.tile_px)
    valid = np.isfinite(tmpl).all(axis=(1, 2)) & np.isfinite(dst_win).all(axis=(1, 2)) & sane
    src_win, dst_win = np.nan_to_num(src_win), np.nan_to_num(dst_win)
    weights = lsm.window_weights(t, params.taper_px)
    # -- forward
    win_t = lsm.to_tensor(dst_win, device)
    tmpl_t = lsm.to_tensor(src_win[:, half_b - h:half_b + h + 1, half_b - h:half_b + h + 1], device)
    local = qc - wc + half_f                                      # template centre, window px
    if radius > 0:
        rect = _rectify(win_t, local, A, h + radius)
        shift, _ = lsm.ncc_search(tmpl_t, rect)
        local = local + np.einsum("nij,nj->ni", A, shift.cpu().numpy().astype(float))
    affine0 = np.concatenate([local[:, :, None], A], axis=2)     # (N, 2, 3)
    res = lsm.lsm_refine(tmpl_t, win_t, affine0, weights, max_iterations=params.max_iterations,
                         tol_px=params.tol_px, acf_kernel=acf_kernel, acf_radius_px=acf_radius,
                         stride=stride[0], give_up=params.give_up)
    q_local = lsm.matched_position(res.theta, delta)
    q = q_local + wc - half_f
    cov = lsm.position_covariance(res.cov_theta, delta)
    # -- backward: template at the matched point's pixel, searched in the source window
    A_f = res.theta[:, [1, 2, 4, 5]].reshape(-1, 2, 2)
    A_back, _ = _sane_affines(np.linalg.inv(np.where(np.abs(np.linalg.det(A_f))[:, None, None] > 1e-3,
                                                     A_f, np.eye(2))))
    cq = np.rint(np.where(np.isfinite(q_local), q_local, half_f))
    delta_b = q_local - cq
    tmpl_b, fits = _crop(dst_win, cq, t)
    # The source position of that pixel: p moved back by the sub-pixel offset of q.
    start = half_b + delta - np.einsum("nij,nj->ni", A_back, delta_b)
    # Only where the forward fit stands: the others are rejected whatever their check says.
    go = np.nonzero(valid & res.converged & fits)[0]
    fb_vec = np.full((len(p), 2), np.nan)
    fb = np.full(len(p), np.inf)
    if go.size:
        back = lsm.lsm_refine(lsm.to_tensor(tmpl_b[go], device), lsm.to_tensor(src_win[go], device),
                              np.concatenate([start[go, :, None], A_back[go]], axis=2), weights,
                              max_iterations=params.max_iterations, tol_px=params.two_way_tol_px,
                              covariance=False, stride=stride[1], give_up=params.give_up)
        fb_vec[go] = lsm.matched_position(back.theta, delta_b[go]) - half_b + c[go] - p[go]
        fb[go] = np.where(back.converged, np.linalg.norm(fb_vec[go], axis=1), np.inf)
    return {"q": q, "cov": cov, "res": res, "valid": valid, "fb": fb, "fb_vec": fb_vec,
            "relief": res.relief_shift, "relief_var": res.relief_shift_var}


# ======================================================================= consensus
def _epipolar(px_left, px_right, ok, params, pair):
    """MAGSAC fundamental matrix of the refined points and everyone's Sampson distance."""
    if ok.sum() < 15:
        raise MatchError(f"{pair}: only {int(ok.sum())} points survived matching")
    F, _ = cv2.findFundamentalMat(px_left[ok], px_right[ok], cv2.USAC_MAGSAC,
                                  params.max_epipolar_px, 0.9999, 20000)
    if F is None or F.shape != (3, 3):
        raise MatchError(f"{pair}: no epipolar geometry fits the refined points")
    return F, sampson_distance_px(F, px_left, px_right)


def _refit_fundamental(px_left, px_right, ok, F0):
    """Least-squares (normalised 8-point) F on the accepted points, for the report."""
    if ok.sum() >= 8:
        F, _ = cv2.findFundamentalMat(px_left[ok], px_right[ok], cv2.FM_8POINT)
        if F is not None and F.shape == (3, 3):
            return F, sampson_distance_px(F, px_left, px_right)
    return F0, sampson_distance_px(F0, px_left, px_right)


# ======================================================================= distribution
def _principal_px(side: _Side, camera: Camera | None) -> np.ndarray:
    if camera is not None and side.io is not None:
        return side.io.mm_to_px(np.asarray(camera.principal_point_mm, dtype=float)[None])[0]
    rows, cols = side.scan.shape
    return np.array([(cols - 1) / 2.0, (rows - 1) / 2.0])


def _overlap_polygon(left: _Side, right: _Side, H: np.ndarray) -> np.ndarray:
    rl, cl = left.scan.shape
    rr, cr = right.scan.shape
    box_l = np.array([[0, 0], [cl - 1, 0], [cl - 1, rl - 1], [0, rl - 1]], np.float32)
    box_r = _apply_h(np.linalg.inv(H), np.array([[0, 0], [cr - 1, 0], [cr - 1, rr - 1], [0, rr - 1]], float))
    area, poly = cv2.intersectConvexConvex(box_l, box_r.astype(np.float32))
    if poly is None or area <= 0:
        return box_l.astype(float)
    return poly.reshape(-1, 2).astype(float)


def _distribution(px_left, left: _Side, right: _Side, H, camera):
    """Counts in the 3 x 3 cells of the overlap's bounding box (left scan) and in the
    six von Gruber regions (near both principal points and above and below them)."""
    poly = _overlap_polygon(left, right, H)
    lo, hi = poly.min(0), poly.max(0)
    rel = (px_left - lo) / np.maximum(hi - lo, 1e-9)
    ij = np.clip(np.floor(rel * 3), 0, 2).astype(int)
    cells = np.zeros(9, int)
    np.add.at(cells, ij[:, 1] * 3 + ij[:, 0], 1)
    cam_l, cam_r = _pair_cameras(camera)
    pp_l = _principal_px(left, cam_l)
    pp_r = _apply_h(np.linalg.inv(H), _principal_px(right, cam_r)[None])[0]
    base = pp_r - pp_l
    base /= max(np.linalg.norm(base), 1e-9)
    perp = np.array([-base[1], base[0]])
    size = min(left.scan.shape)
    d, radius = 0.3 * size, 0.12 * size
    gruber = []
    for centre in (pp_l, pp_r):
        for k in (-1, 0, 1):
            c = centre + k * d * perp
            gruber.append(int(np.count_nonzero(np.linalg.norm(px_left - c, axis=1) < radius)))
    return cells, gruber


# ======================================================================= debug
def _write_debug(folder: Path, pm: PairMatches, ov_l, ov_r, lvl_l, lvl_r, ids_l, ref_l, ids_r, ref_r):
    from pipeline import debug

    stem = f"{Path(pm.left).stem}-{Path(pm.right).stem}"
    sig = pm.sigma_px
    hi = float(np.percentile(sig, 98)) if len(sig) else 0.1
    colours = debug.colour_map(sig, 0.0, hi)
    # The left overview's stretch to uint8 (two percentiles of the whole overview) once,
    # for its matches picture and the coverage picture both.
    bgr_l = debug.to_bgr(ov_l)
    for name, bgr, lvl, px in (("left", bgr_l.copy(), lvl_l, pm.px_left),
                               ("right", debug.to_bgr(ov_r), lvl_r, pm.px_right)):
        img = bgr
        debug.draw_markers(img, _to_overview(px, lvl), "dot", 2.5, colours)
        debug.draw_legend(img, [(f"{pm.left} / {pm.right}: {len(pm)} tie points, {name} scan", debug.COLOURS["text"]),
                                (f"colour: matched sigma 0 (dark) .. {hi:.3f} px (yellow)", debug.COLOURS["text"])])
        debug.save_png(folder / f"{stem}-matches-{name}.png", img)
    # Grid coverage: reference cells of the left photo, accepted or not.
    img = bgr_l
    accepted = set(pm.point_id.tolist())
    ok = np.array([str(pid) in accepted for pid in ids_l], dtype=bool)
    xy = _to_overview(np.asarray(ref_l, dtype=float).reshape(-1, 2), lvl_l)
    debug.draw_markers(img, xy, np.where(ok, "square", "cross"), 3,
                       np.where(ok[:, None], debug.COLOURS["ok"], debug.COLOURS["bad"]))
    debug.draw_legend(img, [(f"{pm.left}: reference grid, green accepted, red rejected", debug.COLOURS["text"]),
                            (f"3x3 cells: {list(pm.cell_counts)}", debug.COLOURS["text"]),
                            (f"von Gruber regions: {list(pm.gruber_counts)}", debug.COLOURS["text"])])
    debug.save_png(folder / f"{stem}-coverage.png", img)
    debug.save_png(folder / f"{stem}-sigma-histogram.png", _histogram(sig, hi))


def _histogram(values: np.ndarray, hi: float, bins: int = 40) -> np.ndarray:
    from pipeline import debug

    h, w = 300, 520
    img = np.full((h, w, 3), 255, np.uint8)
    counts, edges = np.histogram(values, bins=bins, range=(0.0, max(hi, 1e-6)))
    top = max(counts.max(), 1) if counts.size else 1
    bw = (w - 40) / bins
    for i, cnt in enumerate(counts):
        x0 = int(20 + i * bw)
        y0 = int(h - 30 - (h - 70) * cnt / top)
        cv2.rectangle(img, (x0, y0), (int(x0 + bw - 1), h - 30), (160, 110, 40), -1)
    debug.draw_text(img, (20, h - 10), f"0 px  ..  {hi:.3f} px  (matched sigma, larger axis)")
    debug.draw_text(img, (20, 20), f"n = {len(values)}, median {np.median(values) if len(values) else float('nan'):.4f} px")
    return img
