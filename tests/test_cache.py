"""The cache: entries that cannot run code, keys from the import closure, damaged
and foreign entries recomputed. No stage runs here."""

from __future__ import annotations

import io
import logging
import pickle
import sys

import numpy as np
import pytest

from pipeline import batch, project
from pipeline.project import (CACHE_FORMAT, Cache, CacheEntryError, code_version, decode_entry,
                              encode_entry, import_closure)
from pipeline.types import FiducialMark, InteriorOrientation


def _io(name="001.tif") -> InteriorOrientation:
    marks = (FiducialMark("1", 10.5, 20.25, "ok", score=0.9, residual_um=(0.1, -0.2)),
             FiducialMark("2", float("nan"), float("nan"), "missing", reason="not found"))
    return InteriorOrientation(name, "affine", np.array([[0.1, 1e-5, -100.0], [2e-6, -0.1, 100.0],
                                                         [0.0, 0.0, 1.0]]),
                               marks, 1.25, 1.5, (12.0, 12.5), rotation_deg=-0.3,
                               warnings=("w",), redundancy=2)


def test_entries_round_trip_bit_for_bit():
    value = {"io": _io(), "shape": (800, 801), "ids": np.array(["a", "bb"], dtype=object),
             "tuple_keys": {("001.tif", "002.tif"): [np.float64(0.1) * 3, -0.0, float("inf")]},
             "f32": np.arange(5, dtype=np.float32) / 3, "none": None, "flag": np.bool_(True)}
    meta, back = decode_entry(encode_entry({"format": CACHE_FORMAT}, value))
    assert meta == {"format": CACHE_FORMAT}
    io_b = back["io"]
    assert isinstance(io_b, InteriorOrientation) and io_b.marks[0].residual_um == (0.1, -0.2)
    assert io_b.pixel_to_mm.tobytes() == _io().pixel_to_mm.tobytes()
    assert np.isnan(io_b.marks[1].col_px) and io_b.marks[1].reason == "not found"
    assert back["shape"] == (800, 801) and list(back["ids"]) == ["a", "bb"]
    (k, v), = back["tuple_keys"].items()
    assert k == ("001.tif", "002.tif") and v[0] == 0.1 * 3 and str(v[1]) == "-0.0" and v[2] == np.inf
    assert back["f32"].dtype == np.float32 and back["f32"].tobytes() == (np.arange(5, dtype=np.float32) / 3).tobytes()
    assert back["none"] is None and back["flag"] == np.True_


class _Boom:
    """Unpickling this would create a file: the proof that no pickle is loaded."""

    def __reduce__(self):
        return (open, (str(_Boom.target), "w"))


def test_a_planted_pickle_is_never_loaded(tmp_path, caplog):
    cache = Cache(tmp_path / "cache")
    _Boom.target = tmp_path / "pwned"
    # an .npz whose member is an object array (np.save pickles it)
    buf = io.BytesIO()
    np.savez(buf, entry=np.array([_Boom()], dtype=object))
    path = cache._path("fiducials", "k")
    path.parent.mkdir(parents=True)
    path.write_bytes(buf.getvalue())
    with caplog.at_level(logging.WARNING, logger="radtri"):
        assert cache.get("fiducials", "k") is None
    assert not _Boom.target.exists()
    assert "ignored" in caplog.text and "recomputed" in caplog.text and str(path) in caplog.text
    # an old pickle entry beside it is not even opened
    (path.parent / "k.pkl").write_bytes(pickle.dumps(_Boom()))
    assert cache.get("fiducials", "k") is None and not _Boom.target.exists()


def test_damaged_foreign_and_outside_class_entries_are_recomputed(tmp_path, caplog):
    cache = Cache(tmp_path / "cache")
    cache.put("fiducials", "a", {"io": _io()})
    assert cache.get("fiducials", "a")["value"]["io"].pixel_to_mm.tolist() == _io().pixel_to_mm.tolist()
    good = cache._path("fiducials", "a").read_bytes()
    cases = {
        "truncated": good[: len(good) // 2],
        "zeros": b"",
        "foreign": good,                                   # an entry of key 'a' under key 'b'
        "layout": encode_entry({"format": "radtri-cache-0", "stage": "fiducials", "key": "b"}, 1),
        "outside": _edit_entry(encode_entry({"format": CACHE_FORMAT, "stage": "fiducials", "key": "b"}, 1),
                               '{"$dataclass": "os:system", "fields": {}}'),
    }
    for what, data in cases.items():
        cache._path("fiducials", "b").write_bytes(data)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="radtri"):
            assert cache.get("fiducials", "b") is None, what
        assert "ignored" in caplog.text, what
    assert "made for fiducials/a" in _reason(cache, good)
    # a hand-edited entry naming a class outside the project is refused, checksum or not
    entry = encode_entry({"format": CACHE_FORMAT}, {"x": 1})
    with pytest.raises(CacheEntryError, match="outside the project"):
        decode_entry(_edit_entry(entry, '{"$dataclass": "subprocess:Popen", "fields": {"args": "ls"}}'))
    # a number edited by hand: the checksum no longer matches
    with pytest.raises(CacheEntryError, match="checksum"):
        decode_entry(_edit_entry(entry, '{"$dict": [["x", 2]]}', fix_checksum=False))
    assert decode_entry(_edit_entry(entry, '{"$dict": [["x", 2]]}'))[1] == {"x": 2}
    # an array edited in place (same length, so the file is still a valid .npz)
    good_io = cache._path("fiducials", "a").read_bytes()
    arr = _io().pixel_to_mm.tobytes()
    assert good_io.count(arr) == 1
    with pytest.raises(CacheEntryError):
        decode_entry(good_io.replace(arr, (_io().pixel_to_mm * 1.001).tobytes()))


def _reason(cache, data) -> str:
    cache._path("fiducials", "b").write_bytes(data)
    logger = logging.getLogger("radtri")
    stream = io.StringIO()
    h = logging.StreamHandler(stream)
    logger.addHandler(h)
    try:
        cache.get("fiducials", "b")
    finally:
        logger.removeHandler(h)
    return stream.getvalue()


def _edit_entry(data: bytes, value_json: str, fix_checksum: bool = True) -> bytes:
    """The entry with its JSON value replaced by hand; with ``fix_checksum`` as an
    attacker would, with a checksum made to match."""
    import json

    with np.load(io.BytesIO(data), allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    entry = json.loads(arrays.pop("entry").tobytes().decode())
    entry["value"] = json.loads(value_json)
    if fix_checksum:
        meta = {k: v for k, v in entry.items() if k not in ("value", "checksum")}
        entry["checksum"] = project._checksum(meta, entry["value"], arrays)
    arrays["entry"] = np.frombuffer(json.dumps(entry).encode(), np.uint8)
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def test_a_result_the_format_cannot_hold_is_not_cached(tmp_path, caplog):
    cache = Cache(tmp_path / "cache")
    with caplog.at_level(logging.WARNING, logger="radtri"):
        cache.put("strip", "k", {"f": lambda: 1})
    assert "not cached" in caplog.text and cache.get("strip", "k") is None


def test_stage_keys_follow_the_import_closure():
    # the network adjustment is computed by the strip stage (through its entry point,
    # pipeline.stages.adjustment): its module is in the key
    strip_modules = import_closure(["pipeline.stages.adjustment"])
    assert "pipeline.stages.network" in strip_modules and "pipeline.stages.radial" in strip_modules
    used = set().union(*(batch._modules_used_by(getattr(batch, f)) for f in batch.STAGE_FUNCTIONS["strip"]))
    assert "pipeline.stages.network" in import_closure(used)
    assert "pipeline.stages.lsm" in import_closure(
        set().union(*(batch._modules_used_by(getattr(batch, f)) for f in batch.STAGE_FUNCTIONS["tiepoints"])))
    codes = {s: batch.stage_code(s) for s in batch.STAGES}
    assert len(set(codes.values())) == len(codes)


def test_a_change_anywhere_in_the_closure_changes_the_key(tmp_path, monkeypatch):
    pkg = tmp_path / "fakepkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "a.py").write_text("def f():\n    from .sub import c\n    return c.g()\n")
    (pkg / "sub" / "c.py").write_text("from fakepkg import d\n\ndef g():\n    return d.h()\n")
    (pkg / "d.py").write_text("def h():\n    return 1\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert import_closure(["fakepkg.a"], prefix="fakepkg") == (
        "fakepkg", "fakepkg.a", "fakepkg.d", "fakepkg.sub", "fakepkg.sub.c")
    before = code_version("fakepkg.a", prefix="fakepkg")
    (pkg / "d.py").write_text("def h():\n    return 2\n")      # two imports away
    assert code_version("fakepkg.a", prefix="fakepkg") != before
    after = code_version("fakepkg.a", prefix="fakepkg")
    monkeypatch.setattr(project, "library_versions", lambda: {"numpy": "0.0"})
    assert code_version("fakepkg.a", prefix="fakepkg") != after   # a library update too
    for m in [m for m in sys.modules if m.startswith("fakepkg")]:
        del sys.modules[m]


def test_library_versions_are_known():
    v = project.library_versions()
    assert set(v) >= {"numpy", "scipy", "opencv", "torch", "kornia"}
    assert v["numpy"] == np.__version__
