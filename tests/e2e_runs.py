"""The command-line runs the end-to-end tests share: each rendered strip is run
once per test session (memoised here), later tests reuse its results folder."""

from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
CHECK_TOOL = ROOT.parent / "shared" / "tools" / "check_contract.py"
if not CHECK_TOOL.is_file():
    CHECK_TOOL = Path("/work/shared/tools/check_contract.py")


@dataclass
class Run:
    case_dir: Path
    scans: Path
    out: Path
    rc: int
    stdout: str
    stderr: str
    seconds: float

    @property
    def report(self) -> dict:
        return json.loads((self.out / "report.json").read_text())

    def csv(self, name: str) -> list[dict]:
        with open(self.out / name, newline="") as fh:
            return list(csv.DictReader(fh))


def radtri(*args: str, timeout: float = 1500) -> tuple[int, str, str, float]:
    """Run the command line as a user does (``python -m pipeline``)."""
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-m", "pipeline", *map(str, args)], capture_output=True,
                       text=True, timeout=timeout, cwd=ROOT, env=env)
    return r.returncode, r.stdout, r.stderr, time.perf_counter() - t0


def check_contract(kind: str, path: Path) -> None:
    """Run the contract checker of the shared tools on a results (``kind='results'``)
    or input folder; an explicit skip, with the reason, where the tool is absent."""
    import pytest

    if not CHECK_TOOL.is_file():
        pytest.skip(f"the contract checker {CHECK_TOOL} is absent")
    r = subprocess.run([sys.executable, str(CHECK_TOOL), kind, str(path)], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr


def copy_scans(case_dir: Path, dst: Path) -> Path:
    """A private copy of a case's scan folder (copy2 keeps the times, so the cache
    of a run on the original still applies to the copy)."""
    shutil.copytree(case_dir / "scans", dst, copy_function=shutil.copy2)
    return dst


def add_check_points(case_dir: Path, scans: Path, noise_px: float = 0.1, seed: int = 7) -> list[str]:
    """Add check points off the flight line, measured from the truth.

    The renderer's check points lie on the flight line, midway between two nadir
    points: there the two radial directions are collinear and radial triangulation
    cannot fix the point along the line (the adjustment says so with a large sX, or
    leaves the point out). To test the accuracy where the method works, points beside
    the line near each inner station (seen by three photos) are added as check
    points: true ground position, true height, and their pixel positions projected
    from the truth plus ``noise_px`` of noise, with that sigma_px, as an operator
    measuring a natural point would give them.
    """
    from pipeline.synth import load_truth

    truth = load_truth(case_dir)
    rng = np.random.default_rng(seed)
    centres = np.array([p.center_m for p in truth.photos], float)
    base = np.median(np.diff(centres[:, 0]))
    ids, control, meas = [], [], []
    for k in range(1, len(centres) - 1):
        for sign in (1.0, -1.0):
            X, Y = centres[k, 0] + sign * 0.1 * base, centres[k, 1] + sign * 550.0
            Z = float(np.asarray(truth.height(np.array([X]), np.array([Y]))).ravel()[0])
            rows = []
            for i, name in enumerate(truth.images):
                px = truth.project(i, np.array([[X, Y, Z]]))[0]
                if np.all(np.isfinite(px)):
                    px = px + rng.normal(0.0, noise_px, 2)
                    rows.append([name, px[0], px[1]])
            if len(rows) >= 2:
                pid = f"K{len(ids) + 1}"
                ids.append(pid)
                control.append(f"{pid},{X:.4f},{Y:.4f},{Z:.4f},check\n")
                meas += [f"{n},{pid},{c:.4f},{r:.4f},{noise_px}\n" for n, c, r in rows]
    with open(scans / "control.csv", "a") as fh:
        fh.writelines(control)
    with open(scans / "measurements.csv", "a") as fh:
        fh.writelines(meas)
    return ids


def run_case(case_dir: Path, work: Path, *extra: str, debug: bool = True) -> Run:
    """The case's scans (check points off the flight line added) run through the command
    line; ``debug``: with ``--debug`` (its images cost about a third of a run's CPU)."""
    scans = copy_scans(case_dir, work / "scans")
    add_check_points(case_dir, scans)
    out = work / "out"
    rc, so, se, sec = radtri("run", scans, "--out", out, *(("--debug",) if debug else ()), *extra)
    return Run(case_dir, scans, out, rc, so, se, sec)


_RUNS: dict[str, Run] = {}
DEBUG_RUNS = frozenset({"nominal"})
"""The session's runs made with ``--debug``: the nominal one, whose debug images
test_end_to_end checks; nothing reads the hard run's, which is made without them
(the same results: the images are drawn beside the numbers, never into them)."""


def case_run(name: str, render, tmp_path_factory) -> Run:
    """The rendered case ``name`` run through the command line once per session
    (--workers 2; ``--debug`` for :data:`DEBUG_RUNS`); later calls return the same run."""
    if name not in _RUNS:
        _RUNS[name] = run_case(render(name), tmp_path_factory.mktemp(name), "--workers", "2",
                               debug=name in DEBUG_RUNS)
    return _RUNS[name]
