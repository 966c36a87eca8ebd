"""The command line: help, version, entry points, and the stage selection options."""

from __future__ import annotations

import json
import shutil

import pytest

from e2e_runs import radtri
from pipeline import __version__
from pipeline.cli import build_parser, main


def test_help_explains_with_an_example(capsys):
    with pytest.raises(SystemExit) as e:
        main(["run", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in ("--out", "--debug", "--workers", "--device", "--order", "--only", "--from", "--quiet",
                "--verbose", "--method", "example:", "radtri run"):
        assert opt in text
    assert main([]) == 2


def test_version_and_python_m_pipeline():
    rc, so, se, _ = radtri("--version")
    assert rc == 0 and so.strip() == f"radtri {__version__}"
    rc, so, se, _ = radtri("--help")
    assert rc == 0 and "demo" in so and "render" in so


def test_parser_options():
    a = build_parser().parse_args(["run", "s", "--out", "o", "--workers", "3", "--device", "cuda",
                                   "--only", "tilt", "--from", "parallax", "-q", "--method", "sequential"])
    assert (a.workers, a.device, a.only, a.from_stage, a.quiet, a.method) == (3, "cuda", "tilt", "parallax",
                                                                              True, "sequential")
    with pytest.raises(SystemExit):
        build_parser().parse_args(["run", "s", "--out", "o", "-q", "-v"])


def test_render_lists_cases():
    rc, so, se, _ = radtri("render", "--list")
    assert rc == 0 and "nominal" in so.split() and "hard" in so.split()
    rc, so, se, _ = radtri("render", "no-such-case", "/tmp/radtri-none")
    assert rc == 2 and "no-such-case" in se


def test_demo_finds_the_bundled_strip(tmp_path):
    from pipeline.batch import bundled_strip

    try:
        scans, _ = bundled_strip()
    except FileNotFoundError:
        pytest.skip("no bundled strip under fixtures/ yet")
    rc, so, se, _ = radtri("demo", "--out", tmp_path / "demo", "--only", "fiducials")
    assert rc == 0, se[-3000:]
    rep = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert rep["stopped_after"] == "fiducials" and len(rep["images"]) >= 2
    assert all(i["fiducials"] for i in rep["images"])


def test_only_stops_after_the_stage(nominal_run, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, _ = radtri("run", nominal_run.scans, "--out", out, "--only", "tiepoints")
    assert rc == 0, se[-3000:]
    rep = json.loads((out / "report.json").read_text())
    assert rep["stopped_after"] == "tiepoints" and "adjustment" not in rep
    assert set(rep["cache"]) == {"fiducials", "tiepoints"}
    assert all(p["n_tiepoints"] > 0 for p in rep["pairs"])


def test_from_recomputes_the_stage_and_later_ones(nominal_run, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    rc, so, se, _ = radtri("run", nominal_run.scans, "--out", out, "--from", "tilt", "--quiet")
    assert rc == 0, se[-3000:]
    assert so == "" and se == ""          # --quiet: nothing when nothing failed
    c = json.loads((out / "report.json").read_text())["cache"]
    assert c["fiducials"]["computed"] == 0 and c["tiepoints"]["computed"] == 0
    assert c["parallax"]["computed"] == 0
    assert c["tilt"]["computed"] == 1 and c["strip"]["computed"] == 1
    rep = json.loads((out / "report.json").read_text())
    assert rep["adjustment"]["sigma0"] == nominal_run.report["adjustment"]["sigma0"]


def test_progress_bar_on_a_terminal_log_lines_otherwise(nominal_run, nominal_rerun, tmp_path):
    import os
    import subprocess
    import sys

    from e2e_runs import ROOT

    out = tmp_path / "out"
    shutil.copytree(nominal_run.out, out)
    master, slave = os.openpty()
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    r = subprocess.run([sys.executable, "-m", "pipeline", "run", str(nominal_run.scans), "--out", str(out)],
                       stdout=subprocess.PIPE, stderr=slave, cwd=ROOT, env=env, timeout=600)
    os.close(slave)
    chunks = []
    while True:
        try:
            data = os.read(master, 65536)
        except OSError:
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    tty_text = b"".join(chunks).decode(errors="replace")
    assert r.returncode == 0
    assert "\r" in tty_text and "[" + "#" * 30 + "]" in tty_text and "5/5" in tty_text
    assert "fiducials 1/5" not in tty_text          # no log lines on a terminal
    # not a terminal: one plain line per unit (the session's rerun of the same results, stderr a pipe)
    se = nominal_rerun.stderr
    assert nominal_rerun.rc == 0 and "fiducials 1/5 001.tif: cached" in se and "\r" not in se


def test_cuda_without_a_gpu_is_a_usage_error(tmp_path):
    import torch

    if torch.cuda.is_available():
        pytest.skip("a CUDA device is present")
    rc, so, se, _ = radtri("run", tmp_path, "--out", tmp_path / "o", "--device", "cuda")
    assert rc == 2 and "no CUDA device" in se
