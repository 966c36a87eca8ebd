"""The pixel size a scan file declares, read when the scan is opened (pipeline.scan):
small files written here with known TIFF, JFIF and pHYs tags."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import tifffile
from PIL import Image

from pipeline.scan import open_scan
from pipeline.stages.fiducials import file_pixel_size_um

GREY = (np.arange(24 * 32, dtype=np.uint16).reshape(24, 32) % 251).astype(np.uint8)


def _jpeg_with_jfif(path, unit: int, x: int, y: int):
    """A JPEG whose JFIF APP0 says ``unit`` (0 aspect, 1 inch, 2 cm) and density x, y."""
    Image.fromarray(GREY).save(path, dpi=(300, 300))
    data = bytearray(path.read_bytes())
    at = data.find(b"JFIF\x00")
    data[at + 7] = unit
    data[at + 8:at + 12] = x.to_bytes(2, "big") + y.to_bytes(2, "big")
    path.write_bytes(bytes(data))


def _written(tmp_path):
    """name -> (file, expected um or None, software default?)."""
    cases = {}

    def tif(name, **kw):
        tifffile.imwrite(tmp_path / name, kw.pop("data", GREY), **kw)
        return tmp_path / name

    cases["tiff 1200 x 600 dpi"] = (tif("a.tif", resolution=(1200, 600), resolutionunit=2),
                                    (25.4e3 / 1200, 25.4e3 / 600), False)
    cases["tiff 500 per cm, 16 bit"] = (tif("b.tif", data=GREY.astype(np.uint16) * 257, resolution=(500, 500),
                                            resolutionunit=3), (20.0, 20.0), False)
    cases["tiff rational 4000/3 dpi"] = (tif("c.tif", resolution=((4000, 3), (4000, 3)), resolutionunit=2),
                                         (25.4e3 * 3 / 4000,) * 2, False)
    cases["tiff unit none"] = (tif("d.tif", resolution=(300, 300), resolutionunit=1), None, False)
    cases["tiff 72 dpi"] = (tif("e.tif", resolution=(72, 72), resolutionunit=2), (25.4e3 / 72,) * 2, True)
    cases["tiff no tags"] = (tif("f.tif"), None, False)
    Image.fromarray(GREY).save(tmp_path / "a.jpg", dpi=(300, 300))
    cases["jpeg 300 dpi"] = (tmp_path / "a.jpg", (25.4e3 / 300,) * 2, False)
    _jpeg_with_jfif(tmp_path / "b.jpg", 2, 100, 50)
    cases["jpeg 100 x 50 per cm"] = (tmp_path / "b.jpg", (100.0, 200.0), False)
    _jpeg_with_jfif(tmp_path / "c.jpg", 0, 1, 1)
    cases["jpeg aspect only"] = (tmp_path / "c.jpg", None, False)
    Image.fromarray(np.dstack([GREY] * 3)).save(tmp_path / "d.jpg", dpi=(96, 96))
    cases["jpeg rgb 96 dpi"] = (tmp_path / "d.jpg", (25.4e3 / 96,) * 2, True)
    Image.fromarray(GREY).save(tmp_path / "a.png", dpi=(400, 400))         # pHYs 15748 per m
    cases["png 400 dpi"] = (tmp_path / "a.png", (1e6 / round(400 / 0.0254),) * 2, False)
    cv2.imwrite(str(tmp_path / "b.png"), GREY.astype(np.uint16) * 257)    # no pHYs
    cases["png 16 bit no pHYs"] = (tmp_path / "b.png", None, False)
    return cases


def test_declared_pixel_size_read_when_the_scan_is_opened(tmp_path):
    for name, (path, um, default) in _written(tmp_path).items():
        tag = open_scan(path).file_pixel_size_um
        if um is None:
            assert tag is None, (name, tag)
            continue
        assert tag is not None, name
        np.testing.assert_allclose(tag[0], um, rtol=1e-9, err_msg=name)
        assert tag[1].endswith("(a software default)") == default, (name, tag[1])
        kind = {".tif": "TIFF XResolution", ".jpg": "JPEG JFIF", ".png": "PNG pHYs"}[path.suffix]
        assert kind in tag[1], (name, tag[1])


def test_same_numbers_as_the_fiducial_stage_reader(tmp_path):
    """The tags read on opening mean what ``fiducials.file_pixel_size_um`` (which reopens the
    file) says: the same pixel sizes, the same software defaults."""
    for name, (path, _, _) in _written(tmp_path).items():
        new, old = open_scan(path).file_pixel_size_um, file_pixel_size_um(path)
        assert (new is None) == (old is None), (name, new, old)
        if new is not None:
            np.testing.assert_allclose(new[0], old[0], rtol=1e-9, err_msg=name)
            assert new[1].endswith("(a software default)") == old[1].endswith("(a software default)")


def test_exif_resolution_of_a_jpeg_without_jfif_density(tmp_path):
    """A JPEG whose JFIF says nothing (unit 0) but whose EXIF says 600 dpi: Pillow's dpi."""
    exif = Image.Exif()
    exif[0x011A], exif[0x011B], exif[0x0128] = 600.0, 600.0, 2       # XResolution, YResolution, inch
    Image.fromarray(GREY).save(tmp_path / "a.jpg", exif=exif)
    data = bytearray((tmp_path / "a.jpg").read_bytes())
    at = data.find(b"JFIF\x00")
    assert at > 0 and data[at + 7] == 0
    tag = open_scan(tmp_path / "a.jpg").file_pixel_size_um
    assert tag is not None and "EXIF" in tag[1]
    assert tag[0] == pytest.approx((25.4e3 / 600,) * 2)


@pytest.mark.parametrize("layout", [dict(tile=(64, 64), compression="zlib"), dict(rowsperstrip=16, compression="zlib")],
                         ids=["tiles", "strips"])
def test_windows_of_a_compressed_tiff_read_through_the_tile_cache(tmp_path, monkeypatch, layout):
    """Windows read again, overlapping and beyond the border, are the file's pixels; the
    decoded tiles kept stay within the cache's bytes."""
    import pipeline.scan as scan_module

    img = np.random.default_rng(3).integers(0, 65535, (300, 260), dtype=np.uint16)
    tifffile.imwrite(tmp_path / "s.tif", img, **layout)
    monkeypatch.setattr(scan_module, "TILE_CACHE_BYTES", 40_000)     # a few tiles: eviction runs
    scan = open_scan(tmp_path / "s.tif")
    rng = np.random.default_rng(4)
    for _ in range(60):
        r0, c0 = (int(v) for v in rng.integers(-40, 290, 2))
        rows, cols = (int(v) for v in rng.integers(1, 120, 2))
        win = scan.read_window(r0, c0, rows, cols)
        want = np.full((rows, cols), np.nan, np.float32)
        ra, rb, ca, cb = max(r0, 0), min(r0 + rows, 300), max(c0, 0), min(c0 + cols, 260)
        if rb > ra and cb > ca:
            want[ra - r0:rb - r0, ca - c0:cb - c0] = img[ra:rb, ca:cb]
        np.testing.assert_array_equal(win, want)
    reader = scan._reader
    assert 0 < reader._cached_bytes <= 40_000
    assert reader._cached_bytes == sum(t.nbytes for t in reader._segments.values())
