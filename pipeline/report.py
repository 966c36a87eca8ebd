"""The results folder's files: report.json, points.csv, tiepoints.csv, report.html.

``write_outputs(state)`` turns a run's :class:`~pipeline.batch.RunState` into
files, each written atomically. ``report.json`` holds every figure the stages
give; ``report.html`` is self-contained (inline CSS, pictures as base64 PNG,
no script, a Content-Security-Policy that forbids any), rendered from the Jinja2
template ``pipeline/templates/report.html.j2`` with autoescaping on, so a point id
like ``<script>`` shows as text.
"""

from __future__ import annotations

import base64
import csv
import datetime as _dt
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from pipeline import __version__
from pipeline.project import (DEFAULT_MEASUREMENT_SIGMA_PX, atomic_write_json, atomic_write_text,
                              jsonable)

__all__ = ["build_report", "write_outputs", "draw_strip_plot", "render_html", "print_summary",
           "write_batch_summary", "sigma_px_of", "POINTS_HEADER", "TIEPOINTS_HEADER"]

POINTS_HEADER = ["id", "kind", "X", "Y", "sX", "sY", "n_photos", "cXY"]
DIRECTIONS_HEADER = ["image", "id", "residual_rad", "sigma_rad", "standardised_residual",
                     "redundancy", "robust_sigma_factor"]
DIRECTIONS_CSV = "directions.csv"
TIEPOINTS_HEADER = ["id", "image", "col", "row", "sigma_px"]
STRIP_PLOT = Path("debug") / "strip" / "strip_plot.png"


def _f(v) -> float | None:
    try:
        v = float(v)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def sigma_px_of(cov_px: np.ndarray) -> np.ndarray:
    """One standard error per measurement from its 2 x 2 covariance: the root of the
    mean of the two variances (for a circular error, the per-coordinate sigma)."""
    cov = np.asarray(cov_px, dtype=float).reshape(-1, 2, 2)
    return np.sqrt(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]))


# ------------------------------------------------------------------ report.json
def _camera_index(project) -> dict:
    """Image name -> the index of its camera in report.json's ``cameras``."""
    return {n: k for k, (_, names) in enumerate(project.cameras()) for n in names} if project else {}


def _camera_entries(project) -> list[dict]:
    """Every camera of the run with the images it applies to (a block whose strip
    folders hold cameras of their own has several; a strip one)."""
    return [{**cam.to_dict(), "images": list(names)} for cam, names in project.cameras()]


def _image_entry(state, name: str, camera_index: dict | None = None) -> dict:
    entry: dict[str, Any] = {"name": name}
    if state.project is not None:        # each image's camera, named (and its index in "cameras")
        entry["camera"] = state.project.camera_of(name).name
        entry["camera_index"] = (camera_index or {}).get(name, 0)
    io_ = state.ios.get(name)
    failed = [p for p in state.failures if p.item == name]
    # status: the verdict on the interior orientation (CONTRACT.md): ok / unverified / failed
    if failed:
        entry["status"] = "failed"
        entry["reason"] = "; ".join(p.reason for p in failed)
    elif io_ is not None:
        entry["status"] = io_.status
    else:
        entry["status"] = "unverified"
    entry["failures"] = [p.reason for p in failed]
    entry["warnings"] = list(io_.warnings) if io_ is not None else \
        ([] if failed else ["no interior orientation was computed"])
    if state.segment and name not in state.segment:
        entry["triangulated"] = False
    if name in state.scan_shapes:
        entry["shape_px"] = list(state.scan_shapes[name])
    fids, excluded = {}, {}
    if io_ is not None:
        for m in io_.marks:
            col, row = _f(m.col_px), _f(m.row_px)
            rx, ry = (_f(m.residual_um[0]), _f(m.residual_um[1])) if m.residual_um else (None, None)
            d = {"col": col, "row": row, "status": m.status,
                 "residual_um": math.hypot(rx, ry) if rx is not None and ry is not None else None,
                 "residual_x_um": rx, "residual_y_um": ry,
                 "score": _f(m.score), "contrast": _f(m.contrast), "sigma_px": _f(m.sigma_px)}
            if m.reason:
                d["reason"] = m.reason
            if col is None or row is None:
                excluded[m.id] = {"status": m.status, "reason": m.reason}
            else:
                fids[m.id] = d
        entry["interior"] = {
            "model": io_.model, "rms_um": _f(io_.rms_um), "sigma0_um": _f(io_.sigma0_um),
            "pixel_size_um": [_f(v) for v in io_.pixel_size_um],
            "rotation_deg": _f(io_.rotation_deg), "redundancy": getattr(io_, "redundancy", None),
            "turn_deg": getattr(io_, "turn_deg", 0),
            "n_marks_used": sum(1 for m in io_.marks if m.status == "ok"),
            "pixel_to_mm": np.asarray(io_.pixel_to_mm).tolist(),
            "warnings": list(io_.warnings)}
    entry["fiducials"] = fids
    if excluded:
        entry["fiducials_missing"] = excluded
    photos = {p.image: p for p in getattr(state.strip, "photos", ()) or ()}
    if name in photos:
        p = photos[name]
        entry.update({"phi": _f(p.phi_rad), "omega": _f(p.omega_rad), "kappa": _f(p.kappa_rad),
                      "sigma_phi": _f(p.sigma_phi_rad), "sigma_omega": _f(p.sigma_omega_rad),
                      "sigma_kappa": _f(p.sigma_kappa_rad), "levelling": p.levelling})
        entry = {k: v for k, v in entry.items() if not (k in ("phi", "omega", "kappa") and v is None)}
    if state.vertical is not None and name in state.vertical.images:
        i = state.vertical.images.index(name)
        entry["nadir_px"] = [_f(v) for v in np.asarray(state.vertical.nadir_px)[i]]
    return entry


def _model_error_entry(pm) -> dict:
    """The pair's estimated tie-point model error (issue 21): across the epipolar lines
    from its epipolar residuals, along them from the relief check; empty for pair
    matches of an older cache that lack it."""
    if not getattr(pm, "model_sigma_along_px", 0.0):
        return {}
    return {"model_sigma_px": {"across": _f(pm.model_sigma_px), "along": _f(pm.model_sigma_along_px),
                               "relief": _f(getattr(pm, "relief_sigma_px", 0.0))}}


def _pair_entries(state) -> list[dict]:
    stats = {(s.left, s.right): s for s in getattr(state.tiepoints, "pairs", ()) or ()}
    ros = {(r.left, r.right): r for r in state.ros or ()}
    imgs = state.project.images if state.project else ()
    out = []
    pairs = list(getattr(state, "pairs", None) or zip(imgs[:-1], imgs[1:]))   # a block: every overlapping pair
    for left, right in pairs:
        item = f"{left}-{right}"
        e: dict[str, Any] = {"left": left, "right": right}
        failed = [p for p in state.failures if p.item == item]
        if failed:
            e["status"] = "failed"
            e["reason"] = "; ".join(p.reason for p in failed)
        elif (left, right) not in state.pair_matches:
            e["status"] = "not matched"
            e["reason"] = "a scan of the pair has no interior orientation"
        else:
            e["status"] = "ok"
        s = stats.get((left, right))
        if s is None and (left, right) in state.pair_matches:
            s = getattr(state.pair_matches[(left, right)], "stats", None)
        pm = state.pair_matches.get((left, right))
        if pm is not None:
            for name in ("gruber_counts", "cell_counts"):
                if getattr(pm, name, None):
                    e[name] = [int(v) for v in getattr(pm, name)]
            e.update(_model_error_entry(pm))
        if s is not None:
            e.update({"n_tiepoints": int(s.n_tiepoints), "n_candidates": int(s.n_candidates),
                      "median_sigma_px": _f(s.median_sigma_px), "cells_covered": int(s.cells_covered),
                      "n_rejected": dict(s.n_rejected),
                      "principal_point_transfer_px": dict(s.principal_point_transfer_px)})
        r = ros.get((left, right))
        if r is not None:
            sig = np.sqrt(np.clip(np.diag(np.asarray(r.covariance, float)), 0, None))
            before = np.asarray(r.y_parallax_before_um, float)
            inl = np.asarray(r.inlier, bool)
            e.update({
                "y_parallax_rms_um": _f(r.y_parallax_rms_um),
                "y_parallax_before_rms_um": _f(np.sqrt(np.mean(before[inl] ** 2))) if inl.any() else None,
                "ro_sigma0": _f(r.sigma0),
                "ro_parameters": {n: {"value": _f(v), "sigma": _f(sg)}
                                  for n, v, sg in zip(r.parameters, np.asarray(r.values), sig)},
                "n_inliers": int(inl.sum()), "n_outliers": int((~inl).sum()),
                "iterations": int(r.iterations), "von_gruber": r.von_gruber})
        out.append(e)
    return out


def _adjustment_entry(state) -> dict | None:
    adj = state.adjustment
    if adj is None:
        return None
    ids = np.asarray(adj.point_id).astype(str)
    kind = np.asarray(adj.kind).astype(str)
    cov = np.asarray(adj.cov_XY_m2, float)
    sx, sy = np.sqrt(cov[:, 0, 0]), np.sqrt(cov[:, 1, 1])
    index = {pid: i for i, pid in enumerate(ids)}
    control = [{"id": str(i), "vX": _f(v[0]), "vY": _f(v[1])}
               for i, v in zip(np.asarray(adj.control_id).astype(str), np.asarray(adj.control_residual_m))]
    check = []
    for i, d in zip(np.asarray(adj.check_id).astype(str), np.asarray(adj.check_difference_m)):
        j = index.get(i)
        check.append({"id": i, "dX": _f(d[0]), "dY": _f(d[1]),
                      "sX": _f(sx[j]) if j is not None else None, "sY": _f(sy[j]) if j is not None else None})
    e: dict[str, Any] = {
        "method": adj.method, "datum": getattr(adj, "datum", ""), "relative": bool(getattr(adj, "relative", False)),
        "sigma0": _f(adj.sigma0), "redundancy": int(adj.redundancy),
        "n_points": int(len(ids)), "n_points_by_kind": {k: int((kind == k).sum()) for k in np.unique(kind)},
        "control": control, "check": check, "notes": list(adj.notes),
        "extra": _extra_summary(adj.extra)}
    # in a local datum check points are not compared (their coordinates are in another system)
    lost = [] if getattr(adj, "relative", False) else _checks_not_triangulated(
        state, set(np.asarray(adj.check_id).astype(str)))
    if lost:
        e["check_not_triangulated"] = lost
    if control:
        v = np.array([[c["vX"] or 0.0, c["vY"] or 0.0] for c in control])
        e["control_rmse_m"] = _rmse(v)
    d = np.array([[c["dX"], c["dY"]] for c in check if c["dX"] is not None and c["dY"] is not None])
    if len(d):
        e["check_rmse_m"] = _rmse(d)
        s = np.array([[c["sX"], c["sY"]] for c in check if c["sX"] is not None and c["sY"] is not None])
        if len(s):
            # What the adjustment predicts for those differences (the given check
            # coordinates taken as exact): the root mean square of the standard errors.
            e["check_predicted_m"] = _rmse(s)
    st = np.asarray(adj.stations_XY_m, float)
    seg = state.segment or ()
    e["stations"] = [{"image": seg[i] if i < len(seg) else str(i), "X": _f(x), "Y": _f(y)}
                     for i, (x, y) in enumerate(st)]
    return e


def _extra_summary(extra: dict) -> dict:
    """The method's figures for report.json; the residual of every direction goes to
    directions.csv (one row each: tens of thousands on a long strip), summarised here."""
    out = {k: v for k, v in extra.items() if k != "directions"}
    d = extra.get("directions")
    if isinstance(d, dict) and len(d.get("id", ())):
        w = np.asarray(d["standardised_residual"], float)
        w = w[np.isfinite(w)]
        out["directions"] = {"file": DIRECTIONS_CSV, "n": int(len(d["id"])),
                             "rms_standardised_residual": _f(np.sqrt(np.mean(w ** 2))) if len(w) else None,
                             "max_abs_standardised_residual": _f(np.max(np.abs(w))) if len(w) else None}
    return out


def _checks_not_triangulated(state, triangulated: set[str]) -> list[dict]:
    """Check points of control.csv that have no triangulated position, with the reason,
    so that a missing check point is never silently left out of the check RMSE."""
    obs = state.observations
    lost = []
    for c in getattr(state.project, "control", ()) or ():
        if c.role != "check" or c.id in triangulated:
            continue
        n = 0 if obs is None else int(len(np.unique(obs.image_index[obs.point_id == c.id])))
        if n == 0:
            why = "not measured in any scan of the strip (measurements.csv)"
        elif n == 1:
            why = "measured in one scan only: a radial direction from one photo fixes no point"
        else:
            why = (f"measured in {n} scans, but its rays cross at too small an angle (a point on "
                   "or near the base line between nadir points, where radial triangulation "
                   "cannot fix the position along the line); see the adjustment notes")
        lost.append({"id": c.id, "n_photos": n, "reason": why})
    return lost


def directions_rows(adj):
    """Rows of directions.csv: the residual of every direction of the network."""
    d = (getattr(adj, "extra", None) or {}).get("directions") if adj is not None else None
    if not isinstance(d, dict):
        return []
    cols = [d.get(k, ()) for k in DIRECTIONS_HEADER]
    return [[str(a), str(b)] + [_num_csv(v) for v in rest]
            for a, b, *rest in zip(*cols)]


def _num_csv(v) -> str:
    v = float(v)
    return repr(v) if math.isfinite(v) else ""


def _rmse(v: np.ndarray) -> dict:
    v = np.asarray(v, float).reshape(-1, 2)
    return {"X": float(np.sqrt(np.mean(v[:, 0] ** 2))), "Y": float(np.sqrt(np.mean(v[:, 1] ** 2))),
            "planimetric": float(np.sqrt(np.mean(np.sum(v ** 2, axis=1)))), "n": int(len(v))}


def _strip_entry(state) -> dict:
    st = state.strip
    e: dict[str, Any] = {"images": list(state.segment), "levelling": getattr(st, "levelling", None),
                         "notes": list(getattr(st, "notes", ()) or ())}
    if st is not None:
        for name in ("sigma0", "scales", "centers", "extra"):
            if hasattr(st, name):
                e[name] = jsonable(getattr(st, name))
    return e


def _focal_entry(state) -> dict | None:
    """The focal-length check of the levelling step (``parallax.focal_check``), each
    focal length's cameras (and a block's strips) named; None before stage 3."""
    fc = (getattr(state.strip, "extra", None) or {}).get("focal_check")
    if not fc:
        return None
    fc = jsonable(fc)
    project = state.project
    for c in fc.get("cameras", ()):
        if project is not None:
            c["camera"] = list(dict.fromkeys(project.camera_of(n).name for n in c["images"]))
            if project.is_block:
                c["strips"] = list(dict.fromkeys(n.split("/", 1)[0] for n in c["images"]))
    return fc


def focal_warnings(fc: dict | None) -> list[str]:
    """One warning per focal length the height control says is off (the camera, a
    block's strips, the stated and implied focal lengths): a wrong camera.json gives
    wrong tilts, heights and tilt-corrected coordinates while the check points still
    look right."""
    out = []
    if (fc or {}).get("settled") is False and fc.get("status") == "off":
        names = sorted({n for c in fc.get("cameras", ()) for n in (c.get("camera") or [])})
        strips = sorted({n for c in fc.get("cameras", ()) for n in (c.get("strips") or [])})
        out.append(f"camera {' / '.join(names) or '?'}" + (f" (strips {', '.join(strips)})" if strips else "")
                   + f": {fc['reason']}. Check the focal lengths")
    elif (fc or {}).get("settled") is False:
        names = sorted({n for c in fc.get("cameras", ()) for n in (c.get("camera") or [])})
        out.append(f"camera {' / '.join(names) or '?'}: its focal length could not be checked against the height "
                   f"control ({fc['reason']}): a camera.json whose focal length is wrong (a strip flown with "
                   "another cone?) does this; the tilts and heights may be wrong while the check points look "
                   "right. Check the focal lengths")
    for c in (fc or {}).get("cameras", ()):
        if not c.get("off"):
            continue
        where = f" (strip {', '.join(c['strips'])})" if c.get("strips") else ""
        out.append(f"camera {' / '.join(c.get('camera') or ['?'])}{where}: the height control implies a focal "
                   f"length of {c['estimate_mm']:.2f} +- {c['sigma_mm']:.2f} mm, not the {c['focal_mm']:g} mm of "
                   f"camera.json ({100 * (c['ratio'] - 1):+.1f} %, {abs(c['z']):.0f} sigma; the check names "
                   f"more than {100 * fc['tolerance_rel']:g} % and {fc['k_sigma']:g} sigma): phi and omega "
                   f"move by up to {c['tilt_shift_rad']:.1e} rad with it; the tilts, heights and "
                   "tilt-corrected coordinates of these photos are wrong while the check points can look "
                   "right. Check the camera's focal length")
    return out


def status_doubts(fc: dict | None) -> list[dict]:
    """What the run's own checks say is wrong in results that were computed: one entry
    per focal length the height control names off (``parallax.focal_check``), with its
    cameras, a block's strips and the figures. A focal length that cannot be checked
    (no height control, flat control, not settled) is no doubt: nothing said it is wrong."""
    out = []
    if (fc or {}).get("status") == "off" and fc.get("settled") is False:   # no value reached: every camera
        cams = fc.get("cameras", ())
        out.append({"check": "focal_length", "camera": sorted({n for c in cams for n in (c.get("camera") or [])}),
                    "strips": sorted({n for c in cams for n in (c.get("strips") or [])}),
                    "images": [n for c in cams for n in c["images"]], "reason": fc["reason"]})
    for c in (fc or {}).get("cameras", ()):
        if c.get("off"):
            out.append({"check": "focal_length", "camera": list(c.get("camera") or []),
                        "strips": list(c.get("strips") or []), "images": list(c["images"]),
                        "focal_mm": c["focal_mm"], "estimate_mm": c["estimate_mm"], "sigma_mm": c["sigma_mm"],
                        "z": c["z"], "ratio": c["ratio"], "tilt_shift_rad": c["tilt_shift_rad"],
                        "reason": f"the height control implies a focal length of {c['estimate_mm']:.2f} +- "
                                  f"{c['sigma_mm']:.2f} mm, not the {c['focal_mm']:g} mm stated "
                                  f"({100 * (c['ratio'] - 1):+.1f} %, {abs(c['z']):.0f} sigma): the tilts, "
                                  "heights and tilt-corrected coordinates of "
                                  + (f"strip {', '.join(c['strips'])}" if c.get("strips") else "these photos")
                                  + " are wrong"})
    return out


def run_status(state) -> str:
    """``failed`` (something could not be processed), ``unverified`` (everything was
    computed but the run's own checks say part of it is wrong: a focal length the height
    control names off, :func:`status_doubts`), ``relative`` (adjusted in a local datum,
    without ground control) or ``ok``. Only ``ok`` and ``relative`` claim the results
    are right (CONTRACT.md: a harness takes only ``ok`` as a claim)."""
    if state.failures:
        return "failed"
    if status_doubts(_focal_entry(state)):
        return "unverified"
    return "relative" if getattr(state.adjustment, "relative", False) else "ok"


def build_report(state) -> dict:
    """Every figure of the run as a JSON-able dict (the contract's fields at least)."""
    project = state.project
    opts = state.options
    images = list(project.images) if project else []
    cam_index = _camera_index(project)
    rep: dict[str, Any] = {
        "radtri_version": __version__,
        "created_utc": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "scans_dir": str(state.scans_dir),
        "status": run_status(state),
        # why the status is not ``ok`` where the results were computed but a check doubts them
        "status_reasons": status_doubts(_focal_entry(state)),
        # what shapes the results; not how the work was spread (--workers, --scheduler),
        # so that a rerun elsewhere gives the same report apart from times and dates
        "options": {"debug": opts.debug, "device": opts.device,
                    "order_file": str(opts.order_file) if opts.order_file else None,
                    "only": opts.only, "from": opts.from_stage, "method": opts.method,
                    "polynomial": opts.polynomial, "io_model": opts.io_model, "seed": opts.seed},
        "camera": (dict(project.camera.to_dict()) if project else None),
        "cameras": _camera_entries(project) if project else [],
        "images": [_image_entry(state, n, cam_index) for n in images],
        "pairs": _pair_entries(state) if project else [],
        "strip": _strip_entry(state),
        "adjustment": _adjustment_entry(state),
        "failures": [p.to_dict() for p in state.failures],
        "warnings": list(state.warnings) + focal_warnings(_focal_entry(state)),
        "focal_length_check": _focal_entry(state),
        "stopped_after": state.stopped_after,
        "cache": state.cache_counts,
        "timings_s": dict(state.timings_s),
        "total_s": state.total_s,
        "exports": jsonable(getattr(state, "exports", {}) or {}),
    }
    if project:
        rep["control"] = [{"id": c.id, "X": c.X_m, "Y": c.Y_m, "Z": c.Z_m, "role": c.role}
                          for c in project.control]
        rep["measurement_default_sigma_px"] = DEFAULT_MEASUREMENT_SIGMA_PX
    if state.observations is not None:
        rep["n_observations"] = int(len(state.observations))
    if project is not None and project.is_block:
        rep["block"] = _block_entry(state)
    if rep["adjustment"] is None:
        del rep["adjustment"]
    ref = _reference_entry(state)
    if ref is not None:
        rep["reference"] = ref
        if "adjustment" in rep and ref.get("status") == "used":
            rep["adjustment"]["auto_control"] = ref["points"]
            rep["adjustment"]["crs"] = ref["crs"]
    return rep


def _block_entry(state) -> dict:
    """A block's strips, the side-lap pairs found and their tie points, the strip order."""
    project = state.project
    strip_of = {n: project.strip_of(n) for n in project.images}
    side = {}
    for e in _pair_entries(state):
        i, j = strip_of[e["left"]], strip_of[e["right"]]
        if i != j:
            key = f"{project.strips[i][0].split('/')[0]}-{project.strips[j][0].split('/')[0]}"
            side.setdefault(key, {"side_pairs": 0, "n_tiepoints": 0})
            side[key]["side_pairs"] += 1
            side[key]["n_tiepoints"] += int(e.get("n_tiepoints") or 0)
    out = dict(jsonable(getattr(state, "block", {}) or {}))
    doubts = status_doubts(_focal_entry(state))
    # a strip's status: ``unverified`` where a check names its results wrong (its focal
    # length), else the run's (``failed`` where anything failed), not lowered by another
    # strip's doubt
    base = "failed" if state.failures else "relative" if getattr(state.adjustment, "relative", False) else "ok"
    strips = []
    for s in project.strips:
        name = s[0].split("/")[0]
        why = [d["reason"] for d in doubts if name in d["strips"]]
        strips.append({"name": name, "images": list(s), "status": "unverified" if why else base,
                       "status_reasons": why})
    out.update({"strips": strips, "side_lap": side})
    return out


def _reference_entry(state) -> dict | None:
    """The automatic control of a modern reference (``--reference-ortho``): how it was
    verified, every point used with its standard errors, source and residuals
    (adjusted minus given, m), the outliers by name; or why there is none."""
    ref = getattr(state, "reference", None)
    if not ref:
        return None
    ref = dict(ref)
    adj = state.adjustment
    if ref.get("status") == "used" and adj is not None:
        res = {str(i): v for i, v in zip(np.asarray(adj.control_id).astype(str),
                                          np.asarray(adj.control_residual_m, float))}
        ref["points"] = [dict(p, vX=_f(res[p["id"]][0]) if p["id"] in res else None,
                              vY=_f(res[p["id"]][1]) if p["id"] in res else None) for p in ref["points"]]
        v = np.array([[p["vX"], p["vY"]] for p in ref["points"] if p["vX"] is not None])
        if len(v):
            ref["residual_rmse_m"] = _rmse(v)
    return jsonable(ref)


# ------------------------------------------------------------------ CSVs
def _csv_text(header: list[str], rows) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(header)
    w.writerows(rows)
    return buf.getvalue()


def _g(v: float) -> str:
    return "" if v is None or not math.isfinite(v) else repr(float(v))


def points_rows(adj) -> list[list]:
    if adj is None:
        return []
    cov = np.asarray(adj.cov_XY_m2, float)
    rows = []
    for pid, k, xy, c, n in zip(np.asarray(adj.point_id).astype(str), np.asarray(adj.kind).astype(str),
                                np.asarray(adj.XY_m, float), cov, np.asarray(adj.n_photos)):
        rows.append([pid, k, _g(xy[0]), _g(xy[1]), _g(math.sqrt(c[0, 0])), _g(math.sqrt(c[1, 1])),
                     int(n), _g(c[0, 1])])
    return rows


def tiepoint_rows(obs, adj) -> list[list]:
    """Every image measurement of every point in points.csv, as measured."""
    if obs is None or adj is None:
        return []
    keep = set(np.asarray(adj.point_id).astype(str))
    ids = np.asarray(obs.point_id).astype(str)
    sig = sigma_px_of(obs.cov_px)
    rows = []
    for pid, ii, px, s in zip(ids, np.asarray(obs.image_index), np.asarray(obs.px, float), sig):
        if pid in keep:
            rows.append([pid, obs.images[int(ii)], _g(px[0]), _g(px[1]), _g(s)])
    return rows


# ------------------------------------------------------------------ strip plot
AUTO_CONTROL_COLOUR = (60, 170, 60)   # BGR: automatic control points (a modern reference)


def draw_strip_plot(adj, segment=(), width_px: int = 1400, control=(), strips=None,
                    side_lap_ids=()) -> np.ndarray | None:
    """The strip (or block) on the ground: every point with its standard-error ellipse,
    the control residual vectors and the check-point errors (both exaggerated by
    stated factors), the photo stations. A block (``strips``: the station indices of
    each strip, in flight order) draws each strip's flight line in its own colour and
    the tie points seen from two strips (``side_lap_ids``) apart. Ground X to the
    right, Y up. BGR uint8."""
    if adj is None:
        return None
    import cv2

    from pipeline import debug as dbg

    xy = np.asarray(adj.XY_m, float)
    st = np.asarray(adj.stations_XY_m, float).reshape(-1, 2)
    allxy = np.vstack([xy, st]) if len(st) else xy
    allxy = allxy[np.all(np.isfinite(allxy), axis=1)]
    if len(allxy) == 0:
        return None
    lo, hi = allxy.min(0), allxy.max(0)
    span = np.maximum(hi - lo, 1e-9)
    margin, legend_h = 60, 120
    s = (width_px - 2 * margin) / span[0]
    height = int(min(max(span[1] * s + 2 * margin + legend_h, 400), 3 * width_px))
    s = min(s, (height - 2 * margin - legend_h) / span[1])
    img = np.full((height, width_px, 3), (236, 244, 247), np.uint8)   # pale cream (BGR)

    def to_px(p):
        p = np.asarray(p, float)
        return np.column_stack([margin + (p[..., 0] - lo[0]) * s,
                                height - margin - (p[..., 1] - lo[1]) * s]) if p.ndim == 2 else \
            np.array([margin + (p[0] - lo[0]) * s, height - margin - (p[1] - lo[1]) * s])

    cov = np.asarray(adj.cov_XY_m2, float)
    good = np.all(np.isfinite(cov.reshape(len(cov), -1)), axis=1)
    semi = np.sqrt(np.clip(np.linalg.eigvalsh(0.5 * (cov[good] + np.swapaxes(cov[good], 1, 2)))[:, -1], 0, None)) \
        if good.any() else np.zeros(0)
    k_ell = dbg.exaggeration_for(semi, 8.0, s)
    ctrl = np.asarray(adj.control_residual_m, float).reshape(-1, 2)
    chk = np.asarray(adj.check_difference_m, float).reshape(-1, 2)
    # Control residuals are usually far smaller than check errors: each gets its own
    # factor, chosen so the median vector is about 40 px and the longest at most 200 px.
    k_ctrl, k_chk = (_vector_factor(v, s) for v in (ctrl, chk))
    kind = np.asarray(adj.kind).astype(str)
    ids = np.asarray(adj.point_id).astype(str)
    pix = to_px(xy)
    flip = np.diag([1.0, -1.0])          # ground Y up is picture row down
    tie = kind == "tie"
    for p, c in zip(pix[tie], cov[tie]):
        dbg.draw_ellipse(img, p, flip @ c @ flip, k_ell * s, (150, 205, 240), 1)
    side = tie & np.isin(ids, np.asarray(list(side_lap_ids), dtype=str)) if len(side_lap_ids) else tie & False
    for p in pix[tie & ~side]:
        dbg.draw_marker(img, p, "dot", 1.2, (110, 110, 110))
    for p in pix[side]:
        dbg.draw_marker(img, p, "dot", 1.6, SIDE_LAP_COLOUR)
    lines = [list(g) for g in strips] if strips else [list(range(len(st)))]
    for k, line in enumerate(lines):
        if len(line) >= 2:
            colour = STRIP_COLOURS[k % len(STRIP_COLOURS)] if strips else (60, 60, 60)
            cv2.polylines(img, [np.round(to_px(st[line]) * 16).astype(np.int32)], False, colour,
                          2 if strips else 1, cv2.LINE_AA, 4)
    for i, p in enumerate(st):
        q = to_px(p)
        cv2.circle(img, (int(round(q[0])), int(round(q[1]))), 6, (255, 255, 255), -1, cv2.LINE_AA)
        dbg.draw_marker(img, q, "circle", 6, dbg.COLOURS["station"], 2)
        dbg.draw_text(img, (q[0] + 8, q[1] - 9), segment[i] if i < len(segment) else f"#{i}", scale=0.45)
    index = {pid: i for i, pid in enumerate(ids)}
    for role, shape, colour, vids, vecs, k in (
            ("control", "triangle", dbg.COLOURS["control"], np.asarray(adj.control_id).astype(str), ctrl, k_ctrl),
            ("check", "square", dbg.COLOURS["check"], np.asarray(adj.check_id).astype(str), chk, k_chk)):
        done = set()
        for pid, v in zip(vids, vecs):
            j = index.get(pid)
            if j is None:
                continue
            done.add(pid)
            p = pix[j]
            if kind[j] == "auto-control":     # from a modern reference: their own colour, no labels
                dbg.draw_marker(img, p, shape, 5, AUTO_CONTROL_COLOUR, 2)
                dbg.draw_vector(img, p, (v[0], -v[1]), k * s, AUTO_CONTROL_COLOUR, 1)
                continue
            dbg.draw_ellipse(img, p, flip @ cov[j] @ flip, k_ell * s, dbg.COLOURS["ellipse"], 2)
            dbg.draw_marker(img, p, shape, 7, colour, 2)
            dbg.draw_vector(img, p, (v[0], -v[1]), k * s, colour, 2)
            dbg.draw_text(img, (p[0] + 9, p[1] + 18), pid, colour=colour, scale=0.45)
        for j in np.flatnonzero(kind == role):
            if ids[j] not in done:
                dbg.draw_marker(img, pix[j], shape, 7, colour, 2)
                dbg.draw_text(img, (pix[j][0] + 9, pix[j][1] + 18), ids[j], colour=colour, scale=0.45)
    block_lines = [(f"side-lap tie point, seen from two strips ({int(side.sum())})", SIDE_LAP_COLOUR),
                   ("flight line of each strip", STRIP_COLOURS[0])] if strips else []
    dbg.draw_legend(img, [
        (f"tie point ({int(tie.sum())}) with its standard-error ellipse x{k_ell:g}", (150, 205, 240)),
        *block_lines,
        (f"control point ({int((kind == 'control').sum())}): residual (adjusted - given) x{k_ctrl:g}",
         dbg.COLOURS["control"]),
        (f"check point ({int((kind == 'check').sum())}): error (triangulated - given) x{k_chk:g}",
         dbg.COLOURS["check"]),
        ("photo station: the nadir point on the ground", dbg.COLOURS["station"]),
    ] + ([(f"automatic control from the reference ({int((kind == 'auto-control').sum())}): residual "
           f"x{k_ctrl:g}", AUTO_CONTROL_COLOUR)] if (kind == "auto-control").any() else []), origin=(12, 22))
    dbg.draw_scale_bar(img, s, "m", origin=(width_px - 260, height - 20))
    dbg.draw_vector(img, (width_px - 40, 70), (0, -1), 40, dbg.COLOURS["text"], 2)
    dbg.draw_text(img, (width_px - 46, 88), "N", scale=0.6, background=None)
    return img


SIDE_LAP_COLOUR = (40, 140, 40)           # BGR
STRIP_COLOURS = ((200, 90, 30), (40, 120, 220), (150, 60, 160), (30, 160, 160))


def _block_plot_args(state) -> dict:
    """The strips' station indices and the side-lap tie points of a block (else none)."""
    project, seg = state.project, tuple(state.segment or ())
    if project is None or not project.is_block or not seg:
        return {}
    strips = [[i for i, n in enumerate(seg) if project.strip_of(n) == k] for k in range(len(project.strips))]
    side = set()
    obs = getattr(state.tiepoints, "observations", None)
    if obs is not None and len(obs):
        strip_of = np.array([project.strip_of(n) for n in obs.images])[obs.image_index]
        pid = np.asarray(obs.point_id).astype(str)
        order = np.argsort(pid, kind="stable")
        p_s, s_s = pid[order], strip_of[order]
        first = np.r_[True, p_s[1:] != p_s[:-1]]
        lo = np.minimum.reduceat(s_s, np.flatnonzero(first))
        hi = np.maximum.reduceat(s_s, np.flatnonzero(first))
        side = set(p_s[first][lo != hi].tolist())
    return {"strips": [g for g in strips if g], "side_lap_ids": side}


def _vector_factor(vecs: np.ndarray, px_per_m: float) -> float:
    from pipeline import debug as dbg

    lengths = np.hypot(*np.asarray(vecs, float).reshape(-1, 2).T)
    lengths = lengths[np.isfinite(lengths) & (lengths > 0)]
    if lengths.size == 0:
        return 1.0
    k = dbg.exaggeration_for(lengths, 40.0, px_per_m)
    while k > 1e-6 and lengths.max() * k * px_per_m > 200:
        k = dbg.nice_number(k * 0.99)
    return k


# ------------------------------------------------------------------ report.html
# The page is the template pipeline/templates/report.html.j2, rendered by Jinja2 with
# autoescaping on: every value from the input (ids, file names, the camera's name,
# reasons) is escaped by the engine, none by hand. This module only shapes the
# figures of report.json into rows for the template's tables.
VERDICT_CLASS = {"ok": "ok", "unverified": "unverified", "failed": "failed", "relative": "unverified",
                 "not triangulated": "unverified"}
VON_GRUBER_COLUMNS = (("difference_to_least_squares_rad", "difference to least squares (rad)", "{:.2e}"),
                      ("omega_rad", "omega (rad)", "{:.6f}"), ("phi_rad", "phi (rad)", "{:.6f}"),
                      ("kappa_rad", "kappa (rad)", "{:.6f}"), ("by", "by", "{:.5f}"), ("bz", "bz", "{:.5f}"),
                      ("max_residual_um", "max residual (um)", "{:.2f}"))
DASH = "\u2013"


def _num(v, fmt: str = "{:.3f}") -> str:
    """A number as text, a dash where there is none (plain text: the engine escapes it)."""
    v = _f(v)
    return DASH if v is None else fmt.format(v)


def _png_data_uri(image: np.ndarray, max_side: int = 1600) -> str:
    import cv2

    from pipeline import debug as dbg

    h, w = image.shape[:2]
    if max(h, w) > max_side:
        f = max_side / max(h, w)
        image = cv2.resize(image, (max(1, int(w * f)), max(1, int(h * f))), interpolation=cv2.INTER_AREA)
    return "data:image/png;base64," + base64.b64encode(dbg.encode_png(image)).decode("ascii")


def _img_file_uri(path: Path, max_side: int = 1600) -> str | None:
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        return None
    return _png_data_uri(img, max_side)


def _texts(items) -> list[str]:
    return [(it.get("reason") or json.dumps(it)) if isinstance(it, dict) else str(it) for it in items or ()]


def _reasons(entry: dict) -> tuple[list[str], list[str]]:
    """The failures and the warnings of a scan or pair entry, as plain texts."""
    failures = _texts(entry.get("failures"))
    warnings = _texts(entry.get("warnings")) + _texts((entry.get("interior") or {}).get("warnings"))
    reason = entry.get("reason")
    if reason:
        (failures if entry.get("status") == "failed" else warnings).append(reason)
    return list(dict.fromkeys(failures)), list(dict.fromkeys(warnings))


def _marks(im: dict) -> list[dict]:
    marks = [{"id": k, "col": _num(v.get("col")), "row": _num(v.get("row")), "status": v.get("status"),
              "rx": _num(v.get("residual_x_um"), "{:.2f}"), "ry": _num(v.get("residual_y_um"), "{:.2f}"),
              "score": _num(v.get("score")), "sigma": _num(v.get("sigma_px")), "reason": v.get("reason", "")}
             for k, v in (im.get("fiducials") or {}).items()]
    return marks + [{"id": k, "col": DASH, "row": DASH, "status": v.get("status"), "rx": "", "ry": "",
                     "score": "", "sigma": "", "reason": v.get("reason", "")}
                    for k, v in (im.get("fiducials_missing") or {}).items()]


def _camera_rows(rep: dict) -> list[dict]:
    """The cameras of a run with several (a block whose strips have their own): name,
    focal length, principal point and the images each applies to; empty for one."""
    cams = rep.get("cameras") or []
    if len(cams) < 2:
        return []
    rows = []
    for k, c in enumerate(cams):
        ims = c.get("images") or []
        strips = sorted({n.split("/", 1)[0] for n in ims if "/" in n})
        rows.append({"index": k, "name": c.get("name"), "focal_mm": _num(c.get("focal_length_mm")),
                     "pp_mm": " / ".join(_num(v, "{:.4f}") for v in c.get("principal_point_mm") or []),
                     "distortion": "yes" if c.get("radial_distortion") else "no",
                     "layout": _layout_line(c) or "", "n_images": len(ims),
                     "strips": ", ".join(strips) if strips else ", ".join(ims)})
    return rows


def _image_rows(rep: dict) -> list[dict]:
    rows = []
    for im in rep.get("images", []):
        it = im.get("interior") or {}
        ps = it.get("pixel_size_um") or [None, None]
        failures, warnings = _reasons(im)
        if im.get("triangulated") is False:
            warnings.append("not in the triangulated part of the strip")
        rows.append({
            "name": im.get("name"), "status": im.get("status"), "camera": im.get("camera"),
            "verdict": VERDICT_CLASS.get(im.get("status"), "unverified"),
            "model": it.get("model"), "rms_um": _num(it.get("rms_um"), "{:.2f}"),
            "n_marks": it.get("n_marks_used"), "redundancy": it.get("redundancy"),
            "pixel_um": f"{_num(ps[0])} / {_num(ps[1])}", "rotation_deg": _num(it.get("rotation_deg")),
            "angles": [f"{_num(im.get(k), '{:.6f}')} \u00b1 {_num(im.get('sigma_' + k), '{:.6f}')}"
                       for k in ("phi", "omega", "kappa")],
            "failures": failures, "warnings": warnings, "marks": _marks(im)})
    return rows


def _gruber_row(pair: str, vg: dict) -> dict:
    """One pair's von Gruber cross-check: a column a figure, its six points as rows."""
    ids = list(vg.get("point_id") or [])
    n = len(ids)
    std = list(vg.get("standard_positions_mm") or [[None, None]] * n)
    dist = list(vg.get("distance_to_standard_mm") or [None] * n)
    py = list(vg.get("y_parallax_um") or [None] * n)
    points = [{"id": pid, "standard": " / ".join(_num(c, "{:.1f}") for c in std[i]),
               "distance": _num(dist[i]), "py": _num(py[i], "{:.1f}")} for i, pid in enumerate(ids)]
    return {"pair": pair, "cells": [_num(vg.get(k), fmt) for k, _, fmt in VON_GRUBER_COLUMNS],
            "points": points}


def _pair_rows(rep: dict) -> tuple[list[dict], list[dict]]:
    rows, gruber = [], []
    for p in rep.get("pairs", []):
        failures, warnings = _reasons(p)
        rows.append({"left": p.get("left"), "right": p.get("right"), "status": p.get("status"),
                     "verdict": VERDICT_CLASS.get(p.get("status"), "unverified"),
                     "n_tiepoints": p.get("n_tiepoints", ""), "sigma": _num(p.get("median_sigma_px")),
                     "model": " / ".join(_num((p.get("model_sigma_px") or {}).get(k))
                                         for k in ("across", "along")) if p.get("model_sigma_px") else "",
                     "cells": p.get("cells_covered", ""),
                     "before": _num(p.get("y_parallax_before_rms_um"), "{:.2f}"),
                     "after": _num(p.get("y_parallax_rms_um"), "{:.2f}"),
                     "sigma0": _num(p.get("ro_sigma0")), "outliers": p.get("n_outliers", ""),
                     "failures": failures, "warnings": warnings,
                     "ro": [{"name": k, "value": _num(v.get("value"), "{:.7f}"),
                             "sigma": _num(v.get("sigma"), "{:.7f}")}
                            for k, v in (p.get("ro_parameters") or {}).items()]})
        vg = p.get("von_gruber")
        if isinstance(vg, dict) and vg:
            gruber.append(_gruber_row(f"{p.get('left')} {DASH} {p.get('right')}", vg))
    return rows, gruber


def _scalar_rows(d: dict) -> tuple[list[list[str]], dict]:
    """A dict's scalar figures as (name, value) rows; the rest (lists, tables) apart."""
    rows, rest = [], {}
    for k, v in (d or {}).items():
        if isinstance(v, bool) or v is None or isinstance(v, str):
            rows.append([k, "" if v is None else str(v)])
        elif isinstance(v, (int, float)):
            rows.append([k, _num(v, "{:.6g}")])
        else:
            rest[k] = v
    return rows, rest


def _adjustment_view(adj: dict) -> dict | None:
    if not adj:
        return None
    rows = [["method", adj.get("method")], ["sigma0", _num(adj.get("sigma0"))],
            ["redundancy", adj.get("redundancy")], ["points", adj.get("n_points")]]
    rows += [[f"\u2003{k}", v] for k, v in (adj.get("n_points_by_kind") or {}).items()]
    for key, label in (("control_rmse_m", "control residual RMS"), ("check_rmse_m", "check error RMSE"),
                       ("check_predicted_m", "check error predicted")):
        if adj.get(key):
            r = adj[key]
            rows.append([f"{label} X / Y / planimetric (m)",
                         f"{_num(r['X'])} / {_num(r['Y'])} / {_num(r['planimetric'])}"])
    extra_rows, extra_rest = _scalar_rows(adj.get("extra"))
    return {"rows": rows, "datum": adj.get("datum"), "relative": bool(adj.get("relative")),
            "control": [[c["id"], _num(c.get("vX")), _num(c.get("vY"))] for c in adj.get("control") or ()],
            "check": [[c["id"], _num(c.get("dX")), _num(c.get("dY")), _num(c.get("sX")), _num(c.get("sY"))]
                      for c in adj.get("check") or ()],
            "lost": [[c["id"], c.get("n_photos"), c.get("reason")] for c in adj.get("check_not_triangulated") or ()],
            "notes": list(adj.get("notes") or ()), "extra_rows": extra_rows,
            "extra_json": json.dumps(jsonable(extra_rest), indent=1) if extra_rest else ""}


def _debug_figures(out_dir: Path, max_side: int, per_stage: int) -> list[dict]:
    """Thumbnails of the debug images, stage by stage (the page stays a few MB), each
    linked to its full-resolution file in the results folder."""
    root = out_dir / "debug"
    stages = []
    if not root.is_dir():
        return stages
    for stage_dir in sorted(p for p in root.iterdir() if p.is_dir()):
        pngs = [p for p in sorted(stage_dir.rglob("*.png"))
                if p.resolve() != (out_dir / STRIP_PLOT).resolve()]
        if not pngs:
            continue
        figs = []
        for p in pngs[:per_stage]:
            uri = _img_file_uri(p, max_side)
            if uri:
                figs.append({"uri": uri, "rel": p.relative_to(out_dir).as_posix(), "name": p.name})
        stages.append({"name": stage_dir.name, "n": len(pngs), "figures": figs,
                       "folder": stage_dir.relative_to(out_dir).as_posix(),
                       "more": [p.name for p in pngs[per_stage:]]})
    return stages


def _template():
    import jinja2

    env = jinja2.Environment(loader=jinja2.PackageLoader("pipeline", "templates"),
                             autoescape=True, undefined=jinja2.StrictUndefined,
                             trim_blocks=True, lstrip_blocks=True)
    return env.get_template("report.html.j2")


def _boxes(rep: dict, adj: dict) -> list[tuple[str, str]]:
    images, pairs = rep.get("images", []), rep.get("pairs", [])
    chk, pred = adj.get("check_rmse_m"), adj.get("check_predicted_m")
    return [("scans ok", f"{sum(1 for i in images if i.get('status') == 'ok')} / {len(images)}"),
            ("pairs", f"{sum(1 for p in pairs if p.get('status') == 'ok')} / {len(pairs)}"),
            ("points", str(adj.get("n_points", DASH))), ("sigma0", _num(adj.get("sigma0"))),
            ("check RMSE (m)", _num(chk.get("planimetric") if chk else None)),
            ("predicted (m)", _num(pred.get("planimetric") if pred else None)),
            ("time (s)", _num(rep.get("total_s"), "{:.1f}"))]


def _layout_line(cam: dict) -> str | None:
    """issue 19: a camera whose fiducial layout is not a certificate's says so on the page."""
    layout = cam.get("fiducial_layout")
    if not layout or layout == "certificate":
        return None
    src = cam.get("fiducial_layout_source")
    return f"fiducial layout {layout}" + (f" ({src})" if src else "")


def render_html(rep: dict, out_dir: Path, strip_plot: np.ndarray | None, max_point_rows: int = 2000,
                max_debug_side: int = 640, max_debug_per_stage: int = 24) -> str:
    """The self-contained report page (the sections are in the template)."""
    out_dir = Path(out_dir)
    cam = rep.get("camera") or {}
    adj = rep.get("adjustment") or {}
    pair_rows, gruber = _pair_rows(rep)
    pts = _read_points_for_html(out_dir, max_point_rows)
    cache = rep.get("cache") or {}
    strip = rep.get("strip") or {}
    ctx = {
        "title": f"radtri report: {Path(rep.get('scans_dir', '')).name}",
        "scans_dir": rep.get("scans_dir"), "camera_name": cam.get("name"),
        "cameras": _camera_rows(rep),
        "camera_layout": _layout_line(cam),
        "focal_mm": _num(cam.get("focal_length_mm")), "version": rep.get("radtri_version"),
        "created": rep.get("created_utc"), "status": rep.get("status"),
        "status_reasons": [d.get("reason") if isinstance(d, dict) else d for d in rep.get("status_reasons") or ()],
        "run_verdict": VERDICT_CLASS.get(rep.get("status"), "failed"), "boxes": _boxes(rep, adj),
        "failures": rep.get("failures", []), "warnings": rep.get("warnings", []),
        "stopped_after": rep.get("stopped_after"),
        "strip_plot": _png_data_uri(strip_plot, 2000) if strip_plot is not None else None,
        "adjustment": _adjustment_view(adj),
        "images": _image_rows(rep), "levelling": strip.get("levelling"), "strip_notes": strip.get("notes", []),
        "focal": _focal_view(rep.get("focal_length_check")),
        "pairs": pair_rows, "gruber": gruber, "gruber_header": [label for _, label, _ in VON_GRUBER_COLUMNS],
        "points": None if pts is None else {
            "total": pts[1],
            "rows": [r[:2] + [_num(r[2]), _num(r[3]), _num(r[4], "{:.4f}"), _num(r[5], "{:.4f}"), r[6]]
                     for r in pts[0]]},
        "debug": _debug_figures(out_dir, max_debug_side, max_debug_per_stage),
        "times": [[s, _num(t, "{:.2f}")] + [(cache.get(s) or {}).get(k, "") for k in ("computed", "cached", "failed")]
                  for s, t in (rep.get("timings_s") or {}).items()],
        "options": ", ".join(f"{k}={v}" for k, v in (rep.get("options") or {}).items()),
        "exports": rep.get("exports") or {},
    }
    return _template().render(**ctx)


def _read_points_for_html(out_dir: Path, max_rows: int):
    p = out_dir / "points.csv"
    if not p.is_file():
        return None
    with open(p, newline="", encoding="utf-8") as fh:
        rows = list(csv.reader(fh))[1:]
    if not rows:
        return None
    special = [r for r in rows if r[1] != "tie"]
    ties = [r for r in rows if r[1] == "tie"]
    return special + ties[: max(0, max_rows - len(special))], len(rows)


# ------------------------------------------------------------------ all outputs
def write_outputs(state) -> dict:
    """Write report.json, points.csv, tiepoints.csv, the strip plot and report.html."""
    out = Path(state.out_dir)
    (out / "debug").mkdir(parents=True, exist_ok=True)
    rep = build_report(state)
    atomic_write_text(out / "points.csv", _csv_text(POINTS_HEADER, points_rows(state.adjustment)))
    atomic_write_text(out / "tiepoints.csv",
                      _csv_text(TIEPOINTS_HEADER, tiepoint_rows(state.observations, state.adjustment)))
    dir_rows = directions_rows(state.adjustment)
    if dir_rows:
        atomic_write_text(out / DIRECTIONS_CSV, _csv_text(DIRECTIONS_HEADER, dir_rows))
    plot = None
    try:
        plot = draw_strip_plot(state.adjustment, state.segment, **_block_plot_args(state))
    except Exception as exc:  # a picture must never cost the figures
        rep.setdefault("warnings", []).append(f"strip plot not drawn: {type(exc).__name__}: {exc}")
    if plot is not None:
        from pipeline import debug as dbg      # with cv2: only where there is a plot

        dbg.save_png(out / STRIP_PLOT, plot)
    atomic_write_json(out / "report.json", rep)
    atomic_write_text(out / "report.html", render_html(rep, out, plot))
    return rep


# ------------------------------------------------------------------ against truth
def truth_comparison(state, case_dir: Path) -> dict:
    """The run's figures against a rendered case's truth (for ``radtri demo``).

    Fiducial centres (px), phi and omega (rad), and the check points' planimetric
    error against the adjustment's prediction, in metres and in ground pixels.
    """
    from pipeline.synth import load_truth

    truth = load_truth(case_dir)
    fid_err = []
    for name, io_ in state.ios.items():
        if name not in truth.images:
            continue
        true = truth.fiducials_px[truth.images.index(name)]
        for m in io_.marks:
            if m.status == "ok" and m.id in true and math.isfinite(m.col_px):
                fid_err.append(math.hypot(m.col_px - true[m.id][0], m.row_px - true[m.id][1]))
    tilt = []
    for p in getattr(state.strip, "photos", ()) or ():
        if p.image in truth.images:
            t = truth.photos[truth.images.index(p.image)]
            tilt.append({"image": p.image, "dphi": p.phi_rad - t.phi_rad, "domega": p.omega_rad - t.omega_rad,
                         "sigma_phi": p.sigma_phi_rad, "sigma_omega": p.sigma_omega_rad})
    out: dict[str, Any] = {"case_dir": str(case_dir), "gsd_m": truth.gsd_m}
    if fid_err:
        e = np.array(fid_err)
        out["fiducials"] = {"n": len(e), "rms_px": float(np.sqrt(np.mean(e ** 2))), "max_px": float(e.max())}
    if tilt:
        out["tilts"] = {"per_image": tilt,
                        "max_abs_phi_rad": max(abs(t["dphi"]) for t in tilt),
                        "max_abs_omega_rad": max(abs(t["domega"]) for t in tilt)}
    adj = state.adjustment
    if adj is not None:
        ids = np.asarray(adj.point_id).astype(str)
        kind = np.asarray(adj.kind).astype(str)
        d, s2 = [], []
        for j in np.flatnonzero(kind == "check"):
            t = truth.points.get(ids[j])
            if t is None:
                continue
            d.append(np.asarray(adj.XY_m[j], float) - (t["X"], t["Y"]))
            s2.append(np.trace(np.asarray(adj.cov_XY_m2[j], float)))
        if d:
            d = np.array(d)
            rmse = float(np.sqrt(np.mean(np.sum(d ** 2, axis=1))))
            pred = float(np.sqrt(np.mean(s2)))
            out["check"] = {"n": len(d), "rmse_m": rmse, "predicted_m": pred,
                            "rmse_gsd": rmse / truth.gsd_m, "ratio_to_predicted": rmse / pred if pred else None}
    return out


def truth_comparison_lines(cmp: dict) -> list[str]:
    lines = ["against the truth of the rendered strip:"]
    if "fiducials" in cmp:
        f = cmp["fiducials"]
        lines.append(f"  fiducial centres  {f['rms_px']:.4f} px RMS, {f['max_px']:.4f} px max ({f['n']} marks)")
    if "tilts" in cmp:
        t = cmp["tilts"]
        lines.append(f"  phi, omega        max error {t['max_abs_phi_rad']:.2e}, {t['max_abs_omega_rad']:.2e} rad")
    if "check" in cmp:
        c = cmp["check"]
        lines.append(f"  check points      RMSE {c['rmse_m']:.3f} m = {c['rmse_gsd']:.2f} GSD, predicted "
                     f"{c['predicted_m']:.3f} m ({c['n']} points)")
    return lines


def _focal_view(fc: dict | None) -> dict | None:
    """The focal-length check for the page: its line and a row per focal length."""
    if not fc:
        return None
    rows = [[", ".join(c.get("camera") or []), ", ".join(c.get("strips") or []), _num(c.get("focal_mm"), "{:g}"),
             _num(c.get("estimate_mm"), "{:.2f}"), _num(c.get("sigma_mm"), "{:.2f}"),
             _num(None if c.get("ratio") is None else 100 * (c["ratio"] - 1), "{:+.2f}"),
             _num(c.get("z"), "{:+.1f}"), _num(c.get("tilt_shift_rad"), "{:.1e}"),
             "off" if c.get("off") else ("ok" if c.get("determined") else "not determined")
             if c.get("estimate_mm") is not None else ""] for c in fc.get("cameras", ())]
    return {"status": fc.get("status"), "text": fc.get("text"), "rows": rows,
            "estimated": any(c.get("estimate_mm") is not None for c in fc.get("cameras", ())),
            "verdict": {"ok": "ok", "off": "failed"}.get(fc.get("status"), "unverified")}


# ------------------------------------------------------------------ the summary
def summary_lines(state) -> list[str]:
    rep_adj = _adjustment_entry(state) if state.adjustment is not None else {}
    imgs = state.project.images if state.project else ()
    n_ok = len(state.segment) if state.adjustment is not None else len(state.ios)
    lines = [f"scans     {n_ok} of {len(imgs)} processed" if imgs else "scans     none",
             f"pairs     {len(state.pair_matches)} of {len(state.pairs) or max(len(imgs) - 1, 0)} matched"]
    if state.adjustment is not None:
        lines.append(f"points    {rep_adj['n_points']} ({', '.join(f'{v} {k}' for k, v in rep_adj['n_points_by_kind'].items())})")
        lines.append(f"sigma0    {rep_adj['sigma0']:.3f}  ({rep_adj['method']} adjustment, redundancy "
                     f"{rep_adj['redundancy']})")
        if getattr(state.adjustment, "relative", False):
            lines.append(f"datum     RELATIVE: {rep_adj['datum']}")
        if rep_adj.get("check_rmse_m"):
            c, p = rep_adj["check_rmse_m"], rep_adj.get("check_predicted_m") or {}
            lines.append(f"check     RMSE {c['planimetric']:.3f} m planimetric over {c['n']} points"
                         + (f" (predicted {p['planimetric']:.3f} m)" if p else ""))
        for c in rep_adj.get("check_not_triangulated", ()):
            lines.append(f"          check point {c['id']} not triangulated: {c['reason']}")
    fc = _focal_entry(state)
    if fc:
        lines.append(f"focal     {fc['text']}")
        lines += [f"WARNING   {w}" for w in focal_warnings(fc)]
    doubts = status_doubts(fc)
    if doubts and not state.failures:
        lines.append(f"UNVERIFIED status unverified: {len(doubts)} result(s) the run's checks name wrong:")
        lines += [f"  - {(', '.join(d['camera']) or 'camera')}"
                  + (f" (strip {', '.join(d['strips'])})" if d["strips"] else "") + f": {d['reason']}"
                  for d in doubts]
    times = "  ".join(f"{k} {v:.1f}s" for k, v in state.timings_s.items())
    lines.append(f"time      {times}  total {state.total_s:.1f}s")
    counts = state.cache_counts
    if counts:
        lines.append("work      " + "  ".join(f"{k} {v.get('computed', 0)} computed/{v.get('cached', 0)} cached"
                                             for k, v in counts.items()))
    if state.failures:
        lines.append(f"FAILED    {len(state.failures)} problem(s):")
        lines += [f"  - {p}" for p in state.failures]
    lines.append(f"results   {state.out_dir}/report.html")
    return lines


def print_summary(state, title: str | None = None) -> None:
    """The summary on stdout; with --quiet only what failed, on stderr."""
    import logging
    import sys

    quiet = not logging.getLogger("radtri").isEnabledFor(logging.INFO)
    lines = summary_lines(state)
    if quiet:
        lines = [ln for ln in lines if ln.startswith(("FAILED", "UNVERIFIED", "  - "))]
        if lines and title:
            lines.insert(0, f"== {title}")
        for ln in lines:
            print(ln, file=sys.stderr)
        return
    if title:
        print(f"== {title}")
    for line in lines:
        print(line)


def write_batch_summary(out_dir: Path, results) -> None:
    """``OUT/summary.json`` for a folder of folders: each project's status and figures."""
    rows = []
    for name, st in results:
        adj = _adjustment_entry(st) if st.adjustment is not None else {}
        rows.append({"project": name, "status": run_status(st),
                     "n_failures": len(st.failures), "sigma0": adj.get("sigma0"),
                     "check_rmse_m": (adj.get("check_rmse_m") or {}).get("planimetric"),
                     "report": f"{name}/report.json"})
    atomic_write_json(Path(out_dir) / "summary.json", {"projects": rows})
