"""The global steps in the one graph of tasks (``batch._run_graph``): a pair's relative
orientation starts as soon as the pairs that share its photos are matched, while the
strip's other pairs still match, and it is the same number for number as the one from the
whole strip's observations; the joint steps (orientation, tilt, strip) follow."""

from __future__ import annotations

import contextlib
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from block_runs import link_cache
from pipeline import batch


@contextlib.contextmanager
def _threads_kept():
    """A unit run in this process sets OpenCV's and torch's threads to one (as a worker
    does); the test session gets its own back."""
    import cv2

    torch = __import__("sys").modules.get("torch")
    n_cv, n_torch = cv2.getNumThreads(), torch.get_num_threads() if torch else None
    try:
        yield
    finally:
        cv2.setNumThreads(n_cv)
        if torch is not None:
            torch.set_num_threads(n_torch)


def test_a_pairs_relative_orientation_starts_before_the_strip_is_matched(nominal_run, tmp_path, monkeypatch):
    """On the nominal strip (5 scans, 4 pairs) with the tie points of its last pair slow to
    come (their stored matches, after a wait), on 4 threads: the first pair's relative
    orientation is done before the last pair's tie points; the results are the session
    run's byte for byte, and every relative orientation is the one from the whole strip's
    photo coordinates, bit for bit."""
    from pipeline.stages import parallax, photo

    out = link_cache(nominal_run.out, tmp_path / "out")
    with _threads_kept():
        cached = batch.run_project(nominal_run.scans, batch.RunOptions(out_dir=out, progress="none"))
        stored = dict(cached.pair_matches)
        pairs = list(stored)
        assert len(pairs) == 4
        events, lock = [], threading.Lock()

        def note(what, pair):
            with lock:
                events.append((what, pair))

        def tiepoints(path_l, path_r, *args, **kwargs):
            pair = (Path(path_l).name, Path(path_r).name)
            time.sleep(3.0 if pair == pairs[-1] else 0.05)
            note("tiepoints", pair)
            return {"matches": stored[pair], "seconds": 0.0}

        real_relative = batch._relative_unit

        def relative(obs, ios, camera, fmt, left, right, debug_dir):
            value = real_relative(obs, ios, camera, fmt, left, right, debug_dir)
            note("relative", (value["ro"].left, value["ro"].right))
            return value

        @contextlib.contextmanager
        def threads(options, n_units):
            with ThreadPoolExecutor(max_workers=4) as pool:
                yield pool

        monkeypatch.setattr(batch, "_features_unit", lambda *a: {"features": None, "seconds": 0.0})
        monkeypatch.setattr(batch, "_coarse_unit", lambda *a: {"coarse": None, "error": None, "seconds": 0.0})
        monkeypatch.setattr(batch, "_tiepoints_unit", tiepoints)
        monkeypatch.setattr(batch, "_relative_unit", relative)
        monkeypatch.setattr(batch, "_executor", threads)
        state = batch.run_project(nominal_run.scans, batch.RunOptions(out_dir=out, progress="none",
                                                                      from_stage="tiepoints"))
    assert state.exit_code == 0, state.failures
    assert state.cache_counts["tiepoints"]["computed"] == 4 and state.cache_counts["relative"]["computed"] == 4
    assert events.index(("relative", pairs[0])) < events.index(("tiepoints", pairs[-1])), events
    for name in ("points.csv", "tiepoints.csv", "directions.csv"):
        assert (out / name).read_bytes() == (nominal_run.out / name).read_bytes(), name
    coords = photo.photo_coordinates(state.observations, [state.ios[n] for n in state.segment],
                                     state.project.camera)
    for k, ro in enumerate(state.ros):
        whole = parallax.relative_orientation(coords, k, k + 1)
        assert (ro.left, ro.right) == (whole.left, whole.right)
        for field in ("values", "covariance", "y_parallax_before_um", "y_parallax_after_um", "inlier"):
            assert np.array_equal(getattr(ro, field), getattr(whole, field)), (k, field)
        assert ro.sigma0 == whole.sigma0 and list(ro.point_id) == list(whole.point_id)


def test_a_block_strips_turned_scan_is_re_identified_with_the_strips_own_camera(render, tmp_path):
    """A block whose top-level camera.json holds three of the four corner crosses (a layout
    whose marks tell a turn: nothing to re-identify with it) and whose strip s1 holds its own
    camera, the four corner crosses (a layout whose marks cannot tell a turn), its middle scan turned
    by 90 degrees: the turn check runs for s1's camera, and the scan is read again turned
    with it (with the top-level camera, as before, it stayed read nominal)."""
    import json

    from pipeline.camera import load_camera
    from pipeline.stages.fiducials import turn
    from pipeline.synth import load_truth
    from pipeline.synth.substrip import first_scans
    from test_turned import SYMMETRIC, _turned_strip

    case = render("nominal", seed=5, **SYMMETRIC)
    truth = load_truth(case)
    cam = load_camera(case / "scans" / "camera.json").to_dict()
    three = {**cam, "fiducials_mm": dict(list(cam["fiducials_mm"].items())[:3])}
    block = tmp_path / "block"
    _turned_strip(case, block / "s1", {1: 1}, cam)
    first_scans(case, block / "s2", three, 2)
    (block / "s2" / "camera.json").unlink()
    (block / "camera.json").write_text(json.dumps(three))
    project = batch.load_block(block, min_scans=1)
    assert turn.self_turns(project.camera) == [] and turn.self_turns(project.camera_of("s1/x")) == [1, 2, 3]
    with _threads_kept():
        state = batch.run_project(block, batch.RunOptions(out_dir=tmp_path / "out", block=True, only="fiducials",
                                                          progress="none", use_cache=False))
    middle = f"s1/{truth.images[1]}"
    assert state.ios[middle].turn_deg == 90, state.warnings
    assert [state.ios[f"s1/{n}"].turn_deg for n in (truth.images[0], truth.images[2])] == [0, 0]
    assert any(w.startswith(middle) and "re-identified" in w for w in state.warnings), state.warnings


@pytest.mark.slow
def test_pairs_start_before_every_scan_is_read_and_a_re_identified_scans_are_redone(render, tmp_path,
                                                                                    monkeypatch):
    """The strip of three scans of the symmetric layout (its marks cannot tell a turn), the
    last turned by 270 degrees, its first scan slow to read, on 4 threads: the last pair's
    tie points start before the first scan is read (no barrier at the re-identification of
    turned scans, which needs every scan), on the last scan as first read (nominal), and
    are matched again on it re-identified; the first pair, whose scans the
    re-identification leaves as read, is matched once. (Slow: three real matchings of
    2,000 px scans; the barrier is only there on a layout that turns.)"""
    from pipeline.camera import load_camera
    from pipeline.synth import load_truth
    from test_turned import SYMMETRIC, _turned_strip

    case = render("nominal", seed=5, **SYMMETRIC)
    names = load_truth(case).images[:3]
    scans = _turned_strip(case, tmp_path / "scans", {2: 3}, load_camera(case / "scans" / "camera.json").to_dict())
    events, lock = [], threading.Lock()
    real_fiducials, real_tiepoints = batch._fiducials_unit, batch._tiepoints_unit

    def fiducials(path, *args):
        if Path(path).name == names[0]:
            time.sleep(4.0)
        value = real_fiducials(path, *args)
        with lock:
            events.append(("read", Path(path).name))
        return value

    def tiepoints(path_l, path_r, io_l, io_r, *args):
        with lock:
            events.append(("match", (Path(path_l).name, Path(path_r).name), io_l.turn_deg, io_r.turn_deg))
        return real_tiepoints(path_l, path_r, io_l, io_r, *args)

    @contextlib.contextmanager
    def threads(options, n_units):
        with ThreadPoolExecutor(max_workers=4) as pool:
            yield pool

    import kornia  # noqa: F401 - imported whole before the threads (a unit on one sets torch's threads)
    import torch  # noqa: F401

    monkeypatch.setattr(batch, "_fiducials_unit", fiducials)
    monkeypatch.setattr(batch, "_tiepoints_unit", tiepoints)
    monkeypatch.setattr(batch, "_executor", threads)
    with _threads_kept():
        state = batch.run_project(scans, batch.RunOptions(out_dir=tmp_path / "out", only="tiepoints",
                                                          progress="none"))
    assert state.exit_code == 0, state.failures
    assert state.ios[names[2]].turn_deg == 270
    first, last = (names[0], names[1]), (names[1], names[2])
    matched = [e for e in events if e[0] == "match"]
    assert [e for e in matched if e[1] == first] == [("match", first, 0, 0)]
    assert [e for e in matched if e[1] == last] == [("match", last, 0, 0), ("match", last, 0, 270)]
    assert events.index(matched[0]) < events.index(("read", names[0])), events
    counts = state.cache_counts
    assert counts["tiepoints"]["computed"] == 2, counts     # the speculative units are not stored
    # each pair is stored (and loaded) under the key of its scans as re-identified
    for p in (first, last):
        key = batch.digest({"stage": "tiepoints", "code": batch.stage_code("tiepoints"),
                            **batch._pair_key(state, *p), "device": "cpu", "seed": 0})
        assert state.keys["tiepoints"][p] == key
