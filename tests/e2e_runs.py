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


def copy_scans(case_dir: Path, dst: Path) -> Path:
    """A private copy of a case's scan folder (copy2 keeps the times, so the cache
    of a run on the original still applies to the copy)."""
    shutil.copytree(case_dir / "scans", dst, copy_function=shutil.copy2)
    return dst


def run_case(case_dir: Path, work: Path, *extra: str) -> Run:
    scans = copy_scans(case_dir, work / "scans")
    out = work / "out"
    rc, so, se, sec = radtri("run", scans, "--out", out, "--debug", *extra)
    return Run(case_dir, scans, out, rc, so, se, sec)


_RUNS: dict[str, Run] = {}
STAGE_MODULES = ("pipeline.synth", "pipeline.stages.fiducials", "pipeline.stages.tiepoints",
                 "pipeline.stages.parallax", "pipeline.stages.tilt", "pipeline.stages.strip")


def need_stages() -> None:
    """Skip (not fail) while a stage or the renderer is not on this branch yet."""
    import pytest

    for name in STAGE_MODULES:
        pytest.importorskip(name)


def nominal(render, tmp_path_factory) -> Run:
    """The nominal strip, run once per session with --debug --workers 2."""
    need_stages()
    if "nominal" in _RUNS:
        return _RUNS["nominal"]
    case = render("nominal")
    run = run_case(case, tmp_path_factory.mktemp("nominal"), "--workers", "2")
    _RUNS["nominal"] = run
    return run


def hard(render, tmp_path_factory) -> Run:
    """The hard strip, run once per session."""
    need_stages()
    if "hard" in _RUNS:
        return _RUNS["hard"]
    case = render("hard")
    run = run_case(case, tmp_path_factory.mktemp("hard"))
    _RUNS["hard"] = run
    return run
