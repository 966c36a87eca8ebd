"""report.html and the result files from a known adjustment (no stage runs here).

The adjustment is made up with known figures, so every number in the files can
be checked; the ids, the camera name and a scan name carry HTML, which must show
as text. A headless chromium (when installed) opens the page and must show the
strip plot.
"""

from __future__ import annotations

import csv
import json
import re
import shutil
import subprocess
from html.parser import HTMLParser

import cv2
import numpy as np
import pytest
import tifffile

from pipeline.batch import RunOptions, RunState
from pipeline.project import Problem, load_project
from pipeline.report import draw_strip_plot, render_html, write_outputs
from pipeline.types import Adjustment, Observations
from e2e_runs import check_contract

EVIL_ID = "<script>alert('x')</script>"
EVIL_CAMERA = "<img src=x onerror=alert(1)>"
EVIL_SCAN = "a<b>&.tif"


def _state(tmp_path) -> RunState:
    d = tmp_path / "scans"
    d.mkdir()
    names = ["1.tif", "2.tif", EVIL_SCAN]
    for n in names:
        tifffile.imwrite(d / n, np.zeros((16, 16), np.uint8))
    (d / "camera.json").write_text(json.dumps({
        "name": EVIL_CAMERA, "focal_length_mm": 153.0, "principal_point_mm": [0, 0],
        "format_mm": [230, 230], "fiducials_mm": {"1": [-106, -106], "2": [106, 106], "3": [-106, 106]}}))
    project = load_project(d)
    rng = np.random.default_rng(3)
    n_tie = 60
    xy = np.column_stack([rng.uniform(0, 3000, n_tie), rng.uniform(-800, 800, n_tie)])
    ids = [f"t{i}" for i in range(n_tie)] + [EVIL_ID, "G2", "C&1"]
    kinds = ["tie"] * n_tie + ["control", "control", "check"]
    xy = np.vstack([xy, [[100, 500], [2900, -600], [1500, 0]]])
    cov = np.tile(np.diag([0.04, 0.09]), (len(ids), 1, 1))
    adj = Adjustment(method="network", point_id=np.array(ids), kind=np.array(kinds), XY_m=xy,
                     cov_XY_m2=cov, n_photos=np.full(len(ids), 2), sigma0=1.03, redundancy=57,
                     control_id=np.array([EVIL_ID, "G2"]),
                     control_residual_m=np.array([[0.12, -0.05], [-0.12, 0.05]]),
                     check_id=np.array(["C&1"]), check_difference_m=np.array([[0.3, -0.4]]),
                     stations_XY_m=np.array([[0, 0], [1500, 0], [3000, 0]]))
    obs = Observations(images=project.images, point_id=np.array([EVIL_ID, EVIL_ID, "t0", "gone"]),
                       image_index=np.array([0, 1, 2, 0]),
                       px=np.array([[1.5, 2.25], [3.0, 4.0], [5, 6], [7, 8]]),
                       cov_px=np.tile(np.diag([0.01, 0.04]), (4, 1, 1)))
    state = RunState(d, tmp_path / "out", RunOptions(out_dir=tmp_path / "out"), project=project,
                     segment=project.images, observations=obs, adjustment=adj)
    state.failures.append(Problem("fiducials", EVIL_SCAN, f"mark {EVIL_ID} missing"))
    state.timings_s = {"fiducials": 1.0, "strip": 0.5}
    return state


def test_result_files_hold_the_adjustment(tmp_path):
    state = _state(tmp_path)
    rep = write_outputs(state)
    out = state.out_dir
    rows = list(csv.DictReader(open(out / "points.csv", newline="")))
    assert len(rows) == 63
    g = next(r for r in rows if r["id"] == EVIL_ID)
    assert (g["kind"], float(g["X"]), float(g["sX"]), float(g["sY"]), g["n_photos"]) == (
        "control", 100.0, 0.2, pytest.approx(0.3), "2")
    tp = list(csv.DictReader(open(out / "tiepoints.csv", newline="")))
    # every measurement of a point in points.csv, none of another point
    assert [(r["id"], r["image"]) for r in tp] == [(EVIL_ID, "1.tif"), (EVIL_ID, "2.tif"), ("t0", EVIL_SCAN)]
    assert float(tp[0]["col"]) == 1.5 and float(tp[0]["sigma_px"]) == pytest.approx(np.sqrt(0.025))
    j = json.loads((out / "report.json").read_text())
    assert j == json.loads(json.dumps(rep))
    adj = j["adjustment"]
    assert adj["control"][0] == {"id": EVIL_ID, "vX": 0.12, "vY": -0.05}
    assert adj["check"][0]["dX"] == 0.3 and adj["check"][0]["dY"] == -0.4
    assert adj["check_rmse_m"]["planimetric"] == pytest.approx(0.5)
    assert adj["check_predicted_m"]["planimetric"] == pytest.approx(np.sqrt(0.13))
    assert j["failures"][0]["item"] == EVIL_SCAN
    # No interior orientation in this state: nothing verified (CONTRACT.md: only ok is a claim).
    assert [i["status"] for i in j["images"]] == ["unverified", "unverified", "failed"]
    check_contract("results", out)


class _Page(HTMLParser):
    """Every element, attribute and text of a page, as a browser's parser sees them."""

    def __init__(self, page: str):
        super().__init__(convert_charrefs=True)
        self.tags, self.attrs, self.text = [], [], []
        self.feed(page)

    def handle_starttag(self, tag, attrs):
        self.tags.append(tag)
        self.attrs += [(tag, k, v or "") for k, v in attrs]

    def handle_data(self, data):
        if not self.tags or self.tags[-1] != "style":    # the text shown, not the CSS
            self.text.append(data)


def _assert_inert(page: str, hostile: list[str]) -> None:
    """No markup from the input: no script, no handler, no foreign source; each
    hostile string is shown as text."""
    parsed = _Page(page)
    assert "script" not in parsed.tags and "iframe" not in parsed.tags
    assert not [a for a in parsed.attrs if a[1].lower().startswith("on")]
    srcs = [v for tag, k, v in parsed.attrs if k == "src"]
    assert srcs and all(s.startswith("data:image/png;base64,") for s in srcs)
    assert parsed.tags.count("img") == len(srcs)
    text = "".join(parsed.text)
    for s in hostile:
        assert s in text, s
    assert "Content-Security-Policy" in page
    assert "http://" not in page and "https://" not in page


def test_html_escapes_every_input_string(tmp_path):
    state = _state(tmp_path)
    write_outputs(state)
    page = (state.out_dir / "report.html").read_text()
    _assert_inert(page, [EVIL_ID, EVIL_CAMERA, EVIL_SCAN])
    assert EVIL_CAMERA not in page and EVIL_SCAN not in page and EVIL_ID not in page


def test_verdicts_reasons_datum_and_von_gruber_columns(tmp_path):
    """The fields issue 10 and 14 add (a scan's verdict with its reasons, the local
    datum of a strip without control) shown with colour, hostile text inert."""
    state = _state(tmp_path)
    rep = write_outputs(state)
    rep["status"] = "relative"
    rep["images"][0].update(status="unverified", warnings=[f"only 3 marks: {EVIL_ID}"], failures=[])
    rep["images"][2].update(status="failed", failures=[f"no marks {EVIL_CAMERA}"], warnings=[])
    rep["adjustment"]["datum"] = f"first base = 1 {EVIL_ID}"
    rep["pairs"] = [{"left": "1.tif", "right": EVIL_SCAN, "status": "ok", "n_tiepoints": 5,
                     "von_gruber": {"difference_to_least_squares_rad": 1.8e-4, "omega_rad": 0.0017, "phi_rad": 0.0188,
                                    "kappa_rad": -0.0052, "by": -0.0057, "bz": -0.0427, "max_residual_um": 1.73,
                                    "point_id": [EVIL_ID, "b", "c", "d", "e", "f"],
                                    "distance_to_standard_mm": [0, 1, 2, 3, 4, 5],
                                    "y_parallax_um": [1, 2, 3, 4, 5, 6],
                                    "standard_positions_mm": [[0, 0]] * 6}}]
    page = render_html(rep, state.out_dir, draw_strip_plot(state.adjustment, state.segment))
    _assert_inert(page, [EVIL_ID, EVIL_CAMERA, EVIL_SCAN, f"first base = 1 {EVIL_ID}"])
    assert "{" not in "".join(_Page(page).text).split("Options:")[0]   # no raw dict anywhere
    assert re.search(r'class="v unverified">unverified<', page)
    assert re.search(r'class="v failed">failed<', page)
    assert re.search(r'<li class="unverified">only 3 marks: &lt;script', page)
    assert "local datum" in page
    # the von Gruber cross-check as columns: its figures in cells of their own
    row = re.search(r"<tr><td class=\"t\">1.tif [^<]*</td>((?:<td>[^<]*</td>)+)</tr>", page)
    assert row and re.findall(r"<td>([^<]*)</td>", row.group(1)) == [
        "1.80e-04", "0.001700", "0.018800", "-0.005200", "-0.00570", "-0.04270", "1.73"]


def test_strip_plot_shows_points_vectors_and_ellipses(tmp_path):
    state = _state(tmp_path)
    img = draw_strip_plot(state.adjustment, state.segment)
    assert img.ndim == 3 and img.shape[1] == 1400
    control_red = np.all(img == (40, 40, 220), axis=2).sum()
    check_blue = np.all(img == (200, 120, 0), axis=2).sum()
    assert control_red > 50 and check_blue > 20


def _chromium() -> str | None:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        if shutil.which(name):
            return shutil.which(name)
    return None


@pytest.mark.skipif(_chromium() is None, reason="chromium is not installed (apt-get install chromium)")
def test_report_opens_in_headless_chromium(tmp_path):
    state = _state(tmp_path)
    write_outputs(state)
    page = state.out_dir / "report.html"
    shot = tmp_path / "shot.png"
    for attempt in range(2):   # a loaded machine can make chromium give up once
        # a private profile, so a chromium already running elsewhere is not joined
        r = subprocess.run([_chromium(), "--headless", "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                            f"--user-data-dir={tmp_path / f'profile{attempt}'}", "--no-first-run",
                            "--enable-logging=stderr", "--v=0", f"--screenshot={shot}",
                            "--window-size=1450,1400", page.as_uri()],
                           capture_output=True, text=True, timeout=180)
        if shot.is_file():
            break
    assert shot.is_file(), r.stderr[-2000:]
    console = [ln for ln in r.stderr.splitlines() if "CONSOLE" in ln or "Content Security Policy" in ln]
    assert not console, console
    img = cv2.imread(str(shot))
    # The strip plot's cream background fills a large part of the first screen: the
    # picture was decoded and shown (a broken image would leave it white).
    cream = np.all(np.abs(img.astype(int) - (236, 244, 247)) <= 3, axis=2).sum()
    assert cream > 200_000, cream
    shutil.copy(shot, state.out_dir / "screenshot.png")


def test_debug_ellipse_axes_follow_the_covariance():
    from pipeline import debug as dbg

    for cov, wide in ((np.diag([16.0, 1.0]), True), (np.diag([1.0, 16.0]), False)):
        img = np.zeros((101, 101, 3), np.uint8)
        dbg.draw_ellipse(img, (50, 50), cov, 5.0, (255, 255, 255), 1)
        rows, cols = np.nonzero(img[:, :, 0] > 128)
        width, height = cols.max() - cols.min(), rows.max() - rows.min()
        # semi-axes 4 * 5 = 20 px and 1 * 5 = 5 px
        assert abs((width if wide else height) - 40) <= 2 and abs((height if wide else width) - 10) <= 2
    # a tilted covariance: the long axis along the diagonal col = row
    img = np.zeros((101, 101), np.uint8)
    dbg.draw_ellipse(img, (50, 50), np.array([[8.5, 7.5], [7.5, 8.5]]), 5.0, 255, 1)
    rows, cols = np.nonzero(img > 128)
    d = np.hypot(cols - 50, rows - 50)
    far = d > 0.9 * d.max()
    assert np.all(np.sign(cols[far] - 50) == np.sign(rows[far] - 50))
    assert dbg.nice_number(0.037) == 0.02 and dbg.nice_number(730) == 500


def test_vectors_of_any_length_are_drawn():
    from pipeline import debug as dbg

    img = np.zeros((60, 60, 3), np.uint8)
    for length in (0.0, 0.3, 5.0, 30.0, 200.0):
        dbg.draw_vector(img, (30, 30), (length, 0.0), 1.0, (255, 255, 255), 1)
    assert img[30, 31:58].min() > 0


def test_markers_of_an_array_are_the_markers_point_by_point():
    """draw_markers (debug24) draws the pixels draw_marker draws, point by point in the
    same order: the marks overlap, so a change of order would show; coordinates on the
    half sixteenth of a pixel test the rounding, NaN rows are skipped."""
    from pipeline import debug as dbg

    rng = np.random.default_rng(7)
    pts = rng.uniform(-4.0, 124.0, (600, 2))
    pts[::37] = np.nan
    pts[1] = (10.5 / 16 + 40, 7.5 / 16 + 40)
    pts[2] = (-2.5, np.inf)
    kinds = rng.choice(["dot", "square", "cross", "circle", "triangle"], len(pts))
    colours = rng.integers(0, 256, (len(pts), 3)).astype(np.uint8)
    for kind, col in (("dot", colours), ("square", (40, 40, 220)), ("cross", colours), (kinds, colours)):
        one = np.zeros((120, 120, 3), np.uint8)
        for i, p in enumerate(pts):
            c = tuple(int(v) for v in (col[i] if np.ndim(col) == 2 else col))
            dbg.draw_marker(one, p, kind if isinstance(kind, str) else kind[i], 2.5, c)
        many = np.zeros_like(one)
        dbg.draw_markers(many, pts, kind, 2.5, col)
        assert one.any() and np.array_equal(one, many), kind if isinstance(kind, str) else "mixed"
    dbg.draw_markers(many, np.zeros((0, 2)), "dot", 2.0, np.zeros((0, 3)))   # nothing to draw
