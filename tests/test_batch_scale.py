"""Archive scale: identical reruns (1 worker against 2, local against a Dask
cluster), a run killed with -9 and resumed, a cluster worker killed mid-run.

Two small rendered strips (3 and 2 photos of 800 px) in one folder of folders; the
serial run of that folder is the reference every other run must equal byte for
byte (points.csv, tiepoints.csv, directions.csv) and, apart from times, dates and
cache counts, report.json.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from e2e_runs import ROOT, copy_scans, radtri

pytestmark = pytest.mark.slow

OUTPUTS = ("points.csv", "tiepoints.csv", "directions.csv")
STRIPS = ("strip_a", "strip_b")
PHOTOS = {"strip_a": 3, "strip_b": 2}
# What may differ between two runs of the same input: when and how fast they ran,
# and how much came from the cache.
VOLATILE = ("created_utc", "timings_s", "total_s", "cache")


def _stable_report(out: Path) -> dict:
    rep = json.loads((out / "report.json").read_text())
    return {k: v for k, v in rep.items() if k not in VOLATILE}


def assert_same_results(out: Path, ref: Path) -> None:
    for name in OUTPUTS:
        assert (out / name).read_bytes() == (ref / name).read_bytes(), f"{out / name} differs from {ref / name}"
    assert _stable_report(out) == _stable_report(ref)
    leftovers = [p for p in out.rglob("*.tmp")]
    assert not leftovers, leftovers


@pytest.fixture(scope="session")
def archive(render, tmp_path_factory) -> Path:
    """A folder of two strip folders (two independent renders: 3 and 2 photos)."""
    parent = tmp_path_factory.mktemp("archive") / "flights"
    for seed, name in zip((1, 2), STRIPS):
        copy_scans(render("nominal", seed=seed, n_photos=PHOTOS[name], scan_size_px=800), parent / name)
    return parent


@pytest.fixture(scope="session")
def serial(archive, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("serial") / "out"
    rc, so, se, _ = radtri("run", archive, "--out", out, "--workers", "1")
    assert rc == 0, se[-3000:]
    for s in STRIPS:
        rep = json.loads((out / s / "report.json").read_text())
        assert rep["status"] == "ok" and rep["cache"]["tiepoints"]["computed"] == PHOTOS[s] - 1
        assert rep["adjustment"]["check"], "the strips must be triangulated for the comparison to mean anything"
    return out


def test_two_workers_give_identical_results(archive, serial, tmp_path):
    out = tmp_path / "out"
    rc, so, se, _ = radtri("run", archive, "--out", out, "--workers", "2")
    assert rc == 0, se[-3000:]
    for s in STRIPS:
        assert_same_results(out / s, serial / s)


def _wait_for(pred, timeout_s: float, proc=None) -> None:
    t0 = time.monotonic()
    while not pred():
        if proc is not None and proc.poll() is not None:
            raise AssertionError(f"the run ended (rc {proc.returncode}) before the moment to kill it")
        if time.monotonic() - t0 > timeout_s:
            raise AssertionError("timed out")
        time.sleep(0.05)


def test_killed_run_resumes_with_the_same_outputs(archive, serial, tmp_path):
    """kill -9 as soon as the first pair's tie points are in the cache; the rerun reuses
    the three scans and that pair, computes the rest, and equals the serial run."""
    scans, out = archive / "strip_a", tmp_path / "out"
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    proc = subprocess.Popen([sys.executable, "-m", "pipeline", "run", str(scans), "--out", str(out), "-q"],
                            cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        _wait_for(lambda: any((out / "cache" / "tiepoints").glob("*.npz")), 600, proc)
        proc.send_signal(signal.SIGKILL)
        proc.wait(30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    assert not (out / "report.json").exists()
    # a write the kill cut off: left behind as a temporary file, never as the target
    (out / "cache" / "tiepoints" / ".deadbeef.npz.a1b2c3d4.tmp").write_bytes(b"half")
    rc, so, se, _ = radtri("run", scans, "--out", out)
    assert rc == 0, se[-3000:]
    cache = json.loads((out / "report.json").read_text())["cache"]
    assert cache["fiducials"] == {"computed": 0, "cached": 3, "failed": 0}
    assert cache["tiepoints"]["cached"] >= 1 and cache["tiepoints"]["failed"] == 0
    assert "removed" in se and ".deadbeef.npz.a1b2c3d4.tmp" in se
    assert_same_results(out, serial / "strip_a")


def test_a_second_run_on_the_same_results_folder_is_refused(archive, serial, tmp_path):
    from pipeline.project import results_folder_lock

    out = tmp_path / "out"
    with results_folder_lock(out):
        rc, so, se, _ = radtri("run", archive / "strip_a", "--out", out)
    assert rc == 2 and "in use by another radtri run" in se
    assert not (out / "report.json").exists()


# ------------------------------------------------------------------ Dask
@pytest.fixture(scope="module")
def local_cluster():
    distributed = pytest.importorskip("distributed")
    # the workers import this worktree's pipeline, as the command line does
    before = os.environ.get("PYTHONPATH")
    os.environ["PYTHONPATH"] = str(ROOT) + os.pathsep + (before or "")
    try:
        with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                      dashboard_address=None, silence_logs=40) as cluster:
            yield cluster
    finally:
        if before is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = before


def test_dask_cluster_gives_the_serial_results(archive, serial, local_cluster, tmp_path):
    out = tmp_path / "out"
    rc, so, se, _ = radtri("run", archive, "--out", out, "--scheduler", local_cluster.scheduler_address)
    assert rc == 0, se[-3000:]
    assert "cluster: " in se
    for s in STRIPS:
        assert_same_results(out / s, serial / s)


def test_a_block_gives_the_same_results_on_1_and_2_workers_and_a_cluster(block_2x3_case, block_2x3_run,
                                                                          local_cluster, tmp_path):
    """A block is a graph of tasks per scan, overlap try, pair and global step: on 1
    worker, on 2 local workers and on a Dask cluster (2 worker processes) its
    results are the same byte for byte. (The 2 x 3 block of 800 px scans, four forward
    and three side pairs; its 2-worker run is the session's, tests/conftest.py, made
    from an empty results folder as these are.)"""
    block = block_2x3_case / "block"
    outs = {"two": block_2x3_run.out}
    assert block_2x3_run.rc == 0, block_2x3_run.stderr[-3000:]
    for name, extra in (("serial", ("--workers", "1")),
                        ("cluster", ("--scheduler", local_cluster.scheduler_address))):
        outs[name] = tmp_path / name
        rc, so, se, _ = radtri("run", block, "--block", "--out", outs[name], *extra)
        assert rc == 0, se[-3000:]
    assert "cluster: " in se
    rep = json.loads((outs["serial"] / "report.json").read_text())
    assert rep["cache"]["fiducials"]["computed"] == 6 and rep["cache"]["overlap"]["computed"] == 9
    assert rep["block"]["side_lap"]["s1-s2"]["n_tiepoints"] > 0 and rep["adjustment"]["check"]
    two = json.loads((outs["two"] / "report.json").read_text())
    assert two["cache"]["fiducials"]["computed"] == 6 and two["cache"]["overlap"]["computed"] == 9
    for name in ("two", "cluster"):
        assert_same_results(outs[name], outs["serial"])


def test_scheduler_from_the_environment_and_unreachable(archive, tmp_path):
    pytest.importorskip("distributed")
    env = {"RADTRI_SCHEDULER": "tcp://127.0.0.1:9",            # nothing listens there
           "DASK_DISTRIBUTED__COMM__TIMEOUTS__CONNECT": "2s"}
    before = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    try:
        rc, so, se, _ = radtri("run", archive / "strip_a", "--out", tmp_path / "o")
    finally:
        for k, v in before.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    assert rc == 2 and "tcp://127.0.0.1:9" in se and "cannot connect" in se
    assert not (tmp_path / "o" / "report.json").exists()


def test_a_killed_worker_has_its_tasks_redone(archive, serial, local_cluster, tmp_path):
    """One worker process is killed (SIGKILL) while the pairs of a strip are being
    matched; the scheduler gives its tasks to the other (and to the nanny's new
    worker) and the run completes with the serial results."""
    from distributed import Client

    from pipeline import batch

    out = tmp_path / "out"
    result = {}
    opts = batch.RunOptions(out_dir=out, scheduler=local_cluster.scheduler_address, progress="none")
    with Client(local_cluster.scheduler_address) as client:
        def busy() -> list[str]:
            """Workers running a task of the pairs (all three scans are done)."""
            if len(list(out.glob("cache/fiducials/*.npz"))) < 3:
                return []
            return [w for w, keys in client.processing().items() if keys]

        t = threading.Thread(target=lambda: result.setdefault("rc", batch.run(archive / "strip_a", opts)))
        t.start()
        try:
            _wait_for(lambda: bool(busy()), 600)
            victim = busy()[0]
            pid = client.run(os.getpid, workers=[victim])[victim]
            os.kill(pid, signal.SIGKILL)
        finally:
            t.join(900)
        assert pid not in client.run(os.getpid).values()      # it was killed and replaced
    assert result.get("rc") == 0
    rep = json.loads((out / "report.json").read_text())
    assert rep["failures"] == [] and rep["cache"]["tiepoints"]["computed"] == 2
    assert_same_results(out, serial / "strip_a")


def test_a_scan_failing_on_a_worker_is_reported_like_a_local_failure(local_cluster, tmp_path):
    from pipeline.batch import bundled_strip

    src = bundled_strip()[0]          # the bundled strip's scan folder
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("camera.json", "001.jpg", "002.jpg"):
        shutil.copy2(src / name, scans / name)
    (scans / "003.jpg").write_bytes(b"")
    reports = []
    for extra in ((), ("--scheduler", local_cluster.scheduler_address)):
        out = tmp_path / f"out{len(reports)}"
        rc, so, se, _ = radtri("run", scans, "--out", out, "--only", "fiducials", *extra)
        assert rc == 1 and "003.jpg" in se and "Traceback" not in se
        reports.append(_stable_report(out))
    assert reports[0] == reports[1]
    (failure,) = reports[1]["failures"]
    assert failure["stage"] == "fiducials" and failure["item"] == "003.jpg" and "ScanError" in failure["reason"]
