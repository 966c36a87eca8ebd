"""Benchmark of the simultaneous direction-network adjustment.

Usage::

    python scripts/bench_network.py [--photos 100] [--points 20000] [--seed 0]
    python scripts/bench_network.py --monte-carlo 400 [--nadir-sigma-um 8]

Simulates an exact strip (vertical photos at different flying heights over
points at different heights, 5 um image noise), gives the network the true
values perturbed by about 2 m as initial values (as the sequential method would),
and reports the wall and CPU time of :func:`pipeline.stages.network.adjust_network`,
then (a second run) its peak traced memory (tracemalloc) and the process's peak RSS.

``--monte-carlo N`` instead checks the network's propagated covariances: N full
adjustments of a 5-photo strip (138 points) with fresh image noise (and control
noise, and optionally nadir-point noise), the empirical covariance of every point
against the propagated one (relative element differences, off-diagonals scaled by
the standard errors; the sampling error of a variance is sqrt(2 / N)).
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
from helpers import simulate_strip  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--photos", type=int, default=100)
    ap.add_argument("--points", type=int, default=20000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--monte-carlo", type=int, default=0, metavar="N")
    ap.add_argument("--nadir-sigma-um", type=float, default=0.0)
    a = ap.parse_args()
    if a.monte_carlo:
        return monte_carlo(a.monte_carlo, a.nadir_sigma_um / 1000.0)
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
    # timed without tracemalloc (which slows every allocation), then again for memory
    t0, c0 = time.perf_counter(), time.process_time()
    net = adjust_network(v, control, initial=init, control_sigma_m=0.05)
    dt, dc = time.perf_counter() - t0, time.process_time() - c0
    tracemalloc.start()
    adjust_network(v, control, initial=init, control_sigma_m=0.05)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    true = np.array([g[p] for p in net.point_id])
    print(f"adjust_network: {dt:.2f} s wall, {dc:.2f} s CPU (all threads), peak traced memory {peak / 2**20:.0f} MiB, "
          f"peak RSS {rss:.0f} MiB")
    print(f"  {len(net.point_id)} points, {net.extra['n_directions']} directions, "
          f"{net.extra['iterations']} iterations, sigma0 {net.sigma0:.3f} (r = {net.redundancy}), "
          f"RMS error vs truth {np.sqrt(((net.XY_m - true) ** 2).sum(axis=1).mean()):.3f} m")


def monte_carlo(n: int, nadir_sigma_mm: float) -> None:
    from helpers import network_monte_carlo

    t0 = time.perf_counter()
    rel = network_monte_carlo(n, nadir_sigma_mm)
    print(f"network Monte Carlo, {n} adjustments ({time.perf_counter() - t0:.0f} s), "
          f"{len(rel)} points, nadir sigma {1000 * nadir_sigma_mm:.0f} um: relative element "
          f"difference median {np.median(rel):.3f}, 95th percentile {np.percentile(rel, 95):.3f}, "
          f"max {rel.max():.3f} (sampling error of a variance {np.sqrt(2 / n):.3f})")


if __name__ == "__main__":
    main()
