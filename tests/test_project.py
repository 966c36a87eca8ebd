"""The project folder: parsing and validating inputs, atomic writes, cache keys.

No stage runs here: small hand-made folders whose every figure is known.
"""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest
import tifffile

from pipeline.project import (DEFAULT_MEASUREMENT_SIGMA_PX, Cache, ProjectError,
                              atomic_write_bytes, atomic_write_json, code_version, digest,
                              load_project, measurements_to_observations, natural_key,
                              scan_fingerprint)

CAMERA = {
    "name": "RC10 test <b>",
    "focal_length_mm": 153.0,
    "principal_point_mm": [0.0, 0.0],
    "format_mm": [230.0, 230.0],
    "fiducials_mm": {"1": [-106.0, -106.0], "2": [106.0, 106.0],
                     "3": [-106.0, 106.0], "4": [106.0, -106.0]},
}


def make_folder(tmp_path, names=("1.tif", "2.tif", "10.tif"), camera=CAMERA,
                control=None, measurements=None):
    d = tmp_path / "scans"
    d.mkdir()
    for n in names:
        tifffile.imwrite(d / n, np.full((32, 32), 100, np.uint8))
    if camera is not None:
        (d / "camera.json").write_text(json.dumps(camera))
    if control is not None:
        (d / "control.csv").write_text(control)
    if measurements is not None:
        (d / "measurements.csv").write_text(measurements)
    return d


def test_natural_order_and_order_file(tmp_path):
    d = make_folder(tmp_path, names=("img10.tif", "img2.tif", "img1.tif"))
    p = load_project(d)
    assert p.images == ("img1.tif", "img2.tif", "img10.tif")
    assert sorted(["b10", "b9", "a100"], key=natural_key) == ["a100", "b9", "b10"]
    order = tmp_path / "order.txt"
    order.write_text("# flight order\nimg10.tif\nimg1.tif\n")
    p = load_project(d, order)
    assert p.images == ("img10.tif", "img1.tif")
    assert p.problems == []


def test_order_file_refuses_paths_outside_and_unknown_names(tmp_path):
    d = make_folder(tmp_path)
    (tmp_path / "x.tif").write_bytes(b"")
    order = tmp_path / "order.txt"
    order.write_text("1.tif\n../x.tif\n/etc/passwd\nnone.tif\n2.tif\n1.tif\n")
    p = load_project(d, order)
    assert p.images == ("1.tif", "2.tif")
    msgs = {pr.item: pr.reason for pr in p.problems}
    assert "outside" in msgs["order.txt:2"] or "path" in msgs["order.txt:2"]
    assert "'../x.tif'" in msgs["order.txt:2"]
    assert "path" in msgs["order.txt:3"]
    assert "no scan" in msgs["order.txt:4"]
    assert "twice" in msgs["order.txt:6"]


def test_symlink_out_of_the_folder_is_not_a_scan(tmp_path):
    d = make_folder(tmp_path)
    outside = tmp_path / "secret.tif"
    tifffile.imwrite(outside, np.zeros((8, 8), np.uint8))
    os.symlink(outside, d / "3.tif")
    p = load_project(d)
    assert "3.tif" not in p.images
    assert any(pr.item == "3.tif" and "outside" in pr.reason for pr in p.problems)


def test_control_file_parsed_with_empty_z_and_bad_rows_named(tmp_path):
    control = ("id,X,Y,Z,role\n"
               "G1,1000.5,2000.25,,control\n"
               "G2,10x,2000,50,control\n"          # line 3: bad X
               "G3,1,2,3,maybe\n"                  # line 4: bad role
               "G4,1,nan,3,check\n"                # line 5: not finite
               "G5,7,8,9,check\n"
               "G5,7,8,9,check\n")                 # line 7: duplicate of line 6
    d = make_folder(tmp_path, control=control)
    p = load_project(d)
    assert [c.id for c in p.control] == ["G1"]
    g1 = p.control[0]
    assert (g1.X_m, g1.Y_m, g1.Z_m, g1.role) == (1000.5, 2000.25, None, "control")
    msgs = {pr.item: pr.reason for pr in p.problems}
    assert "X is not a number: '10x'" in msgs["control.csv:3"]
    assert "role" in msgs["control.csv:4"]
    assert "Y is not a finite number" in msgs["control.csv:5"]
    assert "G5" in msgs["control.csv:6,7"] and "2 times" in msgs["control.csv:6,7"]


def test_control_header_must_match(tmp_path):
    d = make_folder(tmp_path, control="name,E,N,H\nG1,1,2,3\n")
    with pytest.raises(ProjectError, match=r"control.csv:1: header .* must start with id,X,Y,Z,role"):
        load_project(d)


def test_measurements_parsed_default_sigma_and_refusals(tmp_path):
    control = "id,X,Y,Z,role\nG1,0,0,0,control\nG2,5,5,0,check\n"
    meas = ("image,id,col,row,sigma_px\n"
            "1.tif,G1,10.5,20.25,0.1\n"
            "2.tif,G1,11,21,\n"                 # default sigma
            "../x.tif,G1,1,1,0.1\n"             # line 4: outside
            "9.tif,G1,1,1,0.1\n"                # line 5: no such scan
            "1.tif,G2,abc,1,0.1\n"              # line 6: bad number
            "1.tif,G2,1,1,-1\n"                 # line 7: bad sigma
            "2.tif,G2,3,3,0.2\n"
            "2.tif,G2,3,4,0.2\n"                # lines 8,9: twice in one scan
            "10.tif,pp:1.tif,3,4,0.2\n")        # line 10: reserved id
    d = make_folder(tmp_path, control=control, measurements=meas)
    (tmp_path / "x.tif").write_bytes(b"")
    p = load_project(d)
    assert [(m.image, m.id, m.col_px, m.row_px, m.sigma_px) for m in p.measurements] == [
        ("1.tif", "G1", 10.5, 20.25, 0.1), ("2.tif", "G1", 11.0, 21.0, DEFAULT_MEASUREMENT_SIGMA_PX)]
    msgs = {pr.item: pr.reason for pr in p.problems}
    assert "'../x.tif'" in msgs["measurements.csv:4"] and "refused" in msgs["measurements.csv:4"]
    assert "'9.tif' is no scan" in msgs["measurements.csv:5"]
    assert "col is not a number" in msgs["measurements.csv:6"]
    assert "sigma_px must be positive" in msgs["measurements.csv:7"]
    assert "measured 2 times in '2.tif'" in msgs["measurements.csv:8,9"]
    assert "reserved" in msgs["measurements.csv:10"]
    obs = measurements_to_observations(p.measurements, p.images)
    assert list(obs.point_id) == ["G1", "G1"]
    assert list(obs.image_index) == [0, 1]
    np.testing.assert_allclose(obs.cov_px[1], np.eye(2) * DEFAULT_MEASUREMENT_SIGMA_PX ** 2)


def test_measurements_without_sigma_column(tmp_path):
    d = make_folder(tmp_path, measurements="image,id,col,row\n1.tif,A,1,2\n")
    p = load_project(d)
    assert p.measurements[0].sigma_px == DEFAULT_MEASUREMENT_SIGMA_PX
    assert p.problems == []


@pytest.mark.parametrize("field,value,expected", [
    ("focal_length_mm", -1, "focal_length_mm: must be a positive number"),
    ("focal_length_mm", None, "focal_length_mm: missing"),
    ("principal_point_mm", [0.0], "principal_point_mm: must be [number, number]"),
    ("format_mm", "230", "format_mm: must be [number, number]"),
    ("fiducials_mm", {"1": [0, 0]}, "fiducials_mm: must map at least two"),
])
def test_invalid_camera_names_the_field(tmp_path, field, value, expected):
    cam = dict(CAMERA)
    if value is None:
        del cam[field]
    else:
        cam[field] = value
    d = make_folder(tmp_path, camera=cam)
    with pytest.raises(ProjectError) as err:
        load_project(d)
    assert "camera.json" in str(err.value) and expected in str(err.value)


def test_camera_several_wrong_fields_all_named(tmp_path):
    cam = dict(CAMERA, focal_length_mm="x", format_mm=[0, 230])
    del cam["principal_point_mm"]
    d = make_folder(tmp_path, camera=cam)
    with pytest.raises(ProjectError) as err:
        load_project(d)
    for f in ("focal_length_mm", "format_mm", "principal_point_mm"):
        assert f in str(err.value)


def test_missing_and_broken_camera(tmp_path):
    d = make_folder(tmp_path, camera=None)
    with pytest.raises(ProjectError, match="camera.json: missing"):
        load_project(d)
    (d / "camera.json").write_text("{\"name\": ")
    with pytest.raises(ProjectError, match="camera.json: not valid JSON"):
        load_project(d)


def test_too_few_scans(tmp_path):
    d = make_folder(tmp_path, names=("1.tif",))
    with pytest.raises(ProjectError, match="at least two"):
        load_project(d)


def test_atomic_write_never_leaves_half_a_file(tmp_path):
    target = tmp_path / "out" / "report.json"
    atomic_write_json(target, {"a": 1.0, "nan": float("nan"), "arr": np.arange(3)})
    assert json.loads(target.read_text()) == {"a": 1.0, "nan": None, "arr": [0, 1, 2]}

    class Boom(Exception):
        pass

    # A write that fails half-way leaves the old content and no temporary file.
    import pipeline.project as project

    real_fdopen = os.fdopen

    def failing_fdopen(fd, mode):
        fh = real_fdopen(fd, mode)
        orig = fh.write

        def write(data):
            orig(data[: len(data) // 2])
            raise Boom()
        fh.write = write
        return fh

    project.os.fdopen = failing_fdopen
    try:
        with pytest.raises(Boom):
            atomic_write_bytes(target, b"x" * 1000)
    finally:
        project.os.fdopen = real_fdopen
    assert json.loads(target.read_text())["a"] == 1.0
    assert [p.name for p in target.parent.iterdir()] == ["report.json"]


def test_readers_see_old_or_new_file_only(tmp_path):
    target = tmp_path / "f.bin"
    atomic_write_bytes(target, b"a" * 200_000)
    seen, stop = set(), threading.Event()

    def reader():
        while not stop.is_set():
            data = target.read_bytes()
            seen.add((len(data), data[:1]))

    t = threading.Thread(target=reader)
    t.start()
    for i in range(30):
        atomic_write_bytes(target, (b"b" if i % 2 else b"a") * 200_000)
    stop.set()
    t.join()
    assert seen <= {(200_000, b"a"), (200_000, b"b")}


def test_cache_keys_follow_inputs(tmp_path):
    d = make_folder(tmp_path)
    f1 = scan_fingerprint(d / "1.tif")
    assert f1 == scan_fingerprint(d / "1.tif")
    time.sleep(0.01)
    tifffile.imwrite(d / "1.tif", np.full((32, 32), 101, np.uint8))
    assert scan_fingerprint(d / "1.tif") != f1
    # dict order does not matter, values do
    assert digest({"a": 1, "b": [1, 2]}) == digest({"b": [1, 2], "a": 1})
    assert digest({"a": 1}) != digest({"a": 2})
    assert code_version("pipeline.project") != code_version("pipeline.scan")
    assert code_version("pipeline.no_such_module") == code_version("pipeline.no_such_module")

    cache = Cache(tmp_path / "cache")
    assert cache.get("fiducials", "k") is None
    cache.put("fiducials", "k", {"v": np.arange(3)}, debug=False)
    assert cache.get("fiducials", "k")["value"]["v"].tolist() == [0, 1, 2]
    assert cache.get("fiducials", "k", need_debug=True) is None   # debug images wanted: redo
    (tmp_path / "cache" / "fiducials" / "k.npz").write_bytes(b"garbage")
    assert cache.get("fiducials", "k") is None                    # damaged: redo, never trust
