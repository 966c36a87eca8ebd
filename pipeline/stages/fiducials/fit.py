"""The interior orientation fitted on the marks found: pixels to photo millimetres."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import PLANE_MODELS, apply_homogeneous, fit_transform
from pipeline.types import FiducialMark, InteriorOrientation

from .errors import FiducialError
from .params import PARAMS


def fit_interior_orientation(image_name: str, marks: list[FiducialMark], camera: Camera,
                             model: str = "affine") -> InteriorOrientation:
    """Fit scan pixels to photo mm on the found marks; exclude a mark the others contradict.

    Parameters
    ----------
    image_name : str
        The scan's name, for messages.
    marks : list of FiducialMark
        From :func:`detect_fiducials`; only marks with status ``'ok'`` are used.
    camera : Camera
    model : {'affine', 'similarity', 'projective'}

    Returns
    -------
    InteriorOrientation
        Residuals (fitted minus certificate, micrometres) on every found mark,
        RMS and sigma0 of the marks used, pixel sizes, rotation.

    Raises
    ------
    FiducialError
        With fewer than two marks, a mirrored or strongly anisotropic
        transformation, or residuals that are not credible.
    """
    if model not in PLANE_MODELS:
        raise FiducialError(f"{image_name}: unknown interior orientation model {model!r}; "
                            f"use one of {', '.join(sorted(PLANE_MODELS))}")
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    unknown = [m.id for m in marks if m.id not in mm_of]
    if unknown:
        raise FiducialError(f"{image_name}: marks {unknown} are not in the certificate {camera.name!r}")
    marks = list(marks)
    warnings: list[str] = []
    ok = [i for i, m in enumerate(marks) if m.status == "ok"]
    if len(ok) < 2:
        missing = [m.id for m in marks if m.status != "ok"]
        raise FiducialError(f"{image_name}: only {len(ok)} fiducial mark(s) found "
                            f"(missing or rejected: {', '.join(missing) or '-'}); at least two are needed")
    n_needed = max(2, math.ceil(PARAMS.min_found_fraction * len(marks)))
    if len(ok) < n_needed:
        missing = [m.id for m in marks if m.status != "ok"]
        raise FiducialError(f"{image_name}: only {len(ok)} of {len(marks)} fiducial marks of camera "
                            f"{camera.name!r} found (missing: {', '.join(missing)}): wrong camera file, "
                            "or the marks are not visible")
    doubts: list[str] = []
    used_model = _usable_model(model, len(ok))
    if used_model != model:
        warnings.append(f"{model} needs {PLANE_MODELS[model]} marks, {len(ok)} found: fitted {used_model}")
    px = np.array([[m.col_px, m.row_px] for m in marks])
    mm = np.array([mm_of[m.id] for m in marks])
    # Leave-one-out: a mark the others predict badly is excluded (needs redundancy left).
    while len(ok) - 1 > PLANE_MODELS[used_model]:
        H = _fit(image_name, px[ok], mm[ok], used_model)
        pix_um = _pixel_sizes_um(H, px[ok].mean(axis=0))
        loo = []
        for k in ok:
            rest = [j for j in ok if j != k]
            Hk = _fit(image_name, px[rest], mm[rest], used_model)
            err_um = 1e3 * np.hypot(*(apply_homogeneous(Hk, px[k:k + 1])[0] - mm[k]))
            loo.append(err_um / np.mean(pix_um))
        worst = int(np.argmax(loo))
        others = np.delete(np.array(loo), worst)
        if loo[worst] > PARAMS.reject_px and loo[worst] > 4.0 * max(np.median(others), 0.25):
            k = ok[worst]
            marks[k] = dataclasses.replace(
                marks[k], status="rejected",
                reason=f"{loo[worst]:.1f} px from where the other marks put it")
            ok.remove(k)
        else:
            break
    H = _fit(image_name, px[ok], mm[ok], used_model)
    res_mm = apply_homogeneous(H, px) - mm
    for i, m in enumerate(marks):
        if m.status in ("ok", "rejected"):
            marks[i] = dataclasses.replace(m, residual_um=(float(1e3 * res_mm[i, 0]), float(1e3 * res_mm[i, 1])))
    r_ok = 1e3 * res_mm[ok]
    rms_um = float(np.sqrt((r_ok ** 2).sum(axis=1).mean()))
    redundancy = 2 * len(ok) - 2 * PLANE_MODELS[used_model]
    if redundancy > 0:
        sigma0_um = float(np.sqrt((r_ok ** 2).sum() / redundancy))
    else:
        sigma0_um = float("nan")
        doubts.append(f"{len(ok)} marks for a {used_model} fit: no redundancy, the marks cannot "
                      "check each other (sigma0 undefined)")
    centre = px[ok].mean(axis=0)
    pix_um = _pixel_sizes_um(H, centre)
    J = _linear_part(H, centre)
    if np.linalg.det(J) > 0:
        raise FiducialError(f"{image_name}: the marks found fit only a mirrored transformation "
                            f"(photo y runs with the rows): the scan is mirrored")
    rms_px = rms_um / float(np.mean(pix_um))
    if rms_px > PARAMS.max_rms_px and rms_um > PARAMS.max_rms_um:
        raise FiducialError(f"{image_name}: interior orientation not credible: RMS residual "
                            f"{rms_um:.0f} um ({rms_px:.1f} px) on marks {[marks[k].id for k in ok]} "
                            f"of camera {camera.name!r} (wrong camera file?)")
    aniso = pix_um[0] / pix_um[1] - 1.0
    if abs(aniso) > PARAMS.max_pixel_anisotropy:
        raise FiducialError(f"{image_name}: pixel sizes {pix_um[0]:.2f} x {pix_um[1]:.2f} um differ by "
                            f"{100 * aniso:+.1f} %: not a credible scan of camera {camera.name!r} "
                            "(wrong camera file?)")
    # issue 19: the layout's own standard errors (an estimated or nominal layout) are part of
    # the residuals; only what goes beyond them is a doubt
    layout_um = _layout_rms_um(camera, [marks[k].id for k in ok], redundancy)
    if math.sqrt(max(rms_um ** 2 - layout_um ** 2, 0.0)) / float(np.mean(pix_um)) > PARAMS.warn_rms_px:
        doubts.append(f"RMS residual {rms_um:.1f} um ({rms_px:.2f} px) is large: the certificate's "
                      "mark positions may be nominal only, or marks are damaged or not marks"
                      + (f" (the layout's own standard errors account for {layout_um:.1f} um)"
                         if layout_um > 0 else ""))
    if camera.layout != "certificate":
        warnings.append(camera.layout_note())
    for m in marks:
        if m.status != "ok":
            doubts.append(f"mark {m.id} {m.status}: {m.reason}")
    warnings += doubts
    # Rotation of the film in the scan: mm -> px is diag(1,-1) R(theta) D / pixel.
    A = np.linalg.inv(J)
    M = np.diag([1.0, -1.0]) @ A
    rotation_deg = float(np.degrees(np.arctan2(M[1, 0], M[0, 0])))
    return InteriorOrientation(
        image=image_name, model=used_model, pixel_to_mm=H, marks=tuple(marks), rms_um=rms_um,
        sigma0_um=sigma0_um, pixel_size_um=(float(pix_um[0]), float(pix_um[1])),
        rotation_deg=rotation_deg, warnings=tuple(warnings), redundancy=redundancy,
        doubts=tuple(doubts))


def _layout_rms_um(camera: Camera, ids: list[str], redundancy: int) -> float:
    """The RMS residual (um) the layout's own standard errors alone leave in a fit of
    ``redundancy`` over ``len(ids)`` marks (0 for a layout without standard errors)."""
    sigma = getattr(camera, "fiducial_sigma_mm", None)
    if sigma is None or redundancy <= 0 or not ids:
        return 0.0
    sd = dict(zip(camera.fiducial_ids, sigma))
    var_mm2 = np.mean([np.sum(np.square(sd[i])) for i in ids])   # per mark, x and y together
    return float(1e3 * np.sqrt(var_mm2 * redundancy / (2 * len(ids))))


def _usable_model(model: str, n: int) -> str:
    for m in (model, "affine", "similarity"):
        if PLANE_MODELS[m] <= n and PLANE_MODELS[m] <= PLANE_MODELS[model]:
            return m
    return "similarity"


def _fit(image_name: str, px: np.ndarray, mm: np.ndarray, model: str) -> np.ndarray:
    try:
        if model == "similarity":
            # A similarity cannot flip; photo y runs against the rows, so fit on (col, -row).
            F = np.diag([1.0, -1.0, 1.0])
            return fit_transform(px * [1.0, -1.0], mm, model).matrix @ F
        return fit_transform(px, mm, model).matrix
    except ValueError as exc:
        raise FiducialError(f"{image_name}: {exc}") from None


def _linear_part(H: np.ndarray, at_px: np.ndarray) -> np.ndarray:
    """d(x, y)/d(col, row) of ``H`` at one pixel (exact for affine)."""
    uvw = H @ np.array([at_px[0], at_px[1], 1.0])
    xy = uvw[:2] / uvw[2]
    return (H[:2, :2] - np.outer(xy, H[2, :2])) / uvw[2]


def _pixel_sizes_um(H: np.ndarray, at_px: np.ndarray) -> np.ndarray:
    J = _linear_part(H, at_px)
    return 1e3 * np.hypot(J[0], J[1])
