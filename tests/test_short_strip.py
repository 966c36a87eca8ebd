"""The stated standard errors of a short strip against truth.

A strip of 4 scans (3 pairs) of the rendered roll of ``test_roll.py``, run through the
command line with the true camera file. Its 3 rendered check points (6 coordinates) are
too few to tell honest standard errors from wrong ones (the RMS of 6 normal values
scatters by a factor 0.45-1.55 at 95 %), so a grid of check points over the strip,
measured from the truth with the stated 0.1 px, is added: their errors against the
truth must agree with the standard errors that points.csv and report.json state.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.stats import chi2

from pipeline.synth.substrip import check_point_errors


@pytest.fixture(scope="module")
def short_strip(roll_short_strip):
    """The run of the 4 scans with the grid (tests/conftest.py: test_roll's run with the
    true file reuses its cache)."""
    scans, out, truth_xy, gsd_m = roll_short_strip
    return out, truth_xy, gsd_m


@pytest.mark.slow
def test_short_strip_check_points_agree_with_their_stated_standard_errors(short_strip):
    """On 4 scans the errors of the check points against the truth match their stated
    standard errors: RMS predicted over actual within 0.8-1.25 (measured 1.12 on 60 + 3
    points, mean z^2/2 0.84), mean z^2 per coordinate within 0.6-1.5, no point beyond the 0.1 %
    (Bonferroni) limit of its own 2 x 2 covariance, and the report's own figures agree
    too. The overconfidence once reported here (0.26 m against 0.092 m, a factor 2.8)
    would fail each of these."""
    out, truth_xy, gsd_m = short_strip
    ids, d, cov = check_point_errors(out, truth_xy)
    assert sum(p.startswith("Q") for p in ids) >= 30 and {"C1", "C2", "C3"} <= set(ids), ids
    actual = np.sqrt((d ** 2).sum(1).mean() / 2)
    predicted = np.sqrt(np.trace(cov, axis1=1, axis2=2).mean() / 2)
    z2 = np.einsum("ni,nij,nj->n", d, np.linalg.inv(cov), d)
    figures = (f"{len(ids)} check points: actual {actual:.4f} m, predicted {predicted:.4f} m, "
               f"mean z^2/2 {z2.mean() / 2:.2f}, worst {ids[int(z2.argmax())]} z^2 {z2.max():.1f}")
    print(figures)
    assert actual < 0.3 * gsd_m, figures
    assert 0.8 < predicted / actual < 1.25, figures
    assert 0.6 < z2.mean() / 2 < 1.5, figures
    assert z2.max() < chi2.ppf(1 - 0.001 / len(ids), 2), figures
    a = json.loads((out / "report.json").read_text())["adjustment"]
    ratio = a["check_predicted_m"]["planimetric"] / a["check_rmse_m"]["planimetric"]
    assert a["check_rmse_m"]["n"] == len(ids) and 0.8 < ratio < 1.25, (ratio, a["check_rmse_m"])


def test_short_strip_datum_counts_the_control_the_network_used(short_strip):
    """G6 and G7 are seen in one photo each of these 4 scans: the sequential method leaves
    them out, the network intersects them from the stations. The datum's text counts the
    control the reported adjustment used (it once said 5 where the network used 7)."""
    out, _, _ = short_strip
    a = json.loads((out / "report.json").read_text())["adjustment"]
    assert a["method"] == "network" and len(a["control"]) >= 7, a["control"]
    assert a["datum"] == f"ground control ({len(a['control'])} points)", a["datum"]
