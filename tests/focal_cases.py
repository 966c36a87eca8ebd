"""Rendered cases without their scans, for the focal-length check (issue 20, 20i):
the renderer's exact geometry, truth, control and measurements, each scan an empty
file. Stages 3-5 then run on observations cast from the truth
(:func:`block_runs.truth_observations`); no image is drawn, so a case takes a
second or two and any seed or terrain can be had."""

from __future__ import annotations

import contextlib
import dataclasses
from pathlib import Path

import numpy as np


@contextlib.contextmanager
def geometry_only():
    """Render cases without drawing their scans or texture (truth and inputs only)."""
    from pipeline.synth import block, render

    class _NoScan:
        def __init__(self, *a, **k):
            pass

        def block(self, r0, r1):
            return None

    saved = (render._ScanRenderer, render._write_scan, render._preview, render._to_samples, render.ground_model)
    gm = render.ground_model
    render._ScanRenderer = _NoScan
    def no_scan(path, blocks, case):       # an empty file: the folder lists the scan
        for _ in blocks:
            pass
        Path(path).write_bytes(b"")

    render._write_scan = no_scan
    render._preview = lambda *a, **k: None
    render._to_samples = lambda dn, case: None
    render.ground_model = lambda case, seed=0, texture=True: gm(case, seed, texture=False)
    bgm = block._block_ground
    block._block_ground = lambda case, seed, texture=True: bgm(case, seed, texture=False)
    try:
        yield
    finally:
        (render._ScanRenderer, render._write_scan, render._preview, render._to_samples,
         render.ground_model) = saved
        block._block_ground = bgm


def geometry_case(work: Path, name: str, seed: int = 0, **overrides) -> Path:
    """A case rendered without its scans into ``work`` (once): a strip case of
    :data:`pipeline.synth.CASES` (``scans/``), or with ``name`` starting ``block`` a
    block (``block/``, :func:`pipeline.synth.block.render_block_case`); its folder."""
    import hashlib
    import json

    from pipeline.synth import render_case
    from pipeline.synth.block import render_block_case

    key = hashlib.sha256(json.dumps(overrides, sort_keys=True, default=str).encode()).hexdigest()[:8]
    d = Path(work) / f"{name}-{seed}-{key}"
    if not (d / "truth.json").is_file():
        with geometry_only():
            if name.startswith("block"):
                render_block_case(d, seed=seed, **overrides)
            else:
                render_case(name, d, seed=seed, **overrides)
    return d


def scaled(camera, factor: float):
    """``camera`` with its focal length changed by ``factor`` (0.05: 5 % longer)."""
    return dataclasses.replace(camera, focal_mm=round(camera.focal_mm * (1.0 + factor), 4))


def truth_ios(truth, io_error_um: float = 0.0, seed: int = 0) -> list:
    """Every image's interior orientation from the truth (the scanner's true affinity).

    ``io_error_um`` > 0: each one off by a random affinity of about that many
    micrometres at the format's corners (as a fiducial fit leaves it), its marks at
    their true pixels and ``sigma0_um = rms_um = io_error_um`` (what the fit would
    say); else exact, without marks (an orientation given, not measured)."""
    from pipeline.types import FiducialMark, InteriorOrientation

    if io_error_um <= 0:
        return [InteriorOrientation(im, "affine", truth.pixel_to_film[i], (), 0.0, 0.0, (0.0, 0.0))
                for i, im in enumerate(truth.images)]
    rng = np.random.default_rng(seed)
    out = []
    for i, im in enumerate(truth.images):
        e = io_error_um * 1e-3                          # mm
        A = np.eye(3)
        A[:2, :2] += rng.normal(0, e / 115.0, (2, 2))   # linear terms: e at 115 mm
        A[:2, 2] = rng.normal(0, e, 2)
        marks = tuple(FiducialMark(k, float(c), float(r), "ok") for k, (c, r) in truth.fiducials_px[i].items())
        out.append(InteriorOrientation(im, "affine", A @ truth.pixel_to_film[i], marks, io_error_um,
                                       io_error_um, (0.0, 0.0)))
    return out


def stages_3_to_5(truth, project, obs, ios, cameras, ground: bool = True):
    """Photo coordinates, relative orientations, levelling and bundle (stage 3), and
    with ``ground`` the tilts and the ground adjustment (stages 4-5, else None)."""
    from pipeline.stages import adjustment, tilt
    from pipeline.stages.parallax import orient_block, orient_strip, relative_orientation
    from pipeline.stages.photo import photo_coordinates

    coords = photo_coordinates(obs, ios, cameras)
    n = len(truth.images)
    if project.is_block:
        strip = [project.strip_of(im) for im in truth.images]
        forward = [(i, i + 1) for i in range(n - 1) if strip[i] == strip[i + 1]]
        X = np.array([p.center_m[0] for p in truth.photos])
        side = [(i, j) for i in range(n) for j in range(n) if strip[j] == strip[i] + 1
                and abs(X[i] - X[j]) < 300]
        ros = [relative_orientation(coords, i, j) for i, j in forward + side]
        so = orient_block(coords, ros, list(project.control))
        if not ground:
            return ros, so, None
        vertical = tilt.correct_tilts(coords, so.photos, cameras, pairs=forward)
        adj = adjustment.triangulate_block(vertical, list(project.control), so)
    else:
        ros = [relative_orientation(coords, i, i + 1) for i in range(n - 1)]
        so = orient_strip(coords, ros, list(project.control))
        if not ground:
            return ros, so, None
        vertical = tilt.correct_tilts(coords, so.photos, cameras)
        adj = adjustment.triangulate(vertical, list(project.control), levelling=so)
    return ros, so, adj


