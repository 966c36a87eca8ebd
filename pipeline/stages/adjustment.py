"""The entry point of stage 5: the radial triangulation of one strip.

:func:`triangulate` runs the sequential method (:mod:`pipeline.stages.strip`:
pair models, strip formation, ground datum) and, for ``method='network'``
(default), the simultaneous direction-network adjustment
(:mod:`pipeline.stages.network`) started from it, in the same datum
(:mod:`pipeline.stages.datum`). :func:`draw_debug` writes the strip's debug image.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np

from pipeline.stages.datum import Datum, choose_datum, select_control, vertical_blocks
from pipeline.stages.network import adjust_network
from pipeline.stages.radial import TriangulationError
from pipeline.stages.strip import sequential
from pipeline.types import (DEFAULT_CONTROL_SIGMA_M, NADIR_PREFIX, Adjustment, ControlPoint,
                            StripOrientation, VerticalPhotoCoordinates)

__all__ = ["triangulate", "triangulate_block", "draw_debug", "in_reference_frame"]

_GROUND_MODEL = {"off": "similarity", "auto": "auto", "on": "polynomial2"}


def triangulate(vertical: VerticalPhotoCoordinates, control: list[ControlPoint],
                method: str = "network", polynomial: str = "off",
                control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
                covariance: str = "auto", debug_dir: Path | None = None,
                flying_height_m: float | None = None,
                levelling: StripOrientation | None = None) -> Adjustment:
    """The radial triangulation of one strip: the batch orchestrator's entry point.

    Parameters
    ----------
    vertical : VerticalPhotoCoordinates
        Stage 4 output (mm, covariances mm^2, ``nadir:<image>`` rows).
    control : list of ControlPoint
        Control and check points, ground metres. Two or more control points in the
        strip give the ground datum; fewer a local datum (``Adjustment.relative``,
        see :mod:`pipeline.stages.datum`).
    method : {'network', 'sequential'}
    polynomial : {'off', 'auto', 'on'}
        The sequential method's second-degree conformal strip correction: never
        ('off', default), where significant ('auto'), or always ('on', needs >= 4
        control points).
    control_sigma_m : float
        Standard error of one control coordinate, m.
    covariance : {'auto', 'exact', 'approximate'}
        Propagation mode of the sequential method (see
        :func:`pipeline.stages.strip.form_strip`).
    debug_dir : Path, optional
        Where to write ``strip_debug.png`` (see :func:`draw_debug`).
    flying_height_m : float, optional
        Mean flying height over the terrain, m: the scale of a local datum.
    levelling : StripOrientation, optional
        Stage 3's strip (its heights and the uncertainty of its vertical): in a local
        datum on a strip levelled on the terrain's plane, the standard errors include
        the effect of that vertical's error (:func:`pipeline.stages.datum.vertical_blocks`).

    Returns
    -------
    Adjustment
        ``extra`` holds ``sequential_check_rmse_m`` and ``sequential_sigma0`` (for
        the report) besides the method's own figures; ``datum`` names the datum.

    Raises
    ------
    TriangulationError
        For every bad input (coincident control, missing nadir transfers,
        disconnected strips, a polynomial without the control for it), naming the
        problem.
    """
    if method not in ("network", "sequential"):
        raise TriangulationError(f"triangulate: unknown method {method!r}; use 'network' or 'sequential'")
    gm = _GROUND_MODEL.get(polynomial)
    if gm is None:
        raise TriangulationError(f"triangulate: polynomial must be 'off', 'auto' or 'on', got {polynomial!r}")
    seq, datum = sequential(vertical, control, gm, control_sigma_m, covariance, flying_height_m)
    seq = _with_vertical_error(_with_sequential_figures(seq, seq), datum, levelling)
    if method == "sequential":
        if debug_dir is not None:
            draw_debug(seq, None, Path(debug_dir))
        return seq
    net = adjust_network(vertical, control, initial=seq, datum=datum, control_sigma_m=control_sigma_m)
    net = _with_vertical_error(_with_sequential_figures(net, seq), datum, levelling)
    if debug_dir is not None:
        draw_debug(seq, net, Path(debug_dir))
    return net


def triangulate_block(vertical: VerticalPhotoCoordinates, control: list[ControlPoint],
                      levelling: StripOrientation, control_sigma_m: float = DEFAULT_CONTROL_SIGMA_M,
                      debug_dir: Path | None = None, flying_height_m: float | None = None) -> Adjustment:
    """The radial triangulation of a block: the direction network of all its photos.

    The sequential method chains the pairs of one strip; a block has no single
    chain, so the network's initial values come from stage 3's bundle of the whole
    block (``levelling``: its projection centres are the nadir points' plan
    positions, its points the tie points'), carried into the datum by a 2D
    similarity (onto the control points in a control datum; onto the local datum's
    first two nadir points otherwise). The datum, the local datum's scale and the
    error of the vertical are those of a strip (:func:`triangulate`).

    Parameters
    ----------
    vertical : VerticalPhotoCoordinates
        Stage 4 output of the whole block (nadir rows transferred along the strips).
    control : list of ControlPoint
    levelling : StripOrientation
        Stage 3's :func:`pipeline.stages.parallax.orient_block`.
    control_sigma_m, debug_dir, flying_height_m
        As for :func:`triangulate`.

    Returns
    -------
    Adjustment
        ``method='network'``; ``extra['initial_values']`` says where they came from.

    Raises
    ------
    TriangulationError
        As :func:`pipeline.stages.network.adjust_network`.
    """
    images = tuple(vertical.images)
    sel = select_control(vertical.point_id, control)
    datum = choose_datum(sel, images, _first_image_base_mm(vertical), vertical.focal_mm, flying_height_m)
    initial = _initial_from_bundle(levelling, images, datum, sel)
    net = adjust_network(vertical, control, initial=initial, datum=datum, control_sigma_m=control_sigma_m)
    extra = dict(net.extra)
    extra["initial_values"] = f"stage 3's bundle of the block ({levelling.levelling} levelling)"
    net = _with_vertical_error(replace(net, extra=extra), datum, levelling)
    if debug_dir is not None:
        draw_debug(net, None, Path(debug_dir))
    return net


def _first_image_base_mm(vertical: VerticalPhotoCoordinates) -> float:
    """The mean image base of the first pair: its nadir points transferred into each other."""
    pid, img = np.asarray(vertical.point_id).astype(str), vertical.image_index
    r = [np.hypot(*vertical.xy_mm[(pid == NADIR_PREFIX + vertical.images[a]) & (img == b)][0])
         for a, b in ((1, 0), (0, 1))
         if np.any((pid == NADIR_PREFIX + vertical.images[a]) & (img == b))]
    if not r:
        raise TriangulationError(f"no nadir transfer between {vertical.images[0]} and {vertical.images[1]}")
    return float(np.mean(r))


def _similarity_2d(src: np.ndarray, dst: np.ndarray):
    """``dst ~ a src + t`` with ``a`` complex (scale and rotation), least squares."""
    zs, zd = src[:, 0] + 1j * src[:, 1], dst[:, 0] + 1j * dst[:, 1]
    ms, md = zs.mean(), zd.mean()
    a = np.vdot(zs - ms, zd - md) / np.vdot(zs - ms, zs - ms)
    return lambda xy: (lambda z: np.column_stack([z.real, z.imag]))(a * (xy[:, 0] + 1j * xy[:, 1] - ms) + md)


def _initial_from_bundle(so: StripOrientation, images, datum: Datum, sel) -> Adjustment:
    """Stations and points of stage 3's model, in the datum of the network."""
    st = np.asarray(so.centers, float)[:, :2]
    pid = np.asarray(so.point_id).astype(str)
    pts = np.asarray(so.points_XYZ, float)[:, :2]
    if datum.relative:
        src = st[:2]
        dst = np.array([[0.0, 0.0], [datum.base, 0.0]])
    else:
        where = {p: i for i, p in enumerate(pid)}
        have = [c for c in sel.used if c.id in where]
        if len(have) < 2:
            raise TriangulationError(f"only {len(have)} control points are in stage 3's block model")
        src = pts[[where[c.id] for c in have]]
        dst = np.array([[c.X_m, c.Y_m] for c in have])
    to = _similarity_2d(src, dst)
    n = len(pid)
    return Adjustment(method="bundle", point_id=pid, kind=np.full(n, "tie"), XY_m=to(pts),
                      cov_XY_m2=np.zeros((n, 2, 2)), n_photos=np.zeros(n, int), sigma0=float("nan"),
                      redundancy=0, control_id=np.zeros(0, str), control_residual_m=np.zeros((0, 2)),
                      check_id=np.zeros(0, str), check_difference_m=np.zeros((0, 2)),
                      stations_XY_m=to(st), datum=datum.text, relative=datum.relative)


def in_reference_frame(adj: Adjustment, origin_m, auto) -> Adjustment:
    """An adjustment made with automatic control (a modern reference,
    :class:`pipeline.stages.reference.AutoControl`) in a frame shifted by
    ``origin_m``, back in the reference's CRS: the origin added to every point and
    station, the automatic control points of ``kind`` ``'auto-control'``, the datum
    naming the reference (its CRS, the number of points, the hand control)."""
    o = np.asarray(origin_m, float).reshape(1, 2)
    ids = {c.id for c in auto.points}
    kind = np.array(["auto-control" if p in ids else k for p, k in zip(np.asarray(adj.point_id).astype(str),
                                                                        np.asarray(adj.kind).astype(str))],
                    dtype=object)
    n_auto = int(sum(k == "auto-control" for k in kind))
    n_hand = int(len(adj.control_id)) - n_auto
    text = (f"reference {auto.crs}: {n_auto} automatic control points from {auto.source}"
            + (f" and {n_hand} control points of control.csv" if n_hand > 0 else "")
            + " (each with its own standard error)")
    extra = dict(adj.extra)
    extra["reference_origin_m"] = o.ravel().tolist()
    return replace(adj, XY_m=np.asarray(adj.XY_m, float) + o, stations_XY_m=np.asarray(adj.stations_XY_m, float) + o,
                   kind=kind, datum=text, extra=extra)


def _with_vertical_error(adj: Adjustment, datum: Datum, levelling: StripOrientation | None) -> Adjustment:
    """Add the effect of the common error of the vertical to a local datum's
    standard errors (the points' heights from stage 3, in units of the first base)."""
    if not datum.relative or levelling is None or not np.any(levelling.vertical_cov_rad2):
        return adj
    height = dict(zip(np.asarray(levelling.point_id).astype(str), np.asarray(levelling.points_XYZ)[:, 2]))
    z = np.array([height.get(p, np.nan) for p in adj.point_id], float)
    have = np.isfinite(z)
    if not have.any():
        return adj
    dz = np.where(have, z - z[have].mean(), 0.0) * datum.base
    cov = adj.cov_XY_m2 + vertical_blocks(adj.XY_m, dz, levelling.vertical_cov_rad2)
    s = np.sqrt(np.diag(levelling.vertical_cov_rad2))
    note = (f"standard errors include the uncertainty of the vertical ({s[0]:.3g}, {s[1]:.3g} rad, "
            f"levelling on the terrain's plane) through the heights of {int(have.sum())} points")
    return replace(adj, cov_XY_m2=cov, notes=adj.notes + (note,))


def _with_sequential_figures(adj: Adjustment, seq: Adjustment) -> Adjustment:
    extra = dict(adj.extra)
    extra.update({"sequential_check_rmse_m": seq.extra["check_rmse_m"],
                  "sequential_sigma0": seq.sigma0})
    return replace(adj, extra=extra)


def draw_debug(seq: Adjustment, net: Adjustment | None, debug_dir: Path,
               width_px: int = 1600) -> Path:
    """Write ``strip_debug.png``: the points on the ground with the displacement from
    the sequential to the final solution (exaggerated, factor in the legend), the
    rays of flagged directions, control and check points; returns its path."""
    import cv2

    from pipeline import debug as dbg

    final = net if net is not None else seq
    xy = np.asarray(final.XY_m, float)
    st = np.asarray(final.stations_XY_m, float)
    allxy = np.vstack([xy, st])
    lo, hi = allxy.min(0), allxy.max(0)
    margin, legend_h = 60, 130
    s = (width_px - 2 * margin) / max(hi[0] - lo[0], 1e-9)
    height = int(min(max((hi[1] - lo[1]) * s + 2 * margin + legend_h, 400), 3 * width_px))
    s = min(s, (height - 2 * margin - legend_h) / max(hi[1] - lo[1], 1e-9))
    img = np.full((height, width_px, 3), 250, np.uint8)

    def px(p):
        p = np.atleast_2d(p)
        return np.column_stack([margin + (p[:, 0] - lo[0]) * s, height - margin - (p[:, 1] - lo[1]) * s])

    lines = [(f"{final.method}: {len(xy)} points, sigma0 {final.sigma0:.3f}, redundancy {final.redundancy}",
              dbg.COLOURS["text"])]
    P = px(xy)
    dbg.draw_markers(img, P, "dot", 1.2, dbg.COLOURS["tie"])
    if net is not None:
        pos = {p: i for i, p in enumerate(seq.point_id)}
        both = [(i, pos[p]) for i, p in enumerate(net.point_id) if p in pos]
        if both:
            a, b = np.array(both).T
            d = net.XY_m[a] - seq.XY_m[b]
            k = dbg.exaggeration_for(np.hypot(*d.T), 25.0, s)
            for p, v in zip(P[a], d):
                q = p + v * [1, -1] * k * s
                if np.hypot(*(q - p)) >= 1.0:
                    cv2.arrowedLine(img, tuple(np.round(p).astype(int)), tuple(np.round(q).astype(int)),
                                    dbg.COLOURS["vector"], 1, cv2.LINE_AA, 0, 0.25)
            lines.append((f"network minus sequential, x{k:g} (RMS {np.sqrt((d ** 2).sum(1).mean()):.3f} m)",
                          dbg.COLOURS["vector"]))
        bl = net.extra.get("blunders", [])
        ids = {p: i for i, p in enumerate(net.point_id)}
        stations = list(net.extra.get("station_images", []))
        for b_ in bl:
            j = ids.get(b_["id"])
            if j is None or b_["image"] not in stations:
                continue
            i = stations.index(b_["image"])
            q0, q1 = px(st[i])[0], P[j]
            cv2.line(img, tuple(np.round(q0).astype(int)), tuple(np.round(q1).astype(int)),
                     dbg.COLOURS["bad"], 1, cv2.LINE_AA)
        lines.append((f"{len(bl)} flagged directions (|w| > 3.29) drawn as rays", dbg.COLOURS["bad"]))
        lines.append((f"check RMSE: sequential {seq.extra['check_rmse_m']:.3f} m, "
                      f"network {net.extra['check_rmse_m']:.3f} m", dbg.COLOURS["check"]))
    else:
        lines.append((f"check RMSE {seq.extra['check_rmse_m']:.3f} m", dbg.COLOURS["check"]))
    index = {p: i for i, p in enumerate(final.point_id)}
    for pid in final.control_id:
        if pid in index:
            dbg.draw_marker(img, P[index[pid]], "triangle", 7, dbg.COLOURS["control"], 2)
    for pid in final.check_id:
        if pid in index:
            dbg.draw_marker(img, P[index[pid]], "square", 6, dbg.COLOURS["check"], 2)
    for q in px(st):
        dbg.draw_marker(img, q, "circle", 6, dbg.COLOURS["station"], 2)
    dbg.draw_legend(img, lines)
    dbg.draw_scale_bar(img, s, "m")
    debug_dir.mkdir(parents=True, exist_ok=True)
    return dbg.save_png(debug_dir / "strip_debug.png", img)
