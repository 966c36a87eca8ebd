"""Where a rendered block's check-point errors come from (docs/block.md, "Is the stated
error honest").

Reruns stages 4 and 5 (``tilt.correct_tilts``, ``adjustment.triangulate_block``) in
this process on a finished run of ``scripts/block_check_errors.py`` (its stage 3 from
the results cache), with one input swapped for the truth at a time, and prints the
errors of the grid and rendered check points against the truth (RMS per coordinate,
RMS stated, their ratio, mean z^2/2, mean error):

- as run; with the true tilts; with the photos' common tilt error removed; with the
  true interior orientations;
- every control and check point measured exactly (the tie points alone);
- the control as rendered, the check points exact (the control's measuring noise);
- Monte Carlo: ``--draws`` fresh 0.1 px draws of the control and check points'
  measurements (the tie points as matched): the pooled RMS against the stated error;
  and the control's alone: the scatter of the grid's mean error (the block's shift),
  and where the rendered control's shift lies in it (Mahalanobis^2, 2 dof)::

    python scripts/block_error_sources.py /tmp/block_check_errors/2x3-800-s0 \\
        /work/.radtri-cache/block-2x3-800-771865408389934b --draws 40
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path[:0] = [str(ROOT)]

from pipeline.project import Cache, load_block  # noqa: E402
from pipeline.stages import adjustment, tilt  # noqa: E402
from pipeline.synth import load_truth  # noqa: E402


class Rerun:
    """Stages 4-5 of a finished block run, with its inputs open to swapping."""

    def __init__(self, work: Path, case: Path):
        cache_dir = work / "out" / "cache"
        cache = Cache(cache_dir)
        entry = sorted((cache_dir / "parallax").glob("*.npz"))
        if len(entry) != 1:
            raise SystemExit(f"{cache_dir / 'parallax'}: {len(entry)} entries, not one")
        self.coords, _, _, self.strip = cache.get("parallax", entry[0].stem)["value"]
        self.project = load_block(work / "block")
        self.truth = load_truth(case)
        self.index = {n: i for i, n in enumerate(self.truth.images)}
        images = list(self.coords.images)
        self.forward = [(i, i + 1) for i in range(len(images) - 1)
                        if images[i].split("/")[0] == images[i + 1].split("/")[0]]
        self.xyz = {c.id: (c.X_m, c.Y_m, c.Z_m) for c in self.project.control}
        self.role = {c.id: c.role for c in self.project.control}
        pid = np.asarray(self.coords.point_id).astype(str)
        self.rows = np.flatnonzero([p in self.xyz for p in pid])
        self.is_control = np.array([self.role[pid[i]] == "control" for i in self.rows])
        self.exact_px = np.array([self.truth.project(self.index[images[self.coords.image_index[i]]],
                                                     np.array([self.xyz[pid[i]]]))[0] for i in self.rows])

    def photos_true(self, keep_common: bool = False):
        out = []
        e = self.tilt_errors()
        common = e.mean(0) if keep_common else np.zeros(2)
        for p in self.strip.photos:
            t = self.truth.photos[self.index[p.image]]
            out.append(dataclasses.replace(p, phi_rad=t.phi_rad + common[0], omega_rad=t.omega_rad + common[1]))
        return tuple(out)

    def tilt_errors(self) -> np.ndarray:
        return np.array([[p.phi_rad - self.truth.photos[self.index[p.image]].phi_rad,
                          p.omega_rad - self.truth.photos[self.index[p.image]].omega_rad] for p in self.strip.photos])

    def coords_with(self, px=None, ios=None):
        """Photo coordinates with other pixels (of the control and check rows) or other
        interior orientations; the covariances are kept."""
        c = self.coords if px is None else dataclasses.replace(self.coords, px=px)
        ios = c.ios if ios is None else tuple(ios)
        xy = c.xy_mm.copy()
        for k, io in enumerate(ios):
            m = c.image_index == k
            xy[m] = self.project.camera.reduce_to_principal_point_mm(io.px_to_mm(c.px[m]))
        return dataclasses.replace(c, xy_mm=xy, ios=ios)

    def adjust(self, coords=None, photos=None):
        v = tilt.correct_tilts(coords or self.coords, photos or self.strip.photos, self.project.camera,
                               pairs=self.forward)
        return adjustment.triangulate_block(v, list(self.project.control), self.strip)

    def checks(self, adj):
        """Check-point errors against the truth: (is grid, errors (n, 2), covariances)."""
        pid = np.asarray(adj.point_id).astype(str)
        sel = [i for i, p in enumerate(pid) if p in self.xyz and self.role[p] == "check"]
        d = np.array([adj.XY_m[i] - self.xyz[pid[i]][:2] for i in sel])
        return np.array([pid[i].startswith("Q") for i in sel]), d, np.asarray(adj.cov_XY_m2)[sel]

    def px_drawn(self, rng, control_sigma_px: float, check_sigma_px: float, control_as_run: bool = False):
        px = self.coords.px.copy()
        new = self.exact_px.copy()
        sig = np.where(self.is_control, control_sigma_px, check_sigma_px)[:, None]
        new += rng.normal(0.0, 1.0, new.shape) * sig
        if control_as_run:
            new[self.is_control] = self.coords.px[self.rows][self.is_control]
        px[self.rows] = new
        return px


def line(label: str, grid, d, cov) -> str:
    parts = []
    for name, m in (("grid", grid), ("rendered", ~grid)):
        dm, cm = d[m], cov[m]
        act = np.sqrt((dm ** 2).mean())
        pred = np.sqrt(np.trace(cm, axis1=1, axis2=2).mean() / 2)
        z2 = np.einsum("ni,nij,nj->n", dm, np.linalg.inv(cm), dm).mean() / 2
        mean = dm.mean(0)
        parts.append(f"{name} {len(dm)}: act {act:.3f} pred {pred:.3f} ratio {pred / act:.2f} z^2/2 {z2:.2f} "
                     f"mean ({mean[0]:+.3f}, {mean[1]:+.3f})")
    return f"{label:<44} " + " | ".join(parts)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("work", type=Path, help="a case folder of block_check_errors.py (block/, out/)")
    ap.add_argument("case", type=Path, help="the rendered block (truth.json)")
    ap.add_argument("--draws", type=int, default=20)
    ap.add_argument("--seed", type=int, default=11)
    args = ap.parse_args(argv)
    r = Rerun(args.work, args.case)
    e = r.tilt_errors()
    print(f"{args.case.name}: phi errors {np.round(e[:, 0] * 1e4, 2).tolist()} e-4 rad, "
          f"omega {np.round(e[:, 1] * 1e4, 2).tolist()} e-4 rad", flush=True)

    def show(label, adj):
        print(line(label, *r.checks(adj)), flush=True)
        return adj

    show("as run", r.adjust())
    show("true tilts", r.adjust(photos=r.photos_true()))
    show("true tilts + the common tilt error", r.adjust(photos=r.photos_true(keep_common=True)))
    ios = [dataclasses.replace(io, pixel_to_mm=np.linalg.inv(np.asarray(r.truth.film_to_pixel[r.index[io.image]],
                                                                        float))) for io in r.coords.ios]
    show("true interior orientations", r.adjust(coords=r.coords_with(ios=ios)))
    rng = np.random.default_rng(args.seed)
    show("control and check points measured exactly", r.adjust(coords=r.coords_with(r.px_drawn(rng, 0.0, 0.0))))
    shifted = show("control as rendered, check points exact",
                   r.adjust(coords=r.coords_with(r.px_drawn(rng, 0.0, 0.0, control_as_run=True))))
    if args.draws < 2:
        return 0
    pooled, stated = [], None
    for _ in range(args.draws):
        grid, d, cov = r.checks(r.adjust(coords=r.coords_with(r.px_drawn(rng, 0.1, 0.1))))
        pooled.append((d[grid] ** 2).mean(0))
        stated = cov[grid][:, [0, 1], [0, 1]].mean(0)
    act = np.mean(pooled, 0)
    print(f"Monte Carlo, {args.draws} draws of 0.1 px on control and check points: grid RMS "
          f"{np.sqrt(act.mean()):.3f} m against {np.sqrt(stated.mean()):.3f} m stated (ratio "
          f"{np.sqrt(stated.mean() / act.mean()):.2f}); X {np.sqrt(act[0]):.3f} against {np.sqrt(stated[0]):.3f} "
          f"({np.sqrt(stated[0] / act[0]):.2f}), Y {np.sqrt(act[1]):.3f} against {np.sqrt(stated[1]):.3f} "
          f"({np.sqrt(stated[1] / act[1]):.2f})", flush=True)
    means = []
    for _ in range(args.draws):
        grid, d, _ = r.checks(r.adjust(coords=r.coords_with(r.px_drawn(rng, 0.1, 0.0))))
        means.append(d[grid].mean(0))
    means = np.array(means)
    C = np.cov(means.T)
    grid, d, _ = r.checks(shifted)
    obs = d[grid].mean(0)
    print(f"Monte Carlo, {args.draws} draws of 0.1 px on the control alone: the grid's mean error scatters by "
          f"({np.sqrt(C[0, 0]):.3f}, {np.sqrt(C[1, 1]):.3f}) m; the rendered control's ({obs[0]:+.3f}, "
          f"{obs[1]:+.3f}) m lies at Mahalanobis^2 {float(obs @ np.linalg.solve(C, obs)):.1f} (2 dof)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
