"""Lazy access to big film scans: windows at full resolution and reduced overviews.

A 15,000 px square 16-bit scan is 450 MB as stored and 900 MB as float32, so the
stages never hold a whole scan as float. :class:`Scan` reads

* windows at full resolution (``read_window``), decoding only the TIFF tiles or
  strips they touch (uncompressed TIFF is memory-mapped),
* overviews reduced by a power of two (``overview``), built band by band with
  area averaging so that memory stays at one band plus the result.

Pixel convention (the contract's): ``col`` to the right, ``row`` down, the centre
of the top-left pixel at ``(0.0, 0.0)``. Windows are returned as grey float32 in
the scan's digital numbers (0-255 or 0-65535); RGB is reduced to luminance.

The pixel size the file declares (TIFF ``XResolution``/``YResolution``/``ResolutionUnit``,
JPEG JFIF density or EXIF resolution, PNG ``pHYs``) is read once, when the scan is opened
(:attr:`Scan.file_pixel_size_um`): the TIFF's from the tags tifffile has already parsed,
a JPEG's or PNG's from its header by Pillow (``Image.info``), without decoding it again.
"""

from __future__ import annotations

import os
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["Scan", "ScanError", "open_scan", "SCAN_SUFFIXES", "to_uint8", "SOFTWARE_DEFAULT_DPI"]

SCAN_SUFFIXES = (".tif", ".tiff", ".png", ".jpg", ".jpeg")
_LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
# OpenCV refuses images over 2**30 pixels by default; film scans may be larger.
os.environ.setdefault("OPENCV_IO_MAX_IMAGE_PIXELS", str(2**40))

SOFTWARE_DEFAULT_DPI = (72.0, 96.0)
"""Resolutions software writes when it knows none (Pillow itself reports 72 dpi for a JPEG
whose EXIF has no resolution): such a tag is kept, its text ending ``(a software default)``."""
_MM_PER_UNIT = {"inch": 25.4, "cm": 10.0, "m": 1000.0}


class ScanError(ValueError):
    """A scan that cannot be read; the message names the file."""


@dataclass
class Scan:
    """A scan opened for windowed reading. Use :func:`open_scan`.

    Attributes
    ----------
    path : Path
    shape : tuple of int
        ``(rows, cols)`` at full resolution.
    dtype : numpy dtype
        Stored sample type (uint8 or uint16).
    samples : int
        1 for grey, 3 or 4 for colour (alpha is ignored).
    file_pixel_size_um : ((float, float), str) or None
        The pixel size the file declares, ``((um along col, um along row), text)``, the
        text naming the values, their unit and the tag (e.g. ``'1200 x 1200 per inch
        (TIFF XResolution/YResolution)'``); None where the file declares none, or only an
        aspect ratio (TIFF unit none, JFIF unit 0, PNG pHYs unit unknown). 72 and 96 dpi
        (:data:`SOFTWARE_DEFAULT_DPI`) are kept with ``' (a software default)'`` at the
        end of the text: they say nothing about the scan.
    """

    path: Path
    shape: tuple[int, int]
    dtype: np.dtype
    samples: int
    _reader: object
    file_pixel_size_um: tuple[tuple[float, float], str] | None = None

    @property
    def name(self) -> str:
        return self.path.name

    @property
    def max_value(self) -> float:
        """Full scale of the stored samples (255 or 65535)."""
        return float(np.iinfo(self.dtype).max) if np.issubdtype(self.dtype, np.integer) else 1.0

    def read_window(self, row0: int, col0: int, rows: int, cols: int,
                    fill: float | None = None) -> np.ndarray:
        """Grey float32 window of ``rows x cols`` pixels with top-left pixel ``(row0, col0)``.

        Parts outside the scan are filled with ``fill`` (default: NaN), so a window
        can straddle the border and callers see exactly which pixels are real.
        """
        r0, c0 = max(row0, 0), max(col0, 0)
        r1, c1 = min(row0 + rows, self.shape[0]), min(col0 + cols, self.shape[1])
        if (r0, c0, r1, c1) == (row0, col0, row0 + rows, col0 + cols) and rows > 0 and cols > 0:
            # inside the scan: nothing to fill (an overview's bands: no second copy of 100 MB)
            return np.asarray(_grey(self._reader.read(r0, r1, c0, c1)), dtype=np.float32)
        out = np.full((rows, cols), np.nan if fill is None else fill, dtype=np.float32)
        if r1 <= r0 or c1 <= c0:
            return out
        raw = self._reader.read(r0, r1, c0, c1)
        out[r0 - row0:r1 - row0, c0 - col0:c1 - col0] = _grey(raw)
        return out

    def overview(self, level: int, band_rows: int = 2048) -> np.ndarray:
        """Grey float32 image reduced by ``2**level`` with area averaging.

        Built band by band, so memory is one band plus the result. Pixel
        ``(r, c)`` of the overview covers full-resolution pixels
        ``[r * 2**level, (r + 1) * 2**level)``, so its centre is at full-resolution
        coordinate ``(r + 0.5) * 2**level - 0.5``.
        """
        k = 2 ** int(level)
        rows, cols = self.shape[0] // k, self.shape[1] // k
        if rows == 0 or cols == 0:
            raise ScanError(f"{self.path}: too small for overview level {level}")
        out = np.empty((rows, cols), dtype=np.float32)
        band = max(1, band_rows // k)
        for r in range(0, rows, band):
            nr = min(band, rows - r)
            if self.samples == 1 and k > 1:
                # grey: the block sums in integers, straight from the stored samples (no float
                # copy of the band; exact), then the mean rounded once to float32
                raw = self._reader.read(r * k, (r + nr) * k, 0, cols * k)
                out[r:r + nr] = _block_mean(raw.reshape(nr * k, cols * k), k)
                continue
            win = self.read_window(r * k, 0, nr * k, cols * k)
            out[r:r + nr] = win.reshape(nr, k, cols, k).mean(axis=(1, 3))
        return out

    def level_for(self, max_side_px: int) -> int:
        """Smallest overview level whose longer side is at most ``max_side_px``."""
        level = 0
        while max(self.shape) / 2 ** level > max_side_px:
            level += 1
        return level


def to_uint8(image: np.ndarray, low_pct: float = 0.5, high_pct: float = 99.5) -> np.ndarray:
    """Stretch a float image to uint8 between two percentiles (for SIFT and debug views)."""
    finite = image[np.isfinite(image)]
    if finite.size == 0:
        return np.zeros(image.shape, np.uint8)
    lo, hi = np.percentile(finite, [low_pct, high_pct])
    scale = 255.0 / max(hi - lo, 1e-6)
    return np.clip((np.nan_to_num(image, nan=lo) - lo) * scale, 0, 255).astype(np.uint8)


def open_scan(path: str | Path) -> Scan:
    """Open a scan (TIFF incl. BigTIFF, PNG, JPEG; 8 or 16 bit; grey or RGB).

    Raises
    ------
    ScanError
        When the file is missing, of an unknown kind, truncated or unreadable.
    """
    path = Path(path)
    if not path.is_file():
        raise ScanError(f"{path}: no such scan")
    suffix = path.suffix.lower()
    if suffix not in SCAN_SUFFIXES:
        raise ScanError(f"{path}: not a scan ({', '.join(SCAN_SUFFIXES)})")
    try:
        reader = _TiffReader(path) if suffix in (".tif", ".tiff") else _ArrayReader(path)
    except ScanError:
        raise
    except Exception as exc:  # every decoder has its own exception types
        raise ScanError(f"{path}: cannot be read as an image ({type(exc).__name__}: {exc})") from None
    if reader.dtype not in (np.uint8, np.uint16):
        raise ScanError(f"{path}: samples of type {reader.dtype} (expected 8 or 16 bit)")
    return Scan(path=path, shape=reader.shape, dtype=reader.dtype, samples=reader.samples,
                _reader=reader, file_pixel_size_um=_pixel_size(reader.resolution))


def _pixel_size(resolution) -> tuple[tuple[float, float], str] | None:
    """``((um_col, um_row), text)`` from a reader's ``(per_unit, unit, tag)``, or None."""
    if resolution is None:
        return None
    per_unit, unit, tag = resolution
    if unit not in _MM_PER_UNIT or not (np.all(np.isfinite(per_unit)) and min(per_unit) > 0):
        return None
    mm = _MM_PER_UNIT[unit]
    um = (1e3 * mm / per_unit[0], 1e3 * mm / per_unit[1])
    text = f"{per_unit[0]:g} x {per_unit[1]:g} per {unit} ({tag})"
    if all(any(abs(25.4e3 / u - k) < 0.5 for k in SOFTWARE_DEFAULT_DPI) for u in um):
        text += " (a software default)"
    return um, text


def _block_mean(raw: np.ndarray, k: int) -> np.ndarray:
    """Means of the ``k x k`` blocks of an integer image (its size a multiple of ``k``), float32.

    The sums are exact in integers (``uint32`` while ``k * k`` samples fit, ``uint64`` beyond)
    and the mean is rounded once to float32. The float32 mean of a float32 copy (before issue
    18i, and still for colour) is the same wherever its sums stay below 2**24 (16-bit blocks
    up to 16 x 16, 8-bit up to 256 x 256) and within float32 rounding beyond (tested); this
    takes 0.4x its time on the 11,500 px render's level 3 (no float copy of the band)."""
    h, w = raw.shape[0] // k, raw.shape[1] // k
    acc = np.uint32 if k * k * int(np.iinfo(raw.dtype).max) < 2 ** 32 else np.uint64
    s = raw.reshape(h, k, w * k).sum(axis=1, dtype=acc)         # k rows at a time, along whole rows
    s = s.reshape(h, w, k).sum(axis=2, dtype=acc)
    return (s * (1.0 / (k * k))).astype(np.float32)             # k * k a power of two: exact in float64


def _grey(raw: np.ndarray) -> np.ndarray:
    if raw.ndim == 2:
        return raw.astype(np.float32)
    if raw.shape[2] == 1:
        return raw[:, :, 0].astype(np.float32)
    return raw[:, :, :3].astype(np.float32) @ _LUMA


class _ArrayReader:
    """PNG/JPEG: decoded once into its stored (integer) type; windows are views."""

    def __init__(self, path: Path):
        import cv2

        data = np.fromfile(str(path), dtype=np.uint8)
        img = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
        if img is None:
            raise ScanError(f"{path}: cannot be decoded (truncated or not an image)")
        if img.ndim == 3:  # OpenCV decodes colour as BGR(A)
            img = img[:, :, [2, 1, 0]] if img.shape[2] >= 3 else img
        self.array = img
        self.shape = img.shape[:2]
        self.dtype = img.dtype
        self.samples = 1 if img.ndim == 2 else img.shape[2]
        self.resolution = _header_resolution(path)

    def read(self, r0, r1, c0, c1):
        return self.array[r0:r1, c0:c1]


def _header_resolution(path: Path):
    """``(per_unit, unit, tag)`` of a JPEG's or PNG's header, read by Pillow, or None.

    A JPEG's JFIF density is taken in its own unit (inch or cm; unit 0 is an aspect
    ratio only); without one, the ``dpi`` Pillow reads from the EXIF. A PNG's ``pHYs``
    in pixels per metre (Pillow's ``dpi`` is set only for that unit)."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(path) as im:         # lazy: the header only, no decoding
            info, fmt = dict(im.info), im.format
    except (OSError, ValueError, UnidentifiedImageError):
        return None                           # the pixels were decoded: a header Pillow refuses is no tag
    if fmt == "JPEG" and info.get("jfif_unit") in (1, 2) and "jfif_density" in info:
        return (tuple(map(float, info["jfif_density"])), {1: "inch", 2: "cm"}[info["jfif_unit"]],
                "JPEG JFIF density")
    if "dpi" not in info:
        return None
    dpi = tuple(float(d) for d in info["dpi"])
    if fmt == "PNG":
        return tuple(d / 0.0254 for d in dpi), "m", "PNG pHYs"
    return dpi, "inch", f"{fmt} EXIF resolution"


class _TiffReader:
    """TIFF/BigTIFF: memory map when uncompressed and contiguous, else decode only
    the tiles or strips a window touches."""

    def __init__(self, path: Path):
        import tifffile

        self.path = path
        self._tf = tifffile.TiffFile(str(path))
        page = self._tf.pages[0]
        self.page = page
        shape = page.shape
        self.samples = int(page.samplesperpixel)
        if page.planarconfig != 1 and self.samples > 1:  # planar RGB: rare in scans
            self.array = page.asarray()
            self.array = np.moveaxis(self.array, 0, -1) if self.array.shape[0] == self.samples else self.array
        else:
            self.array = None
            if page.is_memmappable:
                try:
                    self.array = self._tf.asarray(out="memmap")
                except Exception:  # memory mapping is an optimisation only
                    self.array = None
        self.shape = (int(shape[0]), int(shape[1]))
        self.dtype = np.dtype(page.dtype)
        self.resolution = _tiff_resolution(page)
        n_bytes = self.shape[0] * self.shape[1] * self.samples * self.dtype.itemsize
        if self.array is None:
            expected = len(page.dataoffsets)
            if expected == 0 or any(o + n > self._file_size() for o, n in
                                    zip(page.dataoffsets, page.databytecounts)):
                raise ScanError(f"{path}: truncated TIFF (image data runs past the end of the file)")
        elif self.array.size * self.dtype.itemsize < n_bytes:
            raise ScanError(f"{path}: truncated TIFF")
        if self.array is not None and page.is_memmappable:
            end = max(o + n for o, n in zip(page.dataoffsets, page.databytecounts))
            if end > self._file_size():
                raise ScanError(f"{path}: truncated TIFF (image data runs past the end of the file)")

    def _file_size(self) -> int:
        return os.path.getsize(self.path)

    def read(self, r0, r1, c0, c1):
        if self.array is not None:
            return np.asarray(self.array[r0:r1, c0:c1])
        page = self.page
        if page.is_tiled:
            th, tw = int(page.tilelength), int(page.tilewidth)
        else:
            th, tw = int(page.rowsperstrip or self.shape[0]), self.shape[1]
        n_across = -(-self.shape[1] // tw)
        out = np.empty((r1 - r0, c1 - c0, self.samples), dtype=self.dtype)
        for tr in range(r0 // th, (r1 - 1) // th + 1):
            for tc in range(c0 // tw, (c1 - 1) // tw + 1):
                seg = self._segment(tr * n_across + tc)
                # Intersection of the tile with the window, in scan pixels.
                y0, x0 = tr * th, tc * tw
                ya, yb = max(r0, y0), min(r1, y0 + seg.shape[0], self.shape[0])
                xa, xb = max(c0, x0), min(c1, x0 + seg.shape[1], self.shape[1])
                out[ya - r0:yb - r0, xa - c0:xb - c0] = seg[ya - y0:yb - y0, xa - x0:xb - x0]
        return out[:, :, 0] if self.samples == 1 else out


    def _segment(self, index: int) -> np.ndarray:
        """Tile or strip ``index`` decoded, ``(rows, cols, samples)``; the last ones decoded are kept
        (:data:`TILE_CACHE_BYTES`): a mark's windows (search, fit, look-alike) overlap, and
        each would decode the same tiles again."""
        cache = self.__dict__.setdefault("_segments", OrderedDict())
        seg = cache.get(index)
        if seg is not None:
            cache.move_to_end(index)
            return seg
        page, fh = self.page, self._tf.filehandle
        fh.seek(page.dataoffsets[index])
        data = fh.read(page.databytecounts[index])
        seg, _, _ = page.decode(data, index, jpegtables=page.jpegtables)
        seg = seg.reshape(seg.shape[-3], seg.shape[-2], seg.shape[-1])
        seg.flags.writeable = False
        if seg.nbytes <= TILE_CACHE_BYTES // 4:
            cache[index] = seg
            self._cached_bytes = getattr(self, "_cached_bytes", 0) + seg.nbytes
            while self._cached_bytes > TILE_CACHE_BYTES:
                self._cached_bytes -= cache.popitem(last=False)[1].nbytes
        return seg


TILE_CACHE_BYTES = 32 * 2 ** 20   # decoded tiles kept per open scan (a 512 px 16-bit tile is 0.5 MB)


def _tiff_resolution(page):
    """``(per_unit, unit, tag)`` of a TIFF page's resolution tags, or None (unit 'none':
    an aspect ratio only). ``ResolutionUnit`` missing means inch (the TIFF default)."""
    tags = page.tags
    if "XResolution" not in tags or "YResolution" not in tags:
        return None

    def value(tag):
        v = tags[tag].value
        return v[0] / v[1] if isinstance(v, tuple) else float(v)

    try:
        unit = int(tags["ResolutionUnit"].value) if "ResolutionUnit" in tags else 2
        per_unit = (value("XResolution"), value("YResolution"))
    except (ValueError, TypeError, ZeroDivisionError):
        return None
    return per_unit, {2: "inch", 3: "cm"}.get(unit), "TIFF XResolution/YResolution"
