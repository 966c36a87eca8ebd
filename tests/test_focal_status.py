"""A focal length the check names off lowers the run's status (issue 20, 20k).

A wrong camera.json leaves the check points looking right while the tilts, heights and
tilt-corrected coordinates are wrong: the worst defect is to report that run ``ok``.
Where ``parallax.focal_check`` names a focal length off, report.json's ``status`` is
``unverified`` (CONTRACT.md: computed, but a doubt), ``status_reasons`` and the block's
strip entry say which camera and strip and by how much, and report.html and the summary
say why. With the right camera the same run stays ``ok``.

And 20e's two-camera block read with the top camera for both strips (20i/20j's open
point: the free focal lengths "did not settle"): not a degeneracy but a gap in the check's
adjustment (points left with one ray spoilt its normals), now settled and strip 2 named.
"""

from __future__ import annotations

import json

import pytest

from pipeline.stages.parallax import FOCAL_K_SIGMA


@pytest.mark.slow
def test_a_strip_camera_10_percent_long_makes_the_block_unverified(block_2x3_case, block_2x3_run, tmp_path):
    """The session's 2 x 3 block (right camera: ``ok``) again with strip s2's own
    camera.json stating a focal length 10 % long (strip s1 from the session run's cache:
    s2's 3 scans and its pairs are redone: 38 s at load 14; the only end-to-end run of a
    wrong strip camera file through the command line): named off, the run ``unverified`` with the
    figures, the strip s2 ``unverified`` and s1 not, exit status 0 (nothing failed), and
    the page says why. The right run's margins: |z| < 0.2 for both strips (20i: 153.34 +-
    1.88, 153.09 +- 1.85 mm) against the 3 sigma and 0.5 % it would take."""
    from block_runs import link_tree, run_block

    right = block_2x3_run.report
    assert right["status"] == "ok" and right["status_reasons"] == [], right["status_reasons"]
    assert [s["status"] for s in right["block"]["strips"]] == ["ok", "ok"]
    fc = right["focal_length_check"]
    assert not any(c["off"] for c in fc["cameras"]) and all(abs(c["z"]) < 3 for c in fc["cameras"]), fc["text"]

    block = link_tree(block_2x3_case / "block", tmp_path / "block")
    cam = json.loads((block / "camera.json").read_text())
    cam["focal_length_mm"] = round(cam["focal_length_mm"] * 1.10, 3)
    (block / "s2" / "camera.json").write_text(json.dumps(cam))
    run = run_block(block_2x3_case, tmp_path, block=block, cache_from=block_2x3_run.out)
    rep = run.report
    assert run.rc == 0 and rep["failures"] == [], run.stdout + run.stderr[-3000:]
    fc = rep["focal_length_check"]
    by_strip = {c["strips"][0]: c for c in fc["cameras"]}
    assert fc["status"] == "off" and by_strip["s2"]["off"] and not by_strip["s1"]["off"], fc["text"]
    assert abs(by_strip["s2"]["estimate_mm"] - 153.012) < 3.5 * by_strip["s2"]["sigma_mm"], fc["text"]
    assert rep["status"] == "unverified"
    (why,) = rep["status_reasons"]
    assert why["check"] == "focal_length" and why["strips"] == ["s2"] and why["focal_mm"] == cam["focal_length_mm"]
    assert why["estimate_mm"] == by_strip["s2"]["estimate_mm"] and "strip s2" in why["reason"]
    strips = {s["name"]: s for s in rep["block"]["strips"]}
    assert strips["s2"]["status"] == "unverified" and strips["s2"]["status_reasons"] == [why["reason"]]
    assert strips["s1"]["status"] == "ok" and strips["s1"]["status_reasons"] == []
    assert "UNVERIFIED status unverified" in run.stdout
    html = (run.out / "report.html").read_text()
    assert 'id="status-reasons"' in html and "Why the status is unverified" in html
    print(f"\nwrong s2 camera ({cam['focal_length_mm']} mm): {by_strip['s2']['estimate_mm']:.2f} +- "
          f"{by_strip['s2']['sigma_mm']:.2f} mm ({by_strip['s2']['z']:+.1f} sigma); s1 {by_strip['s1']['z']:+.2f} sigma")


def test_the_status_is_unverified_only_where_a_focal_length_is_named_off():
    """report.run_status and status_doubts on the check's outcomes: off (named, or not
    settled with a sum of squares fallen beyond chance) lowers ``ok`` and ``relative`` to
    ``unverified``; ok, cannot be checked (no height control, flat, not settled within
    chance) leave it; failures stay ``failed``."""
    from types import SimpleNamespace

    from pipeline import report

    def state(fc, failures=(), relative=False):
        return SimpleNamespace(strip=SimpleNamespace(extra={"focal_check": fc}), project=None,
                               failures=list(failures), adjustment=SimpleNamespace(relative=relative))

    cam = {"images": ["001.tif"], "focal_mm": 153.012}
    named = {"status": "off", "cameras": [dict(cam, off=True, estimate_mm=160.7, sigma_mm=0.5, z=15.4,
                                                ratio=1.05, tilt_shift_rad=1e-3)]}
    fine = {"status": "ok", "cameras": [dict(cam, off=False, estimate_mm=153.1, sigma_mm=0.5, z=0.2,
                                              ratio=1.0, tilt_shift_rad=1e-5)]}
    cannot = {"status": "cannot be checked", "reason": "no height control", "cameras": [cam]}
    unsettled = {"status": "off", "settled": False, "reason": "the stated focal lengths do not fit",
                 "cameras": [dict(cam, off=None)]}
    assert report.run_status(state(named)) == "unverified"
    assert report.run_status(state(named, relative=True)) == "unverified"
    assert report.run_status(state(unsettled)) == "unverified"
    assert report.run_status(state(named, failures=["x"])) == "failed"
    assert report.run_status(state(fine)) == "ok" and report.run_status(state(cannot)) == "ok"
    assert report.run_status(state(cannot, relative=True)) == "relative"
    assert report.run_status(state(None)) == "ok"
    (d,) = report.status_doubts(report.jsonable(named))
    assert d["estimate_mm"] == 160.7 and "160.70 +- 0.50 mm, not the 153.012 mm stated (+5.0 %, 15 sigma)" in d["reason"]
    (w,) = report.focal_warnings(unsettled)
    assert "do not fit" in w and "Check the focal lengths" in w


@pytest.mark.slow
def test_the_two_camera_block_read_with_one_camera_names_strip_2(tmp_path):
    """20e's block (strip 2 flown with a 213.74 mm cone, its own camera.json) run with that
    file removed, so the top camera's 153.012 mm is used for both strips: the user's likely
    mistake. Before 20k the free focal lengths did not settle ("not settled after 30
    steps, at 136.49, 172.83 mm", a warning, status ``ok``): not a degeneracy but a gap
    in the check's adjustment (16 tie points left with one ray by the bundle's rejections
    spoilt its reduced normals at 1e-5 of their diagonal, so the steps were refused and
    the damped ones crawled; and the valley takes 63 steps). Now strip 2 is named off
    near its true 213.74 mm (measured 214.86 +- 1.60 mm), strip 1 not (153.48 +- 1.14),
    and the run is ``unverified``. The whole block is run (its scans' keys hold the
    camera): 38-78 s at load 12-16, the only run of this mistake through the command line."""
    from block_runs import link_tree, run_block
    from conftest import render_block_cached
    from test_block_cameras import CASE

    case = render_block_cached("block-2cams", **CASE)
    block = link_tree(case / "block", tmp_path / "block")
    (block / "s2" / "camera.json").unlink()
    run = run_block(case, tmp_path, block=block)
    rep = run.report
    assert run.rc == 0 and rep["failures"] == [], run.stdout + run.stderr[-3000:]
    fc = rep["focal_length_check"]
    by_strip = {c["strips"][0]: c for c in fc["cameras"]}
    assert fc["status"] == "off" and fc.get("settled") is not False, fc["text"]
    assert by_strip["s2"]["off"] and not by_strip["s1"]["off"], fc["text"]
    assert abs(by_strip["s2"]["estimate_mm"] - 213.74) < 3.5 * by_strip["s2"]["sigma_mm"], fc["text"]
    assert abs(by_strip["s1"]["estimate_mm"] - 153.012) < 3.5 * by_strip["s1"]["sigma_mm"], fc["text"]
    assert rep["status"] == "unverified" and [d["strips"] for d in rep["status_reasons"]] == [["s2"]]
    assert [s["status"] for s in rep["block"]["strips"]] == ["ok", "unverified"]
    print(f"\n{fc['text']}")


@pytest.mark.slow
def test_the_right_3x4_block_is_no_false_alarm_from_its_tie_points(tmp_path_factory):
    """20m: the rendered 3 x 4 block (1,400 px, tests/test_block.py's ``block_run``, the
    same run when both modules run in one session) with its right camera read +0.44 to
    +0.49 % at 1.7-1.9 sigma in all three strips, one step from a false alarm with a little
    more control. The cause is the matched tie points' errors, alike over areas of a
    photo (in place they move every strip by +0.32 %, shuffled among the rays by 0.0 %;
    the geometry with the tracks at their true pixels gives 153.012 mm exactly:
    scripts/focal_check_ties.py). The check now allows for them
    (``FOCAL_TIE_SYSTEMATIC_PX`` per quarter of the format): each strip's share from them
    is 0.3 mm or more, so no amount of control can bring 3 sigma below 1 mm (0.6 %),
    more than the 0.47 % this block's tie points give; the strips read within 1.5 sigma."""
    from block_runs import memo, run_block
    from conftest import render_block_cached

    run = memo("block", lambda: run_block(render_block_cached(), tmp_path_factory.mktemp("block"),
                                          "--export", "gis,colmap"))
    assert run.rc == 0, run.stdout + run.stderr[-3000:]
    fc = run.report["focal_length_check"]
    assert fc["status"] != "off" and run.report["status"] == "ok", fc["text"]
    for c in fc["cameras"]:
        assert c["tie_systematic_mm"] > 0.25, fc["text"]
        assert abs(c["estimate_mm"] - c["focal_mm"]) < FOCAL_K_SIGMA * c["tie_systematic_mm"], fc["text"]
        assert abs(c["z"]) < 1.5, fc["text"]
    print("\n3 x 4 block: " + "; ".join(f"{c['strips'][0]} {c['estimate_mm']:.2f} +- {c['sigma_mm']:.2f} mm "
                                       f"({c['z']:+.2f} sigma, ties' systematic {c['tie_systematic_mm']:.2f})"
                                       for c in fc["cameras"]))
