"""Stage 1: fiducial marks and the interior orientation of one scan.

Three steps, each a function:

1. :func:`detect_fiducials` finds every mark of the certificate in a scan.
   *Coarse*, on an overview (:meth:`Scan.overview`): candidates by normalised
   correlation with a template built from the shape hint, at the scales the scan
   can have (the resolution is unknown: the certificate's mark pattern must fit
   inside the scan, and is assumed to span at least half of it); then the marks
   are identified by a consensus of their geometry with the certificate (every
   pair of candidates against every pair of marks proposes a similarity, the one
   that brings most marks onto candidates wins), not by the best score. The same
   consensus under the seven other turns and mirrorings of the pattern tells a
   scan that is turned by 90 degrees or mirrored.
   *Fine*, at full resolution in small windows (:meth:`Scan.read_window` only):
   integer position by correlation, then the sub-pixel centre by point symmetry
   (cross, dot, ring, circle with cross) or a least-squares template fit (notch,
   template image), see :mod:`pipeline.stages.marks`.
   Both run in a search plan (:mod:`.plan`: ``PLAN``, ``PLAN_HINTED``, ``SearchStep``):
   without a hint the frame search (:mod:`.frame`) first, then the global search at the
   scale and places of its marks (it identifies their design), then the global search
   above everywhere; the plan stops at the first search the verdict accepts.
2. :func:`fit_interior_orientation` fits pixels to photo millimetres
   (similarity, affine or projective), excludes a mark that disagrees with the
   others, and refuses a fit that is not credible.
3. :func:`interior_orientation` does both for the batch and draws the debug image.

The modules: :mod:`.plan` (the search plan and the verdict step), :mod:`.search` (the
global search), :mod:`.coarse` (candidates and consensus on an overview), :mod:`.fine`
(full-resolution centres), :mod:`.notches` (notches in the frame's edge), :mod:`.designs`
(the mark designs as a table), :mod:`.params` (the settings), :mod:`.verdict` (the
verdict's rules; nothing raises while the marks are searched, the entry points raise the
refusal once), :mod:`.fit`, :mod:`.lookalike`, :mod:`.tags`, :mod:`.debug`, and the frame
search's :mod:`.frame`, :mod:`.faint`, :mod:`.pinhole`.

Conventions: pixels ``(col, row)`` with the top-left pixel centre at ``(0, 0)``;
photo mm ``x`` right, ``y`` up (so ``y`` runs against ``row``). Residuals are
*fitted minus certificate*, in photo micrometres ``(x, y)``. The scan's rotation
``rotation_deg`` is the angle ``theta`` of ``mm -> px = c + diag(1, -1) R(theta) D / pixel``
with ``R(theta)`` counter-clockwise in the photo frame (``D`` the film's
deformation, upper triangular).
"""

from __future__ import annotations

from pathlib import Path

from pipeline.camera import Camera
from pipeline.scan import Scan
from pipeline.types import FiducialMark, InteriorOrientation

from . import faint, frame, pinhole  # noqa: F401  (the designs of their own, for the tests)
from . import turn as _turn   # 18h: turned scans
from .coarse import CoarseSolution
from .debug import _debug_overview, _draw_debug
from .fit import fit_interior_orientation
from .plan import _detect_in_plan, _run_plan
from .tags import file_pixel_size_um
from .errors import FiducialError
from .verdict import check_plausibility, refuse

__all__ = ["FiducialError", "interior_orientation", "detect_fiducials",
           "fit_interior_orientation", "check_plausibility", "file_pixel_size_um", "CoarseSolution"]


# ------------------------------------------------------------------ public API
def interior_orientation(scan: Scan, camera: Camera, model: str = "affine",
                         debug_dir: Path | None = None) -> InteriorOrientation:
    """Find the fiducial marks of ``scan`` and fit its interior orientation.

    Parameters
    ----------
    scan : Scan
        An opened scan (:func:`pipeline.scan.open_scan`).
    camera : Camera
        The calibration certificate.
    model : {'affine', 'similarity', 'projective'}
        The pixel to mm transformation (affine by default; fewer marks than the
        model needs fall back to the next simpler model, with a warning).
    debug_dir : Path, optional
        When given, ``<scan stem>_fiducials.png`` is written there: the overview
        with every mark, its id and status, and a chip of each mark with the
        fitted centre and the residual vector drawn to scale.

    Returns
    -------
    InteriorOrientation

    Raises
    ------
    FiducialError
        Naming the scan, when the marks cannot be found or identified, the scan is
        turned or mirrored, or the fit is not credible.
    """
    marks, ctx, io, error = _run_plan(scan, camera, model)
    if io is None:
        if debug_dir is not None:
            ctx = ctx if "overview" in ctx else {"overview": _debug_overview(scan)}
            _draw_debug(Path(debug_dir), scan, camera, marks, None, ctx, verdict=("failed", [error.reason]))
        refuse(error)
    io = _turn.orient(scan, camera, io, ctx)   # 18h hook: the turn (marks, data strip), or nominal said so
    if debug_dir is not None:
        _draw_debug(Path(debug_dir), scan, camera, list(io.marks), io, ctx,
                    verdict=(io.status, list(io.doubts)))
    return io


def detect_fiducials(scan: Scan, camera: Camera, debug_dir: Path | None = None) -> list[FiducialMark]:
    """Find and identify every fiducial mark of the certificate in ``scan``.

    Parameters
    ----------
    scan : Scan
    camera : Camera
    debug_dir : Path, optional
        When given, the debug image (without the fit) is written there.

    Returns
    -------
    list of FiducialMark
        One per certificate mark, in the certificate's order, with status
        ``'ok'`` (found) or ``'missing'`` (with the reason); full-resolution pixels.

    Raises
    ------
    FiducialError
        When no consistent set of marks is found, or the scan is turned by 90
        degrees or mirrored against the certificate.
    """
    marks, ctx = _detect_in_plan(scan, camera)
    if debug_dir is not None:
        _draw_debug(Path(debug_dir), scan, camera, marks, None, ctx)
    return marks
