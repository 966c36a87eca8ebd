"""Property-based tests (hypothesis) of every input parser and of damaged scans.

Whatever the bytes of camera.json, control.csv, measurements.csv, an order file or
a scan, the result is either the parsed content or a named error (ProjectError,
CameraError, ScanError, or a Problem whose item is ``file:line``), never another
exception; and a row that is valid is read exactly.
"""

from __future__ import annotations

import json
import math
import re
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import tifffile
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from pipeline.project import (DEFAULT_MEASUREMENT_SIGMA_PX, ProjectError, load_project, read_control,
                              read_measurements, read_order)
from pipeline.scan import ScanError, open_scan

SETTINGS = settings(max_examples=30, deadline=None, derandomize=True,
                    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])
CAMERA = {"name": "t", "focal_length_mm": 153.0, "principal_point_mm": [0.0, 0.0],
          "format_mm": [230.0, 230.0],
          "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0], "3": [-106.0, 106.0]}}
SCANS = ("1.tif", "2.tif", "10.tif")

# cells as users' spreadsheets produce them, and worse
cell = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True).map(repr),
    st.integers(-10**20, 10**20).map(str),
    st.sampled_from(["", " ", "control", "check", "CONTROL", "1.tif", "../x.tif", "/etc/passwd",
                     "pp:1.tif", "nadir:2.tif", "1e3x", "nan", "-inf", "\x00", "~", "a\\b", "1,5",
                     '"', "\ufeff", "é", "<script>"]),
    st.text(max_size=12),
)
rows = st.lists(st.lists(cell, min_size=0, max_size=7), max_size=8)


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("prop") / "scans"
    d.mkdir()
    for n in SCANS:
        tifffile.imwrite(d / n, np.zeros((16, 16), np.uint8))
    (d / "camera.json").write_text(json.dumps(CAMERA))
    return d


def _csv(header: str, body: list[list[str]]) -> str:
    import csv
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerows(body)
    return header + "\n" + buf.getvalue()


_ITEM = re.compile(r"^(?P<file>[\w.]+):(?P<lines>\d+(,\d+)*)$")


def _assert_named(problems, filename: str, n_lines: int) -> None:
    for p in problems:
        m = _ITEM.match(p.item)
        assert m and m["file"] == filename, p
        assert all(1 <= int(n) <= n_lines for n in m["lines"].split(",")), (p, n_lines)
        assert p.reason


def _lines(text: str) -> int:
    return max(len(text.splitlines()), 1)


def _write_csv(tmp_path_factory, name: str, header: str, body) -> tuple[Path, int]:
    """``name`` with ``header`` and the rows ``body``; its path and number of lines."""
    path = tmp_path_factory.mktemp("csv") / name
    text = _csv(header, body)
    path.write_text(text, encoding="utf-8")
    return path, _lines(text)


# ------------------------------------------------------------------ control.csv
@SETTINGS
@given(body=rows)
def test_control_rows_are_read_or_refused_by_line(folder, tmp_path_factory, body):
    path, n_lines = _write_csv(tmp_path_factory, "control.csv", "id,X,Y,Z,role", body)
    points, problems = read_control(path)
    _assert_named(problems, "control.csv", n_lines)
    for p in points:
        assert p.id and p.role in ("control", "check")
        assert all(math.isfinite(v) for v in (p.X_m, p.Y_m)) and (p.Z_m is None or math.isfinite(p.Z_m))
    assert len({p.id for p in points}) == len(points)


@SETTINGS
@given(pts=st.lists(st.tuples(st.from_regex(r"[A-Za-z][A-Za-z0-9_-]{0,8}", fullmatch=True),
                              st.floats(-1e7, 1e7), st.floats(-1e7, 1e7),
                              st.one_of(st.none(), st.floats(-500, 9000)),
                              st.sampled_from(["control", "check"])),
                    max_size=6, unique_by=lambda t: t[0]))
def test_valid_control_rows_are_read_exactly(tmp_path_factory, pts):
    path = tmp_path_factory.mktemp("c") / "control.csv"
    path.write_text(_csv("id,X,Y,Z,role", [[i, repr(x), repr(y), "" if z is None else repr(z), r]
                                           for i, x, y, z, r in pts]))
    points, problems = read_control(path)
    assert problems == []
    assert [(p.id, p.X_m, p.Y_m, p.Z_m, p.role) for p in points] == list(pts)


@SETTINGS
@given(data=st.binary(max_size=200))
def test_control_file_of_any_bytes(tmp_path_factory, data):
    path = tmp_path_factory.mktemp("c") / "control.csv"
    path.write_bytes(data)
    try:
        points, problems = read_control(path)
    except ProjectError as exc:
        assert "control.csv" in str(exc)
        return
    _assert_named(problems, "control.csv", _lines(data.decode("utf-8-sig")))


# ------------------------------------------------------------------ measurements.csv
@SETTINGS
@given(body=rows)
def test_measurement_rows_are_read_or_refused_by_line(folder, tmp_path_factory, body):
    path, n_lines = _write_csv(tmp_path_factory, "measurements.csv", "image,id,col,row,sigma_px", body)
    ms, problems = read_measurements(path, folder, SCANS)
    _assert_named(problems, "measurements.csv", n_lines)
    for m in ms:
        assert m.image in SCANS and m.id and not m.id.startswith(("pp:", "nadir:"))
        assert math.isfinite(m.col_px) and math.isfinite(m.row_px) and m.sigma_px > 0
    assert len({(m.image, m.id) for m in ms}) == len(ms)


@SETTINGS
@given(ms=st.lists(st.tuples(st.sampled_from(SCANS), st.from_regex(r"[A-Za-z0-9]{1,6}", fullmatch=True),
                             st.floats(-1e5, 1e5), st.floats(-1e5, 1e5),
                             st.one_of(st.none(), st.floats(1e-4, 100))),
                   max_size=8, unique_by=lambda t: (t[0], t[1])))
def test_valid_measurement_rows_are_read_exactly(folder, tmp_path_factory, ms):
    path = tmp_path_factory.mktemp("m") / "measurements.csv"
    path.write_text(_csv("image,id,col,row,sigma_px", [[i, p, repr(c), repr(r), "" if s is None else repr(s)]
                                                       for i, p, c, r, s in ms]))
    got, problems = read_measurements(path, folder, SCANS)
    assert problems == []
    assert [(m.image, m.id, m.col_px, m.row_px, m.sigma_px) for m in got] == [
        (i, p, c, r, DEFAULT_MEASUREMENT_SIGMA_PX if s is None else s) for i, p, c, r, s in ms]


# ------------------------------------------------------------------ order file
@SETTINGS
@given(lines=st.lists(st.one_of(st.sampled_from(SCANS + ("# comment", "", "  1.tif  # first", "../1.tif",
                                                          "/abs/1.tif", "3.tif", "sub/1.tif", "."))
                                , st.text(max_size=10)), max_size=10))
def test_order_file_names_scans_or_refuses_by_line(folder, tmp_path_factory, lines):
    path = tmp_path_factory.mktemp("o") / "order.txt"
    text = "\n".join(lines)
    path.write_text(text, encoding="utf-8")
    try:
        order, problems = read_order(path, folder, SCANS)
    except ProjectError as exc:
        assert "order.txt" in str(exc)
        return
    _assert_named(problems, "order.txt", _lines(text))
    assert set(order) <= set(SCANS) and len(set(order)) == len(order)


# ------------------------------------------------------------------ camera.json
json_values = st.recursive(
    st.one_of(st.none(), st.booleans(), st.floats(allow_nan=False), st.integers(-10**6, 10**6),
              st.text(max_size=8)),
    lambda inner: st.one_of(st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
    max_leaves=12)


def _camera_variants():
    keys = list(CAMERA) + ["fiducial_mark", "distortion", "flying_height_m"]
    return st.one_of(
        json_values,
        st.dictionaries(st.sampled_from(keys), json_values, max_size=7),
        st.dictionaries(st.sampled_from(keys), json_values, max_size=3).map(lambda d: {**CAMERA, **d}),
    )


def _two_scans(folder: Path, tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cam") / "scans"
    d.mkdir()
    for n in SCANS[:2]:
        (d / n).write_bytes((folder / n).read_bytes())
    return d


@SETTINGS
@given(camera=_camera_variants())
def test_camera_json_of_any_shape_is_read_or_named(folder, tmp_path_factory, camera):
    d = _two_scans(folder, tmp_path_factory)
    (d / "camera.json").write_text(json.dumps(camera))
    try:
        load_project(d)
    except ProjectError as exc:
        assert "camera.json" in str(exc)


@SETTINGS
@given(data=st.binary(max_size=120))
def test_camera_json_of_any_bytes(folder, tmp_path_factory, data):
    d = _two_scans(folder, tmp_path_factory)
    (d / "camera.json").write_bytes(data)
    with pytest.raises(ProjectError, match="camera.json"):
        load_project(d)


# ------------------------------------------------------------------ damaged scans
def _png_header(width: int, height: int) -> bytes:
    """A PNG whose header claims ``width x height`` and whose data is a few bytes."""
    def chunk(kind: bytes, payload: bytes) -> bytes:
        return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 64)) + chunk(b"IEND", b"")


def _tiff_header(width: int, height: int) -> bytes:
    """A little-endian TIFF whose one strip of ``width x height`` bytes is not there."""
    entries = [(256, 4, 1, width), (257, 4, 1, height), (258, 3, 1, 8), (259, 3, 1, 1), (262, 3, 1, 1),
               (273, 4, 1, 200), (277, 3, 1, 1), (278, 4, 1, height), (279, 4, 1, min(width * height, 2**32 - 1))]
    ifd = struct.pack("<H", len(entries)) + b"".join(
        struct.pack("<HHI", tag, typ, cnt) + (struct.pack("<HH", val, 0) if typ == 3 else struct.pack("<I", val))
        for tag, typ, cnt, val in entries) + b"\0\0\0\0"
    return b"II*\0" + struct.pack("<I", 8) + ifd + b"\0" * 16


@pytest.fixture(scope="module")
def good_scans(tmp_path_factory) -> dict[str, bytes]:
    import cv2

    d = tmp_path_factory.mktemp("good")
    img = (np.random.default_rng(0).random((48, 64)) * 255).astype(np.uint8)
    tifffile.imwrite(d / "a.tif", img)
    cv2.imwrite(str(d / "a.png"), img)
    cv2.imwrite(str(d / "a.jpg"), img)
    return {p.suffix: p.read_bytes() for p in d.iterdir()}


damage = st.one_of(
    st.tuples(st.just("truncate"), st.floats(0.0, 0.99)),
    st.tuples(st.just("zero"), st.just(0)),
    st.tuples(st.just("flip"), st.integers(0, 400)),
    st.tuples(st.just("random"), st.binary(max_size=300)),
    st.tuples(st.just("huge"), st.sampled_from([(2**31 - 1, 2**31 - 1), (100_000, 100_000), (1, 2**30)])),
)


@SETTINGS
@given(kind=st.sampled_from([".tif", ".png", ".jpg"]), dmg=damage,
       ext=st.sampled_from([None, ".tif", ".png", ".jpg", ".jpeg", ".tiff"]))
def test_a_damaged_scan_is_a_named_error(good_scans, tmp_path_factory, kind, dmg, ext):
    """Truncated, zero bytes, bytes flipped, noise, a header claiming huge dimensions,
    or the wrong extension: open_scan and a window read either work or raise a
    ScanError naming the file."""
    what, arg = dmg
    data = good_scans[kind]
    if what == "truncate":
        data = data[: int(len(data) * arg)]
    elif what == "zero":
        data = b""
    elif what == "flip":
        data = bytearray(data)
        data[arg % len(data)] ^= 0xFF
        data = bytes(data)
    elif what == "random":
        data = arg
    else:
        data = (_tiff_header if kind == ".tif" else _png_header)(*arg)
    path = tmp_path_factory.mktemp("dmg") / f"scan{ext or kind}"
    path.write_bytes(data)
    try:
        scan = open_scan(path)
        scan.read_window(0, 0, 8, 8)
        scan.overview(scan.level_for(32))
    except ScanError as exc:
        assert path.name in str(exc)


def test_damaged_scans_in_a_strip_are_named_and_the_others_complete(tmp_path):
    """Through the command line: a zero-byte scan, a TIFF header claiming 100,000 px
    square, a JPEG named .tif and a truncated JPEG beside two good scans of the
    bundled strip: each is a named failure (no traceback), the good ones are done.
    (A JPEG named .png is decoded by its content, as OpenCV does: a scan like any.)"""
    from e2e_runs import radtri
    from pipeline.batch import bundled_strip

    src = bundled_strip()[0]          # the bundled strip's scan folder
    scans = tmp_path / "scans"
    scans.mkdir()
    for name in ("camera.json", "001.jpg", "002.jpg"):
        (scans / name).write_bytes((src / name).read_bytes())
    jpg = (src / "004.jpg").read_bytes()
    (scans / "004.jpg").write_bytes(b"")
    (scans / "005.tif").write_bytes(_tiff_header(100_000, 100_000))
    (scans / "006.tif").write_bytes(jpg)
    (scans / "008.png").write_bytes(jpg)
    (scans / "007.jpg").write_bytes(jpg[: len(jpg) // 3])
    out = tmp_path / "out"
    rc, so, se, _ = radtri("run", scans, "--out", out, "--only", "fiducials")
    assert rc == 1 and "Traceback" not in se + so
    rep = json.loads((out / "report.json").read_text())
    status = {i["name"]: i["status"] for i in rep["images"]}
    assert [status[n] for n in ("001.jpg", "002.jpg")] == ["ok"] * 2
    failed = {f["item"]: f["reason"] for f in rep["failures"]}
    assert status["008.png"] == "ok"
    for name in ("004.jpg", "005.tif", "006.tif"):
        assert name in failed and name in failed[name], failed
    # a JPEG cut to a third may still decode (its top part): then it is a scan
    # without marks, else a named read error; never anything unnamed
    assert status["007.jpg"] in ("ok", "failed")
    assert all(f["stage"] == "fiducials" for f in rep["failures"])
    assert "truncated" in failed["005.tif"]
