"""Shared fixtures: rendered strips with known truth, rendered once and cached.

``render(name, seed=0, **overrides)`` returns the folder of a rendered case
(``<dir>/scans`` per the contract, ``<dir>/truth.json`` beside it). Cases are
cached under ``.radtri-cache/`` (or ``$RADTRI_TEST_CACHE``) keyed by the case,
its overrides and the renderer's source, so the suite renders each case once
and a change to the renderer invalidates the cache.

Every test that uses the session's command-line runs (``nominal_run``,
``hard_run``, directly or through another fixture) is marked ``slow`` here, so
``pytest -m "not slow"`` is the fast loop (see :func:`pytest_collection_modifyitems`).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import tempfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
CACHE = Path(os.environ.get("RADTRI_TEST_CACHE", ROOT / ".radtri-cache"))
REALDATA = Path(os.environ.get("RADTRI_REALDATA", ROOT.parent / "shared" / "realdata"))


E2E_FIXTURES = frozenset({"nominal_run", "hard_run"})


def pytest_collection_modifyitems(config, items):
    """Mark ``slow`` every test whose fixtures include an end-to-end run."""
    for item in items:
        if E2E_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)


def _renderer_digest(block: bool = False) -> str:
    # the block renderer (synth/block.py) only draws blocks: it keys them, not the strips;
    # the reference renderer (synth/reference.py) and the strip cutter (synth/substrip.py)
    # draw no scans: they key neither
    h = hashlib.sha256()
    for p in sorted((ROOT / "pipeline" / "synth").glob("*.py")):
        if p.name not in ("reference.py", "substrip.py") and (block or p.name != "block.py"):
            h.update(p.read_bytes())
    return h.hexdigest()[:12]


def render_cached(name: str, seed: int = 0, **overrides) -> Path:
    """Render a named case once per renderer version; return its folder."""
    from pipeline.synth import render_case

    return _cached(name, seed, overrides, _renderer_digest(), lambda tmp: render_case(name, tmp, seed=seed, **overrides))


def render_block_cached(name: str = "block", seed: int = 0, **overrides) -> Path:
    """A rendered block (:func:`pipeline.synth.block.render_block_case`) once per renderer
    version; its folder holds ``block/`` (the input) and ``truth.json``."""
    from pipeline.synth.block import render_block_case

    return _cached(name, seed, overrides, _renderer_digest(block=True),
                   lambda tmp: render_block_case(tmp, seed=seed, **overrides))


def render_reference_cached(case_dir: Path, **options) -> Path:
    """A modern reference (:func:`pipeline.synth.reference.render_reference`) of a cached
    strip or block render ``case_dir``, once per renderer version and options; its
    folder holds ``ortho.tif``, ``dem.tif`` and ``reference.json`` (its paths are those
    of the first rendering: use the folder's)."""
    from pipeline.synth import StripCase
    from pipeline.synth.block import BlockCase
    from pipeline.synth.reference import ReferenceOptions, render_reference

    case_dir = Path(case_dir)

    def tup(v):
        return tuple(tup(x) for x in v) if isinstance(v, list) else v

    def render_into(tmp: Path) -> None:
        block = case_dir / "block_case.json"
        if block.is_file():
            d = json.loads(block.read_text())
            case = BlockCase(StripCase(**{k: tup(v) for k, v in d.pop("strip").items()}),
                             **{k: tup(v) for k, v in d.items()})
        else:
            case = StripCase(**{k: tup(v) for k, v in json.loads((case_dir / "truth.json").read_text())["case"].items()})
        render_reference(case, tmp, 0, ReferenceOptions(**options))

    h = hashlib.sha256()
    for p in sorted((ROOT / "pipeline" / "synth").glob("*.py")):
        h.update(p.read_bytes())
    return _cached(f"reference-{case_dir.name}", 0, options, h.hexdigest()[:12], render_into,
                   marker="reference.json")


def _cached(name: str, seed: int, overrides: dict, renderer: str, render_into, marker: str = "truth.json") -> Path:
    key = json.dumps({"name": name, "seed": seed, "overrides": overrides,
                      "renderer": renderer}, sort_keys=True, default=str)
    digest = hashlib.sha256(key.encode()).hexdigest()[:16]
    final = CACHE / f"{name}-{digest}"
    if (final / marker).is_file():
        return final
    CACHE.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{name}-", dir=CACHE))
    try:
        render_into(tmp)
        try:
            tmp.rename(final)
        except OSError:  # another process rendered it first
            shutil.rmtree(tmp, ignore_errors=True)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


@pytest.fixture(scope="session")
def render():
    """The :func:`render_cached` function, for tests that need rendered strips."""
    return render_cached


@pytest.fixture(scope="session")
def realdata() -> Path:
    """``../shared/realdata``; tests that use it are skipped when it is absent."""
    if not REALDATA.is_dir():
        pytest.skip("../shared/realdata is absent")
    return REALDATA


def _case_run(name, render, tmp_path_factory):
    from e2e_runs import case_run

    run = case_run(name, render, tmp_path_factory)
    assert run.rc == 0, run.stdout + run.stderr[-4000:]
    return run


@pytest.fixture(scope="session")
def nominal_run(render, tmp_path_factory):
    """The rendered nominal strip run through the command line once per session."""
    return _case_run("nominal", render, tmp_path_factory)


@pytest.fixture(scope="session")
def hard_run(render, tmp_path_factory):
    """The rendered hard strip run through the command line once per session (without
    ``--debug``: test_hard_strip reads no debug image; the results are the same)."""
    return _case_run("hard", render, tmp_path_factory)


# ------------------------------------------------------------------ runs several test files share
# (each made once per session: a file that needs one of them alone makes it itself)
BLOCK_2X3 = dict(n_strips=2, n_photos=3, n_control=10, n_check=6, scan_size_px=800)
"""The 2 x 3 block of 800 px scans (30 % side lap, the second strip flown back): four
forward and three side pairs, the smallest rendered block the block tests run whole."""


@pytest.fixture(scope="session")
def block_2x3_case() -> Path:
    """The rendered 2 x 3 block of 800 px scans (:data:`BLOCK_2X3`)."""
    return render_block_cached("block-2x3-800", **BLOCK_2X3)


@pytest.fixture(scope="session")
def block_2x3_run(block_2x3_case, tmp_path_factory):
    """``radtri run --block`` (--workers 2) on :func:`block_2x3_case`, from an empty
    results folder, once per session: test_block_small checks it against the truth,
    test_block_errors reruns it from its cache with a grid of check points added,
    test_batch_scale compares it with the serial and the cluster runs, byte for byte."""
    from block_runs import memo, run_block

    return memo("block-2x3-800", lambda: run_block(block_2x3_case, tmp_path_factory.mktemp("block-2x3-800")))


@pytest.fixture(scope="session")
def roll_short_strip(render, tmp_path_factory):
    """The first 4 scans of test_roll's rendered roll with the true camera file, a grid of
    check points added (:func:`pipeline.synth.substrip.add_grid_check_points`, 0.1 px),
    run through the command line once per session: test_short_strip's run, whose results
    cache test_roll's run with the true file reuses (the same scans and camera file: only
    the check points differ, which no scan or pair unit depends on). Returns the scans
    folder, the results folder, the true ``(X, Y)`` of every check point and the GSD (m)."""
    from e2e_runs import radtri
    from pipeline.synth import load_truth
    from pipeline.synth.substrip import add_grid_check_points, first_scans
    from test_roll import ROLL

    n_scans, noise_px = 4, 0.1
    case = render("nominal", **ROLL)
    truth = load_truth(case)
    work = tmp_path_factory.mktemp("short")
    scans = first_scans(case, work / "scans", truth.camera.to_dict(), n_scans)
    grid = add_grid_check_points(case, scans, n_scans, noise_px)
    rc, out, err, _ = radtri("run", scans, "--out", work / "out", "-q")
    assert rc == 0, out + err[-3000:]
    truth_xy = {p: (v["X"], v["Y"]) for p, v in json.loads((case / "truth.json").read_text())["points"].items()}
    truth_xy.update(grid)
    return scans, work / "out", truth_xy, truth.gsd_m


@pytest.fixture(scope="session")
def nominal_rerun(nominal_run, tmp_path_factory):
    """The nominal strip run again through the command line (``--debug``, stderr no
    terminal) on a copy of ``nominal_run``'s results folder, nothing changed, once per
    session: test_end_to_end checks it does no stage work, test_cli that its log is one
    plain line per unit."""
    from e2e_runs import Run, radtri

    out = tmp_path_factory.mktemp("rerun") / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, sec = radtri("run", nominal_run.scans, "--out", out, "--debug")
    return Run(nominal_run.case_dir, nominal_run.scans, out, rc, so, se, sec)
