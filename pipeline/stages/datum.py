"""Ground control selection and the datum of the ground adjustment (stage 5).

Radial directions fix the shape of a strip, never its position, azimuth or scale:
those four come from the datum. Which datum a run gets depends on the control
that is present in the strip (measured in it and given with ``X, Y``):

* two or more control points (``kind='control'``): the ground system of
  ``control.csv``, by a similarity (sequential method) or by weighted coordinate
  observations (network); check points are compared;
* fewer (``kind='local'``): a local datum, the same for both methods:

  - the first photo's nadir point at the origin, the second photo's nadir point
    on the ``+X`` axis;
  - scale: the distance between them ``B = H * b' / f`` metres when the mean
    flying height over the terrain ``H`` is given (``b'`` the mean image base of
    the first pair in its two photos, ``f`` the focal length), else ``B = 1``
    (unit base);
  - with exactly one control point, the whole strip shifted so that that point
    lands on its given ``X, Y`` (position fixed; azimuth and scale as above).

  Standard errors in a local datum are those of the free network: relative to
  the strip as a whole (inner constraints over all its points, an
  S-transformation, :func:`free_network_blocks`), the part of each error that no
  2D similarity can remove, so that they predict the differences from other
  coordinates after a similarity transformation onto them. Check points are not
  compared (their given coordinates are in another system); the run's status is
  ``relative``.

Control given with heights only (no ``X, Y``) cannot be expressed in
:class:`~pipeline.types.ControlPoint`; such points level the tilts in stage 3
(``parallax.orient_strip``) and have no role here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.stages.radial import TriangulationError
from pipeline.types import ControlPoint

__all__ = ["ControlSelection", "Datum", "select_control", "require_control", "choose_datum",
           "anchor_shift", "similarity_basis", "free_network_blocks", "vertical_blocks"]


@dataclass(frozen=True)
class ControlSelection:
    """The control and check points present in a strip (or network)."""

    used: tuple[ControlPoint, ...]       # role 'control', in the strip
    check: tuple[ControlPoint, ...]      # role 'check', in the strip
    missing: tuple[str, ...]             # ids of control.csv not in the strip


@dataclass(frozen=True)
class Datum:
    """How the ground adjustment is fixed (see the module docstring).

    ``base`` is the distance of the first two nadir points in output units
    (metres or the unit base) for a local datum, NaN for ``kind='control'``;
    ``anchor`` the id of the one control point the local datum is shifted onto.
    """

    kind: str                            # 'control' | 'local'
    text: str                            # for report.json ``adjustment.datum``
    base: float = float("nan")
    anchor: ControlPoint | None = None

    @property
    def relative(self) -> bool:
        return self.kind != "control"


def select_control(point_ids, control: list[ControlPoint]) -> ControlSelection:
    """The control and check points of ``control`` that are among ``point_ids``.

    Raises
    ------
    TriangulationError
        Duplicate ids, a bad role, non-finite coordinates.
    """
    ids = [c.id for c in control]
    dup = sorted({i for i in ids if ids.count(i) > 1})
    if dup:
        raise TriangulationError(f"control list: duplicate ids {dup}")
    for c in control:
        if c.role not in ("control", "check"):
            raise TriangulationError(f"control point {c.id!r}: role must be 'control' or 'check', got {c.role!r}")
        if not (np.isfinite(c.X_m) and np.isfinite(c.Y_m)):
            raise TriangulationError(f"control point {c.id!r}: non-finite ground coordinates")
    present = set(point_ids)
    return ControlSelection(tuple(c for c in control if c.role == "control" and c.id in present),
                            tuple(c for c in control if c.role == "check" and c.id in present),
                            tuple(str(c.id) for c in control if c.id not in present))


def require_control(sel: ControlSelection) -> None:
    """Raise unless ``sel`` holds at least two distinct control points (a ground datum)."""
    used = sel.used
    if len(used) < 2:
        raise TriangulationError(
            f"fewer than two ground control points in the strip ({len(used)}: "
            f"{[str(c.id) for c in used]}); missing from the strip: {list(sel.missing)}; "
            "at least two are needed for a ground datum")
    XY = np.array([[c.X_m, c.Y_m] for c in used])
    d = np.hypot(*(XY[:, None, :] - XY[None, :, :]).transpose(2, 0, 1))
    span = d.max()
    close = [(str(used[i].id), str(used[j].id)) for i, j in zip(*np.triu_indices(len(used), 1))
             if d[i, j] <= 1e-6 * max(span, 1.0)]
    if close:
        raise TriangulationError(f"coincident ground control points: {close}")


def choose_datum(sel: ControlSelection, images: tuple[str, ...], image_base_mm: float,
                 focal_mm: float, flying_height_m: float | None = None) -> Datum:
    """The datum for the control in ``sel`` (see the module docstring).

    Parameters
    ----------
    sel : ControlSelection
    images : tuple of str
        The strip's images (the first two name the local datum's axis).
    image_base_mm : float
        Mean image base ``b'`` of the first pair (its two photos), mm.
    focal_mm : float
    flying_height_m : float, optional
        Mean flying height over the terrain, m (sets the local datum's scale).
    """
    if len(sel.used) >= 2:
        require_control(sel)
        return Datum("control", f"ground control ({len(sel.used)} points)")
    if flying_height_m is not None and not (np.isfinite(flying_height_m) and flying_height_m > 0):
        raise TriangulationError(f"flying height must be a positive number of metres, got {flying_height_m}")
    n0, n1 = images[0], images[1]
    parts = [f"local: nadir point of {n0} at the origin, nadir point of {n1} on +X"]
    if flying_height_m is not None:
        base = float(flying_height_m) * image_base_mm / focal_mm
        parts.append(f"scale from the flying height {flying_height_m:g} m over the terrain "
                     f"(first base {base:.3f} m, taken as exact)")
    else:
        base = 1.0
        parts.append("unit base (no flying height given: coordinates in units of the first base)")
    anchor = sel.used[0] if sel.used else None
    if anchor is not None:
        parts.append(f"shifted so that control point {anchor.id} is at its given X, Y "
                     "(position fixed; azimuth and scale not)")
    parts.append("standard errors of the free network (relative to the strip as a whole: inner "
                 "constraints on all points); check points not compared")
    return Datum("local", "; ".join(parts), base, anchor)


def anchor_shift(datum: Datum, point_id, XY: np.ndarray) -> np.ndarray:
    """The translation ``(2,)`` that puts the datum's one control point on its given
    ``X, Y`` (zero without one, or when that point was not triangulated)."""
    if datum.anchor is None:
        return np.zeros(2)
    where = np.flatnonzero(np.asarray(point_id).astype(str) == datum.anchor.id)
    if not len(where):
        return np.zeros(2)
    return np.array([datum.anchor.X_m, datum.anchor.Y_m]) - XY[where[0]]


def similarity_basis(xy: np.ndarray) -> np.ndarray:
    """``G`` (2P, 4): the change of every point ``(P, 2)`` under an infinitesimal
    shift in X, in Y, rotation and scale about the centroid (rows x0, y0, x1, ...)."""
    d = np.asarray(xy, float) - np.mean(xy, axis=0)
    G = np.zeros((2 * len(d), 4))
    G[0::2, 0] = 1.0
    G[1::2, 1] = 1.0
    G[0::2, 2], G[1::2, 2] = -d[:, 1], d[:, 0]
    G[0::2, 3], G[1::2, 3] = d[:, 0], d[:, 1]
    return G


def free_network_blocks(xy: np.ndarray, cov: np.ndarray, CG: np.ndarray) -> np.ndarray:
    """The 2 x 2 covariance blocks of the points in the inner-constraint datum.

    An S-transformation ``C' = S C S^T``, ``S = I - G (G^T G)^-1 G^T`` with ``G`` from
    :func:`similarity_basis`: the part of each point's error that no 2D similarity
    of the whole set of points can remove (the error of the shape of the strip),
    what a comparison with other coordinates after a similarity sees. ``cov`` are
    the blocks ``(P, 2, 2)`` of ``C`` in any minimal datum, ``CG`` the product
    ``C G`` (2P, 4) there.
    """
    G = similarity_basis(xy)
    M = np.linalg.inv(G.T @ G)
    GM = (G @ M).reshape(-1, 2, 4)
    Gi, CGi = G.reshape(-1, 2, 4), np.asarray(CG).reshape(-1, 2, 4)
    core = M @ (G.T @ CG) @ M                     # (4, 4)
    out = (cov - np.einsum("nik,njk->nij", GM, CGi) - np.einsum("nik,njk->nij", CGi, GM)
           + np.einsum("nik,kl,njl->nij", Gi, core, Gi))
    return 0.5 * (out + out.transpose(0, 2, 1))


def vertical_blocks(xy: np.ndarray, dz: np.ndarray, vertical_cov_rad2: np.ndarray) -> np.ndarray:
    """The free-network covariance blocks ``(P, 2, 2)`` that an error of the vertical
    common to all photos gives (levelling on the terrain's plane, no height control).

    Rectified to a vertical off by the small rotation ``e = (about X, about Y)``, the
    radial triangulation maps the terrain by an oblique projection: a point at
    height ``dz`` (about the points' mean, in the units of ``xy``) moves by
    ``dz * (e_Y, -e_X)``. Its covariance ``D cov(e) D^T`` is S-transformed like the
    rest (:func:`free_network_blocks`): the part that a similarity absorbs goes.
    """
    dz = np.asarray(dz, float)
    J0 = np.array([[0.0, 1.0], [-1.0, 0.0]])
    D = (dz[:, None, None] * J0).reshape(-1, 2)                # (2P, 2)
    V = np.asarray(vertical_cov_rad2, float)
    blocks = dz[:, None, None] ** 2 * (J0 @ V @ J0.T)
    CG = D @ (V @ (D.T @ similarity_basis(xy)))
    return free_network_blocks(xy, blocks, CG)
