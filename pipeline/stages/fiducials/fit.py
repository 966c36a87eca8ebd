"""The interior orientation fitted on the marks found: pixels to photo millimetres."""

from __future__ import annotations

import dataclasses

import numpy as np

from pipeline.camera import Camera
from pipeline.geometry import PLANE_MODELS, apply_homogeneous, fit_transform
from pipeline.types import FiducialMark, InteriorOrientation

from .errors import FiducialError
from .params import PARAMS
from .verdict import (Finding, Refusal, anisotropy_rule, first_refusal, marks_rule, mirror_rule, redundancy_rule,
                      refuse, rms_rule)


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
    return refuse_or(fit_marks(image_name, marks, camera, model))


def refuse_or(io: InteriorOrientation | Refusal) -> InteriorOrientation:
    """The fit, or its refusal raised (:func:`.verdict.refuse`)."""
    if isinstance(io, Refusal):
        refuse(io)
    return io


def fit_marks(image_name: str, marks: list[FiducialMark], camera: Camera,
              model: str = "affine") -> InteriorOrientation | Refusal:
    """:func:`fit_interior_orientation` without the raise: the fit, or the first refusal of
    the fit's rules (:func:`.verdict.marks_rule`, then the mirror, RMS and anisotropy rules)."""
    refusal = marks_rule(image_name, marks, camera, model)
    if refusal is not None:
        return refusal
    mm_of = dict(zip(camera.fiducial_ids, camera.fiducials_mm))
    marks = list(marks)
    warnings: list[str] = []
    ok = [i for i, m in enumerate(marks) if m.status == "ok"]
    used_model = _usable_model(model, len(ok))
    if used_model != model:
        warnings.append(f"{model} needs {PLANE_MODELS[model]} marks, {len(ok)} found: fitted {used_model}")
    px = np.array([[m.col_px, m.row_px] for m in marks])
    mm = np.array([mm_of[m.id] for m in marks])
    try:
        H, ok = _fit_leaving_out(image_name, px, mm, used_model, marks, ok)
    except FiducialError as exc:     # the marks found do not determine the model (a line of marks)
        return Refusal(str(exc))
    res_mm = apply_homogeneous(H, px) - mm
    for i, m in enumerate(marks):
        if m.status in ("ok", "rejected"):
            marks[i] = dataclasses.replace(m, residual_um=(float(1e3 * res_mm[i, 0]), float(1e3 * res_mm[i, 1])))
    r_ok = 1e3 * res_mm[ok]
    rms_um = float(np.sqrt((r_ok ** 2).sum(axis=1).mean()))
    redundancy = 2 * len(ok) - 2 * PLANE_MODELS[used_model]
    sigma0_um = float(np.sqrt((r_ok ** 2).sum() / redundancy)) if redundancy > 0 else float("nan")
    centre = px[ok].mean(axis=0)
    pix_um = _pixel_sizes_um(H, centre)
    J = _linear_part(H, centre)
    # issue 19: the layout's own standard errors (an estimated or nominal layout) are part of
    # the residuals; only what goes beyond them is a doubt
    layout_um = _layout_rms_um(camera, [marks[k].id for k in ok], redundancy)
    findings = [redundancy_rule(len(ok), used_model, redundancy), mirror_rule(image_name, J),
                rms_rule(image_name, camera, rms_um, pix_um, [marks[k].id for k in ok], layout_um),
                anisotropy_rule(image_name, camera, pix_um),
                Finding(doubts=tuple(f"mark {m.id} {m.status}: {m.reason}" for m in marks if m.status != "ok"))]
    refusal = first_refusal(findings)
    if refusal is not None:
        return refusal
    doubts = [d for f in findings for d in f.doubts]
    if camera.layout != "certificate":
        warnings.append(camera.layout_note())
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


def _fit_leaving_out(image_name: str, px: np.ndarray, mm: np.ndarray, used_model: str,
                     marks: list[FiducialMark], ok: list[int]) -> tuple[np.ndarray, list[int]]:
    """The fit on the marks ``ok``, less each mark the others predict badly (leave-one-out,
    while redundancy is left; ``marks`` gets those as ``rejected``): ``(H, ok)``."""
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
            ok = [j for j in ok if j != k]
        else:
            break
    return _fit(image_name, px[ok], mm[ok], used_model), ok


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
