"""What a run costs before and around its stages: the import closure of the cache keys
(read from bytecode, not parsed) and what a tie-point run imports."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import pipeline
from pipeline import project


def _pipeline_modules():
    root = Path(pipeline.__file__).parent
    for path in sorted(root.rglob("*.py")):              # found, not imported
        parts = path.relative_to(root.parent).with_suffix("").parts
        name = ".".join(parts[:-1] if parts[-1] == "__init__" else parts)
        yield name, str(path), name if path.name == "__init__.py" else name.rpartition(".")[0]


def test_bytecode_finds_the_imports_the_parser_finds():
    """The cache keys' import closure reads each module's bytecode; on every module of
    the package it finds exactly the modules an AST walk finds (imports inside
    functions, relative ones, ``from x import y`` as x and x.y, TYPE_CHECKING blocks)."""
    n = 0
    for name, path, package in _pipeline_modules():
        source = Path(path).read_bytes()
        by_ast = project._imported_names(ast.parse(source), package)
        by_code = project._bytecode_imports(compile(source, path, "exec", dont_inherit=True), package)
        assert by_code == by_ast, (name, by_code ^ by_ast if by_code is not None else None)
        n += 1
    assert n > 30


def test_a_valid_bytecode_cache_is_read_and_a_stale_one_is_not(tmp_path):
    import importlib.util
    import os
    import py_compile

    src = tmp_path / "fk" / "a.py"
    src.parent.mkdir()
    src.write_text("def f():\n    from .b import c, d\n    import json as j\n    return j\n")
    pyc = importlib.util.cache_from_source(str(src))
    py_compile.compile(str(src), cfile=pyc)
    code = project._cached_bytecode(str(src))
    assert project._bytecode_imports(code, "fk") == {"json", "fk.b", "fk.b.c", "fk.b.d"}
    st = src.stat()
    os.utime(src, ns=(st.st_atime_ns, st.st_mtime_ns + 5 * 10 ** 9))   # the source changed
    assert project._cached_bytecode(str(src)) is None


# ------------------------------------------------------------------ what a process imports
# Heavy modules that only some work needs (docs/tiepoints.md, "Start-up (issue 21d)", has
# their cost): torch and kornia only where a pair is matched; scipy.signal (it pulls in
# scipy.stats), scipy.optimize and skimage.transform only in the functions that use them.
# (scipy.sparse stays: scipy.spatial's cKDTree imports it.)
MATCHER_ONLY = ("torch", "kornia")
ON_DEMAND = ("scipy.signal", "scipy.stats", "scipy.optimize", "skimage.transform")


def _imported(args: list[str], cwd: Path | None = None, rc: int = 0) -> set[str]:
    """The modules a fresh ``python -X importtime ARGS`` process imports (every one,
    however deep, from importtime's lines on stderr); the process must exit with ``rc``."""
    import subprocess
    import sys

    root = Path(pipeline.__file__).parent.parent
    env = dict(__import__("os").environ, PYTHONPATH=str(root))
    proc = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True, text=True,
                          cwd=cwd or root, env=env, timeout=300)
    assert proc.returncode == rc, proc.stderr[-3000:]
    names = {line.rpartition("|")[2].strip() for line in proc.stderr.splitlines() if line.startswith("import time:")}
    assert "pipeline.cli" in names or "pipeline" in names, proc.stderr[-2000:]
    return names


def _heavy(names: set[str], roots) -> list[str]:
    return sorted(n for n in names if any(n == r or n.startswith(r + ".") for r in roots))


NUMERICAL = ("numpy", "scipy", "torch", "cv2", "skimage", "kornia", "PIL", "tifffile", "jinja2")


@pytest.mark.parametrize("args", [["--help"], ["run", "--help"]])
def test_help_imports_no_numerical_library(args):
    """``radtri --help`` and ``radtri run --help`` answer without numpy, scipy or torch."""
    names = _imported(["-m", "pipeline", *args])
    assert not _heavy(names, NUMERICAL), _heavy(names, NUMERICAL)


def test_a_usage_error_imports_no_numerical_library(tmp_path):
    """A usage error is said before any of the pipeline's modules is imported: a
    SCANS_DIR that is no folder, and ``--device cuda`` on a system with no trace of a
    GPU driver (``cli.GPU_TRACES`` pointed at paths that do not exist, so the claim holds
    on a machine with a GPU too): exit status 2, the reason on stderr, no numpy, scipy,
    torch (issue 21f: the ``--device cuda`` refusal cost 2.4 s of CPU, torch's import)."""
    names = _imported(["-m", "pipeline", "run", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")], rc=2)
    assert not _heavy(names, NUMERICAL) and "pipeline.batch" not in names, _heavy(names, NUMERICAL)
    scans = tmp_path / "scans"
    scans.mkdir()
    code = ("import sys\nfrom pipeline import cli\n"
            f"cli.GPU_TRACES = ({str(tmp_path / 'no-gpu*')!r},)\n"
            f"sys.exit(cli.main(['run', {str(scans)!r}, '--out', {str(tmp_path / 'out')!r}, '--device', 'cuda']))\n")
    names = _imported(["-c", code], rc=2)
    assert not _heavy(names, NUMERICAL) and "pipeline.batch" not in names, _heavy(names, NUMERICAL)
    assert not (tmp_path / "out").exists()
    names = _imported(["-m", "pipeline", "run", str(scans), "--out", str(tmp_path / "out"), "--export", "dxf"], rc=2)
    assert not _heavy(names, NUMERICAL) and "pipeline.export" not in names, _heavy(names, NUMERICAL)


def test_the_command_line_knows_the_export_kinds():
    """``cli.EXPORT_KINDS`` (checked without importing the export module) are the kinds
    ``pipeline.export`` writes, in its order."""
    from pipeline import cli, export

    assert cli.EXPORT_KINDS == export.EXPORTS


def test_the_early_device_answer_is_the_batch_one(tmp_path, monkeypatch):
    """``cli._device_problem_early`` answers only what needs no torch, with the words of
    ``batch.device_problem``: with a trace of a driver it leaves the question to torch
    (None); with none, it refuses as torch would here (where torch finds no device)."""
    from pipeline import batch, cli

    assert cli._device_problem_early("cpu") is None
    (tmp_path / "nvidia0").touch()
    monkeypatch.setattr(cli, "GPU_TRACES", (str(tmp_path / "nvidia*"),))
    assert cli._device_problem_early("cuda") is None
    monkeypatch.setattr(cli, "GPU_TRACES", (str(tmp_path / "none*"),))
    early = cli._device_problem_early("cuda")
    assert early is not None and "cuda" in early
    why = batch.device_problem("cuda")          # torch's own answer on this machine
    if why is not None:
        assert early == why


def test_the_modules_of_a_run_import_neither_torch_nor_unused_scipy():
    """Importing what a run imports before it matches a pair (the command line, the
    batch, the report, stage 1 and the tie-point module with ``merge_pairs``) loads no
    torch or kornia (only a process that matches a pair does) and none of the scipy
    and scikit-image packages that only some functions need (imported in them)."""
    names = _imported(["-c", "import pipeline.cli, pipeline.batch, pipeline.report, pipeline.scan, "
                             "pipeline.stages.fiducials, pipeline.stages.tiepoints, pipeline.geometry, "
                             "pipeline.types, pipeline.camera"])
    assert not _heavy(names, MATCHER_ONLY + ON_DEMAND), _heavy(names, MATCHER_ONLY + ON_DEMAND)


def test_stage_one_alone_imports_no_torch(render, tmp_path):
    """``radtri run --only fiducials`` (the quick check of a camera file, one scan) is
    a process that matches no pair: it never imports torch or kornia."""
    import shutil

    case = render("nominal")          # the session's nominal strip (its first scan): no render of its own
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("camera.json", "001.tif"):
        shutil.copy(case / "scans" / name, scans / name)
    names = _imported(["-m", "pipeline", "run", str(scans), "--out", str(tmp_path / "out"),
                       "--only", "fiducials", "--no-cache", "-q"])
    assert "pipeline.stages.fiducials" in names
    assert not _heavy(names, MATCHER_ONLY), _heavy(names, MATCHER_ONLY)
    assert (tmp_path / "out" / "report.json").is_file()


def test_a_cached_rerun_imports_no_matcher_and_no_spline(nominal_run, tmp_path):
    """A rerun with nothing changed (a copy of the session's nominal results folder)
    does no stage work, and imports neither torch and kornia (only matching needs them)
    nor ``scipy.interpolate`` (the camera's distortion spline is built where the
    distortion is first evaluated, which a rerun served from its cache never does), nor
    the tie-point stage's module (issue 21f). Its outputs are those of the run."""
    import shutil

    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    names = _imported(["-m", "pipeline", "run", str(nominal_run.scans), "--out", str(out), "--debug", "-q"])
    rep = __import__("json").loads((out / "report.json").read_text())
    assert all(c["computed"] == 0 for c in rep["cache"].values()), rep["cache"]
    heavy = _heavy(names, MATCHER_ONLY + ON_DEMAND + ("scipy.interpolate", "pipeline.stages.tiepoints",
                                                      "multiprocessing"))
    assert not heavy, heavy
    for name in ("points.csv", "tiepoints.csv"):
        assert (out / name).read_bytes() == (nominal_run.out / name).read_bytes(), name


def test_the_command_exits_at_once_with_its_status_its_output_and_atexit(tmp_path):
    """``radtri`` ends through ``cli.exit_now``: the run's status (1: no camera.json
    here), its report and its printed summary, the atexit handlers run, and no
    interpreter teardown (an object of ``__main__`` is never finalised: with torch
    loaded the teardown costs 0.6-0.7 s of CPU, ``bench_tiepoints.py --exit``)."""
    import subprocess
    import sys

    (tmp_path / "scans").mkdir()
    code = ("import atexit, sys\n"
            "class Late:\n    def __del__(self):\n        print('torn down', flush=True)\n"
            "late = Late()\n"
            "atexit.register(lambda: print('atexit ran'))\n"
            f"sys.argv = ['radtri', 'run', {str(tmp_path / 'scans')!r}, '--out', {str(tmp_path / 'out')!r}]\n"
            "from pipeline.cli import entry\nentry()\n")
    root = Path(pipeline.__file__).parent.parent
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=root, timeout=120,
                          env=dict(__import__("os").environ, PYTHONPATH=str(root)))
    assert proc.returncode == 1, proc.stderr[-2000:]
    assert "FAILED" in proc.stdout and "camera.json" in proc.stdout
    assert "atexit ran" in proc.stdout
    assert "torn down" not in proc.stdout
    assert (tmp_path / "out" / "report.json").is_file()
