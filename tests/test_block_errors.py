"""Are a block's stated check-point errors honest? (issue 20: predicted within 0.8-1.25
of the actual).

A rendered block's 6 check points cannot say: the RMS of 12 normal values scatters by
a factor of about 0.6-1.4 (95 %). Here the 2 x 3 block of 800 px scans gets a grid of
74 check points over the block, measured from the truth with 0.1 px
(:func:`pipeline.synth.substrip.add_block_grid_check_points`), and goes through the
command. Figures of several seeds: ``scripts/block_check_errors.py``, docs/block.md.
"""

from __future__ import annotations

import json
import os
import shutil

import numpy as np
import pytest


@pytest.mark.slow
def test_block_stated_check_point_errors_against_a_grid_of_true_check_points(block_2x3_case, block_2x3_run,
                                                                            tmp_path):
    """The run starts from the results cache of the session's run of the block
    (tests/conftest.py): the same scans, only check points added, which no scan, overlap
    or pair unit depends on; the global steps are redone with the grid."""
    from block_runs import run_block
    from pipeline.synth.substrip import add_block_grid_check_points, check_point_errors

    case = block_2x3_case
    block = tmp_path / "block"
    shutil.copytree(case / "block", block, copy_function=os.link)
    for f in ("control.csv", "measurements.csv"):      # appended to: copies, not links
        (block / f).unlink()
        shutil.copy2(case / "block" / f, block / f)
    grid = add_block_grid_check_points(case, block)
    assert len(grid) >= 60
    assert block_2x3_run.rc == 0, block_2x3_run.stdout + block_2x3_run.stderr[-3000:]
    run = run_block(case, tmp_path, block=block, cache_from=block_2x3_run.out)
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    assert run.report["cache"]["tiepoints"]["computed"] == 0, run.report["cache"]
    truth_xy = {k: (v["X"], v["Y"]) for k, v in json.loads((case / "truth.json").read_text())["points"].items()}
    ids, d, cov = check_point_errors(run.out, {**truth_xy, **{k: v[:2] for k, v in grid.items()}})
    on_grid = np.array([p in grid for p in ids])
    d, cov = d[on_grid], cov[on_grid]
    assert len(d) == len(grid)
    actual = np.sqrt((d ** 2).mean())
    predicted = np.sqrt(np.trace(cov, axis1=1, axis2=2).mean() / 2)
    z2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d).mean() / 2
    # seed 0 (this render): actual 0.402 m, predicted 0.361 m (0.90), mean z^2/2 1.25,
    # with a shift of the whole block against its control of (+0.21, -0.15) m, which its
    # control's measuring noise gives (control and grid measured exactly: 0.056 m RMS);
    # every photo's common phi/omega error does not enter (tested by swapping in the
    # true tilts: the same to 2 mm). Other seeds and the block flown the same way:
    # docs/block.md.
    assert 0.8 <= predicted / actual <= 1.25, (actual, predicted)
    assert 0.5 <= z2 <= 1.6, z2
