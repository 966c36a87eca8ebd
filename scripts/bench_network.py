"""Benchmark of the simultaneous direction-network adjustment.

Usage::

    python scripts/bench_network.py [--photos 100] [--points 20000] [--seed 0]

Simulates an exact strip (vertical photos at different flying heights over
points at different heights, 5 um image noise), gives the network the true
values perturbed by about 2 m as initial values (as the sequential method would),
and reports the wall time of :func:`pipeline.stages.network.adjust_network`, its
peak traced memory (tracemalloc) and the process's peak RSS.
"""

from __future__ import annotations

import argparse
import resource
import time
import tracemalloc
from pathlib import Path
import sys

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from pipeline.stages.network import adjust_network  # noqa: E402
from pipeline.types import Adjustment, ControlPoint  # noqa: E402
from test_radial import simulate_strip  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=100)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    width = 1400.0
    sim = simulate_strip(a.photos, a.points, seed=a.seed, width_m=width)
    v = sim["vertical"]
    g = sim["ground"]
    rng = np.random.default_rng(a.seed)
    present = sorted(set(v.point_id) - {p for p in v.point_id if p.startswith("nadir:")})
    ctrl_ids = present[:: max(1, len(present) // 12)][:12]
    control = [ControlPoint(p, *(g[p] + rng.normal(0, 0.05, 2)), None, "control") for p in ctrl_ids]
    ids = np.array(present)
    init = Adjustment("sequential", ids, np.array(["tie"] * len(ids)),
                      np.array([g[p] for p in ids]) + rng.normal(0, 2.0, (len(ids), 2)),
                      np.zeros((len(ids), 2, 2)), np.zeros(len(ids), int), 1.0, 0,
                      np.array([]), np.zeros((0, 2)), np.array([]), np.zeros((0, 2)),
                      sim["C"][:, :2] + rng.normal(0, 2.0, (a.photos, 2)))
    print(f"{a.photos} photos, {len(present)} points, {len(v.point_id)} observations")
    tracemalloc.start()
    t0 = time.perf_counter()
    net = adjust_network(v, control, initial=init, control_sigma_m=0.05)
    dt = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    true = np.array([g[p] for p in net.point_id])
    print(f"adjust_network: {dt:.2f} s, peak traced memory {peak / 2**20:.0f} MiB, "
          f"peak RSS {rss:.0f} MiB")
    print(f"  {len(net.point_id)} points, {net.extra['n_directions']} directions, "
          f"{net.extra['iterations']} iterations, sigma0 {net.sigma0:.3f} (r = {net.redundancy}), "
          f"RMS error vs truth {np.sqrt(((net.XY_m - true) ** 2).sum(axis=1).mean()):.3f} m")


if __name__ == "__main__":
    main()
